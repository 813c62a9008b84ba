"""Plot the curves of ``scripts/refine_overfit.py``: the fixed crops' rotation and translation errors against steps.

    python scripts/plot_overfit.py --out docs/images/accuracy/refine_overfit.png "frozen=runs/C1.csv" "batch stats=runs/B3.csv"
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", help="LABEL=CSV")
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args(argv)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from kspecpose.atomic import atomic_write

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for spec in a.runs:
        label, _, path = spec.partition("=")
        if not path:
            raise SystemExit(f"{spec!r}: expected LABEL=CSV")
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
        if not rows:
            raise SystemExit(f"{path}: no rows")
        steps = [int(r["step"]) for r in rows]
        for ax, key in zip(axes, ("rot1", "trans1")):
            (line,) = ax.plot(steps, [float(r[f"train_{key}"]) for r in rows], marker="o", ms=3, label=f"{label}: training crops")
            ax.plot(steps, [float(r[f"held_{key}"]) for r in rows], ls="--", color=line.get_color(), label=f"{label}: held-out")
    axes[0].set_ylabel("rotation error after 1 iteration, deg")
    axes[1].set_ylabel("translation error after 1 iteration, mm")
    for ax in axes:
        ax.set_xlabel("training steps on the fixed crops")
        ax.grid(alpha=0.3)
        ax.set_ylim(bottom=0)
    axes[1].legend(fontsize=7)
    fig.suptitle("The refiner fitted to a few fixed crops, scored in eval mode (as at test time)", fontsize=10)
    fig.tight_layout()
    atomic_write(a.out, lambda tmp: fig.savefig(tmp, dpi=110), suffix=".png")
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
