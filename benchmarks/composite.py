"""Images per second of the detection compositor (:class:`~kspecpose.data.composite.CompositeDetectionDataset`).

    OMP_NUM_THREADS=1 python benchmarks/composite.py              # 640x480, the built-in parts, 1 thread

Builds (or loads) the sprite bank first and reports its time apart, then warms the background cache (once per
process), then times ``--n`` items: process CPU seconds per image (on shared cores closer to the uncontended speed
than the wall clock), images per second and boxes per image.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine_info  # noqa: E402

from kspecpose.data.composite import CompositeDetectionDataset  # noqa: E402
from kspecpose.data.sprites import SpriteBank  # noqa: E402
from kspecpose.objects import builtin_models  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=200)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--cache-dir", default=None)
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    print(machine_info())
    t0, c0 = time.perf_counter(), time.process_time()
    bank = SpriteBank(builtin_models(None), cache_dir=a.cache_dir)
    bank.build()
    print(f"sprite bank: {sum(len(s) for s in bank.parts.values())} part + {sum(len(s) for s in bank.distractors.values())} distractor sprites, "
          f"{time.perf_counter() - t0:.1f} s wall, {time.process_time() - c0:.1f} s CPU (a cache hit only loads)")
    ds = CompositeDetectionDataset(bank, a.n + 100, (a.height, a.width), seed=0)
    c0 = time.process_time()
    for i in range(100):  # every workshop background rendered once
        ds[i]
    print(f"warm-up (backgrounds): {time.process_time() - c0:.1f} s CPU")
    c0, t0, boxes = time.process_time(), time.perf_counter(), 0
    for i in range(100, 100 + a.n):
        boxes += len(ds[i].targets[0]["boxes"])
    cpu, wall = (time.process_time() - c0) / a.n, (time.perf_counter() - t0) / a.n
    print(f"{a.width}x{a.height}: {cpu * 1e3:.1f} ms CPU per image ({1 / cpu:.0f} images/s, {60 / cpu:.0f} per minute), "
          f"{wall * 1e3:.1f} ms wall; {boxes / a.n:.2f} boxes per image")


if __name__ == "__main__":
    main()
