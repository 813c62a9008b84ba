"""The box classifier's confusion matrix on the ground-truth boxes of a BOP split (which part it calls each part).

    python scripts/identity_confusion.py runs/det48/ckpt/identify.ckpt --data /work/data/acc --split test
    python scripts/identity_confusion.py runs/ident12/checkpoints/timed/*.ckpt --data /work/data/acc --split test
    python scripts/identity_confusion.py runs/det48/ckpt/identify.ckpt --data /work/data/acc --composite 150 --composite-seed 777 [--sprite-seed 1]

With ``--composite N`` the boxes are those of N composited training-style images (the sprites of the data's parts
pasted on backgrounds, :class:`~kspecpose.data.composite.CompositeDetectionDataset`) instead of the split's rendered
scenes: a seed the classifier did not train on, and with ``--sprite-seed`` a sprite bank it never saw (other
rotations, materials and lights). Composite boxes are kept at ``--min-visib`` of the visible pixels' share too.

Rows are the true part, columns what the classifier calls it ("no part" first); instances at least ``--min-visib``
visible (30 %, as docs/accuracy.md scores). Several checkpoints give one matrix each, in the order given (a curve
against training time).
"""

from __future__ import annotations

import argparse
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

import torch


def _classifier(ckpt: Path) -> Any:
    from kspecpose.lit import IdentityModule

    return IdentityModule.load_from_checkpoint(str(ckpt), map_location="cpu").net.eval()


def _counts(net: Any, models: Mapping[int, Any], samples: Iterable[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]) -> tuple[list[int], list[str], torch.Tensor]:
    """(obj_ids, names, (M, M + 1) counts) of what the classifier ``net`` calls each box of ``samples`` (image, boxes,
    obj_ids).

    Row i is obj_ids[i], column 0 "no part", column j + 1 obj_ids[j]; boxes of parts the classifier does not know
    are skipped.
    """
    ids = list(net.obj_ids)
    col = {oid: j + 1 for j, oid in enumerate(ids)}
    counts = torch.zeros(len(ids), len(ids) + 1, dtype=torch.long)
    for image, boxes, labels in samples:
        if len(boxes) == 0:
            continue
        called = net.classify(image, boxes).argmax(1)
        for truth, c in zip(labels.tolist(), called.tolist()):
            if truth in col:
                counts[col[truth] - 1, c] += 1
    names = [getattr(models.get(oid), "name", str(oid)) for oid in ids]
    return ids, names, counts


def confusion(ckpt: Path, data: Path, split: str, min_visib: float) -> tuple[list[int], list[str], torch.Tensor]:
    """:func:`_counts` on the ground-truth visible boxes of a BOP split, instances at least ``min_visib`` visible."""
    from kspecpose.data.bop import BopDataset

    ds = BopDataset(data, split)

    def samples() -> Iterator[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        for i in range(len(ds)):
            scene = ds[i]
            keep = scene.visib_fract >= min_visib
            yield scene.image, scene.bbox_visib[keep], scene.obj_ids[keep]

    return _counts(_classifier(ckpt), ds.models, samples())


def composite_confusion(
    ckpt: Path, data: Path, num_images: int, seed: int, sprite_seed: int | None, min_visib: float
) -> tuple[list[int], list[str], torch.Tensor]:
    """:func:`_counts` on the ground-truth boxes of ``num_images`` composited images of the classifier's parts, at the size
    of the data's test images."""
    from kspecpose.data.bop import BopDataset
    from kspecpose.data.composite import CompositeDetectionDataset
    from kspecpose.data.sprites import SpriteBank

    net = _classifier(ckpt)
    source = BopDataset(data, "test")
    models = source.models
    bank = SpriteBank({oid: models[oid] for oid in net.obj_ids}, {} if sprite_seed is None else {"seed": sprite_seed})
    ds = CompositeDetectionDataset(bank, num_images, tuple(source[0].image.shape[-2:]), seed=seed, min_visib_fract=min_visib)

    def samples() -> Iterator[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        for i in range(len(ds)):
            b = ds[i]
            yield b.images[0], b.targets[0]["boxes"], b.targets[0]["labels"]

    return _counts(net, models, samples())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoints", nargs="+", type=Path, help="identify.ckpt files (python train.py stage=identify)")
    p.add_argument("--data", type=Path, required=True, help="BOP dataset root")
    p.add_argument("--split", default="test")
    p.add_argument("--min-visib", type=float, default=0.3)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--composite", type=int, default=0, help="score N composited images instead of the split")
    p.add_argument("--composite-seed", type=int, default=777, help="seed of the composited images")
    p.add_argument("--sprite-seed", type=int, default=None, help="seed of another sprite bank (default: the training one)")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    for ckpt in a.checkpoints:
        if a.composite:
            ids, names, counts = composite_confusion(ckpt, a.data, a.composite, a.composite_seed, a.sprite_seed, a.min_visib)
        else:
            ids, names, counts = confusion(ckpt, a.data, a.split, a.min_visib)
        right = int(sum(counts[i, i + 1] for i in range(len(ids))))
        total = int(counts.sum())
        print(f"\n{ckpt}: {right} of {total} right ({100.0 * right / max(total, 1):.1f} %)")
        print("| truth \\ called | no part | " + " | ".join(names) + " | right |")
        print("|---" * (len(names) + 3) + "|")
        for i, name in enumerate(names):
            row = counts[i].tolist()
            share = 100.0 * row[i + 1] / max(sum(row), 1)
            print(f"| {name} ({sum(row)}) | " + " | ".join(str(v) for v in row) + f" | {share:.1f} % |")


if __name__ == "__main__":
    main()
