"""Refinement stage speed: refiner ms per iteration (net + render), training crops/s, EdgeAlignRefiner ms.

    python benchmarks/refine.py                 # CPU, 240x240 crops, full-width FlowNetS, batch 1 and 8
    python benchmarks/refine.py --quick         # fewer repeats, batch 1 and 4
    python benchmarks/refine.py --device cuda --threads 0

Per refiner iteration it times the parts (crop, render of edges + mask, network forward, pose update) and the
whole ``Refiner`` call divided by its iterations. Training is ``RefinerModule.compute_loss`` + backward + Adam
step on rendered crops: phase 1 (flow + mask, one iteration) and phase 2 (pose + aux, ``n_iter_train``
unrolled iterations with in-loop re-rendering and flow targets). Prints the figures and the machine.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import default_device, machine_info, wall_times  # noqa: E402

from kspecpose.data.samples import RefineBatch  # noqa: E402
from kspecpose.geometry import crop_and_resize, crop_box_from_pose, crop_intrinsics  # noqa: E402
from kspecpose.lit import RefinerModule  # noqa: E402
from kspecpose.models import RefineNet  # noqa: E402
from kspecpose.objects import builtin  # noqa: E402
from kspecpose.refine import EdgeAlignRefiner, Refiner  # noqa: E402
from kspecpose.render import Renderer, optical_flow  # noqa: E402

H, W = 480, 640


def timed(fn, device: torch.device, repeats: int) -> float:
    """Median seconds of ``fn()`` over ``repeats`` runs after one warm-up."""
    times = wall_times(fn, device, 1, repeats)
    return times[len(times) // 2]


def scene(B: int, device: torch.device, backend: str):
    """B views of the pulley in 640x480 images (rendered edges + mask as the picture) and noisy starts."""
    model = builtin("pulley")
    models = {model.obj_id: model}
    g = torch.Generator().manual_seed(0)
    K = torch.tensor([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]], device=device).expand(B, 3, 3)
    R = axis_angle_to_rotation_matrix(torch.randn(B, 3, generator=g)).to(device)
    t = torch.tensor([[0.0, 0.0, 250.0]], device=device) + torch.randn(B, 3, generator=g).to(device) * torch.tensor([10.0, 10.0, 20.0], device=device)
    R0 = axis_angle_to_rotation_matrix(torch.randn(B, 3, generator=g).to(device) * 0.1) @ R
    t0 = t + torch.randn(B, 3, generator=g).to(device) * torch.tensor([3.0, 3.0, 15.0], device=device)
    ids = torch.full((B,), model.obj_id, device=device)
    full = Renderer(H, W, backend=backend).render(models, ids, R, t, K)
    image = (0.2 + 0.5 * full.mask.float() + 0.3 * full.edges).clamp(0, 1).expand(-1, 3, -1, -1).contiguous()
    return models, ids, K, R, t, R0, t0, image


def refine_batch(models, ids, K, R, t, R0, t0, image, S: int, backend: str) -> RefineBatch:
    model = models[int(ids[0])]
    box = crop_box_from_pose(t0, K, model.diameter, 1.5)
    K_crop = crop_intrinsics(K, box, S)
    B = R.shape[0]
    r = Renderer(S, S, backend=backend).render(models, torch.cat([ids, ids]), torch.cat([R0, R]), torch.cat([t0, t]), torch.cat([K_crop, K_crop]))
    fl = optical_flow(r.depth[:B], R0, t0, R, t, K_crop, depth_tgt=r.depth[B:])
    return RefineBatch(
        image=crop_and_resize(image, box, S), K_crop=K_crop, box=box, K=K.clone(), R_init=R0, t_init=t0, R=R, t=t,
        edges_init=r.edges[:B].float(), mask_init=r.mask[:B].float(), mask_visib=r.mask[B:].float(),
        flow=fl.flow, flow_valid=fl.valid, obj_id=ids, diameter=torch.full((B,), float(model.diameter), device=K.device),
    )


def bench_inference(B: int, S: int, width: float, device: torch.device, backend: str, repeats: int) -> dict[str, float]:
    models, ids, K, R, t, R0, t0, image = scene(B, device, backend)
    net = RefineNet(width=width).to(device).eval()
    refiner = Refiner(net, models, n_iter=4, crop_size=S, render_backend=backend)
    box = crop_box_from_pose(t0, K, models[int(ids[0])].diameter, 1.5)
    K_crop = crop_intrinsics(K, box, S)
    crop = crop_and_resize(image, box, S)
    r = refiner.render(ids, R0, t0, K_crop)
    x = torch.cat([crop, r.edges, r.mask.float()], dim=1)
    with torch.no_grad():
        out = net(x)
        res = {
            "crop": timed(lambda: crop_and_resize(image, crop_box_from_pose(t0, K, 33.0, 1.5), S), device, repeats),
            "render": timed(lambda: refiner.render(ids, R0, t0, K_crop), device, repeats),
            "net": timed(lambda: net(x), device, repeats),
            "update": timed(lambda: out.apply(R0, t0, K_crop), device, repeats),
            "refiner": timed(lambda: refiner(image, K, ids, R0, t0), device, max(1, repeats // 2)) / 4,
        }
    return {k: 1000.0 * v / B for k, v in res.items()}


def bench_training(B: int, S: int, width: float, phase: int, n_iter: int, device: torch.device, backend: str, repeats: int) -> float:
    scn = scene(B, device, "torch")
    batch = refine_batch(*scn, S=S, backend="torch")
    module = RefinerModule(RefineNet(width=width), objects=scn[0], n_iter_train=n_iter, render_backend=backend).to(device)
    module.set_phase(phase)
    opt = torch.optim.Adam(module.parameters(), lr=1e-4)

    def step() -> None:
        opt.zero_grad(set_to_none=True)
        res, _ = module.compute_loss(batch)
        res.total.backward()
        opt.step()

    return B / timed(step, device, repeats)


def bench_edge_align(B: int, S: int, device: torch.device, backend: str, repeats: int) -> float:
    models, ids, K, R, t, R0, t0, image = scene(B, device, backend)
    ea = EdgeAlignRefiner(models, crop_size=S, render_backend=backend)
    return 1000.0 * timed(lambda: ea(image, K, ids, R0, t0), device, repeats) / B


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default=str(default_device()))
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: leave torch's default)")
    p.add_argument("--crop", type=int, default=240)
    p.add_argument("--width", type=float, default=1.0, help="FlowNetS width multiplier")
    p.add_argument("--batch-sizes", type=int, nargs="+", default=None)
    p.add_argument("--backend", default="torch", choices=("torch", "gl"), help="in-loop renderer backend")
    p.add_argument("--quick", action="store_true")
    a = p.parse_args()
    if a.threads > 0:
        torch.set_num_threads(a.threads)
    device = torch.device(a.device)
    repeats = 3 if a.quick else 7
    sizes = a.batch_sizes or ([1, 4] if a.quick else [1, 8])
    print(f"# refine benchmark | {machine_info(device)}")
    print(f"# crop {a.crop}x{a.crop}, RefineNet width {a.width}, render backend {a.backend}, device {device}")
    print("\n## Refiner inference, ms per crop and iteration (median)")
    print("| batch | crop | render (edges+mask) | net forward | pose update | Refiner call / iteration |")
    print("|---|---|---|---|---|---|")
    for B in sizes:
        r = bench_inference(B, a.crop, a.width, device, a.backend, repeats)
        print(f"| {B} | {r['crop']:.2f} | {r['render']:.1f} | {r['net']:.1f} | {r['update']:.2f} | {r['refiner']:.1f} |")
    print("\n## Training, crops/s (compute_loss + backward + Adam step)")
    print("| batch | phase 1 (flow + mask, 1 iteration) | phase 2 (pose + aux, 2 unrolled iterations) |")
    print("|---|---|---|")
    for B in sizes:
        if B < 2:
            continue  # batch norm needs two samples in training
        p1 = bench_training(B, a.crop, a.width, 1, 2, device, a.backend, max(1, repeats // 2))
        p2 = bench_training(B, a.crop, a.width, 2, 2, device, a.backend, max(1, repeats // 2))
        print(f"| {B} | {p1:.2f} | {p2:.2f} |")
    print("\n## EdgeAlignRefiner (4 outer x 30 steps), ms per object")
    print("| batch | ms / object |")
    print("|---|---|")
    for B in sizes:
        print(f"| {B} | {bench_edge_align(B, a.crop, device, a.backend, max(1, repeats // 3)):.0f} |")


if __name__ == "__main__":
    main()
