"""Data throughput: synthetic images generated per second (1 vs 2 worker processes), optical-flow ground truth
pairs per second, and DataLoader samples/s against training steps/s (is the loader the bottleneck?).

    python benchmarks/data.py            # full: 640x480 images, 240 crops
    python benchmarks/data.py --quick    # fewer images, smaller crops

Prints its figures and the machine they were measured on.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import default_device, machine_info  # noqa: E402


def bench_generate(root: Path, scenes: int, images: int, workers: int, width: int, height: int) -> float:
    from kspecpose.data.generate import generate_dataset

    out = root / f"gen_w{workers}"
    res = generate_dataset(out, objects=None, num_scenes=scenes, images_per_scene=images, split="train", seed=0,
                           params={"width": width, "height": height}, num_workers=workers, progress=False)
    return res.images / res.seconds


def bench_flow(pairs: int, size: int, device: torch.device) -> float:
    from kspecpose.objects import builtin
    from kspecpose.render import Renderer, optical_flow

    model = builtin("pulley")
    K = torch.tensor([[size * 2.0, 0, size / 2 - 0.5], [0, size * 2.0, size / 2 - 0.5], [0, 0, 1.0]], device=device)[None].expand(pairs, 3, 3)
    R = torch.eye(3, device=device).expand(pairs, 3, 3).contiguous()
    t = torch.tensor([[0.0, 0.0, 80.0]], device=device).expand(pairs, 3).contiguous()
    from kornia.geometry.conversions import axis_angle_to_rotation_matrix

    R2 = axis_angle_to_rotation_matrix(torch.full((pairs, 3), 0.05, device=device)) @ R
    t2 = t + torch.tensor([1.0, -1.0, 3.0], device=device)
    r = Renderer(size, size, backend="torch")
    d_src = r.render({1: model}, [1] * pairs, R, t, K, edges=False).depth
    d_tgt = r.render({1: model}, [1] * pairs, R2, t2, K, edges=False).depth
    optical_flow(d_src, R, t, R2, t2, K, depth_tgt=d_tgt)
    n = 0
    start = time.perf_counter()
    while time.perf_counter() - start < 1.0:
        optical_flow(d_src, R, t, R2, t2, K, depth_tgt=d_tgt)
        n += pairs
    return n / (time.perf_counter() - start)


def bench_loader(root: Path, stage: str, crop: int, workers: int, batches: int) -> float:
    from kspecpose.data import PoseDataModule

    dm = PoseDataModule(stage=stage, source="bop", root=str(root), crop_size=crop, batch_size=8, num_workers=workers,
                        num_train=None, num_val=2, augment=True)
    dm.setup("fit")
    loader = dm.train_dataloader()
    it = iter(loader)
    next(it)
    start, n = time.perf_counter(), 0
    for _ in range(batches):
        try:
            b = next(it)
        except StopIteration:
            it = iter(loader)
            b = next(it)
        n += b.image.shape[0]
    return n / (time.perf_counter() - start)


def bench_train_step(stage: str, crop: int, device: torch.device, steps: int, size: str) -> float:
    """Samples/s of the forward + backward + step of the stage's net on random tensors of a batch of 8."""
    B = 8
    if stage == "rough":
        from kspecpose.models import RoughPoseNet

        net = RoughPoseNet("resnet18" if size == "quick" else "resnet34", crop_size=crop).to(device)
        x = torch.rand(B, 3, crop, crop, device=device)

        def loss_fn():
            o = net(x)
            return o.vp_logits.logsumexp(1).mean() + o.ipr_logits.logsumexp(1).mean() + o.offset.square().mean()
    else:
        from kspecpose.models import RefineNet

        net = RefineNet(width=0.25 if size == "quick" else 1.0).to(device)
        x = torch.rand(B, 5, crop, crop, device=device)

        def loss_fn():
            o = net(x)
            return o.d_rot.square().mean() + sum(f.square().mean() for f in o.flow) + o.mask_logits.mean()

    opt = torch.optim.Adam(net.parameters(), 1e-4)
    for _ in range(2):
        opt.zero_grad()
        loss_fn().backward()
        opt.step()
    start = time.perf_counter()
    for _ in range(steps):
        opt.zero_grad()
        loss_fn().backward()
        opt.step()
    if device.type == "cuda":
        torch.cuda.synchronize()
    return B * steps / (time.perf_counter() - start)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--device", default=None)
    args = ap.parse_args()
    device = torch.device(args.device) if args.device else default_device()
    quick = args.quick
    scenes, images = (2, 2) if quick else (4, 4)
    width, height = (640, 480)
    crop = 96 if quick else 240
    print(f"machine: {machine_info(device)}")
    tmp = Path(tempfile.mkdtemp(prefix="kspecpose_bench_data_"))
    try:
        rates = {}
        for w in (0, 2):
            rates[w] = bench_generate(tmp, scenes, images, w, width, height)
            label = "1 process" if w == 0 else f"{w} worker processes"
            print(f"generate {width}x{height}, {scenes * images} images, {label}: {rates[w]:.2f} images/s")
        print(f"generate scaling 2 workers / 1 process: {rates[2] / rates[0]:.2f}x")
        print(f"flow ground truth {crop}x{crop}, batch 32 (torch): {bench_flow(32, crop, device):.0f} pairs/s")
        root = tmp / "gen_w0"
        for stage in ("rough", "refine"):
            size = "quick" if quick else "paper"
            train = bench_train_step(stage, crop, device, 3 if quick else 5, size)
            for w in (0, 2):
                load = bench_loader(root, stage, crop, w, 4 if quick else 10)
                verdict = "loader-bound" if load < train else "compute-bound"
                print(f"{stage:6s} crops {crop}: loader ({w} workers) {load:7.1f} samples/s vs training step ({size} net) {train:7.1f} samples/s -> {verdict}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
