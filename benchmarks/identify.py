"""How often template verification names the right part in a box: ``PoseEstimator.identify`` on GT boxes.

    python benchmarks/identify.py --data-root DATA --split test --threads 1
    python benchmarks/identify.py --data-root DATA --images 8            # a quick look
    python benchmarks/identify.py --data-root DATA --images 16 --top 0   # every object through the whole cascade

The class-agnostic detector (``python train.py stage=detect``) finds "a part"; the pipeline then names it by running
the training-free cascade of every known object in the box and keeping the best-verified pose. Given the GT visible
box of every instance at least ``--min-visib`` visible, this prints the share named right per object, the
confusion matrix (rows: the truth, columns: the name given), the score margin to the runner-up, and the time per box:
the ceiling of the detector's "recall with the right id" for that recipe.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine_info  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data-root", default="data/builtin")
    ap.add_argument("--split", default="test")
    ap.add_argument("--images", type=int, default=None, help="the first N images (default: all)")
    ap.add_argument("--min-visib", type=float, default=0.3)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--top", type=int, default=None, help="cascade.identify_top: objects per box given the whole cascade (0: all; default: conf)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    from tqdm import tqdm

    from kspecpose.data.bop import BopDataset
    from kspecpose.pipeline import PoseEstimator

    ds = BopDataset(Path(args.data_root), args.split)
    models = ds.models
    template = None if args.top is None else {"cascade": {"identify_top": args.top}}
    est = PoseEstimator(models, rough="template", device="cpu", template=template)
    ids = sorted(models)
    col = {o: i for i, o in enumerate(ids)}
    confusion = torch.zeros(len(ids), len(ids), dtype=torch.long)
    margins: dict[int, list[float]] = {o: [] for o in ids}
    n_img = len(ds) if args.images is None else min(len(ds), args.images)
    print(machine_info("cpu"), f"threads {torch.get_num_threads()}", f"identify_top {args.top if args.top is not None else 'conf default'}")
    seconds, boxes = 0.0, 0
    for i in tqdm(range(n_img), desc="images", unit="image"):
        sc = ds[i]
        keep = (sc.visib_fract >= args.min_visib).nonzero().flatten()
        if keep.numel() == 0:
            continue
        t0 = time.perf_counter()
        ident = est.identify(sc.image, sc.K, sc.bbox_visib[keep].float(), exact_boxes=True)  # GT boxes: exact
        seconds += time.perf_counter() - t0
        boxes += keep.numel()
        for k, g in enumerate(keep.tolist()):
            truth, named = int(sc.obj_ids[g]), int(ident.obj_ids[k])
            confusion[col[truth], col[named]] += 1
            margins[truth].append(float(ident.scores[k] - ident.runner_up_scores[k]) * (1 if truth == named else -1))
    names = [getattr(models[o], "name", str(o)) for o in ids]
    print(f"\n{boxes} boxes in {n_img} images; {seconds / max(boxes, 1):.2f} s per box ({len(ids)} objects screened, batched per image)\n")
    print("| object | boxes | named right | median signed margin to the runner-up |\n|---|---|---|---|")
    for o, name in zip(ids, names):
        n = int(confusion[col[o]].sum())
        right = int(confusion[col[o], col[o]])
        m = torch.tensor(margins[o]).median().item() if margins[o] else float("nan")
        print(f"| {name} | {n} | {100.0 * right / max(n, 1):.1f} % | {m:+.3f} |")
    total = int(confusion.sum())
    print(f"| all | {total} | {100.0 * int(confusion.diag().sum()) / max(total, 1):.1f} % | |")
    print("\nconfusion (rows: truth, columns: named)\n")
    print("| truth \\ named | " + " | ".join(names) + " |\n|---|" + "---|" * len(names))
    for o, name in zip(ids, names):
        print(f"| {name} | " + " | ".join(str(int(x)) for x in confusion[col[o]]) + " |")


if __name__ == "__main__":
    main()
