"""``train(cfg)``: build a stage's datamodule, LightningModule, callbacks and trainer from a Hydra config and fit.

Kept apart from ``@hydra.main`` (``train.py``) so that tests and other programs can call it with a composed config.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import hydra
import pytorch_lightning as pl
import torch
from omegaconf import DictConfig, OmegaConf, open_dict

from kspecpose.atomic import atomic_write

log = logging.getLogger(__name__)

CONFIG_DIR = Path(__file__).resolve().parents[1] / "conf"


@dataclass
class TrainResult:
    """What a training run leaves behind.

    Attributes:
        metrics: final logged metrics (``trainer.callback_metrics``) as floats.
        checkpoint: the stage checkpoint written to ``checkpoint_dir`` (or the last checkpoint), if any.
        output_dir: where logs and checkpoints went.
    """

    metrics: dict[str, float] = field(default_factory=dict)
    checkpoint: Path | None = None
    output_dir: Path | None = None


def compose_config(overrides: list[str] | None = None, config_name: str = "config") -> DictConfig:
    """Compose the project's Hydra config outside ``@hydra.main`` (tests, notebooks, other programs).

    Example:
        >>> cfg = compose_config(["stage=rough"])
        >>> cfg.stage_name
        'rough'
    """
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    if GlobalHydra.instance().is_initialized():
        GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose(config_name=config_name, overrides=list(overrides or []))


def _instantiate_dict(cfg: DictConfig | None) -> list[Any]:
    if not cfg:
        return []
    return [hydra.utils.instantiate(c) for c in cfg.values() if c is not None and "_target_" in c]


def _atomic_save_checkpoint(trainer: pl.Trainer, path: Path) -> None:
    atomic_write(path, lambda tmp: trainer.save_checkpoint(str(tmp)))


def _resolve_ckpt_path(cfg: DictConfig) -> str | None:
    ckpt = cfg.get("ckpt_path")
    if ckpt in (None, "", "none"):
        return None
    if ckpt == "last":
        last = Path(cfg.paths.output_dir) / "checkpoints" / "last.ckpt"
        if last.is_file():
            log.info("resuming from %s", last)
            return str(last)
        log.info("ckpt_path=last but %s does not exist: starting fresh", last)
        return None
    if not Path(ckpt).is_file():
        raise FileNotFoundError(f"ckpt_path: checkpoint {ckpt} not found")
    return str(ckpt)


def _fill_num_classes(cfg: DictConfig, models: Any) -> None:
    """``model.net.num_classes: null`` means "the data's largest obj_id + 1" (a detector that labels a user's own parts)."""
    if OmegaConf.select(cfg, "model.net.num_classes", default="missing") is not None:
        return
    if not models:
        raise ValueError("model.net.num_classes is null (the data's largest obj_id + 1), but the datamodule has no objects: set it")
    with open_dict(cfg):
        cfg.model.net.num_classes = max(int(k) for k in models) + 1
    log.info("model.net.num_classes = %d (largest obj_id + 1)", cfg.model.net.num_classes)


def train(cfg: DictConfig) -> TrainResult:
    """Train one stage as the config says.

    Args:
        cfg: a composed config (see ``conf/config.yaml``), e.g. from :func:`compose_config`.

    Returns:
        :class:`TrainResult` with the final metrics and checkpoint path.
    """
    pl.seed_everything(int(cfg.seed), workers=True)
    output_dir = Path(cfg.paths.output_dir)
    output_dir.mkdir(parents=True, exist_ok=True)
    log.info("stage %s, output in %s", cfg.stage_name, output_dir)

    datamodule: pl.LightningDataModule = hydra.utils.instantiate(cfg.data)
    models = getattr(datamodule, "models", None)
    _fill_num_classes(cfg, models)
    # Passed after instantiation: as an instantiate kwarg Hydra would turn each ObjectModel into a DictConfig.
    module: pl.LightningModule = hydra.utils.instantiate(cfg.model, _partial_=True)(objects=models)

    fast = bool(cfg.trainer.get("fast_dev_run", False))
    callbacks = _instantiate_dict(cfg.get("callbacks"))
    loggers = [] if fast else _instantiate_dict(cfg.get("logger"))
    if not loggers:
        # LearningRateMonitor refuses to run without a logger (fast_dev_run, logger=none).
        callbacks = [c for c in callbacks if not isinstance(c, pl.callbacks.LearningRateMonitor)]
    trainer: pl.Trainer = hydra.utils.instantiate(cfg.trainer, callbacks=callbacks, logger=loggers or False)

    trainer.fit(module, datamodule=datamodule, ckpt_path=_resolve_ckpt_path(cfg))
    if cfg.get("test"):
        trainer.test(module, datamodule=datamodule)

    result = TrainResult(output_dir=output_dir)
    result.metrics = {k: float(v) for k, v in trainer.callback_metrics.items() if torch.is_tensor(v) and v.numel() == 1}
    if cfg.get("checkpoint_dir"):
        path = Path(cfg.checkpoint_dir) / f"{cfg.stage_name}.ckpt"
        _atomic_save_checkpoint(trainer, path)
        log.info("wrote %s", path)
        result.checkpoint = path
    else:
        for cb in callbacks:
            if isinstance(cb, pl.callbacks.ModelCheckpoint) and cb.last_model_path:
                result.checkpoint = Path(cb.last_model_path)
    return result


def config_to_yaml(cfg: DictConfig) -> str:
    return OmegaConf.to_yaml(cfg, resolve=False)
