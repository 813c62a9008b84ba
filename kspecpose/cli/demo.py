"""``kspecpose demo``: the main job end to end on the built-in parts, resumable step by step.

1. generate a synthetic specular BOP dataset of the five built-in parts (train and test splits);
2. train the detector, the box classifier that labels its boxes, the rough stage and the refiner
   (``experiment=cpu_quick``), writing ``checkpoints/<stage>.ckpt``;
3. evaluate the cascade on the test split (paper Table I: ADD@0.1d, ADD-S@0.01d, ...), the training-free cascade
   on the same images, and where the cascade's poses are lost (the rough net alone from GT boxes, each refiner
   iteration, what the detector found: :mod:`kspecpose.evaluation.diagnosis`);
4. predict one test image and write an overlay picture.
"""

from __future__ import annotations

import logging
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from omegaconf import DictConfig, OmegaConf

from kspecpose.atomic import atomic_write

if TYPE_CHECKING:
    from kspecpose.evaluation.report import EvaluationReport
    from kspecpose.training import TrainResult

log = logging.getLogger("kspecpose.demo")


def generate_splits(cfg: DictConfig) -> list:
    """Generate (or complete) the train and test splits under ``cfg.data_root``; returns each split's result."""
    from kspecpose.cli.generate import compose as compose_generate
    from kspecpose.cli.generate import run as run_generate

    results = []
    for split, scenes, seed in (("train", cfg.train_scenes, cfg.seed), ("test", cfg.test_scenes, cfg.seed + 1000)):
        g = compose_generate(
            [
                f"output_dir={cfg.data_root}",
                f"split={split}",
                f"num_scenes={scenes}",
                f"images_per_scene={cfg.images_per_scene}",
                f"seed={seed}",
                f"num_workers={cfg.num_workers}",
                *[str(o) for o in cfg.get("generate_overrides", [])],
            ]
        )
        res = run_generate(g)
        print(f"[demo] {split}: {res.num_scenes} scenes, {res.images} images ({res.generated} scenes new) in {res.seconds:.0f} s")
        results.append(res)
    return results


def train_stage(cfg: DictConfig, stage: str, extra: list[str] | None = None) -> TrainResult:
    """Train one stage on the generated train split into ``checkpoint_dir/<stage>.ckpt`` (kept if it exists).

    ``extra`` overrides come after the config's ``train_overrides[stage]``. A kept checkpoint gives a result with no
    metrics.
    """
    from kspecpose.training import TrainResult, compose_config, train

    ckpt = Path(cfg.checkpoint_dir) / f"{stage}.ckpt"
    if ckpt.is_file():
        print(f"[demo] {ckpt} exists: skipping stage {stage} (delete it to retrain)")
        return TrainResult(checkpoint=ckpt)
    start = time.perf_counter()
    result = train(compose_config(stage_overrides(cfg, stage, extra)))
    shown = {k: round(v, 3) for k, v in sorted(result.metrics.items()) if k.startswith("val/")}
    print(f"[demo] stage {stage}: {time.perf_counter() - start:.0f} s, {shown}")
    return result


def stage_overrides(cfg: DictConfig, stage: str, extra: list[str] | None = None) -> list[str]:
    """The ``train.py`` overrides of :func:`train_stage`: the stage on the generated train split, then ``extra``."""
    return [
        f"stage={stage}",
        f"experiment={cfg.experiment}",
        "data=bop",
        f"data.root={cfg.data_root}",
        f"checkpoint_dir={cfg.checkpoint_dir}",
        f"paths.output_dir={Path(cfg.output_dir) / 'runs' / stage}",
        "ckpt_path=last",
        f"seed={cfg.seed}",
        *[str(o) for o in cfg.train_overrides.get(stage, [])],
        *(extra or []),
    ]


def evaluate_mode(cfg: DictConfig, mode: str = "cascade", boxes: str = "detector") -> Path:
    """``kspecpose evaluate`` on the test split into ``output_dir/eval/<mode>[_gt_boxes]/``; returns that folder."""
    return evaluate_report(cfg, mode, boxes)[0]


def evaluate_report(cfg: DictConfig, mode: str = "cascade", boxes: str = "detector") -> tuple[Path, EvaluationReport]:
    """:func:`evaluate_mode`, and the report it printed."""
    from kspecpose.cli.evaluate import run as run_evaluate
    from kspecpose.training import compose_config

    name = mode if boxes == "detector" else f"{mode}_gt_boxes"
    out = Path(cfg.output_dir) / "eval" / name
    ecfg = compose_config(
        [
            f"mode={mode}",
            f"boxes={boxes}",
            f"data_root={cfg.data_root}",
            "split=test",
            f"checkpoint_dir={cfg.checkpoint_dir}",
            f"max_images={cfg.evaluate_images}",
            f"output_dir={out}",
            # Quoted: an unquoted '=' in a value is an override parse error.
            f"title='kspecpose demo: mode={mode} boxes={boxes}'",
            *[str(o) for o in cfg.get("evaluate_overrides", [])],
        ],
        config_name="evaluate",
    )
    rep = run_evaluate(ecfg)
    print(f"[demo] mode={mode} boxes={boxes} ({out / 'table.md'})")
    print(rep.markdown())
    return out, rep


def draw_overlay(cfg: DictConfig) -> Path:
    """The cascade's poses on the first test image, drawn into ``output_dir/overlay.png``."""
    import numpy as np
    from PIL import Image

    from kspecpose.data.bop import BopDataset
    from kspecpose.pipeline import PoseEstimator
    from kspecpose.viz import draw_pose_overlay

    ds = BopDataset(cfg.data_root, "test")
    scene = ds[0]
    est = PoseEstimator.from_checkpoint_dir(cfg.checkpoint_dir, objects=ds.models)
    image = (scene.image.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
    poses = est.estimate(image, scene.K)
    pic = draw_pose_overlay(image, scene.K, poses, est.objects)
    out = Path(cfg.output_dir) / "overlay.png"
    atomic_write(out, lambda tmp: Image.fromarray(pic).save(tmp))
    print(f"[demo] {len(poses)} poses in scene {scene.scene_id} image {scene.im_id}; overlay: {out}")
    return out


def run(cfg: DictConfig) -> None:
    start = time.perf_counter()
    from kspecpose.evaluation.diagnosis import diagnose_cascade

    generate_splits(cfg)
    train_s: dict[str, float] = {}
    for stage in cfg.stages:
        kept = (Path(cfg.checkpoint_dir) / f"{stage}.ckpt").is_file()
        t0 = time.perf_counter()
        train_stage(cfg, str(stage))
        if not kept:
            train_s[str(stage)] = time.perf_counter() - t0
    table, cascade = evaluate_report(cfg)
    # Beside the learned cascade (far from trained on a CPU budget), the training-free cascade on the same images:
    # what a CPU user can rely on today.
    template = evaluate_report(cfg, "template", "gt") if cfg.template_table else None
    if cfg.get("diagnose", True):
        # A Table I of zeros says nothing of which stage lost the poses: the rough net alone from exact boxes, and
        # the cascade's own steps, tell them apart.
        rough = evaluate_report(cfg, "rough", "gt")[1] if "rough" in cfg.stages else None
        with open(table / "results_bop19.csv") as f:
            returned = max(0, sum(1 for line in f if line.strip()) - 1)  # the header
        diag = diagnose_cascade(cascade, rough, template[1] if template else None, train_s, estimates=returned)
        print("[demo] " + diag.text())
    overlay = draw_overlay(cfg)
    print(f"[demo] done in {(time.perf_counter() - start) / 60:.1f} min: table {table / 'table.md'}"
          + (f", training-free {template[0] / 'table.md'}" if template else "") + f", overlay {overlay}")


def main(argv: list[str] | None = None) -> int:
    from kspecpose.training import compose_config

    logging.basicConfig(level=logging.INFO, format="%(message)s")
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in ("-h", "--help"):
        print(__doc__)
        print(OmegaConf.to_yaml(compose_config([], config_name="demo")))
        return 0
    run(compose_config(argv, config_name="demo"))
    return 0
