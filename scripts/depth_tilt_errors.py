"""Where a part's pose errors lie: depth, sideways, and the tilt of its long axis, per instance and by apparent size.

    python scripts/depth_tilt_errors.py DATA --results eval/template/results_bop19.csv --object shaft
    python scripts/depth_tilt_errors.py DATA --split test --results R.csv --object 4 --worst 20

For an elongated part a pose can look aligned while it is wrong in depth and tilt together (a thinner, farther, more
tilted rod projects to the same length); the ADD-S table does not show which. For each GT instance at least
``--min-visib`` visible that has an estimate (matched like ``kspecpose.evaluation.starts.match_to_instances``), this
prints the depth error ``dz`` (estimate minus truth, mm: positive is too far), the sideways error, the angle between
the estimated and the true long axis (the model axis of its largest extent in models_info.json, taken modulo its
direction), and the axis' tilt from the viewing ray, then medians by apparent size (longer side of the visible box).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import torch


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data_root", type=Path)
    ap.add_argument("--split", default="test")
    ap.add_argument("--results", type=Path, required=True, help="a results_bop19.csv of kspecpose evaluate")
    ap.add_argument("--object", required=True, help="obj_id or name")
    ap.add_argument("--min-visib", type=float, default=0.3)
    ap.add_argument("--worst", type=int, default=15, help="print this many instances, largest |dz| first")
    a = ap.parse_args()
    from kspecpose.data.bop import BopDataset, resolve_obj_ids
    from kspecpose.evaluation.starts import match_to_instances, read_bop19_csv

    ds = BopDataset(a.data_root, a.split)
    (obj,) = resolve_obj_ids([a.object], a.data_root / "models")
    info = json.loads((a.data_root / "models" / "models_info.json").read_text())[str(obj)]
    axis = int(torch.tensor([info["size_x"], info["size_y"], info["size_z"]]).argmax())
    results = read_bop19_csv(a.results)
    rows = []
    for i in range(len(ds)):
        sc = ds[i]
        got = match_to_instances(results.get((int(sc.scene_id), int(sc.im_id)), []), sc.obj_ids, sc.t)
        for g, est in got.items():
            if int(sc.obj_ids[g]) != obj or float(sc.visib_fract[g]) < a.min_visib:
                continue
            a_gt, a_est = sc.R[g][:, axis].double(), est.R[:, axis].double()
            t_gt = sc.t[g].double()
            d = est.t.double() - t_gt
            box = sc.bbox_visib[g]
            rows.append(dict(
                scene=int(sc.scene_id), im=int(sc.im_id), box=float((box[2:] - box[:2]).max()),
                dz=float(d[2]), side=float(d[:2].norm()),
                axis_err=math.degrees(math.acos(min(1.0, abs(float(a_gt @ a_est))))),
                tilt=math.degrees(math.acos(min(1.0, abs(float(a_gt @ (t_gt / t_gt.norm())))))),
            ))
    if not rows:
        raise SystemExit(f"no matched instance of object {obj} in {a.results}")
    rows.sort(key=lambda r: -abs(r["dz"]))
    print(f"object {obj} ({getattr(ds.models[obj], 'name', obj)}), long axis {'xyz'[axis]}, {len(rows)} instances\n")
    print("| scene | image | box px | dz mm | sideways mm | axis error ° | axis tilt from the ray ° |\n|---|---|---|---|---|---|---|")
    for r in rows[: a.worst]:
        print(f"| {r['scene']} | {r['im']} | {r['box']:.0f} | {r['dz']:+.1f} | {r['side']:.1f} | {r['axis_err']:.1f} | {r['tilt']:.1f} |")
    print("\n| box px | instances | median abs dz mm | too far / too near (|dz| > 5 mm) | median axis error ° |\n|---|---|---|---|---|")
    for lo, hi in ((0, 40), (40, 80), (80, 160), (160, 1e9), (60, 1e9)):
        sel = [r for r in rows if lo <= r["box"] < hi]
        if not sel:
            continue
        dz = torch.tensor([r["dz"] for r in sel])
        ax = torch.tensor([r["axis_err"] for r in sel])
        label = f">= {lo}" if hi > 1e8 else f"{lo}-{hi:.0f}"
        print(f"| {label} | {len(sel)} | {float(dz.abs().median()):.1f} | {int((dz > 5).sum())} / {int((dz < -5).sum())} | {float(ax.median()):.1f} |")


if __name__ == "__main__":
    main()
