"""The same instances posed on a split and on its degraded copy, side by side: what a degradation costs, as pictures.

    python scripts/plot_paired_poses.py /work/data/acc --splits test test_clutter \
        --results EVAL/base/results_bop19.csv EVAL/clutter/results_bop19.csv --object shaft --rows 4 --out pairs.png

Each row is one GT instance (at least 30 % visible and ``--min-box`` px): per split its crop with the matched
estimate's edges drawn, titled with its ADD-S in diameters, green where it passes 0.1 d and red where not.
Estimates are matched as ``kspecpose evaluate`` matches them (bop_toolkit's, :func:`results_common.match_scene`).
Rows are chosen by ``--pick``: ``lost`` (right on the first split, wrong on the second; the default), ``kept``,
``gained`` or ``any``; the first ``--rows`` in split order.
"""

from __future__ import annotations

import argparse

import numpy as np
from results_common import adds_in_diameters, match_scene, open_split  # scripts/ is on the path when a script runs

from kspecpose.data.bop import resolve_obj_ids


def main(argv: list[str] | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from kspecpose.viz.overlay import draw_pose_overlay

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("data_root")
    p.add_argument("--splits", nargs="+", required=True, help="the split and its copies (the same GT)")
    p.add_argument("--results", nargs="+", required=True, help="one results_bop19.csv per split")
    p.add_argument("--object", default=None, help="only this obj_id or name")
    p.add_argument("--pick", choices=("lost", "kept", "gained", "any"), default="lost")
    p.add_argument("--rows", type=int, default=4)
    p.add_argument("--min-box", type=float, default=0.0)
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    if len(a.splits) != len(a.results) or len(a.splits) < 2:
        p.error(f"--splits and --results need as many entries each, at least 2; got {len(a.splits)} and {len(a.results)}")
    opened = [open_split(a.data_root, s, [r], 500) for s, r in zip(a.splits, a.results)]
    ds0, _, points, diameters = opened[0]
    want = set(resolve_obj_ids([a.object], ds0.root / "models")) if a.object is not None else None
    rows = []
    for idx in range(len(ds0)):
        scenes = [o[0][idx] for o in opened]
        matched = [match_scene(o[1][0].estimate_scene(s), s, points, diameters, 0.3) for o, s in zip(opened, scenes)]
        s0 = scenes[0]
        for g in range(s0.num_instances):
            b = s0.bbox_visib[g]
            if float(s0.visib_fract[g]) < 0.3 or (want is not None and int(s0.obj_ids[g]) not in want):
                continue
            if max(float(b[2] - b[0]), float(b[3] - b[1])) < a.min_box:
                continue
            errs = [adds_in_diameters(m[g], s, g, points, diameters) if g in m else float("inf") for m, s in zip(matched, scenes)]
            ok = [e < 0.1 for e in errs]
            pick = {"lost": ok[0] and not ok[-1], "kept": ok[0] and ok[-1], "gained": not ok[0] and ok[-1], "any": True}[a.pick]
            if pick:
                rows.append((scenes, matched, g, errs))
        if len(rows) >= a.rows:
            break
    if not rows:
        raise SystemExit(f"plot_paired_poses.py: no instance is '{a.pick}' between {a.splits[0]} and {a.splits[-1]}")
    rows = rows[: a.rows]
    n = len(a.splits)
    fig, axes = plt.subplots(len(rows), n, figsize=(2.6 * n, 2.6 * len(rows)), squeeze=False)
    for r, (scenes, matched, g, errs) in enumerate(rows):
        for c, (s, m, err) in enumerate(zip(scenes, matched, errs)):
            img = (s.image.permute(1, 2, 0).numpy() * 255.0 + 0.5).astype(np.uint8)
            if g in m:
                img = draw_pose_overlay(img, s.K, [m[g]], ds0.models)
            b = s.bbox_visib[g]
            cx, cy = float(b[0] + b[2]) / 2, float(b[1] + b[3]) / 2
            h = 0.75 * max(float(b[2] - b[0]), float(b[3] - b[1])) + 8
            H, W = img.shape[:2]
            x0, y0, x1, y1 = int(max(cx - h, 0)), int(max(cy - h, 0)), int(min(cx + h, W)), int(min(cy + h, H))
            ax = axes[r, c]
            ax.imshow(img[y0:y1, x0:x1])
            ax.axis("off")
            label = "not posed" if g not in m else f"ADD-S {err:.2f} d"
            ax.set_title(f"{a.splits[c]}: {label}", fontsize=8, color="tab:green" if err < 0.1 else "tab:red")
    what = ", ".join(ds0.models[o].name for o in sorted(want)) if want is not None else "instances"
    fig.suptitle(f"{what}: {a.pick}", fontsize=9)
    fig.tight_layout()
    fig.savefig(a.out, dpi=110)
    print(f"wrote {a.out} ({len(rows)} rows)")


if __name__ == "__main__":
    main()
