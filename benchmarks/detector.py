"""Detector candidates' speed at 640x480: inference ms per image (batch 1 and 8) and a training step's ms per image.

    python benchmarks/detector.py                         # CPU, every candidate, 1 thread
    python benchmarks/detector.py --archs fcos_resnet18_fpn --batch-sizes 1 8 --threads 2
    python benchmarks/detector.py --device cuda --threads 0 --train

Inference is ``DetectorModule.detect`` (torchvision resize + net + post-processing + box conversion) on random
images with randomly initialised nets: a Faster R-CNN's cost depends on its proposal count, not on the content, and
the one-stage heads are dense, so the figures hold for trained nets too (up to NMS on more boxes). Each figure is the
median and the minimum wall time over the repeats, and the process CPU time: on shared cores the minimum and the
CPU time are closer to the uncontended speed than the median. Prints the figures and the machine.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import default_device, machine_info  # noqa: E402

from kspecpose.lit import DetectorModule  # noqa: E402
from kspecpose.models import build_detector  # noqa: E402

CANDIDATES = [
    "fasterrcnn_mobilenet_v3_large_320_fpn",
    "fasterrcnn_mobilenet_v3_large_320_s16_fpn",
    "fasterrcnn_mobilenet_v3_large_fpn",
    "fcos_resnet18_fpn",
    "retinanet_resnet18_fpn",
    "fcos_resnet50_fpn",
    "retinanet_resnet50_fpn",
]


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn, device: torch.device, warmup: int, iters: int) -> tuple[float, float, float]:
    """(median wall, min wall, mean process CPU) seconds per call."""
    for _ in range(warmup):
        fn()
    _sync(device)
    walls, cpu0 = [], time.process_time()
    for _ in range(iters):
        t0 = time.perf_counter()
        fn()
        _sync(device)
        walls.append(time.perf_counter() - t0)
    cpu = (time.process_time() - cpu0) / iters
    walls.sort()
    return walls[len(walls) // 2], walls[0], cpu


def fake_targets(B: int, device: torch.device) -> list[dict[str, torch.Tensor]]:
    boxes = torch.tensor([[100.0, 100.0, 160.0, 150.0], [300.0, 200.0, 330.0, 280.0], [420.0, 300.0, 440.0, 315.0]])
    return [{"boxes": boxes.to(device), "labels": torch.tensor([1, 3, 4], device=device)} for _ in range(B)]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--archs", nargs="+", default=CANDIDATES)
    p.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 8])
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--train", action="store_true", help="also time a training step (loss + backward + AdamW)")
    p.add_argument("--train-batch", type=int, default=2)
    p.add_argument("--iters", type=int, default=3)
    p.add_argument("--device", default=None)
    p.add_argument("--threads", type=int, default=1, help="torch threads (0: torch's default)")
    a = p.parse_args()
    if a.threads > 0:
        torch.set_num_threads(a.threads)
    device = torch.device(a.device) if a.device else default_device()
    print(machine_info(device))
    print(f"images {a.width}x{a.height}; ms per image: median / min wall, CPU (process time)")
    g = torch.Generator().manual_seed(0)
    images = [torch.rand(3, a.height, a.width, generator=g).to(device) for _ in range(max(a.batch_sizes + [a.train_batch]))]
    for arch in a.archs:
        torch.manual_seed(0)
        net = build_detector(arch, num_classes=6)
        module = DetectorModule(net).to(device)
        cfg = net.build_config
        n_params = sum(p.numel() for p in net.parameters()) / 1e6
        cols = [f"{arch:<40s} {n_params:5.1f}M  resize {cfg['min_size']}/{cfg['max_size']}"]
        for B in a.batch_sizes:
            med, lo, cpu = timed(lambda: module.detect(images[:B], score_threshold=0.0), device, 1, a.iters)
            cols.append(f"B={B}: {med / B * 1e3:6.0f} / {lo / B * 1e3:6.0f} ms, CPU {cpu / B * 1e3:6.0f} ms")
        if a.train:
            opt = torch.optim.AdamW(net.parameters(), lr=1e-4)
            targets = fake_targets(a.train_batch, device)

            def step() -> None:
                loss = sum(module.compute_loss(images[: a.train_batch], targets).values())
                opt.zero_grad()
                loss.backward()
                opt.step()

            med, lo, cpu = timed(step, device, 1, a.iters)
            B = a.train_batch
            cols.append(f"train B={B}: {med / B * 1e3:6.0f} / {lo / B * 1e3:6.0f} ms, CPU {cpu / B * 1e3:6.0f} ms")
        print(" | ".join(cols), flush=True)


if __name__ == "__main__":
    main()
