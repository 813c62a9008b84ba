"""How large a verification gain must be before the refiners' guard believes it: the guard's operating curve.

    python scripts/guard_margin.py DATA_ROOT [--split calib] [--max-images 32] [--moves 16]

The guard (``PoseEstimator(guard=True)``, :func:`kspecpose.coarse.keep_better`) keeps a refined pose where its raw
verification is above its start's (a tie keeps the start); a margin would ask for a gain above ``margin``. A
refiner that has not learned moves a good pose by a few millimetres and degrees in no useful direction. This script plays that refiner: from each pose of the training-free
cascade (GT visible boxes) it makes ``--moves`` random moves of the size such a refiner makes (``--rot-deg`` about a
random axis through the centre, ``--xy-mm`` sideways, ``--z-mm`` in depth; the defaults are of the size by which the
CPU-trained refiners moved template poses, docs/accuracy.md), verifies every moved pose the same way, and counts per
margin:

- *false accepts*: moves the guard would keep that are further from the truth (ADD-S error up by more than 1 %
  of the diameter) -- the poses it must refuse;
- *true accepts*: moves it would keep that are closer to the truth (down by more than 1 % of the diameter).

Use a split that is not the test split (e.g. ``kspecpose generate split=calib seed=2000``).
"""

from __future__ import annotations

import argparse
import math

import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix
from tqdm.auto import tqdm

from kspecpose.data.bop import BopDataset
from kspecpose.metrics import add_s
from kspecpose.pipeline import PoseEstimator


def random_moves(R: torch.Tensor, t: torch.Tensor, n: int, rot_deg: float, xy_mm: float, z_mm: float, gen: torch.Generator):
    """``n`` moves of each pose: a rotation of ``rot_deg`` about a random camera axis and a Gaussian shift (mm).

    Returns (N * n, 3, 3), (N * n, 3), pose-major.
    """
    N = R.shape[0]
    axis = torch.randn(N * n, 3, generator=gen)
    axis = axis / axis.norm(dim=1, keepdim=True) * math.radians(rot_deg)
    dR = axis_angle_to_rotation_matrix(axis)
    shift = torch.randn(N * n, 3, generator=gen) * torch.tensor([xy_mm, xy_mm, z_mm])
    return dR @ R.repeat_interleave(n, 0), t.repeat_interleave(n, 0) + shift


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data_root")
    ap.add_argument("--split", default="calib")
    ap.add_argument("--max-images", type=int, default=32)
    ap.add_argument("--min-visib-fract", type=float, default=0.3)
    ap.add_argument("--moves", type=int, default=16)
    ap.add_argument("--rot-deg", type=float, default=2.0)
    ap.add_argument("--xy-mm", type=float, default=1.0)
    ap.add_argument("--z-mm", type=float, default=4.0)
    ap.add_argument("--margins", type=float, nargs="+", default=[0.0, 0.002, 0.005, 0.01, 0.02, 0.03])
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    ds = BopDataset(args.data_root, args.split)
    models = ds.models
    est = PoseEstimator(models, rough="template")
    points = {i: m.sample_points(300, seed=0) for i, m in models.items()}
    gen = torch.Generator().manual_seed(args.seed)
    gains, changes = [], []
    for idx in tqdm(range(min(len(ds), args.max_images)), desc="guard margin"):
        sc = ds[idx]
        keep = [g for g in range(sc.num_instances) if int(sc.obj_ids[g]) in models and float(sc.visib_fract[g]) >= args.min_visib_fract]
        if not keep:
            continue
        n = len(keep)
        b, ids = sc.bbox_visib[keep], sc.obj_ids[keep]
        x = sc.image[None].expand(n, -1, -1, -1)
        K = sc.K[None].expand(n, 3, 3).float()
        res = est.rough(x, K, b, ids, exact_boxes=True)
        R0, t0 = res.R.float(), res.t.float()
        R1, t1 = random_moves(R0, t0, args.moves, args.rot_deg, args.xy_mm, args.z_mm, gen)
        # As the guard does: the cascade's own verification of its poses against the moved poses' in the box.
        view = est.verifier.view(x, K, b)
        rows = torch.arange(n).repeat_interleave(args.moves)
        v1 = est.verifier(view, rows, ids[rows], R1, t1).raw
        gains.append(v1 - res.verification.raw.to(v1)[rows])
        for j, g in enumerate(keep):
            m, pts = models[int(ids[j])], points[int(ids[j])]
            R_gt, t_gt = sc.R[g : g + 1].float(), sc.t[g : g + 1].float()
            e0 = add_s(R0[j : j + 1], t0[j : j + 1], R_gt, t_gt, pts)
            sl = slice(j * args.moves, (j + 1) * args.moves)
            e1 = add_s(R1[sl], t1[sl], R_gt.expand(args.moves, 3, 3), t_gt.expand(args.moves, 3), pts)
            changes.append((e1 - e0) / float(m.diameter))
    gain, change = torch.cat(gains), torch.cat(changes)
    worse, better = change > 0.01, change < -0.01
    print(f"{int(gain.numel())} moves of {int(gain.numel()) // args.moves} poses ({args.rot_deg} deg, {args.xy_mm} mm sideways, "
          f"{args.z_mm} mm in depth): {int(worse.sum())} further from the truth by > 0.01 d, {int(better.sum())} closer")
    print(f"exact ties (gain 0: the moved pose draws the same edges): {int((gain == 0).sum())}")
    q = torch.quantile(gain, torch.tensor([0.5, 0.9, 0.95, 0.99]))
    print("verification gain of the moves: median {:.4f}, 90 % {:.4f}, 95 % {:.4f}, 99 % {:.4f}".format(*q.tolist()))
    print("| a move is kept when its gain is | moves kept | false accepts (further) | true accepts (closer) |\n|---|---|---|---|")
    rules = [(">= 0 (ties kept)", gain >= 0)] + [(f"> {mg:g}", gain > mg) for mg in args.margins]
    for rule, kept in rules:
        print(f"| {rule} | {int(kept.sum())} ({100.0 * float(kept.float().mean()):.1f} %) | {int((kept & worse).sum())} "
              f"({100.0 * float((kept & worse).sum()) / max(int(worse.sum()), 1):.1f} % of the further) | {int((kept & better).sum())} "
              f"({100.0 * float((kept & better).sum()) / max(int(better.sum()), 1):.1f} % of the closer) |")


if __name__ == "__main__":
    main()
