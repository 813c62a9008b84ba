"""Peak memory and time of ``PoseEstimator.identify`` on a busy image, for several ``cascade.max_boxes``.

    python benchmarks/cascade_memory.py --data-root DATA --split test_clutter --boxes 16 --max-boxes 0 8 4 --threads 2

The identity runs every detector box as its best two parts through the training-free cascade; posed all at once its
memory grows by about 60 MB per box and part, so ``template.cascade.max_boxes`` poses a few boxes at a time. Each
setting runs in a process of its own (so that the peak resident set is that setting's): the first image of the split
with at least one instance, its GT visible boxes repeated to ``--boxes`` and jittered by 5 % of their size (a
detector's boxes), one warm-up box first (the template cache), then the timed call. Prints the peak resident set before
and after the call, the seconds and the names given.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine_info  # noqa: E402


def peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def child(args: argparse.Namespace) -> None:
    from kspecpose.data.bop import BopDataset
    from kspecpose.pipeline import PoseEstimator

    ds = BopDataset(Path(args.data_root), args.split)
    sc = next(ds[i] for i in range(len(ds)) if ds[i].num_instances > 0)
    b = sc.bbox_visib.float()
    reps = b[torch.arange(args.boxes) % b.shape[0]]
    size = (reps[:, 2:] - reps[:, :2]).repeat(1, 2)
    reps = reps + 0.05 * size * torch.randn(args.boxes, 4, generator=torch.Generator().manual_seed(0))
    est = PoseEstimator(ds.models, rough="template", device="cpu", template={"cascade": {"max_boxes": args.child_max_boxes}})
    est.identify(sc.image, sc.K, reps[:1])
    before = peak_mb()
    t0 = time.perf_counter()
    ident = est.identify(sc.image, sc.K, reps)
    seconds = time.perf_counter() - t0
    print(json.dumps({"max_boxes": args.child_max_boxes, "before_mb": before, "peak_mb": peak_mb(), "seconds": seconds,
                      "names": ident.obj_ids.tolist()}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data-root", default="data/builtin")
    ap.add_argument("--split", default="test")
    ap.add_argument("--boxes", type=int, default=16, help="boxes in the call (GT boxes repeated and jittered)")
    ap.add_argument("--max-boxes", type=int, nargs="+", default=[0, 8], help="cascade.max_boxes values (0: all at once)")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--child-max-boxes", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.boxes < 1:
        ap.error("--boxes: expected >= 1")
    if args.child_max_boxes is not None:
        child(args)
        return
    print(machine_info("cpu"), f"| {args.boxes} boxes, {args.data_root}/{args.split}")
    print("| max_boxes | peak before the call, MB | peak in the call, MB | seconds | names |\n|---|---|---|---|---|")
    for m in args.max_boxes:
        cmd = [sys.executable, __file__, "--data-root", args.data_root, "--split", args.split, "--boxes", str(args.boxes),
               "--child-max-boxes", str(m)] + (["--threads", str(args.threads)] if args.threads else [])
        run = subprocess.run(cmd, capture_output=True, text=True)
        if run.returncode != 0:
            sys.exit(f"max_boxes={m}: the measuring process failed:\n{run.stderr[-2000:]}")
        r = json.loads(run.stdout.strip().splitlines()[-1])
        print(f"| {m} | {r['before_mb']:.0f} | {r['peak_mb']:.0f} | {r['seconds']:.1f} | {r['names'][:8]}{' ...' if len(r['names']) > 8 else ''} |")


if __name__ == "__main__":
    main()
