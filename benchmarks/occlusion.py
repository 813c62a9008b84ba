"""The time of ``PoseEstimator``'s occlusion check (``kspecpose.occlusion.OcclusionCheck``) per image.

    python benchmarks/occlusion.py --threads 1                                     # synthetic: 8 built-in parts a scene
    python benchmarks/occlusion.py --data-root DATA --split test --results eval/template/results_bop19.csv

With a results file (``kspecpose evaluate``'s ``results_bop19.csv``) the poses of each image of the split are
checked as the estimator checks them (its scores too); without one, ``--images`` synthetic scenes of ``--poses``
built-in parts at random poses 250-600 mm away are. Prints the machine, the poses per image and the time per image
(mean, median, max), and how many poses were dropped.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from machine import machine_info


def _synthetic(n_images: int, n_poses: int, seed: int):
    import numpy as np

    from kspecpose.data.scenes import random_rotation
    from kspecpose.objects import builtin_models

    models = builtin_models()
    ids = sorted(models)
    g = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    K = torch.tensor([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])
    for _ in range(n_images):
        obj = [ids[int(i)] for i in torch.randint(len(ids), (n_poses,), generator=g)]
        R = torch.from_numpy(np.stack([random_rotation(rng) for _ in range(n_poses)])).float()
        z = 250.0 + 350.0 * torch.rand(n_poses, generator=g)
        xy = (torch.rand(n_poses, 2, generator=g) - 0.5) * z[:, None] * 0.4
        yield models, obj, R, torch.cat([xy, z[:, None]], 1), K, (480, 640), torch.rand(n_poses, generator=g)


def _from_results(data_root: str, split: str, results: str):
    from kspecpose.data.bop import BopDataset
    from kspecpose.evaluation import ResultsReplay

    ds = BopDataset(data_root, split)
    replay = ResultsReplay(results)
    for i in range(len(ds)):
        s = ds[i]
        ests = replay.estimate_scene(s)
        if not ests:
            continue
        R = torch.stack([e.R.float() for e in ests])
        t = torch.stack([e.t.float() for e in ests])
        yield ds.models, [int(e.obj_id) for e in ests], R, t, s.K, tuple(s.image.shape[-2:]), [e.score for e in ests]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data-root", default=None)
    ap.add_argument("--split", default="test")
    ap.add_argument("--results", default=None, help="a BOP19 results CSV of --data-root/--split")
    ap.add_argument("--images", type=int, default=20, help="synthetic scenes (without --results)")
    ap.add_argument("--poses", type=int, default=8, help="poses per synthetic scene")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--backend", default="torch", choices=["torch", "gl"])
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    from kspecpose.occlusion import OcclusionCheck

    print(machine_info())
    if (a.results is None) != (a.data_root is None):
        raise SystemExit("--results and --data-root go together (or give neither for synthetic scenes)")
    scenes = _from_results(a.data_root, a.split, a.results) if a.results else _synthetic(a.images, a.poses, 0)
    check = OcclusionCheck(render_backend=a.backend)
    times, counts, dropped = [], [], 0
    for k, (models, ids, R, t, K, size, scores) in enumerate(scenes):
        start = time.perf_counter()
        hidden, _ = check(models, ids, R, t, K, size, scores=scores)
        elapsed = time.perf_counter() - start
        if k > 0 or a.results:  # the first synthetic call builds the renderer and the meshes' arrays
            times.append(elapsed)
            counts.append(len(ids))
            dropped += int(hidden.sum())
    if not times:
        raise SystemExit("no image with poses to check")
    ms = [1000 * x for x in times]
    print(f"{check!r}")
    print(f"{len(times)} images, {statistics.mean(counts):.1f} poses per image (max {max(counts)}), {dropped} dropped")
    print(f"per image: mean {statistics.mean(ms):.1f} ms, median {statistics.median(ms):.1f} ms, max {max(ms):.1f} ms")


if __name__ == "__main__":
    main()
