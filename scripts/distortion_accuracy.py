"""What a lens's distortion costs the training-free poses, and what undistorting first gets back.

    python scripts/distortion_accuracy.py DATA_ROOT [--split test] [--dist -0.25,0.08,0,0] [--max-images 20] \
        [--working-range 133.33,900] [--overlay out.png]

The split's images are renders (a pinhole, no distortion). Each is bent as a lens with ``--dist`` (OpenCV's k1, k2,
p1, p2[, k3, ...]) would take it (:func:`kspecpose.geometry.distortion.distort_image`), its visible masks with it,
and each instance's GT visible box is that of its bent mask, as a labelled photo's would be. The training-free
cascade (``PoseEstimator(rough="template")``, the exact boxes as ``kspecpose evaluate boxes=gt`` gives them) then
runs three times per image:

- ``clean``: the render and its own boxes (the reference);
- ``distorted``: the bent photo with K alone (a user who does not pass the lens's coefficients);
- ``dist given``: the bent photo with ``estimate(..., dist=)`` (``kspecpose predict --dist``): undistorted with K
  kept, the boxes with it;
- ``round trip``: the render bent and undistorted again, with its own boxes: what the two resamplings of this
  synthetic test cost by themselves (a real photo is resampled once, by the undistortion).

Printed: ADD@0.1d, ADD-S@0.1d (BOP ADI), MSSD@0.1d and the median translation error per mode, over the instances at
least ``--min-visib`` visible in the render whose bent mask is not empty, and per object; how far the lens moved
their box centres. Nothing is tuned by this script.
"""

from __future__ import annotations

import argparse
from collections import defaultdict

import torch
from tqdm.auto import tqdm

from kspecpose.data.bop import BopDataset, mask_bbox_xywh
from kspecpose.geometry import bop_bbox_to_box, symmetry_transforms
from kspecpose.geometry.distortion import distort_image, undistort_image
from kspecpose.metrics import add, add_s, mssd, translation_error
from kspecpose.pipeline import PoseEstimator

MODES = ("clean", "round trip", "distorted", "dist given")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data_root")
    ap.add_argument("--split", default="test")
    ap.add_argument("--dist", default="-0.25,0.08,0,0", help="OpenCV coefficients k1,k2,p1,p2[,k3,...]")
    ap.add_argument("--max-images", type=int, default=20)
    ap.add_argument("--min-visib", type=float, default=0.3)
    ap.add_argument("--working-range", default="133.33,900", help="ZMIN,ZMAX in mm, as `kspecpose evaluate` sets it for the split, or 'none'")
    ap.add_argument("--overlay", default=None, help="PNG: the image where undistorting first gained most, posed without and with the coefficients")
    a = ap.parse_args()
    dist = torch.tensor([[float(v) for v in a.dist.split(",")]])
    ds = BopDataset(a.data_root, a.split, load_masks=True)
    models = ds.models
    template = {} if a.working_range == "none" else {"verify": {"working_range": [float(v) for v in a.working_range.split(",")]}}
    est = PoseEstimator(models, rough="template", template=template)
    points = {i: m.sample_points(500, seed=0) for i, m in models.items()}
    syms = {i: symmetry_transforms(m.symmetries or {}, 10.0) for i, m in models.items()}
    hits: dict[str, dict[str, list[float]]] = {m: defaultdict(list) for m in MODES}
    per_obj: dict[tuple[str, str], list[float]] = defaultdict(list)
    moved: list[float] = []
    overlay = None
    for idx in tqdm(range(min(len(ds), a.max_images)), desc="distortion"):
        sc = ds[idx]
        K = sc.K.float()
        bent = distort_image(sc.image[None].float(), K[None], dist)[0].clamp(0, 1)
        bent_masks = distort_image(sc.masks_visib[None].float(), K[None], dist, mode="nearest")[0] > 0.5
        keep, bent_boxes = [], []
        for g in range(sc.num_instances):
            if int(sc.obj_ids[g]) not in models or float(sc.visib_fract[g]) < a.min_visib:
                continue
            bbox = mask_bbox_xywh(bent_masks[g].numpy())
            if bbox[2] < 0:  # nothing of it left in the photo
                continue
            keep.append(g)
            bent_boxes.append(bop_bbox_to_box(torch.tensor(bbox, dtype=torch.float32)))
        if not keep:
            continue
        ids = sc.obj_ids[keep]
        b_clean, b_bent = sc.bbox_visib[keep].float(), torch.stack(bent_boxes)
        moved += ((b_bent[:, :2] + b_bent[:, 2:]) / 2 - (b_clean[:, :2] + b_clean[:, 2:]) / 2).norm(dim=1).tolist()
        # The bent photo undistorted again: what estimate(dist=) computes inside, posed here from the render's boxes.
        round_trip = undistort_image(bent[None], K[None], dist)[0].clamp(0, 1)
        runs = {
            "clean": est.estimate(sc.image, K, boxes=b_clean, obj_ids=ids, exact_boxes=True),
            "round trip": est.estimate(round_trip, K, boxes=b_clean, obj_ids=ids, exact_boxes=True),
            "distorted": est.estimate(bent, K, boxes=b_bent, obj_ids=ids, exact_boxes=True),
            "dist given": est.estimate(bent, K, boxes=b_bent, obj_ids=ids, exact_boxes=True, dist=dist[0]),
        }
        gained = 0
        for mode, poses in runs.items():
            for j, g in enumerate(keep):
                oid = int(ids[j])
                m, p = models[oid], poses[j]
                R, t = p.R[None].float(), p.t[None].float()
                Rg, tg = sc.R[g : g + 1].float(), sc.t[g : g + 1].float()
                d = float(m.diameter)
                sR, st = syms[oid]
                row = hits[mode]
                row["add"].append(float(add(R, t, Rg, tg, points[oid]) < 0.1 * d))
                row["adds"].append(float(add_s(R, t, Rg, tg, points[oid]) < 0.1 * d))
                row["mssd"].append(float(mssd(R, t, Rg, tg, points[oid], sR, st) < 0.1 * d))
                row["te"].append(float(translation_error(t, tg)))
                per_obj[(mode, m.name)].append(row["adds"][-1])
                gained += {"dist given": 1, "distorted": -1}.get(mode, 0) * int(row["adds"][-1])
        # The picture: the image where undistorting first gained the most poses (ADD-S), the first one on a tie.
        if a.overlay and (overlay is None or gained > overlay[0]):
            overlay = (gained, bent, round_trip, K, runs)
    n = len(hits["clean"]["adds"])
    if n == 0:
        raise SystemExit("distortion_accuracy.py: no instance to score")
    mv = torch.tensor(moved)
    print(f"\n{n} instances; dist = {dist[0].tolist()}; the lens moved their box centres by median {mv.median():.1f} px, "
          f"90 % {torch.quantile(mv, 0.9):.1f} px, max {mv.max():.1f} px\n")
    print("| images | ADD@0.1d | ADD-S@0.1d | MSSD@0.1d | median te, mm |\n|---|---|---|---|---|")
    for mode in MODES:
        r = hits[mode]
        pct = {k: 100.0 * sum(v) / len(v) for k, v in r.items() if k != "te"}
        print(f"| {mode} | {pct['add']:.1f} | {pct['adds']:.1f} | {pct['mssd']:.1f} | {torch.tensor(r['te']).median():.1f} |")
    names = sorted({name for _, name in per_obj})
    print("\nADD-S@0.1d by object:\n\n| object | " + " | ".join(MODES) + " |\n" + "|---" * (len(MODES) + 1) + "|")
    for name in names:
        cells = [per_obj[(mode, name)] for mode in MODES]
        print(f"| {name} ({len(cells[0])}) | " + " | ".join(f"{100.0 * sum(c) / len(c):.1f}" for c in cells) + " |")
    if overlay is not None:
        write_overlay(a.overlay, *overlay[1:], models)


def write_overlay(path: str, bent: torch.Tensor, und: torch.Tensor, K: torch.Tensor, runs, models) -> None:
    import numpy as np
    from PIL import Image

    from kspecpose.atomic import atomic_write
    from kspecpose.viz import draw_pose_overlay

    def u8(x: torch.Tensor) -> np.ndarray:
        return (x.clamp(0, 1).permute(1, 2, 0) * 255).round().to(torch.uint8).numpy()

    left = draw_pose_overlay(u8(bent), K, runs["distorted"], models)
    right = draw_pose_overlay(u8(und), K, runs["dist given"], models)
    pic = np.concatenate([left, np.full((left.shape[0], 8, 3), 255, np.uint8), right], axis=1)
    atomic_write(path, lambda tmp: Image.fromarray(pic).save(tmp), suffix=".png")
    print(f"\nwrote {path}: left, the bent photo posed with K alone; right, undistorted first (dist given)")


if __name__ == "__main__":
    main()
