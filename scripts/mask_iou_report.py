"""Where a refiner's mask head stands: IoU per part, by how good the start was, and a picture of its crops.

Builds refiner crops of a BOP split from the paper's noisy starts (as validation does), runs the checkpoint's mask
head on them, and prints the mean IoU per part (with and without the crops whose visible mask is empty: a small part
whose start is a diameter off lies outside its own crop), the IoU by the start's own IoU, and the pooled IoU
(intersections over unions summed over the crops). ``--picture`` draws rows of RGB crop | GT visible mask |
mask rendered at the start | rendered edges | predicted mask | predicted probability.

    python scripts/mask_iou_report.py CKPT --data_root DATA --split test --crops 280 --picture mask_rows.png
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint")
    ap.add_argument("--data_root", required=True)
    ap.add_argument("--split", default="test")
    ap.add_argument("--crops", type=int, default=280)
    ap.add_argument("--seed", type=int, default=12345)
    ap.add_argument("--render_backend", default="gl", help="as the training data were rendered (data.render_backend)")
    ap.add_argument("--picture", type=Path, help="PNG of the first --rows crops of --objects")
    ap.add_argument("--rows", type=int, default=8)
    ap.add_argument("--objects", nargs="*", default=None, help="part names for the picture (default: all)")
    ap.add_argument("--crop_box", choices=["pose", "observed"], help="default: as the checkpoint was trained")
    a = ap.parse_args(argv)

    from refine_crops import checkpoint_crops

    from kspecpose.data import BopDataset, RefineBatch
    from kspecpose.lit import RefinerModule
    from kspecpose.losses import mask_iou
    from kspecpose.models.refine_net import RefineNet

    masked = BopDataset(a.data_root, a.split, load_masks=True)
    models = masked.models
    module = RefinerModule.load_from_checkpoint(a.checkpoint, map_location="cpu", objects=models)
    hp = module.hparams
    ds = checkpoint_crops(hp, masked, seed=a.seed, render_backend=a.render_backend, crop_box=a.crop_box)
    b = RefineBatch.collate([ds[i] for i in range(min(a.crops, len(ds)))])
    net = module.net.eval()
    if not net.use_mask:
        raise SystemExit(f"{a.checkpoint}: the refiner has no mask head")
    with torch.no_grad():
        logits = torch.cat(
            [net(RefineNet.make_input(b.image[s : s + 32], b.edges_init[s : s + 32], b.mask_init[s : s + 32])).mask_logits for s in range(0, len(b), 32)]
        )
    target = b.mask_visib > 0.5
    iou = mask_iou(logits, target)
    start = mask_iou(b.mask_init > 0.5, target)
    pred = logits > 0
    inter, union = (pred & target).sum((1, 2, 3)).float(), (pred | target).sum((1, 2, 3)).float()
    empty = target.sum((1, 2, 3)) == 0
    print(f"{a.checkpoint}: {len(b)} crops of {a.split} (paper noise, seed {a.seed})")
    print(f"mean IoU {float(iou.mean()):.3f}, pooled {float(inter.sum() / union.sum().clamp(min=1)):.3f}, start {float(start.mean()):.3f}")
    print("| part | crops | IoU | IoU, crops with a visible part | crops with none in them | IoU of the start |")
    print("|---|---|---|---|---|---|")
    for obj_id in sorted(b.obj_id.unique().tolist()):
        k = b.obj_id == obj_id
        full = k & ~empty
        print(f"| {models[obj_id].name} | {int(k.sum())} | {float(iou[k].mean()):.3f} | "
              f"{float(iou[full].mean()) if full.any() else float('nan'):.3f} | {int((k & empty).sum())} | {float(start[k].mean()):.3f} |")
    print("| the start's own IoU | crops | IoU |")
    print("|---|---|---|")
    for lo, hi in ((0.0, 0.3), (0.3, 0.6), (0.6, 1.01)):
        k = (start >= lo) & (start < hi)
        print(f"| [{lo:.1f}, {min(hi, 1.0):.1f}{']' if hi > 1 else ')'} | {int(k.sum())} | {float(iou[k].mean()) if k.any() else float('nan'):.3f} |")

    if a.picture:
        import numpy as np
        from PIL import Image

        from kspecpose.atomic import atomic_write

        wanted = None if not a.objects else {i for i, m in models.items() if m.name in set(a.objects)}
        idx = [i for i in range(len(b)) if wanted is None or int(b.obj_id[i]) in wanted][: a.rows]

        def gray(x: torch.Tensor) -> np.ndarray:
            return np.repeat((x.clamp(0, 1).numpy() * 255).astype(np.uint8)[..., None], 3, -1)

        rows = []
        for i in idx:
            rgb = (b.image[i].permute(1, 2, 0).clamp(0, 1).numpy() * 255).astype(np.uint8)
            cells = [rgb, gray(b.mask_visib[i, 0]), gray(b.mask_init[i, 0]), gray(b.edges_init[i, 0]), gray(pred[i, 0].float()),
                     gray(torch.sigmoid(logits[i, 0]))]
            rows.append(np.concatenate(cells, 1))
            print(f"picture row {len(rows)}: {models[int(b.obj_id[i])].name}, IoU {float(iou[i]):.2f} (start {float(start[i]):.2f})")
        img = Image.fromarray(np.concatenate(rows, 0))
        scale = max(1, 128 // int(hp.crop_size))
        img = img.resize((img.width * scale, img.height * scale), Image.NEAREST)
        atomic_write(a.picture, lambda tmp: img.save(tmp), suffix=".png")
        print(f"wrote {a.picture}")


if __name__ == "__main__":
    main()
