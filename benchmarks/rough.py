"""Rough stage speed: training images/s and inference ms per crop (net forward, and forward + pose decoding).

    python benchmarks/rough.py                       # CPU, 240x240 ResNet34, batch 1 and 8
    python benchmarks/rough.py --device cuda --threads 0 --batch-sizes 1 8 32

Prints the figures and the machine they were measured on. Synthetic inputs (speed does not depend on content).
"""

from __future__ import annotations

import argparse
import functools
import sys
from pathlib import Path

import torch
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine_info, wall_times  # noqa: E402

from kspecpose.geometry import ViewpointBins, square_box
from kspecpose.lit import RoughPoseModule
from kspecpose.models import RoughPoseNet
from kspecpose.objects import ObjectModel


def fake_batch(B: int, S: int, device: torch.device, model: ObjectModel) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    K = torch.tensor([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]]).expand(B, 3, 3)
    box = square_box(torch.tensor([[280.0, 200.0, 360.0, 280.0]]).expand(B, 4), 1.2)
    bins = ViewpointBins(64, 60)
    vp, ipr = torch.randint(0, 64, (B,), generator=g), torch.randint(0, 60, (B,), generator=g)
    R = bins.decode(vp, ipr)
    t = torch.tensor([[0.0, 0.0, 400.0]]).expand(B, 3)
    batch = dict(image=torch.rand(B, 3, S, S, generator=g), box=box, K=K, R=R, t=t, R_canon=R, t_canon=t, vp=vp, ipr=ipr,
                 offset=torch.zeros(B, 2), obj_id=torch.full((B,), model.obj_id), diameter=torch.full((B,), model.diameter))
    return {k: v.to(device) for k, v in batch.items()}


def timed(fn, device: torch.device, warmup: int, iters: int) -> tuple[float, float]:
    """(median, min) seconds per call; on shared cores the min is the better estimate of the uncontended speed."""
    times = wall_times(fn, device, warmup, iters)
    return times[len(times) // 2], times[0]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--backbone", default="resnet34", choices=["resnet18", "resnet34", "resnet50"])
    p.add_argument("--crop-size", type=int, default=240)
    p.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 8])
    p.add_argument("--train-batch-size", type=int, default=8)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0 = torch's default)")
    p.add_argument("--iters", type=int, default=10)
    p.add_argument("--warmup", type=int, default=3)
    args = p.parse_args()
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    print(f"machine: {machine_info(device)}")
    print(f"config: {args.backbone}, {args.crop_size}x{args.crop_size} crops, 64 viewpoints x 60 in-plane bins, float32")

    model = ObjectModel.from_trimesh(trimesh.creation.cylinder(radius=16.0, height=10.0, sections=64), obj_id=1)
    torch.manual_seed(0)
    net = RoughPoseNet(args.backbone, crop_size=args.crop_size)
    module = RoughPoseModule(net, optimizer=functools.partial(torch.optim.AdamW, lr=1e-3), objects={1: model},
                             crop_size=args.crop_size, crop_pad=1.2).to(device)

    # Training: forward + loss + backward + AdamW step (what training_step costs, without data loading).
    opt = module.configure_optimizers()
    batch = fake_batch(args.train_batch_size, args.crop_size, device, model)

    def train_step() -> None:
        _, loss = module.compute_loss(batch)
        opt.zero_grad(set_to_none=True)
        loss.loss.backward()
        opt.step()

    module.train()
    med, best = timed(train_step, device, args.warmup, args.iters)
    B = args.train_batch_size
    print(f"train  batch {B:3d}: {B / med:8.1f} images/s median ({B / best:.1f} best; {1e3 * med:.0f} ms/step median)")

    module.eval()
    for B in args.batch_sizes:
        b = fake_batch(B, args.crop_size, device, model)
        with torch.inference_mode():
            fwd, fwd_best = timed(lambda: module(b["image"]), device, args.warmup, args.iters)
            out = module(b["image"])
            dec, _ = timed(lambda: module.decode(out, b["box"], b["K"], b["obj_id"]), device, args.warmup, args.iters)
        print(
            f"infer  batch {B:3d}: net {1e3 * fwd / B:7.2f} ms/crop median ({1e3 * fwd_best / B:.2f} best), "
            f"decode {1e3 * dec / B:6.3f} ms/crop, {B / (fwd + dec):7.1f} crops/s median"
        )


if __name__ == "__main__":
    main()
