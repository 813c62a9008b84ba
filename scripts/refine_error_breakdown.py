"""What keeps a refiner's poses from ADD@0.1d: the error per axis after each iteration, and ADD if one part were exact.

Builds refiner crops of a BOP split from the paper's noisy starts (as validation does), refines them on the fixed
crops, and prints for each iteration the mean |error| in x, y and z (mm, camera frame, against the GT's symmetric
equivalent nearest in rotation), the median depth error in % of the depth, the mean rotation error, and the share
under ADD@0.1d as it is, with the translation replaced by the GT's, and with the rotation replaced by the GT's.

    python scripts/refine_error_breakdown.py CKPT --data_root DATA --split test --crops 96 --n_iter 4
"""

from __future__ import annotations

import argparse

import torch


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint")
    ap.add_argument("--data_root", required=True)
    ap.add_argument("--split", default="test")
    ap.add_argument("--crops", type=int, default=96)
    ap.add_argument("--n_iter", type=int, default=None, help="default: the checkpoint's n_iter_test")
    ap.add_argument("--seed", type=int, default=12345)
    ap.add_argument("--render_backend", default="gl", help="as the training data were rendered (data.render_backend)")
    a = ap.parse_args(argv)

    from refine_crops import checkpoint_crops

    from kspecpose.data import BopDataset, RefineBatch
    from kspecpose.lit import RefinerModule

    masked = BopDataset(a.data_root, a.split, load_masks=True)
    models = masked.models
    module = RefinerModule.load_from_checkpoint(a.checkpoint, map_location="cpu", objects=models).eval()
    hp = module.hparams
    ds = checkpoint_crops(hp, masked, seed=a.seed, render_backend=a.render_backend)
    batch = RefineBatch.collate([ds[i] for i in range(min(a.crops, len(ds)))])
    res, _ = module.refine_batch(batch, n_iter=a.n_iter)
    diam = batch.diameter.reshape(-1)

    def add_ok(R: torch.Tensor, t: torch.Tensor) -> float:
        return float((module.pose_errors(R, t, batch)["add"] < float(hp.add_threshold) * diam).float().mean() * 100)

    print(f"{a.checkpoint}: {len(batch)} crops of {a.split} (paper noise, seed {a.seed})")
    print("| iteration | mean abs x, y, z error, mm | median depth error, % | rotation error, deg | ADD@0.1d, % | with the GT translation | with the GT rotation |")
    print("|---|---|---|---|---|---|---|")
    for k in range(res.n_iter + 1):
        R, t = res.R_iters[k], res.t_iters[k]
        e = module.pose_errors(R, t, batch)
        d = (t - e["t_ref"]).abs()
        depth = float((d[:, 2] / e["t_ref"][:, 2]).median() * 100)
        xyz = ", ".join(f"{float(v):.1f}" for v in d.mean(0))
        print(f"| {k} | {xyz} | {depth:.1f} | {float(e['rot_err_deg'].mean()):.1f} | {add_ok(R, t):.1f} | "
              f"{add_ok(R, e['t_ref']):.1f} | {add_ok(e['R_ref'], t):.1f} |")


if __name__ == "__main__":
    main()
