"""What the box refiner costs per image: the detector alone against the detector with ``box_refine.ckpt``.

    python benchmarks/box_refiner.py CHECKPOINT_DIR --data-root DATA --split test --images 20 --threads 1
        [--test-scales 1 1.5 2] [--mirrored]

``CHECKPOINT_DIR`` holds ``detect.ckpt`` and ``box_refine.ckpt``. Each image is detected both ways, interleaved (so
that a busy machine slows both alike), at the estimator's threshold as ``PoseEstimator`` runs them; it prints the
mean and median milliseconds per image of each and the boxes read per image.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine_info  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint_dir")
    ap.add_argument("--data-root", default="data/builtin")
    ap.add_argument("--split", default="test")
    ap.add_argument("--images", type=int, default=20)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--test-scales", type=float, nargs="*", default=None)
    ap.add_argument("--mirrored", action="store_true", help="read each crop with its mirrors too")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    from kspecpose.data.bop import BopDataset
    from kspecpose.pipeline import PoseEstimator

    ck = Path(args.checkpoint_dir)
    ds = BopDataset(Path(args.data_root), args.split)
    inference = {"test_scales": args.test_scales} if args.test_scales else None
    est = PoseEstimator.from_checkpoints(detector=ck / "detect.ckpt", box_refiner=ck / "box_refine.ckpt", rough="template",
                                         objects=ds.models, detector_inference=inference, device="cpu")
    refined = est.detector
    refined.mirrored = bool(args.mirrored)
    plain = refined.detector
    print(machine_info("cpu"), f"threads {torch.get_num_threads()}", f"mirrored {refined.mirrored}")
    times: dict[str, list[float]] = {"detector": [], "detector + box refiner": []}
    read = 0
    n = min(args.images, len(ds))
    for i in range(n):
        image = ds[i].image
        for name, det in (("detector", plain), ("detector + box refiner", refined)):
            t0 = time.perf_counter()
            out = det.detect([image], score_threshold=0.0)[0]
            times[name].append(1000 * (time.perf_counter() - t0))
        read += int((out.scores >= refined.min_score).sum())
    for name, t in times.items():
        print(f"{name}: {statistics.mean(t):.1f} ms per image (median {statistics.median(t):.1f}) over {n} images")
    print(f"boxes read again: {read / max(n, 1):.1f} per image (scores >= {refined.min_score:.2f})")


if __name__ == "__main__":
    main()
