"""Stage and full-cascade speed of the shipped configurations: detector, rough and refiner ms per image / crop
(batch 1 and 8), and the cascade's ms per image with 1 and with 4 objects for N = 1, 2 and 4 refiner iterations.

    python benchmarks/cascade.py            # experiment=paper and experiment=cpu_quick
    python benchmarks/cascade.py --quick    # fewer repetitions

Each experiment's detector, rough and refine modules are built from the Hydra configs exactly as ``train.py``
builds them (``benchmarks/configs.py``; random weights, since speed does not depend on them), and the refiner is
``make_refiner(render_backend="torch")`` as ``PoseEstimator.from_checkpoints`` / ``kspecpose evaluate`` /
``kspecpose predict`` make it. The input is a rendered specular 640x480 scene of the built-in parts with its GT
boxes as the "detections" (a random detector's boxes would change the work from run to run); the detector pass
is timed on the same image and added once per image.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from configs import EXPERIMENTS, describe, stage_module  # noqa: E402
from machine import default_device, machine_info, wall_and_cpu_times  # noqa: E402


def timed(fn, reps: int, device: torch.device) -> tuple[float, float]:
    """(wall, CPU) seconds of the fastest of ``reps`` calls after a warm-up (on shared cores the best estimate of
    the uncontended time)."""
    wall, cpu = wall_and_cpu_times(fn, device, 1, reps)
    return wall[0], cpu[0]


def ms(t: tuple[float, float], per: int = 1) -> str:
    """``wall [CPU]`` milliseconds of a :func:`timed` result, divided by ``per``."""
    return f"{1e3 * t[0] / per:.1f} [{1e3 * t[1] / per:.1f}]"


def plus(a: tuple[float, float], b: tuple[float, float]) -> tuple[float, float]:
    return a[0] + b[0], a[1] + b[1]


def scene():
    from kspecpose.data.scene_render import SyntheticScenes
    from kspecpose.objects import builtin_models

    models = builtin_models()
    src = SyntheticScenes(models, num_images=1, seed=3, params={"num_objects": [4, 4], "num_distractors": [0, 0]})
    return models, src[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--device", default=None)
    ap.add_argument("--experiments", nargs="*", default=list(EXPERIMENTS))
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default); 1 makes the CPU figures "
                    "an upper bound of the uncontended wall time on shared cores")
    args = ap.parse_args()
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device) if args.device else default_device()
    reps = 3 if args.quick else 5
    print(f"machine: {machine_info(device)}")
    print("ms: wall clock of the fastest call [in brackets its CPU time, all threads of this process]")

    from kspecpose.geometry import crop_and_resize, crop_box_from_pose, crop_intrinsics, square_box
    from kspecpose.pipeline import PoseEstimator
    from kspecpose.render import Renderer

    torch.manual_seed(0)
    models, s = scene()
    img = s.image.to(device)
    n_obj = s.num_instances
    boxes, ids = s.bbox_visib, s.obj_ids
    K = s.K.to(device)

    for exp in args.experiments:
        det, det_cfg = stage_module("detect", exp, models)
        rough, rough_cfg = stage_module("rough", exp, models)
        ref_module, ref_cfg = stage_module("refine", exp, models)
        det, rough, ref_module = det.to(device).eval(), rough.to(device).eval(), ref_module.to(device).eval()
        S = int(ref_cfg.data.crop_size)
        print(f"[{exp}] detector {describe('detect', det_cfg)} | rough {describe('rough', rough_cfg)} | "
              f"refiner {describe('refine', ref_cfg)} (inference: torch renderer)")
        for B in (1, 8):
            batch = [img] * B
            with torch.no_grad():
                t = timed(lambda: det.detect(batch), reps, device)
            print(f"[{exp}] detector 640x480, batch {B}: {ms(t, B)} ms/image")
        refiner = ref_module.make_refiner(n_iter=1, render_backend="torch")
        gl = Renderer(S, S, backend="gl", edge_width=ref_module.hparams.edge_width, sharp_angle_deg=ref_module.hparams.sharp_angle_deg)
        obj = s.obj_ids[:1].to(device)
        for B in (1, 8):
            x = torch.rand(B, 3, int(rough_cfg.data.crop_size), int(rough_cfg.data.crop_size), device=device)
            rbox = square_box(torch.tensor([[280.0, 200.0, 360.0, 280.0]], device=device).expand(B, 4), rough.hparams.crop_pad)
            Kb = K[None].expand(B, 3, 3)
            with torch.no_grad():
                t_r = timed(lambda: rough.decode(rough(x), rbox, Kb, obj.expand(B)), reps, device)
            Rb, tb = s.R[:1].expand(B, 3, 3).to(device), s.t[:1].expand(B, 3).to(device)
            imgs = img[None].expand(B, -1, -1, -1)
            t_f = timed(lambda: refiner(imgs, Kb, obj.expand(B), Rb, tb), reps, device)
            box = crop_box_from_pose(tb, Kb, models[int(obj[0])].diameter, refiner.pad)
            crops = crop_and_resize(imgs, box, S)
            K_crop = crop_intrinsics(Kb, box, S)
            ren = refiner.render(obj.expand(B), Rb, tb, K_crop)
            t_render = timed(lambda: refiner.render(obj.expand(B), Rb, tb, K_crop), reps, device)
            t_gl = timed(lambda: gl.render(models, obj.expand(B), Rb, tb, K_crop), reps, device)
            with torch.no_grad():
                t_net = timed(lambda: refiner.net(torch.cat([crops, ren.edges, ren.mask.float()], 1)), reps, device)
            print(
                f"[{exp}] batch {B}: rough {ms(t_r, B)} ms/crop | refiner iteration {ms(t_f, B)} ms/crop "
                f"(torch render edges+mask {ms(t_render, B)}, net {ms(t_net, B)}; the GL renderer would take {ms(t_gl, B)})"
            )
        t_det = timed(lambda: det.detect([img]), reps, device)
        for n_iter in (1, 2, 4):
            est = PoseEstimator(models, detector=det, rough=rough, refiner=ref_module.make_refiner(n_iter=n_iter, render_backend="torch"), device=device)
            t_one = timed(lambda: est.estimate(img, K, boxes=boxes[:1], obj_ids=ids[:1]), reps, device)
            t_all = timed(lambda: est.estimate(img, K, boxes=boxes, obj_ids=ids), reps, device)
            print(
                f"[{exp}] cascade N={n_iter}: 1 object {ms(plus(t_det, t_one))} ms per image | {n_obj} objects "
                f"{ms(plus(t_det, t_all))} ms per image = {ms(plus(t_det, t_all), n_obj)} ms per object "
                f"(detect {ms(t_det)} + rough/refine {ms(t_one)} / {ms(t_all)})", flush=True
            )


if __name__ == "__main__":
    main()
