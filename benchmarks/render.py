"""Renderer throughput at 240x240: renders/s per mesh size, output, backend, single vs batched.

Also times a trimesh ray-casting baseline (mask + depth; with Embree, ``pip install embreex``) in the same
run, one pose per call and all poses of a batch in one call, and prints the ratio against the target for
both, single against single and batched against batched: GL mask+depth+edges on the ~5k-face mesh >= 2x the
baseline and >= 250 renders/s.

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


def has_embree() -> bool:
    import trimesh.ray

    return bool(trimesh.ray.has_embree)


def ray_engine() -> str:
    """Which trimesh ray intersector the baseline uses: Embree (``pip install embreex``) or the pure rtree one."""
    if has_embree():
        return "trimesh with Embree (embreex), the fastest ray cast trimesh offers"
    return ("trimesh's rtree intersector: Embree is missing (pip install embreex), and this one is ~400x slower, "
            "so the baseline is not the fastest ray cast")


def raycast_fns(mesh, R, t, K):
    """Two trimesh baselines for mask + depth of the B poses ``R`` (B, 3, 3), ``t`` (B, 3) in one call each:
    ``intersects_location``, and ``intersects_first`` + plane depth.

    The mesh stays in its own frame, so its BVH is built once (outside the timing) and reused for every pose, as
    a data pipeline would; each pose's camera rays ``s * d_cam`` (``d_cam`` with z = 1, so ``s`` is the depth) are
    moved into the object frame, ``o + s * d`` with ``o = -R^T t`` and ``d = R^T d_cam``.
    """
    B, P = len(R), SIZE * SIZE
    v, u = np.mgrid[0:SIZE, 0:SIZE]
    d_cam = (np.linalg.inv(K) @ np.stack([u.ravel(), v.ravel(), np.ones(P)])).T
    o = np.repeat(-np.einsum("bji,bj->bi", R, t), P, axis=0)
    d = np.einsum("bji,pj->bpi", R, d_cam).reshape(B * P, 3)
    mesh.ray.intersects_first(o[:1], d[:1])  # build the BVH outside the timing
    normals, corners = mesh.face_normals, mesh.triangles[:, 0]

    def location():
        loc, ray, _ = mesh.ray.intersects_location(o, d, multiple_hits=False)
        depth = np.zeros(B * P)
        depth[ray] = ((loc - o[ray]) * d[ray]).sum(1) / (d[ray] * d[ray]).sum(1)
        return depth.reshape(B, SIZE, SIZE)

    def first():
        tri = mesh.ray.intersects_first(o, d)
        hit = tri >= 0
        n, p = normals[tri[hit]], corners[tri[hit]]
        depth = np.zeros(B * P)
        # The ray o + s d meets the face's plane n.(x - p) = 0 at s = n.(p - o) / n.d.
        depth[hit] = (n * (p - o[hit])).sum(1) / (n * d[hit]).sum(1)
        return depth.reshape(B, SIZE, SIZE)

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
    print(f"ray-cast baseline: {ray_engine()}")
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
        # Ray casting batches by putting every pose's rays in one call: time it one pose and B poses per call
        # (a few poses without Embree, whose absence makes each pose take seconds).
        rb = B if has_embree() else min(B, 4)
        single_fns = raycast_fns(model.mesh, R[:1].numpy(), t[:1].numpy(), K.numpy())
        batch_fns = raycast_fns(model.mesh, R[:rb].numpy(), t[:rb].numpy(), K.numpy())
        rc = {}
        for i, how in enumerate(("intersects_location", "intersects_first + plane depth")):
            rc[how] = (rate(single_fns[i], 1, budget / 2), rate(batch_fns[i], rb, budget, min_calls=1))
            print(f"{faces:>7} {'trimesh':>8} {'ray mask+depth':>18} {fmt(rc[how][0])} {fmt(rc[how][1])}  ({how}, batch {rb})")
        # The faster of the two ray casts, single and batched, by each measure (wall clock, per CPU-second).
        results[(faces, "raycast")] = tuple(tuple(max(r[k][i] for r in rc.values()) for i in (0, 1)) for k in (0, 1))
    depth = Renderer(SIZE, SIZE).render([model], [1] * B, R, t, K, edges=False).depth.to(dev)
    R2, t2 = random_poses(B, model.diameter, seed=1)
    Rd, td, Kd, R2d, t2d = (x.to(dev) for x in (R, t, K, R2, t2))
    fl = rate(synced(lambda: optical_flow(depth, Rd, td, R2d, t2d, Kd, depth_tgt=depth)), B, budget)
    print(f"{'-':>7} {'torch':>8} {'optical_flow':>18} {fmt(None)} {fmt(fl)}")
    print(f"load average at end: {load()}")
    five = min((f for f in {k[0] for k in results if len(k) == 3}), key=lambda f: abs(f - 5000), default=None)
    if five is not None:
        embree = has_embree()
        gl = results[(five, "gl", "mask+depth+edges")]
        base = results[(five, "raycast")]
        for j, mode in enumerate(("single (1 pose per call)", f"batched ({B} GL / {rb} ray-cast poses per call)")):
            for i, what in enumerate(("wall clock", "per CPU-second")):
                ours, theirs = gl[j][i], base[j][i]
                ok = ours >= 2 * theirs and ours >= 250
                print(
                    f"target ({five} faces, {mode}, {what}): GL mask+depth+edges {ours:.1f}/s = {ours / theirs:.2f}x "
                    f"the faster ray-cast mask+depth ({theirs:.1f}/s); >= 2x and >= 250/s: {'met' if ok else 'NOT met'}"
                    + ("" if embree else " (no verdict: the baseline ran without Embree)")
                )


if __name__ == "__main__":
    main()
