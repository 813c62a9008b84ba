"""A picture of accuracy against image degradation: one example crop per degraded split above, ADD-S@0.1d and
MSSD@0.1d per degradation below, for two settings side by side.

    python scripts/plot_robustness.py --data /work/data/acc --split test --crop 000003/000001 \
        --before EVAL/base EVAL/dark ... --after EVAL/B07_base EVAL/B07_dark ... \
        --names clean dark ... --labels "exposure floor off" "min_brightness 0.7" --out robustness.png

The n-th ``--before`` and ``--after`` folders are ``kspecpose evaluate`` outputs on the split named by the n-th
``--names`` (``clean`` is ``--split`` itself, any other name ``<split>_<name>`` from ``scripts/degrade_split.py``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from robustness_table import mean_row  # scripts/ is on the path when a script runs


def main(argv: list[str] | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from PIL import Image

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True)
    p.add_argument("--split", default="test")
    p.add_argument("--crop", default="000000/000000", help="SCENE/IMAGE of the example crops")
    p.add_argument("--box", type=int, nargs=4, default=[160, 120, 480, 360], help="x0 y0 x1 y1 of the example crops")
    p.add_argument("--names", nargs="+", required=True)
    p.add_argument("--before", nargs="+", required=True)
    p.add_argument("--after", nargs="+", required=True)
    p.add_argument("--labels", nargs=2, default=["before", "after"])
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    if not len(a.names) == len(a.before) == len(a.after):
        p.error(f"--names, --before and --after need as many entries each, got {len(a.names)}, {len(a.before)}, {len(a.after)}")
    n = len(a.names)
    scene, im = a.crop.split("/")
    fig = plt.figure(figsize=(2.0 * n, 5.6))
    for i, name in enumerate(a.names):
        split = a.split if name == "clean" else f"{a.split}_{name}"
        path = next(iter(sorted((Path(a.data) / split / scene / "rgb").glob(f"{im}.*"))), None)
        if path is None:
            p.error(f"no image {im} in {Path(a.data) / split / scene / 'rgb'}")
        ax = fig.add_subplot(2, n, i + 1)
        ax.imshow(np.asarray(Image.open(path).convert("RGB").crop(tuple(a.box))))
        ax.set_title(name, fontsize=9)
        ax.axis("off")
    x = np.arange(n)
    for j, (col, title) in enumerate((("ADD-S@0.1d", "ADD-S@0.1d, %"), ("MSSD@0.1d", "MSSD@0.1d, %"))):
        ax = fig.add_subplot(2, 2, 3 + j)
        b = [float(mean_row(Path(d))[col]) for d in a.before]
        c = [float(mean_row(Path(d))[col]) for d in a.after]
        ax.bar(x - 0.2, b, 0.4, color="0.6", label=a.labels[0])
        ax.bar(x + 0.2, c, 0.4, color="tab:blue", label=a.labels[1])
        ax.set_xticks(x, a.names, rotation=45, ha="right", fontsize=8)
        ax.set_title(title, fontsize=10)
        ax.set_ylim(0, 100)
        ax.grid(axis="y", alpha=0.3)
        if j == 0:
            ax.legend(fontsize=8, loc="lower left")
    fig.suptitle(f"training-free cascade, GT boxes, {a.data}/{a.split} and degraded copies", fontsize=10)
    fig.tight_layout()
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(a.out, dpi=110)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
