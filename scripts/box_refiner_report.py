"""How far the box refiner moves a detector's boxes towards the ground truth, per part, with a picture.

    python scripts/box_refiner_report.py DATA_ROOT CHECKPOINT_DIR [--split test] [--out boxes.png] [--examples 12]
        [--test-scales 1 1.5 2]

``CHECKPOINT_DIR`` holds ``detect.ckpt`` and ``box_refine.ckpt`` (``python train.py stage=box_refine``). For every GT
instance at least ``--min-visib`` visible whose best detector box (score at least the detector checkpoint's cut)
overlaps its GT visible box by IoU >= ``--iou``, it prints each part's mean and median side error (the mean over the
four sides of |side - GT side|, as a fraction of the GT box's longer side: the unit of the template cascade's box
terms) for the detector's box, the refined box and the refined box read with its mirrors
(``BoxRefiner.refine(mirrored=True)``). ``--out`` draws the first ``--examples`` instances: the GT box (green), the
detector's (red) and the refined one (cyan) on a crop about each. Nothing is tuned here.
"""

from __future__ import annotations

import argparse
from collections import defaultdict
from pathlib import Path

import torch
from torchvision.ops import box_iou
from tqdm.auto import tqdm

from kspecpose.data.bop import BopDataset
from kspecpose.lit.box_refiner_module import side_errors
from kspecpose.pipeline import PoseEstimator

VARIANTS = ("detector", "refined", "mirrored")


def _draw(examples: list[tuple], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    cols = min(4, len(examples))
    rows = (len(examples) + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.2 * rows), squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    for ax, (img, name, gt, det, ref) in zip(axes.flat, examples):
        side = float((gt[2:] - gt[:2]).max())
        c = (gt[:2] + gt[2:]) / 2
        x0, y0 = float(c[0]) - 0.9 * side, float(c[1]) - 0.9 * side
        ax.imshow(img.permute(1, 2, 0).clamp(0, 1).numpy())
        for b, colour in ((gt, "lime"), (det, "red"), (ref, "cyan")):
            b = b.tolist()
            ax.add_patch(Rectangle((b[0], b[1]), b[2] - b[0], b[3] - b[1], fill=False, edgecolor=colour, linewidth=1.2))
        ax.set_xlim(x0, x0 + 1.8 * side)
        ax.set_ylim(y0 + 1.8 * side, y0)
        e_det, e_ref = (float(side_errors(b[None], gt[None]).mean()) for b in (det, ref))
        ax.set_title(f"{name}: {100 * e_det:.1f} -> {100 * e_ref:.1f} %", fontsize=9)
    fig.suptitle("GT box (green), detector (red), refined (cyan); mean side error, % of the longer side", fontsize=10)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    print(f"wrote {out}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data_root")
    ap.add_argument("checkpoint_dir", help="holds detect.ckpt and box_refine.ckpt")
    ap.add_argument("--split", default="test")
    ap.add_argument("--min-visib", type=float, default=0.3)
    ap.add_argument("--iou", type=float, default=0.5)
    ap.add_argument("--test-scales", type=float, nargs="*", default=None, help="the CenterNet's test scales (default: its checkpoint's)")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--examples", type=int, default=12)
    ap.add_argument("--device", default=None, help="torch device (default: a GPU when present)")
    args = ap.parse_args()

    ds = BopDataset(args.data_root, args.split)
    ck = Path(args.checkpoint_dir)
    for name in ("detect.ckpt", "box_refine.ckpt"):
        if not (ck / name).is_file():
            raise SystemExit(f"{ck / name} not found: this report needs a detector and a box refiner (python train.py stage=box_refine)")
    inference = {"test_scales": args.test_scales} if args.test_scales else None
    est = PoseEstimator.from_checkpoints(detector=ck / "detect.ckpt", box_refiner=ck / "box_refine.ckpt", rough="template",
                                         objects=ds.models, detector_inference=inference, device=args.device)
    detector, refiner = est.detector.detector, est.detector.refiner.eval()
    names = {o: m.name for o, m in ds.models.items()}
    errors: dict[int, list[torch.Tensor]] = defaultdict(list)
    examples: list[tuple] = []
    for i in tqdm(range(len(ds)), desc="images", unit="image"):
        scene = ds[i]
        det = detector.detect([scene.image], score_threshold=est.score_threshold)[0]
        if not len(det):
            continue
        boxes = det.boxes.float().to(est.device)
        image = scene.image.to(est.device)
        variants = tuple(v.cpu() for v in (boxes, refiner.refine(image, boxes), refiner.refine(image, boxes, mirrored=True)))
        for g in range(scene.num_instances):
            if float(scene.visib_fract[g]) < args.min_visib:
                continue
            gt = scene.bbox_visib[g].float()[None]
            iou = box_iou(gt, variants[0])[0]
            j = int(iou.argmax())
            if float(iou[j]) < args.iou:
                continue
            oid = int(scene.obj_ids[g])
            errors[oid].append(torch.stack([side_errors(v[j : j + 1], gt)[0].mean() for v in variants]))
            if len(examples) < args.examples:
                examples.append((scene.image, names.get(oid, str(oid)), gt[0], variants[0][j], variants[1][j]))
    if not errors:
        raise SystemExit("no GT instance has a detector box: nothing to report")
    print("mean side error / median, fractions of the GT box's longer side:")
    print(f"| part | instances | {' | '.join(VARIANTS)} |")
    print("|---|---|" + "---|" * len(VARIANTS))
    everything = []
    for oid in sorted(errors):
        v = torch.stack(errors[oid])
        everything.append(v)
        cells = " | ".join(f"{float(m):.4f} / {float(md):.4f}" for m, md in zip(v.mean(0), v.median(0).values))
        print(f"| {names.get(oid, oid)} | {len(v)} | {cells} |")
    v = torch.cat(everything)
    cells = " | ".join(f"{float(m):.4f} / {float(md):.4f}" for m, md in zip(v.mean(0), v.median(0).values))
    print(f"| all | {len(v)} | {cells} |")
    if args.out is not None:
        _draw(examples, args.out)


if __name__ == "__main__":
    main()
