"""Detector candidates' speed at 640x480: inference ms per image (batch 1 and 8) and a training step's ms per image.

    python benchmarks/detector.py                         # CPU, every candidate, 1 thread
    python benchmarks/detector.py --archs fcos_resnet18_fpn --batch-sizes 1 8 --threads 2
    python benchmarks/detector.py --device cuda --threads 0 --train
    python benchmarks/detector.py --archs centernet_s4 --resize 240 320 --train   # the cpu_quick detector
    python benchmarks/detector.py --accuracy --archs fcos_resnet18_fpn fasterrcnn_mobilenet_v3_large_320_s16_fpn

``--accuracy`` is how the default arch was chosen: it renders a fixed synthetic set (``--height/--width``, default
320x240 then, 240 train / 40 val images of the built-in parts), trains every arch from scratch for the same CPU time
(``--cpu-seconds``, batch 4, AdamW 1e-3, random horizontal flips, gradient norm clipped at 10) and prints COCO mAP,
mAP@0.5 and recall@100 on the val images (about 10 minutes of CPU per arch plus the renders).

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
from machine import default_device, machine_info, sync  # noqa: E402

from kspecpose.lit import DetectorModule  # noqa: E402
from kspecpose.models import build_detector  # noqa: E402

CANDIDATES = [
    "centernet_s4",
    "fasterrcnn_mobilenet_v3_large_320_fpn",
    "fasterrcnn_mobilenet_v3_large_320_s16_fpn",
    "fasterrcnn_mobilenet_v3_large_fpn",
    "fcos_resnet18_fpn",
    "retinanet_resnet18_fpn",
    "fcos_resnet50_fpn",
    "retinanet_resnet50_fpn",
]


def timed(fn, device: torch.device, warmup: int, iters: int) -> tuple[float, float, float]:
    """(median wall, min wall, mean process CPU) seconds per call."""
    for _ in range(warmup):
        fn()
    sync(device)
    walls, cpu0 = [], time.process_time()
    for _ in range(iters):
        t0 = time.perf_counter()
        fn()
        sync(device)
        walls.append(time.perf_counter() - t0)
    cpu = (time.process_time() - cpu0) / iters
    walls.sort()
    return walls[len(walls) // 2], walls[0], cpu


def fake_targets(B: int, device: torch.device) -> list[dict[str, torch.Tensor]]:
    boxes = torch.tensor([[100.0, 100.0, 160.0, 150.0], [300.0, 200.0, 330.0, 280.0], [420.0, 300.0, 440.0, 315.0]])
    return [{"boxes": boxes.to(device), "labels": torch.tensor([1, 3, 4], device=device)} for _ in range(B)]


def render_set(height: int, width: int, n_train: int, n_val: int) -> dict[str, list]:
    from kspecpose.data import PoseDataModule

    dm = PoseDataModule("detect", num_train=n_train, num_val=n_val, num_test=1, image_size=(height, width), augment=False, batch_size=1)
    dm.setup()
    return {split: [(b.images[0], b.targets[0]) for b in (dm.datasets[split][i] for i in range(n))] for split, n in (("train", n_train), ("val", n_val))}


def hflip(image: torch.Tensor, target: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Mirror an image and its boxes: pixel u -> W - 1 - u, so [x1, x2] -> [W - 1 - x2, W - 1 - x1]."""
    boxes = target["boxes"].clone()
    boxes[:, [0, 2]] = (image.shape[-1] - 1) - target["boxes"][:, [2, 0]]
    return image.flip(-1), {"boxes": boxes, "labels": target["labels"]}


def accuracy_for_cpu_time(arch: str, data: dict[str, list], cpu_seconds: float, min_size: int, max_size: int, device: torch.device) -> str:
    import random

    torch.manual_seed(0)
    rng = random.Random(0)
    module = DetectorModule(build_detector(arch, num_classes=6, min_size=min_size, max_size=max_size)).to(device)
    opt = module.configure_optimizers()
    start, steps = time.process_time(), 0
    while time.process_time() - start < cpu_seconds:
        batch = [hflip(*s) if rng.random() < 0.5 else s for s in rng.sample(data["train"], 4)]
        loss = sum(module.compute_loss([b[0].to(device) for b in batch], [{k: v.to(device) for k, v in b[1].items()} for b in batch]).values())
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(module.parameters(), 10.0)
        opt.step()
        steps += 1
    module.eval()
    for image, target in data["val"]:
        module.validation_step(([image.to(device)], [target]), 0)
    res = module.split_metrics["val"].compute()
    return (
        f"{arch:<42s} {steps * 4:5d} images in {cpu_seconds:g}+ CPU s | "
        f"mAP {float(res['map']):.3f}  mAP@0.5 {float(res['map_50']):.3f}  recall@100 {float(res['mar_100']):.3f}"
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--archs", nargs="+", default=CANDIDATES)
    p.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 8])
    p.add_argument("--height", type=int, default=None, help="image height (default 480, 240 with --accuracy)")
    p.add_argument("--width", type=int, default=None, help="image width (default 640, 320 with --accuracy)")
    p.add_argument("--accuracy", action="store_true", help="train each arch for --cpu-seconds and print val mAP instead")
    p.add_argument("--cpu-seconds", type=float, default=400.0)
    p.add_argument("--n-train", type=int, default=240)
    p.add_argument("--n-val", type=int, default=40)
    p.add_argument("--train", action="store_true", help="also time a training step (loss + backward + AdamW)")
    p.add_argument("--train-batch", type=int, default=2)
    p.add_argument("--iters", type=int, default=3)
    p.add_argument("--device", default=None)
    p.add_argument("--threads", type=int, default=1, help="torch threads (0: torch's default)")
    p.add_argument("--identity-head", action="store_true", help="CenterNet archs: with the identity head (the cpu_quick default)")
    p.add_argument("--resize", type=int, nargs=2, default=None, metavar=("MIN", "MAX"), help="the net's own resize (default: the arch's)")
    a = p.parse_args()
    if a.threads > 0:
        torch.set_num_threads(a.threads)
    device = torch.device(a.device) if a.device else default_device()
    a.height = a.height or (240 if a.accuracy else 480)
    a.width = a.width or (320 if a.accuracy else 640)
    print(machine_info(device))
    if a.accuracy:
        data = render_set(a.height, a.width, a.n_train, a.n_val)
        print(f"{a.n_train} train / {a.n_val} val synthetic images {a.width}x{a.height}, {a.cpu_seconds:g} CPU s of training per arch")
        for arch in a.archs:
            print(accuracy_for_cpu_time(arch, data, a.cpu_seconds, min(a.height, a.width), max(a.height, a.width), device), flush=True)
        return
    print(f"images {a.width}x{a.height}; ms per image: median / min wall, CPU (process time)")
    g = torch.Generator().manual_seed(0)
    images = [torch.rand(3, a.height, a.width, generator=g).to(device) for _ in range(max(a.batch_sizes + [a.train_batch]))]
    for arch in a.archs:
        torch.manual_seed(0)
        extra = {"identity_head": True} if a.identity_head and arch.startswith("centernet") else {}
        net = build_detector(arch, num_classes=6, **({"min_size": a.resize[0], "max_size": a.resize[1]} if a.resize else {}), **extra)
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
