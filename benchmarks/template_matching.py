"""Template matching (training-free coarse pose): ms per crop, template build time, bin accuracy on renders.

    python benchmarks/template_matching.py              # 64 x 60 bins, 100 poses per part, 1 thread
    python benchmarks/template_matching.py --quick      # 30 poses per part, fewer timing repeats
    python benchmarks/template_matching.py --refine     # also ADD after EdgeAlignRefiner on the top-1 pose
    python benchmarks/template_matching.py --skip speed build --grid 256x60   # accuracy of a finer template grid

Speed: one crop against 3840 templates (64 x 60 bins, no symmetric sharing) on the CPU, the whole
``TemplateMatcher.match`` call and its parts (crop + Canny, orientations, oriented distance transforms,
chamfer gather + top-k + poses), batch 1 and 8. Build: rendering and sampling every part's templates
(no cache), the number left after symmetric sharing, and a cache write + read. Accuracy: random
rotations of each built-in part rendered at 480 x 640 (80-160 px large, off-centre), matched from
their tight mask box. "Clean" images are Lambertian grey renders (``shade_depth``); "specular" ones
come from ``kspecpose.render.render_rgb`` when it exists. Bin hits use ``within_one_bin`` (declared
symmetries), errors ``symmetric_rotation_error_deg``; "spin-free" ignores the rotation about the
part's turning axis (z), which the pulley and shaft show only through a small hole or flat.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine_info, wall_times  # noqa: E402

from kspecpose.coarse import (  # noqa: E402
    MatchSettings,
    TemplateMatcher,
    TemplateSettings,
    build_templates,
    chamfer_scores,
    edge_orientation,
    image_edges,
    load_templates,
    oriented_distance_maps,
    save_templates,
    symmetric_rotation_error_deg,
    template_cache_key,
    template_cache_path,
    within_one_bin,
)
from kspecpose.coarse.clean_renders import shade_depth  # noqa: E402
from kspecpose.geometry import ViewpointBins, crop_and_resize, square_box  # noqa: E402
from kspecpose.objects import BUILTIN_NAMES, builtin  # noqa: E402
from kspecpose.render import Renderer  # noqa: E402

H, W = 480, 640
K_FULL = torch.tensor([[572.0, 0.0, 319.5], [0.0, 572.0, 239.5], [0.0, 0.0, 1.0]])


def random_rotations(n: int, g: torch.Generator) -> torch.Tensor:
    from kornia.geometry.conversions import quaternion_to_rotation_matrix

    q = torch.randn(n, 4, generator=g, dtype=torch.float64)
    return quaternion_to_rotation_matrix(q / q.norm(dim=1, keepdim=True)).float()


def scene_poses(model, n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    R = random_rotations(n, g)
    f = float(K_FULL[0, 0])
    z = f * model.diameter / torch.empty(n).uniform_(80.0, 160.0, generator=g)
    uv = torch.stack([torch.empty(n).uniform_(-150, 150, generator=g), torch.empty(n).uniform_(-100, 100, generator=g)], 1)
    t = torch.cat([uv * z[:, None] / f, z[:, None]], 1) - R @ torch.as_tensor(model.center).float()
    return R, t


def tight_boxes(mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    boxes, ok = [], []
    for m in mask[:, 0]:
        vv, uu = torch.nonzero(m, as_tuple=True)
        ok.append(len(uu) > 0)
        boxes.append([uu.min() - 0.5, vv.min() - 0.5, uu.max() + 0.5, vv.max() + 0.5] if len(uu) else [0.0, 0.0, 1.0, 1.0])
    return torch.tensor(boxes, dtype=torch.float32), torch.tensor(ok)


def timed(fn, repeats: int) -> float:
    return statistics.median(wall_times(fn, torch.device("cpu"), warmup=1, iters=repeats)) * 1e3


def bench_speed(repeats: int) -> None:
    model = builtin("housing")
    settings = TemplateSettings(64, 60, deduplicate=False)
    t0 = time.perf_counter()
    matcher = TemplateMatcher([model], settings, use_cache=False)
    matcher.prepare()
    build_s = time.perf_counter() - t0
    tpl = matcher.templates(model.obj_id)
    R, t = scene_poses(model, 8, seed=0)
    out = Renderer(H, W).render([model], [model.obj_id] * 8, R, t, K_FULL)
    image = shade_depth(out.depth, K_FULL.expand(8, 3, 3)).expand(8, 3, H, W).contiguous()
    box, _ = tight_boxes(out.mask)
    K = K_FULL.expand(8, 3, 3)
    ms = matcher.match_settings
    print(f"\n## Speed: {tpl.num_templates} templates x {settings.n_points} points, match crop {ms.match_size} px, "
          f"{ms.n_orientations} orientation channels (build of these templates {build_s:.2f} s)")
    one = timed(lambda: matcher.match(image[:1], box[:1], K[:1], model.obj_id, k=5), repeats)
    eight = timed(lambda: matcher.match(image, box, K, model.obj_id, k=5), max(1, repeats // 4)) / 8
    S = ms.match_size
    cb = square_box(box[:1], ms.crop_pad)
    crop = crop_and_resize(image[:1], cb, S)
    edges = image_edges(crop)
    theta = edge_orientation(edges)
    dist = oriented_distance_maps(edges, theta, ms.n_orientations)
    box_c = torch.tensor([[10.0, 12.0, 84.0, 80.0]])
    parts = {
        "crop + Canny": timed(lambda: image_edges(crop_and_resize(image[:1], cb, S)), repeats),
        "edge orientation": timed(lambda: edge_orientation(edges), repeats),
        "oriented distance transforms": timed(lambda: oriented_distance_maps(edges, theta, ms.n_orientations), repeats),
        "chamfer gather (all templates)": timed(lambda: chamfer_scores(dist, box_c, tpl), repeats),
    }
    print(f"TemplateMatcher.match, 1 crop : {one:7.1f} ms")
    print(f"TemplateMatcher.match, batch 8: {eight:7.1f} ms per crop")
    for name, v in parts.items():
        print(f"  {name:32s} {v:7.1f} ms")


def bench_build() -> None:
    print("\n## Template build (64 x 60 bins, 128 px renders, 64 points; GL renderer; no cache)")
    print(f"{'part':18s} {'build s':>8s} {'templates':>10s} {'of bins':>8s} {'cache write ms':>15s} {'cache read ms':>14s} {'file MB':>8s}")
    settings = TemplateSettings()
    with tempfile.TemporaryDirectory() as d:
        for name in BUILTIN_NAMES:
            model = builtin(name)
            t0 = time.perf_counter()
            tpl = build_templates(model, settings)
            build = time.perf_counter() - t0
            tpl.key = template_cache_key(model, settings)
            path = template_cache_path(d, tpl.key)
            write = timed(lambda: save_templates(path, tpl), 3)
            read = timed(lambda: load_templates(path, tpl.key, settings), 3)
            mb = path.stat().st_size / 2**20
            print(f"{name:18s} {build:8.2f} {tpl.num_templates:10d} {settings.num_bins:8d} {write:15.1f} {read:14.1f} {mb:8.2f}")


def spin_free(symmetries: dict) -> dict:
    return {
        "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}],
        "symmetries_discrete": symmetries.get("symmetries_discrete", []),
    }


def symmetric_add(R_e, t_e, R_g, t_g, pts, symmetries) -> torch.Tensor:
    """ADD minimised over the symmetric equivalents ``(R S_R, R S_t + t)`` of the estimate, mm."""
    from kspecpose.geometry import symmetry_transforms
    from kspecpose.metrics import add

    sR, st = symmetry_transforms(symmetries)
    per = [add(R_e @ a, (R_e @ b) + t_e, R_g, t_g, pts) for a, b in zip(sR, st)]
    return torch.stack(per).amin(0)


def evaluate(matchers: dict, images: torch.Tensor, box: torch.Tensor, R: torch.Tensor, t: torch.Tensor, model, refine) -> dict:
    res = matchers[model.obj_id].match(images, box, K_FULL.expand(len(box), 3, 3), model.obj_id, k=5)
    bins = ViewpointBins(64, 60)
    top1 = within_one_bin(res.R[:, 0], R, bins, model.symmetries)
    top5 = torch.stack([within_one_bin(res.R[:, j], R, bins, model.symmetries) for j in range(res.R.shape[1])], 1).any(1)
    err = symmetric_rotation_error_deg(res.R[:, 0], R, model.symmetries)
    err_sf = symmetric_rotation_error_deg(res.R[:, 0], R, spin_free(model.symmetries))
    dz = ((res.t[:, 0, 2] - t[:, 2]) / t[:, 2]).abs()
    row = {
        "top1": float(top1.float().mean()),
        "top5": float(top5.float().mean()),
        "err_med": float(err.median()),
        "le15": float((err <= 15).float().mean()),
        "sf15": float((err_sf <= 15).float().mean()),
        "dz": float(dz.median()),
    }
    if refine is not None:
        pts = model.sample_points(1000, seed=0)
        rgb = images if images.shape[1] == 3 else images.expand(-1, 3, -1, -1).contiguous()
        ref = refine(rgb, K_FULL, torch.full((len(box),), model.obj_id), res.R[:, 0].contiguous(), res.t[:, 0].contiguous())
        ok = 0.1 * model.diameter
        row["add0"] = float((symmetric_add(res.R[:, 0], res.t[:, 0], R, t, pts, model.symmetries) <= ok).float().mean())
        row["add1"] = float((symmetric_add(ref.R, ref.t, R, t, pts, model.symmetries) <= ok).float().mean())
    return row


def bench_accuracy(n: int, refine_on: bool, grid: tuple[int, int] = (64, 60), parts: list[str] | None = None) -> None:
    try:
        from kspecpose.render import render_rgb
    except ImportError:
        render_rgb = None
    refine = None
    if refine_on:
        from kspecpose.refine import EdgeAlignRefiner

        refine = EdgeAlignRefiner({m.obj_id: m for m in (builtin(x) for x in BUILTIN_NAMES)}, render_backend="gl")
    cache = Path(tempfile.mkdtemp(prefix="kspecpose-templates-"))
    matchers = {}
    header = f"{'part':18s} {'images':9s} {'templates':>9s} {'top-1 bin':>9s} {'top-5 bin':>9s} {'rot err med':>11s} {'<=15 deg':>8s} {'spin-free <=15':>14s} {'depth err':>9s}"
    if refine_on:
        header += f" {'ADD(sym)<0.1d top-1':>19s} {'after EdgeAlign':>15s}"
    print(
        f"\n## Accuracy, {n} random poses per part, templates on a {grid[0]} x {grid[1]} grid, bin hits in 64 x 60 bins "
        "(within one bin = same or one of 6 neighbouring viewpoints, in-plane +-1)"
    )
    print(header)
    for name in parts or BUILTIN_NAMES:
        model = builtin(name)
        settings = TemplateSettings(n_viewpoints=grid[0], n_inplane=grid[1])
        matchers[model.obj_id] = TemplateMatcher([model], settings, MatchSettings(), cache_dir=cache)
        T = matchers[model.obj_id].templates(model.obj_id).num_templates
        R, t = scene_poses(model, n, seed=1 + model.obj_id)
        out = Renderer(H, W).render([model], [model.obj_id] * n, R, t, K_FULL)
        box, ok = tight_boxes(out.mask)
        R, t, box, depth = R[ok], t[ok], box[ok], out.depth[ok]
        kinds = {"clean": shade_depth(depth, K_FULL.expand(len(box), 3, 3))}
        if render_rgb is not None:
            kinds["specular"] = torch.stack(
                [render_rgb([model], [model.obj_id], R[i : i + 1], t[i : i + 1], K_FULL, H, W, seed=i).image for i in range(len(box))]
            )
        for kind, images in kinds.items():
            row = evaluate(matchers, images, box, R, t, model, refine)
            line = (
                f"{name:18s} {kind:9s} {T:9d} {row['top1']:9.2f} {row['top5']:9.2f} {row['err_med']:9.1f} d"
                f" {row['le15']:8.2f} {row['sf15']:14.2f} {100 * row['dz']:8.1f}%"
            )
            if refine_on:
                line += f" {row['add0']:19.2f} {row['add1']:15.2f}"
            print(line, flush=True)
    if render_rgb is None:
        print("(kspecpose.render.render_rgb is not there yet: no specular rows)")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="30 poses per part, fewer timing repeats")
    p.add_argument("--n", type=int, default=None, help="poses per part (default 100, 30 with --quick)")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads (0 = torch's default)")
    p.add_argument("--refine", action="store_true", help="also ADD after EdgeAlignRefiner on the top-1 pose (slow)")
    p.add_argument("--grid", default="64x60", help="template grid of the accuracy section, VIEWPOINTSxINPLANE (e.g. 256x60)")
    p.add_argument("--parts", nargs="*", default=list(BUILTIN_NAMES), choices=list(BUILTIN_NAMES))
    p.add_argument("--skip", nargs="*", default=[], choices=["speed", "build", "accuracy"])
    a = p.parse_args()
    if a.threads > 0:
        torch.set_num_threads(a.threads)
    print(machine_info())
    repeats = 5 if a.quick else 20
    if "speed" not in a.skip:
        bench_speed(repeats)
    if "build" not in a.skip:
        bench_build()
    if "accuracy" not in a.skip:
        grid = tuple(int(x) for x in a.grid.lower().split("x"))
        bench_accuracy(a.n or (30 if a.quick else 100), a.refine, grid, a.parts)


if __name__ == "__main__":
    main()
