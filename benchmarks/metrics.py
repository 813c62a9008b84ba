"""ADD-S throughput (poses/s) on 10k model points: kspecpose.metrics.add_s vs a plain scipy cKDTree baseline.

The baseline is bop_toolkit's ``adi``: per pose, pose both point sets, build a cKDTree on the
estimated ones and query the GT ones. Every method is timed in the same run, on the same poses,
and checked against the baseline's values. Run:

    OMP_NUM_THREADS=2 python benchmarks/metrics.py            # --help for sizes
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import time
from collections.abc import Callable

import numpy as np
import scipy
import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix
from scipy.spatial import cKDTree

from kspecpose.metrics import add_s


def _poses(n: int, seed: int) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    R_gt = axis_angle_to_rotation_matrix(torch.randn(n, 3, generator=g, dtype=torch.float64))
    t_gt = torch.randn(n, 3, generator=g, dtype=torch.float64) * 30 + torch.tensor([0.0, 0.0, 600.0], dtype=torch.float64)
    # Near-GT estimates (a few degrees, a few mm), the regime a refiner is evaluated in.
    dR = axis_angle_to_rotation_matrix(torch.randn(n, 3, generator=g, dtype=torch.float64) * math.radians(3))
    return dR @ R_gt, t_gt + torch.randn(n, 3, generator=g, dtype=torch.float64) * 2, R_gt, t_gt


def _model_points(n: int) -> torch.Tensor:
    try:
        from kspecpose.objects import builtin

        return builtin("pulley").sample_points(n, seed=0, dtype=torch.float64)
    except Exception:  # noqa: BLE001 (any failure: fall back to a synthetic part)
        g = torch.Generator().manual_seed(0)
        a = torch.rand(n, generator=g, dtype=torch.float64) * 2 * math.pi
        z = torch.rand(n, generator=g, dtype=torch.float64) * 20 - 10
        return torch.stack([25 * a.cos(), 25 * a.sin(), z], 1)


def bop_adi(R_e: np.ndarray, t_e: np.ndarray, R_g: np.ndarray, t_g: np.ndarray, pts: np.ndarray, workers: int) -> float:
    d, _ = cKDTree(pts @ R_e.T + t_e).query(pts @ R_g.T + t_g, k=1, workers=workers)
    return float(d.mean())


def _timed(fn: Callable[[], np.ndarray], min_seconds: float) -> tuple[float, np.ndarray]:
    out = fn()  # warm-up (and the values)
    runs, start = 0, time.perf_counter()
    while True:
        fn()
        runs += 1
        elapsed = time.perf_counter() - start
        if elapsed >= min_seconds:
            return elapsed / runs, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--points", type=int, default=10_000)
    ap.add_argument("--poses", type=int, default=32, help="poses per add_s call (KD-tree methods)")
    ap.add_argument("--poses-brute", type=int, default=4, help="poses for the CPU brute-force torch backend (slow)")
    ap.add_argument("--threads", type=int, default=torch.get_num_threads())
    ap.add_argument("--min-seconds", type=float, default=1.0)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    T = args.threads

    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    print(f"platform   {platform.platform()} | {platform.machine()} {platform.processor() or ''}".rstrip())
    print(f"cpus       os.cpu_count()={os.cpu_count()}, usable={cpus}, torch threads={T}")
    print(f"versions   python {platform.python_version()}, torch {torch.__version__}, numpy {np.__version__}, scipy {scipy.__version__}")
    cuda = torch.cuda.is_available()
    print(f"cuda       {torch.cuda.get_device_name(0) if cuda else 'not available'}")
    print(f"workload   ADD-S, {args.points} model points, near-GT estimates (3 deg, 2 mm)\n")

    pts = _model_points(args.points)
    R_e, t_e, R_g, t_g = _poses(args.poses, seed=1)
    pts_np = pts.numpy()
    arrays = [x.numpy() for x in (R_e, t_e, R_g, t_g)]

    def baseline(n: int, workers: int) -> Callable[[], np.ndarray]:
        return lambda: np.array([bop_adi(*(a[b] for a in arrays), pts_np, workers) for b in range(n)])

    rows: list[tuple[str, int, float, np.ndarray]] = []

    def run(name: str, n: int, fn: Callable[[], np.ndarray]) -> None:
        sec, val = _timed(fn, args.min_seconds)
        rows.append((name, n, n / sec, val))
        print(f"  {name:<48s} {n / sec:10.1f} poses/s", flush=True)

    n, nb = args.poses, min(args.poses_brute, args.poses)
    run("baseline: cKDTree per pose (bop adi), 1 worker", n, baseline(n, 1))
    if T > 1:
        run(f"baseline: cKDTree per pose, {T} workers", n, baseline(n, T))
    f32 = [x.float() for x in (R_e, t_e, R_g, t_g)]
    run(f"add_s backend=kdtree (=auto on CPU), {T} threads", n, lambda: add_s(*f32, pts.float(), backend="kdtree").numpy())
    run("add_s backend=kdtree, float64 inputs", n, lambda: add_s(R_e, t_e, R_g, t_g, pts, backend="kdtree").numpy())
    sub = [x[:nb] for x in f32]
    run("add_s backend=torch (chunked brute force), CPU", nb, lambda: add_s(*sub, pts.float(), backend="torch").numpy())
    if cuda:
        dev = [x.cuda() for x in f32]
        pts_d = pts.float().cuda()

        def gpu() -> np.ndarray:
            out = add_s(*dev, pts_d, backend="torch")
            torch.cuda.synchronize()
            return out.cpu().numpy()

        run("add_s backend=torch, CUDA float32", n, gpu)

    ref = rows[0][3]
    print("\nagreement with the baseline (max |difference| in mm, over the poses each method ran):")
    for name, k, _, val in rows[1:]:
        print(f"  {name:<48s} {np.abs(val[:k] - ref[:k]).max():.2e}")
    base = rows[0][2]
    print("\nspeed-up over the 1-worker baseline:")
    for name, _, rate, _ in rows[1:]:
        print(f"  {name:<48s} {rate / base:6.2f}x")


if __name__ == "__main__":
    main()
