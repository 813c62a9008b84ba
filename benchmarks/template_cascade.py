"""Speed of the training-free cascade (``PoseEstimator(objects, rough="template")``): seconds per object with a warm
template cache, the cold template build per part, and where the time goes per stage.

    python benchmarks/template_cascade.py --data-root data/builtin            # the demo's test split
    python benchmarks/template_cascade.py --data-root DIR --images 20 --threads 2
    python benchmarks/template_cascade.py --data-root DIR --images 20 --threads 2 --per-image   # as PoseEstimator calls it

The input is a BOP split's images with their GT visible boxes (instances at least 30 % visible), so the figure is
the pose work alone; the detector is timed in ``benchmarks/cascade.py``. Without the split, 3 scenes of the built-in
parts are generated into a temporary folder first (seed 1000, as the test split of ``kspecpose demo``).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine_info  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data-root", default="data/builtin")
    ap.add_argument("--split", default="test")
    ap.add_argument("--images", type=int, default=10)
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    ap.add_argument("--quick", action="store_true", help="3 images")
    ap.add_argument("--per-image", action="store_true",
                    help="each image's objects in one call, as PoseEstimator.estimate passes them (s per object = the call / its objects)")
    ap.add_argument("--cascade", nargs="*", default=[], metavar="KEY=VALUE",
                    help="CascadeSettings fields as YAML values, e.g. turn_orders=[] n_hypotheses=8")
    ap.add_argument("--verify", nargs="*", default=[], metavar="KEY=VALUE",
                    help="VerifySettings fields as YAML values, e.g. box_tolerance=0")
    ap.add_argument("--match", nargs="*", default=[], metavar="KEY=VALUE",
                    help="MatchSettings fields as YAML values, e.g. min_brightness=0")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    from kspecpose.coarse import TemplateCascade, TemplateMatcher
    from kspecpose.data.bop import BopDataset

    root = Path(args.data_root)
    tmp = None
    if not (root / args.split).is_dir():
        from kspecpose.data.generate import generate_dataset

        tmp = tempfile.TemporaryDirectory()
        root = Path(tmp.name)
        print(f"no split {Path(args.data_root) / args.split}: generating 3 scenes x 4 images into {root}")
        generate_dataset(root, num_scenes=3, images_per_scene=4, split=args.split, seed=1000, progress=False)
    ds = BopDataset(root, args.split)
    models = ds.models
    print(machine_info("cpu"), f"threads {torch.get_num_threads()}", " ".join(args.cascade + args.verify + args.match))
    import yaml

    from kspecpose.coarse import MatchSettings

    match = MatchSettings(**{k: yaml.safe_load(v) for k, _, v in (c.partition("=") for c in args.match)})
    with tempfile.TemporaryDirectory() as cache:
        matcher = TemplateMatcher(models, cache_dir=cache, match_settings=match)
        settings = {k: yaml.safe_load(v) for k, _, v in (c.partition("=") for c in args.cascade)}
        verify = {k: yaml.safe_load(v) for k, _, v in (c.partition("=") for c in args.verify)}
        cascade = TemplateCascade(models, matcher, settings=settings, verify=verify)
        # Once per part and mesh, outside the per-object timing: built (cold), then read from the cache folder by a
        # new cascade, as a process started later would.
        print("| part | cold template build, s | cold near-symmetry search, s | both from the cache, s |\n|---|---|---|---|")
        for oid in sorted(models):
            t0 = time.perf_counter()
            matcher.prepare([oid])
            t1 = time.perf_counter()
            cascade.near_axis(oid)
            t2 = time.perf_counter()
            again = TemplateCascade(models, TemplateMatcher(models, cache_dir=cache, match_settings=match), settings=settings, verify=verify)
            again.matcher.prepare([oid])
            again.near_axis(oid)
            print(f"| {models[oid].name} | {t1 - t0:.2f} | {t2 - t1:.2f} | {time.perf_counter() - t2:.2f} |")
        n_img = 3 if args.quick else args.images
        per_object, stage_sum, n_obj = [], defaultdict(float), 0
        for idx in range(min(n_img, len(ds))):
            sc = ds[idx]
            keep = [g for g in range(sc.num_instances) if int(sc.obj_ids[g]) in models and float(sc.visib_fract[g]) >= 0.3]
            if not keep:
                continue
            calls = [keep] if args.per_image else [[g] for g in keep]  # default: one object per call, the figure a robot sees per part
            for group in calls:
                n = len(group)
                x = sc.image[None].expand(n, -1, -1, -1)
                t0 = time.perf_counter()
                res = cascade(x, sc.K[None].expand(n, 3, 3), sc.bbox_visib[group], sc.obj_ids[group], exact_boxes=True)
                per_object += [(time.perf_counter() - t0) / n] * n
                for name, s in zip(res.stages, res.stage_s):
                    stage_sum[name] += s
                n_obj += n
    if not per_object:
        sys.exit("template_cascade.py: no instance at least 30 % visible in the images read")
    if tmp is not None:
        tmp.cleanup()
    t = torch.tensor(per_object)
    how = "each image's objects in one call" if args.per_image else "one object per call"
    print(f"\n{n_obj} objects in {min(n_img, len(ds))} images ({how}), warm cache: mean {t.mean():.3f} s, median {t.median():.3f} s, "
          f"max {t.max():.3f} s per object (target <= 1.0 s on the 2-core CPU)")
    print("\n| stage | s per object | share |\n|---|---|---|")
    total = sum(stage_sum.values())
    for name, s in stage_sum.items():
        print(f"| {name} | {s / n_obj:.3f} | {100 * s / total:.0f} % |")


if __name__ == "__main__":
    main()
