"""Plot ``benchmarks/detector_curve.py --json`` lines: recall@IoU0.5 (right id) and mAP@0.5 against training minutes.

Lines with ``cpu_min`` (CPU-time checkpoints of one thread) are solid; lines with ``wall_min`` (wall-clock
checkpoints of a run on both cores, added by hand to the JSON) are dashed.

    python benchmarks/plot_detector_curve.py curve.jsonl docs/images/detector_curve.png
"""

from __future__ import annotations

import json
import sys
from collections import defaultdict
from pathlib import Path


def main() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    src, dst = Path(sys.argv[1]), Path(sys.argv[2])
    runs: dict[str, list[dict]] = defaultdict(list)
    for line in src.read_text().splitlines():
        if line.strip():
            r = json.loads(line)
            if r.get("cpu_min") is not None or r.get("wall_min") is not None:
                r["minutes"] = r["cpu_min"] if r.get("cpu_min") is not None else r["wall_min"]
                wall = " [wall-min]" if r.get("cpu_min") is None else ""
                runs[f"{r['label']} ({r['ids']}){wall}"].append(r)
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    def at_threshold(r: dict) -> float:
        # The recall at the checkpoint's own score threshold (older lines: 0.5, in the key's name).
        return next(v for k, v in r.items() if k.startswith("recall@0.5 (score >="))

    cuts = sorted({k.split(">=")[1].strip(" )") for rs in runs.values() for r in rs for k in r if k.startswith("recall@0.5 (score >=")})
    cut_title = f"recall@IoU0.5, score >= {cuts[0]}" if len(cuts) == 1 else "recall@IoU0.5, at each run's score threshold"
    keys = [(at_threshold, cut_title), (lambda r: r["recall@0.5 (any score)"], "recall@IoU0.5, any score"),
            (lambda r: r["mAP@0.5"], "mAP@0.5")]
    for ax, (value, title) in zip(axes, keys):
        for name, rs in sorted(runs.items()):
            rs = sorted(rs, key=lambda r: r["minutes"])
            ax.plot([0] + [r["minutes"] for r in rs], [0] + [value(r) for r in rs], marker="o", label=name,
                    linestyle="--" if name.endswith("[wall-min]") else "-")
        ax.set_xlabel("training minutes")
        ax.set_title(title)
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="upper left")
    fig.suptitle("Detector learning curves, built-in test split (80 images, 280 instances >= 30 % visible); "
                 "solid: CPU-minutes of one thread, dashed: wall-minutes on both cores")
    fig.tight_layout()
    from kspecpose.atomic import atomic_write

    atomic_write(dst, lambda tmp: fig.savefig(tmp, dpi=110))


if __name__ == "__main__":
    main()
