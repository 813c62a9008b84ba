"""``SpriteBank``: every part pre-rendered once (specular RGB + alpha) at many rotations, cached on disk.

A composited detection image (:mod:`kspecpose.data.composite`) pastes these sprites onto backgrounds at any
scale, so the costly shading (:func:`~kspecpose.render.render_rgb`: GGX metal, random lights, a procedural HDR
environment per sprite) is paid once per sprite instead of once per training image.

Convention:
    A sprite is the part at rotation ``R`` (object-to-camera, uniformly random, in-plane rotation included),
    centred on the optical axis at the reference distance where its diameter spans ``fill`` of the ``size``-pixel
    canvas, cropped to its alpha's bounding box. ``rgb`` is premultiplied by ``alpha`` (the renderer's
    anti-aliased coverage): compositing is ``out = rgb + (1 - alpha) * background``.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from kornia.core.check import KORNIA_CHECK

from kspecpose.atomic import atomic_write

log = logging.getLogger(__name__)

_VERSION = 1  # bump when the rendering of sprites changes: old cache files are then ignored


@dataclass(frozen=True)
class SpriteSettings:
    """How sprites are rendered (part of the cache key).

    Attributes:
        n_views: rotations per part (uniformly random, seeded).
        n_views_distractor: rotations per distractor primitive (render-only occluders and negatives).
        size: canvas side in pixels; fill: fraction of it the part's diameter spans.
        supersample: anti-aliasing factor of :func:`~kspecpose.render.render_rgb`.
        focal: focal length of the sprite camera, pixels.
        seed: base seed of rotations, materials, lights and environments.
        chunk: sprites per cache file (the unit of resuming).
    """

    n_views: int = 128
    n_views_distractor: int = 6
    size: int = 160
    fill: float = 0.85
    supersample: int = 2
    focal: float = 600.0
    seed: int = 0
    chunk: int = 32

    def __post_init__(self) -> None:
        KORNIA_CHECK(self.n_views >= 1 and self.n_views_distractor >= 0, f"SpriteSettings: n_views must be >= 1, got {self.n_views}")
        KORNIA_CHECK(32 <= self.size <= 1024, f"SpriteSettings.size must be in 32..1024, got {self.size}")
        KORNIA_CHECK(0.1 < self.fill <= 1.0, f"SpriteSettings.fill must be in (0.1, 1], got {self.fill}")
        KORNIA_CHECK(1 <= self.supersample <= 8 and self.focal > 0 and self.chunk >= 1, "SpriteSettings: bad supersample, focal or chunk")


@dataclass
class Sprites:
    """The sprites of one object: V views, each cropped to its own size.

    Attributes:
        obj_id: the object's id.
        rgb: V uint8 arrays (h, w, 3), premultiplied by alpha; alpha: V uint8 arrays (h, w).
        R: (V, 3, 3) float32 the rotation of each view.
    """

    obj_id: int
    rgb: list[np.ndarray]
    alpha: list[np.ndarray]
    R: np.ndarray

    def __len__(self) -> int:
        return len(self.rgb)


def default_sprite_dir() -> Path:
    """``$KSPECPOSE_CACHE_DIR/sprites``, else ``~/.cache/kspecpose/sprites``."""
    from kspecpose.coarse.template_cache import CACHE_ENV

    root = os.environ.get(CACHE_ENV)
    return (Path(root) if root else Path.home() / ".cache" / "kspecpose") / "sprites"


def sprite_key(model: Any, settings: SpriteSettings, n_views: int) -> str:
    """Cache key of one object's sprites: its mesh hash, the settings and the code version."""
    from kspecpose.objects import mesh_hash

    blob = json.dumps({"mesh": mesh_hash(model), "settings": asdict(settings), "n": int(n_views), "v": _VERSION}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:24]


def _random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    from kspecpose.data.scenes import random_rotation

    return np.stack([random_rotation(rng) for _ in range(n)]).astype(np.float32)


def render_sprite(model: Any, R: np.ndarray, settings: SpriteSettings, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """One sprite: ``(rgb (h, w, 3) uint8 premultiplied, alpha (h, w) uint8)`` cropped to the alpha's box.

    Rendered twice with the same seed (so the same material, lights and environment), over black and over white:
    the difference is ``1 - alpha`` exactly, anti-aliased edges included.
    """
    from kspecpose.render import render_rgb

    S = int(settings.size)
    d = float(settings.focal) * float(model.diameter) / (float(settings.fill) * S)
    c = 0.5 * S - 0.5
    K = torch.tensor([[settings.focal, 0.0, c], [0.0, settings.focal, c], [0.0, 0.0, 1.0]])
    # The model's centre (not its origin) on the optical axis.
    centre = torch.as_tensor(np.asarray(model.center, dtype=np.float32))
    Rt = torch.from_numpy(np.asarray(R, dtype=np.float32))[None]
    t = torch.tensor([[0.0, 0.0, d]]) - (Rt[0] @ centre)[None]
    models = {int(model.obj_id): model}
    kw = dict(seed=int(seed), supersample=int(settings.supersample), exposure=None)
    black = render_rgb(models, [int(model.obj_id)], Rt, t, K, S, S, background=torch.zeros(3, S, S), **kw).image
    white = render_rgb(models, [int(model.obj_id)], Rt, t, K, S, S, background=torch.ones(3, S, S), **kw).image
    alpha = (1.0 - (white - black).mean(0)).clamp(0, 1)
    rgb = torch.minimum(black, alpha[None])
    ys, xs = np.nonzero(alpha.numpy() > 0.02)
    if len(xs) == 0:
        return np.zeros((1, 1, 3), np.uint8), np.zeros((1, 1), np.uint8)
    sl = (slice(ys.min(), ys.max() + 1), slice(xs.min(), xs.max() + 1))
    to8 = lambda x: np.round(x.numpy() * 255.0).astype(np.uint8)  # noqa: E731
    return np.ascontiguousarray(to8(rgb.permute(1, 2, 0))[sl]), np.ascontiguousarray(to8(alpha)[sl])


def _save_chunk(path: Path, rgb: list[np.ndarray], alpha: list[np.ndarray], R: np.ndarray) -> None:
    shapes = np.array([a.shape for a in alpha], dtype=np.int64).reshape(-1, 2)
    flat_rgb, flat_alpha = np.concatenate([x.reshape(-1) for x in rgb]), np.concatenate([x.reshape(-1) for x in alpha])
    atomic_write(path, lambda tmp: np.savez_compressed(tmp, shapes=shapes, R=R, rgb=flat_rgb, alpha=flat_alpha), suffix=".npz")


def _load_chunk(path: Path) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray] | None:
    try:
        with np.load(path) as z:
            shapes, R, rgb_flat, a_flat = z["shapes"], z["R"], z["rgb"], z["alpha"]
    except Exception as exc:  # noqa: BLE001 - a damaged cache file is re-rendered, never trusted
        log.warning("%s: unreadable sprite cache (%s); rendering it again", path, exc)
        return None
    rgb, alpha, i, j = [], [], 0, 0
    for h, w in shapes.tolist():
        alpha.append(a_flat[j : j + h * w].reshape(h, w))
        rgb.append(rgb_flat[i : i + h * w * 3].reshape(h, w, 3))
        i, j = i + h * w * 3, j + h * w
    return rgb, alpha, R


class SpriteBank:
    """Sprites of every part (and of the distractor primitives), rendered once and cached on disk.

    Args:
        models: ``{obj_id: ObjectModel}`` annotated parts.
        settings: :class:`SpriteSettings` or a dict of its fields.
        cache_dir: folder of the cache (default :func:`default_sprite_dir`); ``None`` there too.
        distractors: render-only primitives used as occluders and negatives (default
            :func:`~kspecpose.data.scenes.distractor_library`; ``{}`` for none).
        progress: show a progress bar while rendering.

    Sprites are rendered on first use of :attr:`parts` / :attr:`distractors` (or :meth:`build`), in chunks written
    atomically under ``<cache_dir>/<key>/``, keyed by the mesh hash and the settings: an interrupted build resumes
    where it stopped, and a changed mesh or setting renders anew.

    Example:
        >>> import tempfile
        >>> from kspecpose.render.sample_meshes import box_model
        >>> bank = SpriteBank({1: box_model()}, {"n_views": 2, "size": 48}, cache_dir=tempfile.mkdtemp(), distractors={}, progress=False)
        >>> s = bank.parts[1]
        >>> len(s), s.rgb[0].dtype.name, s.alpha[0].ndim
        (2, 'uint8', 2)
    """

    def __init__(
        self,
        models: Mapping[int, Any],
        settings: SpriteSettings | Mapping[str, Any] | None = None,
        cache_dir: str | Path | None = None,
        distractors: Mapping[int, Any] | None = None,
        progress: bool = True,
    ) -> None:
        KORNIA_CHECK(len(models) > 0, "SpriteBank: no object models given")
        self.models = {int(k): v for k, v in models.items()}
        self.settings = settings if isinstance(settings, SpriteSettings) else SpriteSettings(**dict(settings or {}))
        self.cache_dir = Path(cache_dir) if cache_dir is not None else default_sprite_dir()
        if distractors is None:
            from kspecpose.data.scenes import distractor_library

            distractors = distractor_library()
        self.distractor_models = dict(distractors)
        self.progress = bool(progress)
        self._parts: dict[int, Sprites] | None = None
        self._distractors: dict[int, Sprites] | None = None

    def __getstate__(self) -> dict[str, Any]:
        # Workers reload from the cache instead of receiving every sprite through a pipe.
        state = self.__dict__.copy()
        state["_parts"] = state["_distractors"] = None
        return state

    @property
    def parts(self) -> dict[int, Sprites]:
        if self._parts is None:
            self.build()
        assert self._parts is not None
        return self._parts

    @property
    def distractors(self) -> dict[int, Sprites]:
        if self._distractors is None:
            self.build()
        assert self._distractors is not None
        return self._distractors

    def build(self) -> None:
        """Render (or load) every sprite."""
        st = self.settings
        jobs = [(i, m, st.n_views, True) for i, m in sorted(self.models.items())]
        jobs += [(i, m, st.n_views_distractor, False) for i, m in sorted(self.distractor_models.items()) if st.n_views_distractor > 0]
        total = sum(n for *_, n, _ in jobs)
        bar = None
        if self.progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=total, desc="sprites", unit="sprite", leave=False)
        parts, distractors = {}, {}
        try:
            for obj_id, model, n, is_part in jobs:
                sprites = self._object_sprites(obj_id, model, n, bar)
                (parts if is_part else distractors)[obj_id] = sprites
        finally:
            if bar is not None:
                bar.close()
        self._parts, self._distractors = parts, distractors

    def _object_sprites(self, obj_id: int, model: Any, n: int, bar: Any) -> Sprites:
        st = self.settings
        folder = self.cache_dir / f"{getattr(model, 'name', 'obj')}-{sprite_key(model, st, n)}"
        folder.mkdir(parents=True, exist_ok=True)
        rots = _random_rotations(np.random.default_rng(np.random.SeedSequence([st.seed, obj_id, 1])), n)
        rgb: list[np.ndarray] = []
        alpha: list[np.ndarray] = []
        for c0 in range(0, n, st.chunk):
            c1 = min(n, c0 + st.chunk)
            path = folder / f"views_{c0:05d}_{c1:05d}.npz"
            got = _load_chunk(path) if path.is_file() else None
            if got is None or len(got[0]) != c1 - c0:
                out = []
                for v in range(c0, c1):
                    out.append(render_sprite(model, rots[v], st, seed=int(np.random.SeedSequence([st.seed, obj_id, v]).generate_state(1)[0])))
                    if bar is not None:
                        bar.update(1)
                got = ([o[0] for o in out], [o[1] for o in out], rots[c0:c1])
                _save_chunk(path, *got)
            elif bar is not None:
                bar.update(c1 - c0)
            rgb += got[0]
            alpha += got[1]
        return Sprites(obj_id=int(obj_id), rgb=rgb, alpha=alpha, R=rots)


__all__ = ["SpriteBank", "SpriteSettings", "Sprites", "default_sprite_dir", "render_sprite", "sprite_key"]
