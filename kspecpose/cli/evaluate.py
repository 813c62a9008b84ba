"""``kspecpose evaluate``: per-object ADD / ADD-S / AUC / MSSD / MSPD tables, a BOP19 results CSV and the iteration curve."""

from __future__ import annotations

import logging
import sys
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

log = logging.getLogger(__name__)

MODES = ("cascade", "rough", "template", "refine", "edge_align", "refine+edge_align")


def run(cfg: DictConfig):
    """Run one evaluation as configured (``conf/evaluate.yaml``); returns the :class:`EvaluationReport`."""
    import torch

    from kspecpose.data.bop import BopDataset
    from kspecpose.evaluation.report import write_report
    from kspecpose.evaluation.runner import NoiseProtocol, evaluate_cascade, evaluate_noisy_init
    from kspecpose.pipeline import PoseEstimator

    if cfg.mode not in MODES:
        raise ValueError(f"mode: expected one of {', '.join(MODES)}, got {cfg.mode!r}")
    dataset = BopDataset(cfg.data_root, cfg.split)
    models = dataset.models
    if cfg.objects is not None:
        from kspecpose.data.scenes import resolve_models

        wanted = set(resolve_models(list(cfg.objects)))
        models = {k: v for k, v in models.items() if k in wanted}
    ckpt = Path(cfg.checkpoint_dir) if cfg.checkpoint_dir else None
    names = {k: getattr(m, "name", f"obj_{k:06d}") for k, m in models.items()}
    kw = dict(max_images=cfg.max_images, min_visib_fract=float(cfg.min_visib_fract), num_points=int(cfg.num_points))
    if cfg.mode == "template":
        if cfg.boxes not in ("gt", "detector"):
            raise ValueError(f"boxes: expected gt or detector, got {cfg.boxes!r}")
        est = PoseEstimator.from_checkpoints(
            detector=(ckpt / "detect.ckpt") if cfg.boxes == "detector" and ckpt is not None else None,
            rough="template",
            objects=models,
            device=cfg.device,
            template=OmegaConf.to_container(cfg.template, resolve=True),
        )
        if cfg.boxes == "detector" and est.detector is None:
            raise ValueError("mode=template boxes=detector needs checkpoint_dir with detect.ckpt (or boxes=gt)")
        tables = evaluate_cascade(est, dataset, models, boxes=cfg.boxes, **kw)
    elif cfg.mode in ("cascade", "rough"):
        est = PoseEstimator.from_checkpoints(
            detector=(ckpt / "detect.ckpt") if cfg.mode == "cascade" and cfg.boxes == "detector" else None,
            rough=ckpt / "rough.ckpt",
            refiner=(ckpt / "refine.ckpt") if cfg.mode == "cascade" and (ckpt / "refine.ckpt").is_file() else None,
            objects=models,
            n_iter=cfg.n_iter,
            edge_align=bool(cfg.edge_align) and cfg.mode == "cascade",
            render_backend=cfg.render_backend,
            device=cfg.device,
        )
        boxes = "gt" if cfg.mode == "rough" else cfg.boxes
        tables = evaluate_cascade(est, dataset, models, boxes=boxes, **kw)
    else:
        from kspecpose.refine import EdgeAlignRefiner

        refine = None
        if cfg.mode in ("refine", "refine+edge_align"):
            from kspecpose.lit import RefinerModule

            module = RefinerModule.load_from_checkpoint(str(ckpt / "refine.ckpt"), map_location=torch.device("cpu"), objects=models)
            post = EdgeAlignRefiner(models) if cfg.mode == "refine+edge_align" else None
            refine = module.make_refiner(n_iter=cfg.n_iter, render_backend=cfg.render_backend, post=post)
        else:
            refine = EdgeAlignRefiner(models)
        n = NoiseProtocol(**OmegaConf.to_container(cfg.noise))  # type: ignore[arg-type]
        tables = evaluate_noisy_init(refine, dataset, models, noise=n, seed=int(cfg.seed), **kw)
    title = cfg.title or f"kspecpose evaluate: mode={cfg.mode}, {cfg.data_root}/{cfg.split}"
    rep = write_report(cfg.output_dir, tables, names, float(cfg.add_threshold), float(cfg.add_s_threshold), title=title)
    return rep


def main(argv: list[str] | None = None) -> int:
    from kspecpose.training import compose_config

    logging.basicConfig(level=logging.INFO, format="%(message)s")
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in ("-h", "--help"):
        print("usage: kspecpose evaluate [key=value ...]   (see conf/evaluate.yaml)")
        return 0
    try:
        cfg = compose_config(argv, config_name="evaluate")
        rep = run(cfg)
    except (FileNotFoundError, ValueError) as exc:
        print(f"kspecpose evaluate: {exc}", file=sys.stderr)
        return 2
    print(rep.markdown())
    print(f"wrote {cfg.output_dir}/table.md, table.csv, iterations.csv, per_instance.csv, results_bop19.csv")
    return 0
