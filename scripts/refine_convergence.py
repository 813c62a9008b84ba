"""The learned refiner's convergence study: accuracy and mask IoU against training minutes.

Evaluates each checkpoint a timed training run saved (``python train.py stage=refine ... `` with the
``timed_checkpoint`` callback of conf/callbacks/timed.yaml) on a BOP split, from two kinds of start:

- the paper's noisy-init protocol (GT + 0.3 rad, 10 mm, 80 mm noise; Table III's setting), and
- the training-free path's poses (a ``kspecpose evaluate mode=template boxes=gt`` run's results_bop19.csv),
  or any other stage's (``--starts_name rough`` with a ``mode=rough`` run's results), reporting before / after
  the refiner and after the verification guard;

and the mask IoU of the segmentation head on the split's crops (paper noise). ``--post edge_align`` runs
EdgeAlignRefiner after the learned iterations (as ``mode=refine+edge_align`` and ``edge_align=true`` do). Writes
``convergence.csv`` (one row per checkpoint, start and object) and ``convergence.png``.

    python scripts/refine_convergence.py --run_dir runs/refine --data_root D --split test \\
        --template_results E/results_bop19.csv --out docs/convergence
"""

from __future__ import annotations

import argparse
import csv
import io
from pathlib import Path

import torch


def _minutes(run_dir: Path, ckpt: Path) -> float:
    # Hydra writes the run's config when it starts; each timed checkpoint's mtime is when it was saved.
    configs = list(run_dir.rglob(".hydra/config.yaml"))
    if not configs:
        return float("nan")
    return (ckpt.stat().st_mtime - min(p.stat().st_mtime for p in configs)) / 60.0


def mask_iou_on_split(module, masked, n: int, render_backend: str) -> float:
    """Mean IoU of the mask head on ``n`` crops of the split (a BopDataset with masks), started from the paper's noise."""
    from refine_crops import checkpoint_crops

    from kspecpose.data import RefineBatch
    from kspecpose.losses import mask_iou
    from kspecpose.models.refine_net import RefineNet

    ds = checkpoint_crops(module.hparams, masked, seed=12345, render_backend=render_backend)
    ious = []
    module.net.eval()
    with torch.no_grad():
        for s in range(0, min(n, len(ds)), 16):
            b = RefineBatch.collate([ds[i] for i in range(s, min(s + 16, n, len(ds)))])
            out = module.net(RefineNet.make_input(b.image, b.edges_init, b.mask_init))
            ious.append(mask_iou(out.mask_logits, b.mask_visib))
    return float(torch.cat(ious).mean())


def main(argv: list[str] | None = None) -> None:
    from kspecpose.coarse import PoseVerifier
    from kspecpose.data import BopDataset
    from kspecpose.atomic import atomic_write_text
    from kspecpose.evaluation.report import build_report
    from kspecpose.evaluation.runner import NoiseProtocol, evaluate_noisy_init
    from kspecpose.evaluation.starts import starts_from_results
    from kspecpose.lit import RefinerModule
    from kspecpose.refine import EdgeAlignRefiner

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run_dir", required=True, help="the training run's output dir (holds .hydra/ and checkpoints/timed/)")
    ap.add_argument("--checkpoints", nargs="*", help="default: RUN_DIR/checkpoints/timed/*.ckpt")
    ap.add_argument("--data_root", required=True)
    ap.add_argument("--split", default="test")
    ap.add_argument("--template_results", help="results_bop19.csv of kspecpose evaluate mode=template boxes=gt on the split")
    ap.add_argument("--out", required=True)
    ap.add_argument("--max_images", type=int, default=None)
    ap.add_argument("--mask_crops", type=int, default=160)
    ap.add_argument("--render_backend", default="torch")
    ap.add_argument("--starts_name", default="template", help="what --template_results holds, for the table (e.g. rough)")
    ap.add_argument("--post", choices=["none", "edge_align"], default="none", help="a training-free step after the refiner")
    a = ap.parse_args(argv)

    run_dir = Path(a.run_dir)
    ckpts = [Path(c) for c in a.checkpoints] if a.checkpoints else sorted((run_dir / "checkpoints" / "timed").glob("*.ckpt"))
    if not ckpts:
        raise SystemExit(f"{run_dir}/checkpoints/timed: no checkpoints (train with +callbacks=timed)")
    dataset = BopDataset(a.data_root, a.split)
    masked = BopDataset(a.data_root, a.split, load_masks=True)
    models = dataset.models
    names = {k: m.name for k, m in models.items()}
    kw = dict(max_images=a.max_images, min_visib_fract=0.3, progress=False)
    # The template starts and the guard's verifier are the same for every checkpoint.
    template = (starts_from_results(a.template_results), PoseVerifier(models)) if a.template_results else None
    rows: list[dict[str, object]] = []
    for ckpt in sorted(ckpts, key=lambda p: p.stat().st_mtime):
        module = RefinerModule.load_from_checkpoint(str(ckpt), map_location="cpu", objects=models)
        minutes = _minutes(run_dir, ckpt)
        post = EdgeAlignRefiner(models) if a.post == "edge_align" else None
        refine = module.make_refiner(render_backend=a.render_backend, post=post) if module.phase == 2 else None
        iou = mask_iou_on_split(module, masked, a.mask_crops, a.render_backend)
        base = {"checkpoint": ckpt.name, "minutes": round(minutes, 1), "phase": module.phase, "mask_iou": round(iou, 3)}
        print(f"{ckpt.name}: {minutes:.1f} min, phase {module.phase}, mask IoU {iou:.3f}", flush=True)
        if refine is None:
            rows.append({**base, "start": "-", "object": "mean"})
            continue
        runs = [("noisy_init", evaluate_noisy_init(refine, dataset, models, noise=NoiseProtocol(), **kw))]
        if template is not None:
            runs.append((a.starts_name, evaluate_noisy_init(refine, dataset, models, starts=template[0], verifier=template[1], **kw)))
        for start, tables in runs:
            last = refine.n_iter + (post is not None)  # the post-step's pose is one more step
            steps = {"before": 0, "after": last}
            if start != "noisy_init":
                steps["guarded"] = last + 1
            for label, step in steps.items():
                rep = build_report({k: e.at_step(step) for k, e in tables.items()}, names)
                for r in rep.rows:
                    rows.append({**base, "start": start, "step": label, "object": r["object"], "instances": r["instances"],
                                 "ADD@0.1d": r["ADD@0.1d"], "ADD-S@0.1d": r["ADD-S@0.1d"], "ADD-S@0.01d": r["ADD-S@0.01d"],
                                 "mean_te_mm": r["mean_te_mm"], "mean_re_deg": r["mean_re_deg"]})
                mean = next(r for r in rep.rows if r["object"] == "mean")
                print(f"  {start:10s} {label:8s} ADD@0.1d {mean['ADD@0.1d']}  ADD-S@0.1d {mean['ADD-S@0.1d']}  te {mean['mean_te_mm']} mm", flush=True)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(dict.fromkeys(k for r in rows for k in r)))  # every column, first-seen order
    w.writeheader()
    w.writerows(rows)
    path = Path(a.out) / "convergence.csv"
    atomic_write_text(path, buf.getvalue())
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
