"""The stage modules as ``train.py`` builds them from the Hydra configs, with random weights (speed does not depend
on them): benchmarks time the shipped configuration (nets, crop sizes, detector arch, in-loop renderer) of an
experiment instead of hand-picked look-alikes."""

from __future__ import annotations

from typing import Any, Mapping

import hydra
import torch
from omegaconf import DictConfig

from kspecpose.training import compose_config

# The two settings the project ships: the paper's sizes and the README's main job (`kspecpose demo`).
EXPERIMENTS = ("paper", "cpu_quick")


def stage_config(stage: str, experiment: str, overrides: tuple[str, ...] = ()) -> DictConfig:
    """The composed training config of ``stage`` under ``experiment`` (what ``train.py stage=... experiment=...`` sees)."""
    return compose_config([f"stage={stage}", f"experiment={experiment}", *overrides])


def stage_module(stage: str, experiment: str, models: Mapping[int, Any], overrides: tuple[str, ...] = ()) -> tuple[Any, DictConfig]:
    """(LightningModule with random weights, its config), instantiated as :func:`kspecpose.training.train` does."""
    cfg = stage_config(stage, experiment, overrides)
    module = hydra.utils.instantiate(cfg.model, _partial_=True)(objects=dict(models))
    return module, cfg


def optimizer_of(module: Any) -> torch.optim.Optimizer:
    """The optimizer ``configure_optimizers`` returns, with or without a scheduler around it."""
    out = module.configure_optimizers()
    return out["optimizer"] if isinstance(out, dict) else out


def describe(stage: str, cfg: DictConfig) -> str:
    """A short label of what the config builds for ``stage``."""
    net = cfg.model.net
    if stage == "detect":
        return f"{net.arch}"
    if stage == "rough":
        return f"{net.backbone} {cfg.data.crop_size} px"
    return f"FlowNetS x{net.width} {cfg.data.crop_size} px, {cfg.model.render_backend} in-loop renderer"
