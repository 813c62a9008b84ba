"""Stage and full-cascade speed: detector, rough and refiner ms per image (batch 1 and 8), and the cascade's
ms per object with N = 1, 2 and 4 refiner iterations, at the paper's sizes and at ``cpu_quick``'s.

    python benchmarks/cascade.py            # paper sizes (240 crops, ResNet34, FlowNetS) and cpu_quick sizes
    python benchmarks/cascade.py --quick    # fewer repetitions

Speed does not depend on the weights, so the nets are randomly initialised; the input is a rendered specular
640x480 scene of the built-in parts with its GT boxes as the "detections" (so every run refines the same objects).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import default_device, machine_info, wall_times  # noqa: E402

SIZES = {
    "paper": dict(crop=240, backbone="resnet34", width=1.0),
    "cpu_quick": dict(crop=96, backbone="resnet18", width=0.25),
}


def timed(fn, reps: int, device: torch.device) -> float:
    times = wall_times(fn, device, 1, reps)
    return times[len(times) // 2]


def scene(device: torch.device):
    from kspecpose.data.scenes import SyntheticScenes
    from kspecpose.objects import builtin_models

    models = builtin_models()
    src = SyntheticScenes(models, num_images=1, seed=3, params={"num_objects": [4, 4], "num_distractors": [0, 0]})
    return models, src[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--device", default=None)
    ap.add_argument("--sizes", nargs="*", default=list(SIZES))
    args = ap.parse_args()
    device = torch.device(args.device) if args.device else default_device()
    reps = 2 if args.quick else 5
    print(f"machine: {machine_info(device)}")

    from kspecpose.geometry import crop_and_resize, crop_box_from_pose, crop_intrinsics, square_box
    from kspecpose.lit import DetectorModule, RoughPoseModule
    from kspecpose.models import RefineNet, RoughPoseNet, build_detector
    from kspecpose.models.detector import DEFAULT_ARCH
    from kspecpose.pipeline import PoseEstimator
    from kspecpose.refine import Refiner

    torch.manual_seed(0)
    models, s = scene(device)
    img = s.image.to(device)
    n_obj = s.num_instances
    boxes, ids = s.bbox_visib, s.obj_ids
    det = DetectorModule(build_detector()).to(device).eval()
    for B in (1, 8):
        batch = [img] * B
        with torch.no_grad():
            ms = 1e3 * timed(lambda: det.net(batch), reps, device) / B
        print(f"detector {DEFAULT_ARCH} (the default) 640x480, batch {B}: {ms:7.1f} ms/image")

    for size in args.sizes:
        cfg = SIZES[size]
        S = cfg["crop"]
        rough = RoughPoseModule(RoughPoseNet(cfg["backbone"], crop_size=S), objects=models, crop_size=S, crop_pad=1.2).to(device).eval()
        net = RefineNet(width=cfg["width"]).to(device).eval()
        for B in (1, 8):
            x = torch.rand(B, 3, S, S, device=device)
            with torch.no_grad():
                ms_r = 1e3 * timed(lambda: rough.decode(rough(x), square_box(torch.tensor([[280.0, 200.0, 360.0, 280.0]], device=device).expand(B, 4), 1.2),
                                                         s.K[None].expand(B, 3, 3).to(device), torch.full((B,), 1, device=device)), reps, device) / B
            refiner = Refiner(net, models, n_iter=1, crop_size=S, render_backend="gl")
            Rb = s.R[:1].expand(B, 3, 3).to(device)
            tb = s.t[:1].expand(B, 3).to(device)
            imgs = img[None].expand(B, -1, -1, -1)
            Kb = s.K[None].expand(B, 3, 3).to(device)
            ms_f = 1e3 * timed(lambda: refiner(imgs, Kb, s.obj_ids[:1].expand(B), Rb, tb), reps, device) / B
            box = crop_box_from_pose(tb, Kb, models[int(s.obj_ids[0])].diameter, 1.5)
            crops = crop_and_resize(imgs, box, S)
            K_crop = crop_intrinsics(Kb, box, S)
            ren = refiner.render(s.obj_ids[:1].expand(B).to(device), Rb, tb, K_crop)
            ms_render = 1e3 * timed(lambda: refiner.render(s.obj_ids[:1].expand(B).to(device), Rb, tb, K_crop), reps, device) / B
            with torch.no_grad():
                ms_net = 1e3 * timed(lambda: net(torch.cat([crops, ren.edges, ren.mask.float()], 1)), reps, device) / B
            print(
                f"[{size}] batch {B}: rough ({cfg['backbone']}, {S}px) {ms_r:7.1f} ms/crop | refiner iteration {ms_f:7.1f} ms/crop "
                f"(render edges+mask {ms_render:.1f}, FlowNetS x{cfg['width']} {ms_net:.1f})"
            )
        for n_iter in (1, 2, 4):
            est = PoseEstimator(models, detector=det, rough=rough, refiner=Refiner(net, models, n_iter=n_iter, crop_size=S, render_backend="gl"), device=device)
            t_det = timed(lambda: det.detect([img]), reps, device)
            t_rest = timed(lambda: est.estimate(img, s.K, boxes=boxes, obj_ids=ids), reps, device)
            per_obj = 1e3 * (t_det + t_rest) / n_obj
            print(f"[{size}] cascade N={n_iter}: {per_obj:7.1f} ms/object ({n_obj} objects: detect {1e3 * t_det:.0f} ms + rough/refine {1e3 * t_rest:.0f} ms per image)")


if __name__ == "__main__":
    main()
