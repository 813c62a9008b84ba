"""Can the refiner's pose head learn at all? Fit it to a fixed handful of crops and watch the training error.

The convergence study (docs/accuracy.md) finds that 60 CPU-minutes of pose training halve the translation error
from the paper's noise and leave the rotation where it started. That is either the budget (too few distinct crops
seen) or something that stops the rotation from being learned (the inputs, the loss, the update's convention).
This separates the two: it trains on the same code path as ``stage=refine`` (``RefinerModule.compute_loss``, the
in-loop re-rendering, the same data pipeline) but on ``--n_train`` fixed crops, and reports the errors after one
refiner iteration on those crops and on ``--n_held`` held-out crops of the same split, every ``--every`` steps.

A pose head that can learn the rotation drives the training crops' rotation error well below the start; one that
cannot leaves it near the start however long it trains.

    python scripts/refine_overfit.py --data_root D --split train --init RUN/checkpoints/last.ckpt --steps 600 \\
        --loss l1 --out docs/overfit.csv
"""

from __future__ import annotations

import argparse
import csv
import io
import time
from pathlib import Path

import numpy as np
import torch


def fixed_crops(hp, masked, n: int, offset: int, seed: int, rot_sigma: float, xy_sigma: float, z_sigma: float,
                backend: str):
    """``n`` refiner crops (one start each) from the split's samples ``offset ...``, as a list of RefineBatch."""
    from refine_crops import checkpoint_crops

    ds = checkpoint_crops(hp, masked, seed=seed, render_backend=backend, rot_sigma=rot_sigma, xy_sigma=xy_sigma,
                          z_sigma=z_sigma)
    if offset + n > len(ds):
        raise SystemExit(f"{masked.split_dir}: {len(ds)} instances, asked for {offset} + {n}")
    return [ds[i] for i in range(offset, offset + n)]


def errors(module, batch) -> dict[str, float]:
    """Mean errors before and after one refiner iteration, and the share under ADD (the module's threshold, 0.1 d)."""
    res, _ = module.refine_batch(batch, n_iter=1)
    e0 = module.pose_errors(res.R_iters[0], res.t_iters[0], batch)
    e1 = module.pose_errors(res.R_iters[1], res.t_iters[1], batch)
    d = float(module.hparams.add_threshold) * batch.diameter.reshape(-1)
    return {
        "rot0": float(e0["rot_err_deg"].mean()), "rot1": float(e1["rot_err_deg"].mean()),
        "trans0": float(e0["trans_err_mm"].mean()), "trans1": float(e1["trans_err_mm"].mean()),
        "add0": float((e0["add"] < d).float().mean()), "add1": float((e1["add"] < d).float().mean()),
    }


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data_root", required=True)
    ap.add_argument("--split", default="train")
    ap.add_argument("--init", help="a refine checkpoint to start from (e.g. a phase-1 run's last.ckpt); default a fresh net")
    ap.add_argument("--width", type=float, default=0.25, help="a fresh net's width (cpu_quick)")
    ap.add_argument("--crop_size", type=int, default=96)
    ap.add_argument("--crop_box", default="observed")
    ap.add_argument("--n_train", type=int, default=32)
    ap.add_argument("--n_held", type=int, default=64)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--loss", default="l1", choices=["l1", "cosine"])
    ap.add_argument("--symmetric", action="store_true", help="loss.symmetric=true")
    ap.add_argument("--n_iter_train", type=int, default=2)
    ap.add_argument("--rot_sigma", type=float, default=0.3)
    ap.add_argument("--xy_sigma", type=float, default=10.0)
    ap.add_argument("--z_sigma", type=float, default=80.0)
    ap.add_argument("--every", type=int, default=50)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--render_backend", default="gl")
    ap.add_argument("--module_backend", help="the refiner's in-loop renderer (model.render_backend); default the checkpoint's")
    ap.add_argument("--bn_train", action="store_true", help="phase 2 on batch statistics (freeze_bn_in_phase2=false)")
    ap.add_argument("--bn_batch_stats", action="store_true", help="also score with batch-norm on batch statistics (train mode)")
    ap.add_argument("--out", type=Path, required=True, help="CSV of the curve (steps, seconds, errors)")
    a = ap.parse_args(argv)

    from kspecpose.atomic import atomic_write_text
    from kspecpose.data import BopDataset, RefineBatch
    from kspecpose.lit import RefinerModule
    from kspecpose.models import RefineNet

    torch.manual_seed(a.seed)
    masked = BopDataset(a.data_root, a.split, load_masks=True)
    models = masked.models
    loss = {"name": a.loss, "symmetric": bool(a.symmetric), "n_points": 500}
    if a.init:
        module = RefinerModule.load_from_checkpoint(a.init, map_location="cpu", objects=models, loss=loss, n_iter_train=a.n_iter_train,
                                                     freeze_bn_in_phase2=not a.bn_train)
    else:
        module = RefinerModule(RefineNet(width=a.width, pose_hidden=128, mask_head="skip"), objects=models, loss=loss,
                               n_iter_train=a.n_iter_train, crop_size=a.crop_size, crop_box=a.crop_box,
                               freeze_bn_in_phase2=not a.bn_train)
    module.set_phase(2)
    if a.module_backend:
        module.hparams.render_backend = a.module_backend
    hp = module.hparams
    size = int(hp.crop_size)
    noise = (a.rot_sigma, a.xy_sigma, a.z_sigma)
    t0 = time.time()
    train = fixed_crops(hp, masked, a.n_train, 0, a.seed, *noise, a.render_backend)
    held = fixed_crops(hp, masked, a.n_held, a.n_train, a.seed + 1, *noise, a.render_backend)
    train_all, held_all = RefineBatch.collate(train), RefineBatch.collate(held)
    print(f"{a.n_train} training and {a.n_held} held-out crops of {a.split} at {size} px in {time.time() - t0:.0f} s", flush=True)

    opt = torch.optim.Adam(module.net.parameters(), lr=a.lr)
    rng = np.random.default_rng(a.seed)
    rows: list[dict[str, float]] = []
    t_train = 0.0
    pose_losses: list[float] = []
    for step in range(a.steps + 1):
        if step % a.every == 0 or step == a.steps:
            module.eval()
            tr, he = errors(module, train_all), errors(module, held_all)
            if a.bn_batch_stats:
                module.net.train()  # the net alone: batch statistics whatever the module's setting
                momenta = {m: m.momentum for m in module.net.modules() if isinstance(m, torch.nn.BatchNorm2d)}
                for m in momenta:
                    m.momentum = 0.0  # batch statistics, running ones left as they are
                bt = errors(module, train_all)
                for m, v in momenta.items():
                    m.momentum = v
                tr.update({f"bn_{k}": v for k, v in bt.items()})
            row = {"step": step, "train_seconds": round(t_train, 1),
                   "train_loss_pose": float(np.mean(pose_losses)) if pose_losses else float("nan"),
                   **{f"train_{k}": v for k, v in tr.items()}, **{f"held_{k}": v for k, v in he.items()}}
            rows.append(row)
            print(f"step {step:5d} ({t_train:6.0f} s)  train rot {tr['rot0']:.1f} -> {tr['rot1']:.1f} deg, trans "
                  f"{tr['trans0']:.1f} -> {tr['trans1']:.1f} mm, ADD {tr['add1']:.2f} | held-out rot {he['rot0']:.1f} -> "
                  f"{he['rot1']:.1f}, trans {he['trans0']:.1f} -> {he['trans1']:.1f}, ADD {he['add1']:.2f} | loss {row['train_loss_pose']:.4f}"
                  + (f" | batch-stat BN: train rot {tr['bn_rot1']:.1f}, trans {tr['bn_trans1']:.1f}" if a.bn_batch_stats else ""),
                  flush=True)
            pose_losses = []
            buf = io.StringIO()
            w = csv.DictWriter(buf, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
            atomic_write_text(a.out, buf.getvalue())
        if step == a.steps:
            break
        module.train()  # the module's train(): it keeps phase 2's batch-norm statistics frozen unless told not to
        s = time.time()
        pick = rng.choice(a.n_train, size=min(a.batch, a.n_train), replace=False)
        res, _ = module.compute_loss(RefineBatch.collate([train[i] for i in pick]))
        opt.zero_grad()
        res.total.backward()
        opt.step()
        pose_losses.append(float(res.pose))
        t_train += time.time() - s
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
