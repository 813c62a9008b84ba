"""``CompositeDetectionDataset``: detection training images made by pasting pre-rendered sprites onto backgrounds.

A full scene render (:class:`~kspecpose.data.scene_render.SyntheticScenes`) costs about 0.3 s of CPU per 640x480
image; pasting sprites from a :class:`~kspecpose.data.sprites.SpriteBank` costs a few tens of milliseconds, so the
detector sees many more, and more varied, images (scales, clutter, occlusion, truncation) for the same CPU.

Each image: a background (one of a cached set of :func:`~kspecpose.render.environment.procedural_background`
workshop scenes, re-cropped, flipped and re-tinted, or a cheap procedural texture), then parts and distractor
primitives in random depth order, each a random sprite at a random scale (its box's longer side log-uniform in
``size_range``), in-plane rotation and brightness, with a soft shadow, some partly out of the frame; flat
occluders; then camera effects (gain/gamma, blur, noise). Boxes come from the visible pixels of each pasted
part, and parts less visible than ``min_visib_fract`` are dropped, as :class:`~kspecpose.data.samples.DetectionDataset` does.

Convention:
    Boxes ``(x1, y1, x2, y2)`` hug the visible pixels, pixel centres at integers (``[x_min - 0.5, x_max + 0.5]``);
    labels are obj_ids, or 1 for every part with ``class_agnostic=True``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from kornia.core.check import KORNIA_CHECK
from torch.utils.data import Dataset

from kspecpose.data.bop import mask_bbox_xywh
from kspecpose.data.samples import DetectionBatch, sample_rng
from kspecpose.data.sprites import SpriteBank
from kspecpose.geometry import bop_bbox_to_box

AGNOSTIC_LABEL = 1  # the one foreground class ("part") of a class-agnostic detector


@dataclass(frozen=True)
class CompositeParams:
    """What a composited image holds (plain values, Hydra-friendly).

    Attributes:
        num_parts: inclusive range of pasted parts per image (drawn with repeats).
        num_distractors: inclusive range of pasted distractor primitives (rendered metal/plastic shapes, unlabelled).
        num_occluders: inclusive range of flat occluders (ellipses, boxes), unlabelled.
        size_range: the longer side of a pasted part's box, pixels (log-uniform).
        out_of_frame: a sprite's centre may lie this fraction of its size outside the image.
        texture_prob: probability of a procedural texture background instead of a workshop background.
        n_backgrounds: workshop backgrounds rendered once per process (then re-cropped and re-tinted).
        clutter_prob: the share of those backgrounds drawn dense in sharp edges
            (:func:`~kspecpose.render.environment.clutter_background`: a bench with other objects, cables, grain),
            as a photo's are and the soft workshop backgrounds are not.
        shadow_prob: probability of a soft shadow under a pasted sprite.
        gain: per-sprite brightness factor range; tint: per-channel std of its colour.
        blur_p, blur_sigma: probability and sigma range of a Gaussian blur of the whole image.
        noise_p, noise_std: probability and std range of additive Gaussian noise.
        gamma: gamma range of the whole image.
    """

    num_parts: tuple[int, int] = (1, 6)
    num_distractors: tuple[int, int] = (0, 4)
    num_occluders: tuple[int, int] = (0, 2)
    size_range: tuple[float, float] = (20.0, 200.0)
    out_of_frame: float = 0.3
    texture_prob: float = 0.35
    n_backgrounds: int = 48
    clutter_prob: float = 0.0
    shadow_prob: float = 0.5
    gain: tuple[float, float] = (0.6, 1.4)
    tint: float = 0.06
    blur_p: float = 0.3
    blur_sigma: tuple[float, float] = (0.3, 1.3)
    noise_p: float = 0.6
    noise_std: tuple[float, float] = (0.003, 0.03)
    gamma: tuple[float, float] = (0.8, 1.25)

    def __post_init__(self) -> None:
        for name in ("num_parts", "num_distractors", "num_occluders", "size_range", "gain", "blur_sigma", "noise_std", "gamma"):
            v = tuple(getattr(self, name))
            KORNIA_CHECK(len(v) == 2 and 0 <= v[0] <= v[1], f"CompositeParams.{name}: expected (min, max) with 0 <= min <= max, got {v}")
            object.__setattr__(self, name, v)
        KORNIA_CHECK(self.num_parts[1] >= 1, f"CompositeParams.num_parts: at least one part per image, got {self.num_parts}")
        KORNIA_CHECK(self.size_range[0] >= 4, f"CompositeParams.size_range: parts must be >= 4 px, got {self.size_range}")
        KORNIA_CHECK(0.0 <= self.clutter_prob <= 1.0, f"CompositeParams.clutter_prob: expected a probability in [0, 1], got {self.clutter_prob}")
        KORNIA_CHECK(self.n_backgrounds >= 1, f"CompositeParams.n_backgrounds must be >= 1, got {self.n_backgrounds}")


def procedural_texture(rng: np.random.Generator, height: int, width: int) -> torch.Tensor:
    """A cheap random texture (3, H, W) in [0, 1]: smooth colour noise, with stripes or a checker on top.

    Example:
        >>> tex = procedural_texture(np.random.default_rng(0), 24, 32)
        >>> tex.shape, bool(tex.min() >= 0 and tex.max() <= 1)
        (torch.Size([3, 24, 32]), True)
    """
    h0 = int(rng.integers(2, 24))
    w0 = max(2, int(round(h0 * width / height * rng.uniform(0.5, 2.0))))
    base = torch.from_numpy(rng.uniform(0.05, 0.9, (1, 3, h0, w0)).astype(np.float32))
    # Mostly grey-ish: pull the channels towards their mean.
    base = base.mean(1, keepdim=True) + rng.uniform(0.0, 1.0) * (base - base.mean(1, keepdim=True))
    img = F.interpolate(base, size=(height, width), mode="bicubic" if rng.random() < 0.5 else "bilinear", align_corners=False)[0]
    kind = rng.random()
    if kind < 0.6:
        yy = torch.arange(height, dtype=torch.float32)[:, None]
        xx = torch.arange(width, dtype=torch.float32)[None, :]
        a = rng.uniform(0, math.pi)
        period = rng.uniform(4.0, 80.0)
        phase = (math.cos(a) * xx + math.sin(a) * yy) * (2 * math.pi / period)
        pattern = torch.sin(phase) if kind < 0.3 else torch.sign(torch.sin(phase)) * torch.sign(torch.sin((math.cos(a + 1.57) * xx + math.sin(a + 1.57) * yy) * (2 * math.pi / period)))
        img = img * (1.0 + rng.uniform(0.05, 0.4) * pattern[None])
    return img.clamp(0.0, 1.0)


def _rotate_sprite(sprite: torch.Tensor, angle: float) -> torch.Tensor:
    """(4, h, w) premultiplied RGB + alpha rotated by ``angle`` radians on a canvas that holds all of it."""
    h, w = sprite.shape[-2:]
    side = int(math.ceil(math.hypot(h, w))) + 2
    c, s = math.cos(angle), math.sin(angle)
    # affine_grid maps output -> input in normalised coordinates of each; scale for the differing sizes.
    theta = torch.tensor([[c * side / w, -s * side / w, 0.0], [s * side / h, c * side / h, 0.0]], dtype=torch.float32)
    grid = F.affine_grid(theta[None], [1, 4, side, side], align_corners=False)
    out = F.grid_sample(sprite[None], grid, mode="bilinear", padding_mode="zeros", align_corners=False)[0]
    ys, xs = torch.nonzero(out[3] > 0.02, as_tuple=True)
    if ys.numel() == 0:
        return out[:, :1, :1] * 0
    return out[:, int(ys.min()) : int(ys.max()) + 1, int(xs.min()) : int(xs.max()) + 1]


def _blur(img: torch.Tensor, sigma: float) -> torch.Tensor:
    r = max(1, int(math.ceil(2.5 * sigma)))
    x = torch.arange(-r, r + 1, dtype=torch.float32)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    k = k / k.sum()
    c = img.shape[0]
    out = F.conv2d(F.pad(img[None], (r, r, 0, 0), mode="replicate"), k.view(1, 1, 1, -1).expand(c, 1, 1, -1), groups=c)
    out = F.conv2d(F.pad(out, (0, 0, r, r), mode="replicate"), k.view(1, 1, -1, 1).expand(c, 1, -1, 1), groups=c)
    return out[0]


@dataclass
class _Pasted:
    label: int | None  # obj_id of a part; None for distractors and occluders
    full_px: int  # pixels of its (unclipped) alpha > 0.5
    y0: int
    x0: int
    h: int
    w: int


@dataclass
class CompositeDetectionDataset(Dataset):
    """Composited detection images of the parts of a :class:`~kspecpose.data.sprites.SpriteBank`.

    Item ``i`` is a function of ``(seed, i)`` only (any worker split gives the same data).

    Args:
        bank: the parts' (and distractors') sprites.
        num_images: dataset length.
        image_size: ``(height, width)``.
        seed: base seed.
        params: :class:`CompositeParams` or a dict of its fields.
        min_visib_fract: parts less visible than this (occlusion and the image border) get no box.
        class_agnostic: label every part 1 (:data:`AGNOSTIC_LABEL`) instead of its obj_id.

    Returns (per item):
        a :class:`~kspecpose.data.samples.DetectionBatch` of one image, as :class:`~kspecpose.data.samples.DetectionDataset`.

    Example:
        >>> import tempfile
        >>> from kspecpose.render.sample_meshes import box_model
        >>> bank = SpriteBank({1: box_model()}, {"n_views": 2, "size": 48}, cache_dir=tempfile.mkdtemp(), distractors={}, progress=False)
        >>> ds = CompositeDetectionDataset(bank, 4, (48, 64), params={"size_range": (10, 30), "n_backgrounds": 1})
        >>> b = ds[0]
        >>> b.images[0].shape, b.targets[0]["boxes"].shape[1], bool((b.targets[0]["labels"] == 1).all())
        (torch.Size([3, 48, 64]), 4, True)
    """

    bank: SpriteBank
    num_images: int
    image_size: Sequence[int] = (480, 640)
    seed: int = 0
    params: CompositeParams | Mapping[str, Any] | None = None
    min_visib_fract: float = 0.1
    class_agnostic: bool = False
    _backgrounds: list[torch.Tensor] = field(default_factory=list, repr=False)

    def __post_init__(self) -> None:
        KORNIA_CHECK(int(self.num_images) >= 1, f"CompositeDetectionDataset: num_images must be >= 1, got {self.num_images}")
        size = [int(x) for x in self.image_size]
        KORNIA_CHECK(len(size) == 2 and min(size) >= 16, f"CompositeDetectionDataset: image_size must be (height, width) >= 16, got {self.image_size}")
        self.image_size = tuple(size)
        if not isinstance(self.params, CompositeParams):
            self.params = CompositeParams(**dict(self.params or {}))
        KORNIA_CHECK(0.0 <= float(self.min_visib_fract) <= 1.0, f"min_visib_fract must be in [0, 1], got {self.min_visib_fract}")

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_backgrounds"] = []
        return state

    def __len__(self) -> int:
        return int(self.num_images)

    # ------------------------------------------------------------------ pieces
    def _background(self, rng: np.random.Generator) -> torch.Tensor:
        from kspecpose.render.environment import clutter_background, procedural_background

        H, W = self.image_size
        p: CompositeParams = self.params  # type: ignore[assignment]
        if rng.random() < p.texture_prob:
            return procedural_texture(rng, H, W)
        k = int(rng.integers(p.n_backgrounds))
        while len(self._backgrounds) <= k:
            # 1.25x the image, so random crops differ; seeded by (seed, k): the same in every worker.
            j = len(self._backgrounds)
            seed = int(self.seed) * 7919 + j
            # Which backgrounds are clutter is fixed by (seed, k) as well: the same set in every worker.
            make = clutter_background if np.random.default_rng(seed).random() < p.clutter_prob else procedural_background
            self._backgrounds.append(make(int(H * 1.25), int(W * 1.25), seed=seed))
        bg = self._backgrounds[k]
        y0, x0 = int(rng.integers(bg.shape[1] - H + 1)), int(rng.integers(bg.shape[2] - W + 1))
        out = bg[:, y0 : y0 + H, x0 : x0 + W]
        if rng.random() < 0.5:
            out = out.flip(-1)
        if rng.random() < 0.5:
            out = out.flip(-2)
        out = out[torch.from_numpy(rng.permutation(3))] if rng.random() < 0.3 else out
        return (out * torch.from_numpy(rng.uniform(0.6, 1.3, (3, 1, 1)).astype(np.float32))).clamp(0, 1)

    def _sprite(self, rng: np.random.Generator, sprites: Any) -> torch.Tensor:
        """A random view of ``sprites`` at a random size, rotation and brightness: (4, h, w) premultiplied."""
        p: CompositeParams = self.params  # type: ignore[assignment]
        v = int(rng.integers(len(sprites)))
        rgb = torch.from_numpy(sprites.rgb[v]).permute(2, 0, 1).float() / 255.0
        alpha = torch.from_numpy(sprites.alpha[v]).float()[None] / 255.0
        sp = torch.cat([rgb, alpha])
        lo, hi = p.size_range
        target = math.exp(rng.uniform(math.log(lo), math.log(hi)))
        # Rotated at about 1.5x the final resolution (cheap, and the box of the rotated silhouette is exact), then
        # resized so that its box's longer side is the target.
        pre = 1.5 * target / max(sp.shape[-2:])
        if pre < 0.8:
            size = (max(2, round(sp.shape[-2] * pre)), max(2, round(sp.shape[-1] * pre)))
            sp = F.interpolate(sp[None], size=size, mode="bilinear", antialias=True, align_corners=False)[0]
        sp = _rotate_sprite(sp, rng.uniform(-math.pi, math.pi))
        h, w = sp.shape[-2:]
        scale = target / max(h, w, 1)
        nh, nw = max(1, round(h * scale)), max(1, round(w * scale))
        sp = F.interpolate(sp[None], size=(nh, nw), mode="bilinear", antialias=scale < 1, align_corners=False)[0]
        gain = rng.uniform(*p.gain) * (1.0 + p.tint * rng.normal(size=3))
        sp[:3] = torch.minimum(sp[:3] * torch.from_numpy(gain.astype(np.float32))[:, None, None], sp[3:4])
        return sp

    def _occluder(self, rng: np.random.Generator) -> torch.Tensor:
        """A flat-coloured ellipse or rectangle with a shading gradient, (4, h, w) premultiplied."""
        p: CompositeParams = self.params  # type: ignore[assignment]
        lo, hi = p.size_range
        h = int(math.exp(rng.uniform(math.log(lo), math.log(hi * 1.5))))
        w = int(max(4, h * rng.uniform(0.2, 2.0)))
        yy, xx = torch.meshgrid(torch.linspace(-1, 1, h), torch.linspace(-1, 1, w), indexing="ij")
        alpha = ((yy**2 + xx**2) <= 1.0).float() if rng.random() < 0.5 else torch.ones(h, w)
        grey = rng.uniform(0.05, 0.9)
        colour = np.clip(grey + rng.uniform(0, 0.4) * (rng.random(3) - 0.5), 0, 1).astype(np.float32)
        shade = 1.0 + rng.uniform(-0.4, 0.4) * (math.cos(a := rng.uniform(0, 6.3)) * xx + math.sin(a) * yy)
        rgb = (torch.from_numpy(colour)[:, None, None] * shade[None]).clamp(0, 1) * alpha[None]
        return _rotate_sprite(torch.cat([rgb, alpha[None]]), rng.uniform(-math.pi, math.pi))

    # ------------------------------------------------------------------ one image
    def __getitem__(self, index: int) -> DetectionBatch:
        if not 0 <= index < len(self):
            raise IndexError(f"CompositeDetectionDataset index {index} out of range [0, {len(self)})")
        p: CompositeParams = self.params  # type: ignore[assignment]
        H, W = self.image_size
        rng = sample_rng(self.seed, index, salt=0xC0)
        img = self._background(rng).clone()
        parts, dis = self.bank.parts, self.bank.distractors
        part_ids = sorted(parts)
        n_parts = int(rng.integers(p.num_parts[0], p.num_parts[1] + 1))
        n_dis = int(rng.integers(p.num_distractors[0], p.num_distractors[1] + 1)) if dis else 0
        n_occ = int(rng.integers(p.num_occluders[0], p.num_occluders[1] + 1))
        kinds = [("part", part_ids[int(k)]) for k in rng.integers(len(part_ids), size=n_parts)]
        kinds += [("distractor", sorted(dis)[int(k)]) for k in rng.integers(max(1, len(dis)), size=n_dis)]
        kinds += [("occluder", None)] * n_occ
        order = rng.permutation(len(kinds))
        top = torch.full((H, W), -1, dtype=torch.int16)  # the pasted thing seen at each pixel
        pasted: list[_Pasted] = []
        for k in order.tolist():
            kind, oid = kinds[k]
            sp = self._sprite(rng, parts[oid] if kind == "part" else dis[oid]) if kind != "occluder" else self._occluder(rng)
            h, w = sp.shape[-2:]
            f = p.out_of_frame
            cy = rng.uniform(-f * h, H + f * h)
            cx = rng.uniform(-f * w, W + f * w)
            y0, x0 = int(round(cy - 0.5 * h)), int(round(cx - 0.5 * w))
            ya, yb, xa, xb = max(0, y0), min(H, y0 + h), max(0, x0), min(W, x0 + w)
            full = int((sp[3] > 0.5).sum())
            if yb <= ya or xb <= xa or full == 0:
                pasted.append(_Pasted(None, 0, 0, 0, 0, 0))
                continue
            a = sp[3:4, ya - y0 : yb - y0, xa - x0 : xb - x0]
            if kind != "occluder" and rng.random() < p.shadow_prob:
                self._shadow(img, sp[3], y0, x0, rng)
            region = img[:, ya:yb, xa:xb]
            img[:, ya:yb, xa:xb] = sp[:3, ya - y0 : yb - y0, xa - x0 : xb - x0] + (1.0 - a) * region
            top[ya:yb, xa:xb][a[0] > 0.5] = len(pasted)
            pasted.append(_Pasted(int(oid) if kind == "part" else None, full, ya, xa, yb - ya, xb - xa))
        img = self._camera(img, rng)
        boxes, labels = [], []
        for j, q in enumerate(pasted):
            if q.label is None:
                continue
            vis = top[q.y0 : q.y0 + q.h, q.x0 : q.x0 + q.w] == j
            n_vis = int(vis.sum())
            if n_vis == 0 or n_vis / q.full_px < max(float(self.min_visib_fract), 1e-6):
                continue
            boxes.append(bop_bbox_to_box(torch.tensor(mask_bbox_xywh(vis.numpy(), offset=(q.x0, q.y0)), dtype=torch.float32)).tolist())
            labels.append(AGNOSTIC_LABEL if self.class_agnostic else q.label)
        target = {"boxes": torch.tensor(boxes, dtype=torch.float32).reshape(-1, 4), "labels": torch.tensor(labels, dtype=torch.long)}
        return DetectionBatch(images=[img], targets=[target])

    def _shadow(self, img: torch.Tensor, alpha: torch.Tensor, y0: int, x0: int, rng: np.random.Generator) -> None:
        """Darken the background under a sprite, offset and blurred (a soft contact shadow)."""
        H, W = self.image_size
        h, w = alpha.shape
        small = F.interpolate(alpha[None, None], scale_factor=0.25, mode="area") if min(h, w) >= 8 else alpha[None, None]
        soft = F.interpolate(_blur(small[0], 1.0)[None], size=(h, w), mode="bilinear", align_corners=False)[0, 0]
        dy, dx = (int(round(v * max(h, w))) for v in rng.uniform(-0.08, 0.08, 2))
        ya, yb, xa, xb = max(0, y0 + dy), min(H, y0 + dy + h), max(0, x0 + dx), min(W, x0 + dx + w)
        if yb > ya and xb > xa:
            s = soft[ya - y0 - dy : yb - y0 - dy, xa - x0 - dx : xb - x0 - dx]
            img[:, ya:yb, xa:xb] *= 1.0 - rng.uniform(0.2, 0.6) * s[None]

    def _camera(self, img: torch.Tensor, rng: np.random.Generator) -> torch.Tensor:
        """Gamma, blur and sensor noise on the whole image."""
        p: CompositeParams = self.params  # type: ignore[assignment]
        img = img.clamp(0, 1) ** float(rng.uniform(*p.gamma))
        if rng.random() < p.blur_p:
            img = _blur(img, float(rng.uniform(*p.blur_sigma)))
        if rng.random() < p.noise_p:
            g = torch.Generator().manual_seed(int(rng.integers(2**31)))
            img = img + float(rng.uniform(*p.noise_std)) * torch.randn(img.shape, generator=g)
        return img.clamp(0.0, 1.0).contiguous()


__all__ = ["AGNOSTIC_LABEL", "CompositeDetectionDataset", "CompositeParams", "procedural_texture"]
