"""How much of each part's visible outline the image edges show, grey-level Canny against colour Canny.

    python scripts/outline_recall.py DATA --split test
    python scripts/outline_recall.py DATA --split test --low 0.05 --high 0.1

The training-free cascade sees a part only through its Canny edges. For every GT instance at least ``--min-visib``
visible, the crop the verification reads (``--pad`` times the visible box's longer side, resampled to ``--size`` px)
is cut from the image; the outline of the visible mask (BOP ``mask_visib``) is compared with the crop's edges, and
the share of outline pixels within ``--within`` px of an edge is the *outline recall*. *Clutter* is the share of edge
pixels among the crop's pixels more than 3 px outside the mask (edges a pose must not be drawn to). Printed as one
Markdown row per part, for ``image_edges(color=False)`` and ``image_edges(color=True)`` at the same thresholds.
"""

from __future__ import annotations

import argparse
import glob
import json
import os

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from scipy.ndimage import binary_erosion, distance_transform_edt

from kspecpose.edges import image_edges


def _crop(a: np.ndarray, x0: int, y0: int, S: int) -> np.ndarray:
    # A square window of a (H, W[, C]) array, edge-replicated (image) or zero-filled (mask) past the borders.
    H, W = a.shape[:2]
    pad = [(max(0, -y0), max(0, y0 + S - H)), (max(0, -x0), max(0, x0 + S - W))] + [(0, 0)] * (a.ndim - 2)
    p = np.pad(a, pad, mode="edge" if a.ndim == 3 else "constant")
    return p[y0 + pad[0][0]: y0 + pad[0][0] + S, x0 + pad[1][0]: x0 + pad[1][0] + S]


def instance_rows(root: str, split: str, size: int, pad: float, min_visib: float, low: float, high: float, within: float,
                  min_brightness: float = 0.0):
    """(obj_id, recall grey, recall colour, clutter grey, clutter colour) per GT instance."""
    scenes = sorted(glob.glob(os.path.join(root, split, "*", "scene_gt.json")))
    if not scenes:
        raise SystemExit(f"outline_recall: no {root}/{split}/*/scene_gt.json (a BOP split with mask_visib is expected)")
    rows = []
    for gt_path in scenes:
        sd = os.path.dirname(gt_path)
        gt = json.load(open(gt_path))
        info = json.load(open(os.path.join(sd, "scene_gt_info.json")))
        for im_id, insts in gt.items():
            rgb = glob.glob(os.path.join(sd, "rgb", f"{int(im_id):06d}.*"))
            img = np.asarray(Image.open(rgb[0]).convert("RGB")).astype(np.float32) / 255.0
            for k, (g, inf) in enumerate(zip(insts, info[im_id])):
                if inf["visib_fract"] < min_visib:
                    continue
                mask = np.asarray(Image.open(os.path.join(sd, "mask_visib", f"{int(im_id):06d}_{k:06d}.png"))) > 127
                x, y, w, h = inf["bbox_visib"]
                S = max(2, int(round(max(w, h) * pad)))
                x0, y0 = int(round(x + w / 2 - S / 2)), int(round(y + h / 2 - S / 2))
                t = torch.from_numpy(_crop(img, x0, y0, S)).permute(2, 0, 1)[None]
                t = F.interpolate(t, size=(size, size), mode="bilinear", align_corners=False, antialias=True)
                m = torch.from_numpy(_crop(mask, x0, y0, S).astype(np.float32))[None, None]
                m = F.interpolate(m, size=(size, size), mode="bilinear", align_corners=False)[0, 0].numpy() > 0.5
                outline = m & ~binary_erosion(m)
                ring = ~m & (distance_transform_edt(~m) > 3)
                out = []
                for color in (False, True):
                    e = image_edges(t, low, high, 1.0, color=color, min_brightness=min_brightness)[0, 0].numpy() > 0.5
                    d = distance_transform_edt(~e)
                    out.append((float((d[outline] <= within).mean()) if outline.any() else np.nan, float(e[ring].mean()) if ring.any() else np.nan))
                rows.append((int(g["obj_id"]), out[0][0], out[1][0], out[0][1], out[1][1]))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data_root")
    ap.add_argument("--split", default="test")
    ap.add_argument("--size", type=int, default=160, help="crop side, px (the verification's crop_size)")
    ap.add_argument("--pad", type=float, default=1.3, help="crop side / the visible box's longer side (the verification's pad)")
    ap.add_argument("--min-visib", type=float, default=0.3)
    ap.add_argument("--low", type=float, default=0.1, help="Canny low threshold")
    ap.add_argument("--high", type=float, default=0.2, help="Canny high threshold")
    ap.add_argument("--within", type=float, default=1.5, help="px from an edge that counts an outline pixel as seen")
    ap.add_argument("--min-brightness", type=float, default=0.0, help="image_edges' exposure floor (0: off)")
    a = ap.parse_args()
    rows = np.array(instance_rows(a.data_root, a.split, a.size, a.pad, a.min_visib, a.low, a.high, a.within,
                                  a.min_brightness), dtype=np.float64)
    print(f"{a.data_root}/{a.split}: Canny {a.low} / {a.high}, crops {a.size} px at pad {a.pad}, outline within {a.within} px\n")
    print("| obj_id | instances | outline recall, grey | outline recall, colour | clutter, grey | clutter, colour |")
    print("|---|---|---|---|---|---|")
    for o in sorted(set(rows[:, 0].astype(int))) + ["all"]:
        r = rows if o == "all" else rows[rows[:, 0] == o]
        cells = " | ".join(f"{100 * np.nanmean(r[:, i]):.1f} %" for i in (1, 2, 3, 4))
        print(f"| {o} | {len(r)} | {cells} |")


if __name__ == "__main__":
    main()
