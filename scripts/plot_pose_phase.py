"""The refiner's pose phase against steps, from CSV logs: training pose loss and validation errors per iteration.

Each run is ``LABEL=RUN_DIR`` (a ``python train.py stage=refine ... logger=csv`` output dir). Left: ``train/loss_pose``
(a running mean over 50 logged steps; L1 in diameters and cosine on their own scales). Right: the validation mean
translation error at the start (``val/trans_err_mm_it0``, dotted) and after the last iteration (solid).

    python scripts/plot_pose_phase.py --out docs/images/accuracy/pose_phase.png "L1=runs/pose_l1" "cosine=runs/pose_cos"
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from device_accuracy import latest_metrics_csv, read_log  # noqa: E402  (the CSVLogger readers the GPU run uses)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", help="LABEL=RUN_DIR")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from kspecpose.atomic import atomic_write

    fig, (ax_l, ax_t) = plt.subplots(1, 2, figsize=(10, 3.6))
    for k, spec in enumerate(args.runs):
        label, _, d = spec.partition("=")
        csv_path = latest_metrics_csv(Path(d))
        if csv_path is None:
            raise SystemExit(f"{d}: no csv/version_*/metrics.csv (train with logger=csv)")
        log = read_log(csv_path)
        colour = f"C{k}"
        loss = log.get("train/loss_pose", [])
        if loss:
            v = np.convolve([p[1] for p in loss], np.ones(50) / 50, mode="valid") if len(loss) >= 50 else [p[1] for p in loss]
            ax_l.plot([p[0] for p in loss][len(loss) - len(v) :], v, color=colour, label=label)
        it0 = log.get("val/trans_err_mm_it0", [])
        last = log.get("val/trans_err_mm", [])
        ax_t.plot([p[0] for p in it0], [p[1] for p in it0], color=colour, ls=":", lw=1)
        ax_t.plot([p[0] for p in last], [p[1] for p in last], color=colour, marker="o", ms=3, label=f"{label}: after the iterations")
        print(f"{label}: " + ", ".join(f"step {s} {e:.1f} mm" for s, e in last))
    ax_l.set_title("training pose loss (running mean)")
    ax_l.set_xlabel("step")
    ax_l.legend(fontsize=7)
    ax_t.set_title("validation translation error (dotted: the start)")
    ax_t.set_xlabel("step")
    ax_t.set_ylabel("mm")
    ax_t.legend(fontsize=7)
    fig.tight_layout()
    atomic_write(args.out, lambda tmp: fig.savefig(tmp, dpi=90))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
