"""Validation mask IoU of refiner runs against training minutes, from their CSV logs.

Each run is ``LABEL=RUN_DIR`` (a ``paths.output_dir`` of ``python train.py stage=refine[_pretrain] callbacks=timed``):
the IoU comes from ``RUN_DIR/csv/**/metrics.csv``, and the minutes from the run's timed checkpoints
(``checkpoints/timed/step_*.ckpt``, whose save times against the run's start give its steps per minute).
``--losses`` adds a second panel: each run's training mask loss (a running mean over ``--window`` logged steps)
beside its validation mask loss, which shows a run that fits its training crops and no longer the validation's.

    python scripts/plot_mask_iou.py --out docs/images/accuracy/mask_iou_minutes.png \\
        "width 0.25=runs/w025" "width 0.5=runs/w05"
"""

from __future__ import annotations

import argparse
import csv
import re
from pathlib import Path


def iou_by_step(run_dir: Path) -> list[tuple[int, float]]:
    """``(step, val/mask_iou)`` of every validation in the run's CSV logs."""
    out = []
    for f in sorted(run_dir.glob("csv/**/metrics.csv")):
        for row in csv.DictReader(f.open()):
            if row.get("val/mask_iou"):
                out.append((int(row["step"]), float(row["val/mask_iou"])))
    return sorted(out)


def mask_losses(run_dir: Path, window: int) -> tuple[list[tuple[int, float]], list[tuple[int, float]]]:
    """``(step, train/loss_mask)`` as a running mean over ``window`` logged steps, and ``(step, val/loss_mask)``."""
    train, val = [], []
    for f in sorted(run_dir.glob("csv/**/metrics.csv")):
        for row in csv.DictReader(f.open()):
            if row.get("train/loss_mask"):
                train.append((int(row["step"]), float(row["train/loss_mask"])))
            if row.get("val/loss_mask"):
                val.append((int(row["step"]), float(row["val/loss_mask"])))
    train.sort()
    smooth = [(s, sum(v for _, v in train[max(0, i - window + 1) : i + 1]) / len(train[max(0, i - window + 1) : i + 1]))
              for i, (s, _) in enumerate(train)]
    return smooth, sorted(val)


def checkpoint_minutes(run_dir: Path) -> list[tuple[int, float]]:
    """``(step, wall-clock minutes since the run started)`` of each timed checkpoint, by step."""
    ckpts = sorted((run_dir / "checkpoints" / "timed").glob("step_*.ckpt"))
    configs = list(run_dir.rglob(".hydra/config.yaml"))
    if not ckpts or not configs:
        raise SystemExit(f"{run_dir}: needs checkpoints/timed/step_*.ckpt and .hydra/config.yaml (a callbacks=timed run)")
    start = min(p.stat().st_mtime for p in configs)
    return sorted((int(re.findall(r"\d+", c.stem)[0]), (c.stat().st_mtime - start) / 60.0) for c in ckpts)


def minutes_at(step: int, points: list[tuple[int, float]]) -> float:
    """Minutes at ``step``, linear between the checkpoints (the rate changes at the IoU gate) and beyond the ends
    along the nearest segment; one checkpoint: through the start."""
    if len(points) == 1:
        s1, m1 = points[0]
        return m1 * step / max(1, s1)
    k = 1
    while k < len(points) - 1 and step > points[k][0]:
        k += 1
    (s0, m0), (s1, m1) = points[k - 1], points[k]
    return m0 + (m1 - m0) * (step - s0) / max(1, s1 - s0)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", help="LABEL=RUN_DIR")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--gate", type=float, default=0.85)
    ap.add_argument("--ymin", type=float, default=0.0, help="lower end of the IoU axis")
    ap.add_argument("--losses", action="store_true", help="a second panel: training against validation mask loss")
    ap.add_argument("--window", type=int, default=50, help="--losses: running-mean window, logged steps")
    args = ap.parse_args(argv)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from kspecpose.atomic import atomic_write

    fig, axes = plt.subplots(1, 2 if args.losses else 1, figsize=(13 if args.losses else 7, 4), squeeze=False)
    ax = axes[0, 0]
    for k, spec in enumerate(args.runs):
        label, _, d = spec.partition("=")
        run = Path(d)
        pts = iou_by_step(run)
        if not pts:
            raise SystemExit(f"{run}: no val/mask_iou in csv/**/metrics.csv")
        cp = checkpoint_minutes(run)
        rate = (cp[-1][0] - cp[0][0]) / max(1e-9, 60 * (cp[-1][1] - cp[0][1])) if len(cp) > 1 else cp[0][0] / max(1e-9, 60 * cp[0][1])
        ax.plot([minutes_at(s, cp) for s, _ in pts], [v for _, v in pts], marker="o", ms=3, label=f"{label} ({rate:.1f} steps/s)")
        print(f"{label}: {rate:.2f} steps/s; " + ", ".join(f"step {s} {minutes_at(s, cp):.1f} min {v:.3f}" for s, v in pts))
        if args.losses:
            train, val = mask_losses(run, args.window)
            colour = f"C{k}"
            axes[0, 1].plot([minutes_at(s, cp) for s, _ in train], [v for _, v in train], color=colour, lw=1, alpha=0.7,
                            label=f"{label}: training")
            axes[0, 1].plot([minutes_at(s, cp) for s, _ in val], [v for _, v in val], color=colour, ls="--", marker="o", ms=3,
                            label=f"{label}: validation")
    ax.axhline(args.gate, color="grey", ls="--", lw=1, label=f"gate {args.gate:g}")
    ax.set_xlabel("training minutes (wall clock, including the one-off precompute)")
    ax.set_ylabel("validation mask IoU (paper noise)")
    ax.set_ylim(args.ymin, 1)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    if args.losses:
        axes[0, 1].set_xlabel(ax.get_xlabel())
        axes[0, 1].set_ylabel("mask loss (BCE + Dice)")
        axes[0, 1].set_ylim(0, 0.8)
        axes[0, 1].grid(alpha=0.3)
        axes[0, 1].legend(fontsize=8)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(args.out, lambda tmp: fig.savefig(tmp, dpi=110), suffix=".png")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
