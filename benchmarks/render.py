"""Renderer throughput at 240x240: renders/s per mesh size, output, backend, single vs batched.

Also times a trimesh ray-casting baseline (mask + depth) in the same run and
prints the ratio against the target: GL mask+depth+edges batched on the ~5k-face
mesh >= 2x the baseline and >= 250 renders/s.

    python benchmarks/render.py            # full table (a few minutes on 2 cores)
    python benchmarks/render.py --quick    # shorter timing windows
    python benchmarks/render.py --device cuda   # the torch backend and optical_flow on a GPU (default: a GPU when present)
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np
import torch

from kspecpose.render import Renderer, optical_flow, render_rgb
from kspecpose.render.sample_meshes import pulley_model

SIZE = 240
FOCAL = 480.0


def machine() -> str:
    cpu = platform.processor() or "?"
    try:
        with open("/proc/cpuinfo") as f:
            names = [ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")]
        cpu = names[0] if names else cpu
    except OSError:
        pass
    from kspecpose.render.gl_context import get_gl_state

    st = get_gl_state()  # renderer name and version strings were read when the context was made
    return (
        f"{platform.platform()} | {cpu} | {os.cpu_count()} logical CPUs | torch {torch.__version__} "
        f"({torch.get_num_threads()} threads) | GL_RENDERER {st.renderer} | GL {st.ctx.info.get('GL_VERSION')}"
    )


def load() -> str:
    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "?"


def random_poses(n: int, diameter: float, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(n, 4, generator=g, dtype=torch.float64)
    q = q / q.norm(dim=1, keepdim=True)
    w, x, y, z = q.unbind(1)
    R = torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        ],
        1,
    ).reshape(n, 3, 3)
    # The object spans ~60% of the crop, as in a refiner crop.
    zc = FOCAL * diameter / (0.6 * SIZE)
    t = torch.zeros(n, 3, dtype=torch.float64)
    t[:, 2] = zc
    t[:, :2] = (torch.rand(n, 2, generator=g, dtype=torch.float64) - 0.5) * 0.1 * diameter
    return R, t


def rate(fn, per_call: int, budget_s: float, min_calls: int = 2) -> tuple[float, float]:
    """(renders per wall second, renders per CPU second of this process, all threads)."""
    fn()  # warm-up (context, buffers, JIT)
    calls, t0, c0 = 0, time.perf_counter(), time.process_time()
    while calls < min_calls or time.perf_counter() - t0 < budget_s:
        fn()
        calls += 1
    return calls * per_call / (time.perf_counter() - t0), calls * per_call / (time.process_time() - c0)


def raycast_fns(mesh, R, t, K):
    """Two trimesh baselines for mask + depth of one pose: intersects_location, and intersects_first + plane depth."""
    v, u = np.mgrid[0:SIZE, 0:SIZE]
    d = (np.linalg.inv(K) @ np.stack([u.ravel(), v.ravel(), np.ones(SIZE * SIZE)])).T
    o = np.zeros_like(d)
    m = mesh.copy()
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    m.apply_transform(T)
    m.ray.intersects_first(o[:1], d[:1])  # build the BVH outside the timing
    normals, origins = m.face_normals, m.triangles[:, 0]

    def location():
        loc, ray, _ = m.ray.intersects_location(o, d, multiple_hits=False)
        depth = np.zeros(SIZE * SIZE)
        depth[ray] = loc[:, 2]
        return depth

    def first():
        tri = m.ray.intersects_first(o, d)
        hit = tri >= 0
        n, p = normals[tri[hit]], origins[tri[hit]]
        depth = np.zeros(SIZE * SIZE)
        # Ray o + s d with o = 0 meets the plane n.(x - p) = 0 at s = n.p / n.d; z = s * d_z = s.
        depth[hit] = (n * p).sum(1) / (n * d[hit]).sum(1)
        return depth

    # The BVH is reused across calls, as a data pipeline would do for one pose set.
    location()
    return location, first


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="shorter timing windows")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--faces", type=int, nargs="*", default=[1000, 5000, 50000])
    ap.add_argument("--device", default=None, help="device of the torch backend and optical_flow (default: cuda when present)")
    ap.add_argument(
        "--torch-threads", type=int, default=1,
        help="torch intra-op threads (1: on 2 shared cores, more threads mostly spin in OpenMP barriers)",
    )
    args = ap.parse_args()
    torch.set_num_threads(args.torch_threads)
    dev = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))

    def synced(fn):
        # CUDA kernels run asynchronously: time them to completion.
        if dev.type != "cuda":
            return fn
        return lambda: (fn(), torch.cuda.synchronize())
    budget = 1.0 if args.quick else 3.0
    B = args.batch
    K = torch.tensor([[FOCAL, 0.0, (SIZE - 1) / 2], [0.0, FOCAL, (SIZE - 1) / 2], [0.0, 0.0, 1.0]], dtype=torch.float64)
    print("machine:", machine(), f"| torch backend on {dev}" + (f" ({torch.cuda.get_device_name(dev)})" if dev.type == "cuda" else ""))
    print(f"load average at start: {load()}   image {SIZE}x{SIZE}, batch {B}")
    print("renders/s: wall clock, and in brackets per CPU-second of this process (less sensitive to other load)")
    print(f"{'faces':>7} {'backend':>8} {'output':>18} {'single/s':>18} {'batched/s':>18}")

    def fmt(r) -> str:
        return f"{r[0]:8.1f} [{r[1]:7.1f}]" if r else f"{'-':>18}"

    results: dict = {}
    for nf in args.faces:
        model = pulley_model(nf)
        faces = len(model.mesh.faces)
        R, t = random_poses(B, model.diameter)
        for backend in ("gl", "torch"):
            r = Renderer(SIZE, SIZE, backend=backend)
            # The CPU torch rasteriser is slow on big meshes: smaller batches keep the run short.
            bb = B if backend == "gl" or dev.type == "cuda" else min(B, 16 if faces < 20000 else 4)
            Rb, tb, Kb = (R, t, K) if backend == "gl" else (R.to(dev), t.to(dev), K.to(dev))
            for out_name, edges in (("mask+depth", False), ("mask+depth+edges", True)):
                single = rate(synced(lambda: r.render([model], [1], Rb[:1], tb[:1], Kb, edges=edges)), 1, budget / 2)
                batched = rate(synced(lambda: r.render([model], [1] * bb, Rb[:bb], tb[:bb], Kb, edges=edges)), bb, budget, min_calls=1)
                results[(faces, backend, out_name)] = (single, batched)
                print(f"{faces:>7} {backend:>8} {out_name:>18} {fmt(single)} {fmt(batched)}  (batch {bb})", flush=True)
        rgb = rate(lambda: render_rgb([model], [1], R[:1], t[:1], K, SIZE, SIZE, seed=0), 1, budget / 2)
        print(f"{faces:>7} {'gl':>8} {'rgb (3x SSAA)':>18} {fmt(rgb)} {fmt(None)}", flush=True)
        loc, first = raycast_fns(model.mesh, R[0].numpy(), t[0].numpy(), K.numpy())
        rc_loc = rate(loc, 1, budget / 2)
        rc_first = rate(first, 1, budget / 2)
        results[(faces, "raycast")] = max(rc_loc, rc_first)
        print(f"{faces:>7} {'trimesh':>8} {'ray mask+depth':>18} {fmt(rc_loc)} {fmt(None)}  (intersects_location)")
        print(f"{faces:>7} {'trimesh':>8} {'ray mask+depth':>18} {fmt(rc_first)} {fmt(None)}  (intersects_first + plane depth)")
    depth = Renderer(SIZE, SIZE).render([model], [1] * B, R, t, K, edges=False).depth.to(dev)
    R2, t2 = random_poses(B, model.diameter, seed=1)
    Rd, td, Kd, R2d, t2d = (x.to(dev) for x in (R, t, K, R2, t2))
    fl = rate(synced(lambda: optical_flow(depth, Rd, td, R2d, t2d, Kd, depth_tgt=depth)), B, budget)
    print(f"{'-':>7} {'torch':>8} {'optical_flow':>18} {fmt(None)} {fmt(fl)}")
    print(f"load average at end: {load()}")
    five = min((f for f in {k[0] for k in results if len(k) == 3}), key=lambda f: abs(f - 5000), default=None)
    if five is not None:
        gl_b = results[(five, "gl", "mask+depth+edges")][1]
        base = results[(five, "raycast")]
        for i, what in enumerate(("wall clock", "per CPU-second")):
            ok = gl_b[i] >= 2 * base[i] and gl_b[i] >= 250
            print(
                f"target ({five} faces, {what}): GL mask+depth+edges batched {gl_b[i]:.1f}/s = {gl_b[i] / base[i]:.2f}x "
                f"the faster ray-cast mask+depth ({base[i]:.1f}/s); >= 2x and >= 250/s: {'met' if ok else 'NOT met'}"
            )


if __name__ == "__main__":
    main()
