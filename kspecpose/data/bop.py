"""BOP dataset format: image I/O, models, and a lazy reader for any BOP split (the JSON files: :mod:`kspecpose.data.bop_json`).

The layout (https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md)::

    root/models/obj_{obj_id:06d}.ply, models_info.json
    root/{split}/{scene_id:06d}/rgb|gray/{im_id:06d}.png|jpg|tif
                               depth/{im_id:06d}.png      (uint16, mm = value * depth_scale)
                               mask/, mask_visib/{im_id:06d}_{gt_idx:06d}.png
                               scene_gt.json, scene_camera.json, scene_gt_info.json

Convention:
    Poses are BOP ``cam_R_m2c`` / ``cam_t_m2c`` (object-to-camera, mm). BOP boxes
    are integer ``[x, y, w, h]`` with ``w = x_max - x_min`` (bop_toolkit's
    ``calc_2d_bbox``), ``[-1, -1, -1, -1]`` when empty; :class:`SceneImage` holds
    them as continuous ``(x1, y1, x2, y2)`` boxes that hug the pixels
    (:func:`kspecpose.geometry.bop_bbox_to_box`).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import torch
from PIL import Image

from kspecpose.data.bop_json import (
    BopFormatError,
    load_json,
    load_models_info,
    load_scene_camera,
    load_scene_gt,
    load_scene_gt_info,
    models_info_symmetries,
    save_json,
    scene_camera_entry,
    scene_gt_entry,
)
from kspecpose.geometry import bop_bbox_to_box

IMAGE_DIRS = ("rgb", "gray")
IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".tif", ".tiff")
MODEL_DIRS = ("models", "models_eval", "models_cad")
# kspecpose-written part names beside models_info.json (optional; not part of the BOP format).
MODEL_NAMES = "kspecpose_model_names.json"


# ----------------------------------------------------------------------------------------- boxes
def mask_bbox_xywh(mask: np.ndarray, offset: tuple[int, int] = (0, 0)) -> list[int]:
    """BOP ``[x, y, w, h]`` of a boolean mask (``w = x_max - x_min``), ``[-1] * 4`` if empty.

    Args:
        mask: (H, W) bool.
        offset: ``(x0, y0)`` pixel coordinates of ``mask[0, 0]`` (for an enlarged canvas).

    Example:
        >>> m = np.zeros((4, 5), bool); m[1:3, 2:5] = True
        >>> mask_bbox_xywh(m)
        [2, 1, 2, 1]
    """
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    x0, y0 = int(xs.min()) + offset[0], int(ys.min()) + offset[1]
    return [x0, y0, int(xs.max()) + offset[0] - x0, int(ys.max()) + offset[1] - y0]


# ----------------------------------------------------------------------------------------- images
def _pixels(p: Path, what: str) -> np.ndarray:
    try:
        with Image.open(p) as im:
            return np.asarray(im)
    except (OSError, ValueError) as exc:
        raise BopFormatError(f"{p}: could not read {what} ({exc})") from exc


def _image_pixels(p: Path) -> np.ndarray:
    """An image's pixels as stored: (H, W) gray or (H, W, 3|4) colour, 8 or 16 bits; a palette image as RGB."""
    try:
        with Image.open(p) as im:
            mode, fmt = im.mode, im.format
            if mode in ("RGB", "RGBA") and fmt in ("PNG", "TIFF"):
                # PIL opens a 48-bit PNG or TIFF as 8-bit RGB (the high bytes): OpenCV reads what the file holds.
                import cv2

                arr = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
                if arr is not None and arr.ndim == 3 and arr.shape[2] in (3, 4):
                    return np.ascontiguousarray(arr[..., [2, 1, 0, 3][: arr.shape[2]]])
                return np.asarray(im)
            if mode in ("P", "PA", "CMYK", "YCbCr", "LAB", "HSV"):
                return np.asarray(im.convert("RGB"))
            if mode == "LA":
                return np.asarray(im.convert("L"))
            return np.asarray(im)
    except (OSError, ValueError) as exc:
        raise BopFormatError(f"{p}: could not read image ({exc})") from exc


def read_image(path: str | Path, bit_depth: str = "16") -> np.ndarray:
    """Read an RGB or gray image (png/jpg/tif, 8 or 16 bits; palette images too) as ``(H, W, 3)`` float32 in [0, 1].

    Args:
        bit_depth: how a 16-bit image is scaled: ``'16'`` by 2^16 - 1 (a dataset's frames, all alike), or
            ``'auto'`` (one photo) by the smallest of 2^10, 2^12, 2^14, 2^16 (minus one) that holds its largest
            value: machine-vision cameras store 10-14-bit frames in 16-bit files, low bits first, and read as 16 bits
            such a frame would be 1/4-1/64 of its exposure (a 16-bit frame that dark is brightened the same way).

    Convention:
        A colour PNG or TIFF is read by OpenCV, which keeps 16 bits (PIL keeps only the high bytes); a JPEG by PIL.
    """
    p = Path(path)
    if bit_depth not in ("16", "auto"):
        raise ValueError(f"read_image: bit_depth must be '16' or 'auto', got {bit_depth!r}")
    arr = _image_pixels(p)
    if arr.dtype == np.uint8:
        img = arr.astype(np.float32) / 255.0
    elif arr.dtype in (np.uint16, np.int32, np.int16):
        top = float(max(int(arr.max(initial=0)), 0))
        bits = (10, 12, 14, 16, 31) if bit_depth == "auto" else (16, 31)
        full = next(float(2**b - 1) for b in bits if top <= 2**b - 1)
        img = np.clip(arr.astype(np.float32) / full, 0.0, 1.0)
    elif arr.dtype == bool:
        img = arr.astype(np.float32)
    else:
        img = arr.astype(np.float32)
        if img.max(initial=0) > 1.0:
            img = img / img.max()
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    if img.ndim != 3 or img.shape[2] not in (3, 4):
        raise BopFormatError(f"{p}: expected a gray or RGB image, got array of shape {arr.shape}")
    return np.ascontiguousarray(img[:, :, :3])


def read_image_uint8(path: str | Path) -> np.ndarray:
    """:func:`read_image` of one photo (``bit_depth='auto'``) as ``(H, W, 3)`` uint8, the form a user's photo takes
    in ``PoseEstimator.estimate``.

    Example:
        >>> import tempfile
        >>> from PIL import Image
        >>> f = Path(tempfile.mkdtemp()) / "mono12.png"
        >>> Image.fromarray(np.array([[0, 2048], [4095, 1024]], np.uint16)).save(f)   # a 12-bit frame, low bits first
        >>> read_image_uint8(f)[..., 0].tolist()
        [[0, 128], [255, 64]]
    """
    img = read_image(path, bit_depth="auto")
    return np.round(img * 255.0).astype(np.uint8)


def read_depth(path: str | Path, depth_scale: float = 1.0) -> np.ndarray:
    """Read a BOP depth image (uint16 png or tif) as ``(H, W)`` float32 mm (``value * depth_scale``)."""
    p = Path(path)
    arr = _pixels(p, "depth image")
    if arr.ndim != 2:
        raise BopFormatError(f"{p}: expected a single-channel depth image, got shape {arr.shape}")
    return arr.astype(np.float32) * np.float32(depth_scale)


def read_mask(path: str | Path) -> np.ndarray:
    """Read a BOP mask png as ``(H, W)`` bool."""
    arr = _pixels(Path(path), "mask")
    if arr.ndim == 3:
        arr = arr[..., 0]
    return arr > 0


def write_image(path: str | Path, image: np.ndarray, jpeg_quality: int = 95) -> None:
    """Write ``(H, W, 3)`` float [0, 1] or uint8 as png or jpg (by the suffix)."""
    arr = np.asarray(image)
    if arr.dtype != np.uint8:
        arr = np.clip(np.round(arr * 255.0), 0, 255).astype(np.uint8)
    im = Image.fromarray(arr)
    if Path(path).suffix.lower() in (".jpg", ".jpeg"):
        im.save(path, quality=jpeg_quality)
    else:
        im.save(path)


def write_depth(path: str | Path, depth_mm: np.ndarray, depth_scale: float) -> None:
    """Write depth in mm as a uint16 png of ``round(depth / depth_scale)``; too-far values raise."""
    d = np.round(np.asarray(depth_mm, dtype=np.float64) / depth_scale)
    if d.max(initial=0) > 65535:
        raise ValueError(f"{path}: depth {d.max() * depth_scale:.1f} mm does not fit uint16 with depth_scale {depth_scale}")
    Image.fromarray(d.astype(np.uint16)).save(path)


def write_mask(path: str | Path, mask: np.ndarray) -> None:
    """Write a boolean mask as an 8-bit png (0 / 255)."""
    Image.fromarray(np.asarray(mask, dtype=bool).astype(np.uint8) * 255).save(path)


# ----------------------------------------------------------------------------------------- dataset
@dataclass
class SceneImage:
    """One annotated image, as read from a BOP split or rendered on the fly. N = number of GT instances.

    Attributes:
        image: (3, H, W) float32 RGB in [0, 1] (gray images are repeated to 3 channels).
        K: (3, 3) float32 intrinsics.
        obj_ids: (N,) int64.
        R: (N, 3, 3) float32, t: (N, 3) float32 mm, object-to-camera.
        bbox_obj: (N, 4) float32 continuous ``(x1, y1, x2, y2)`` of the whole silhouette
            (may extend past the image), or None without ``scene_gt_info.json``.
        bbox_visib: (N, 4) float32 box of the visible part, or None. Rows of instances
            with no visible pixel are ``(-1.5, -1.5, -0.5, -0.5)`` (BOP ``[-1] * 4``).
        visib_fract: (N,) float32 visible fraction of the silhouette, or None.
        px_count_visib: (N,) int64 visible pixels, or None.
        depth: (1, H, W) float32 depth in mm (0 = none), or None if not loaded.
        masks: (N, H, W) bool silhouettes (occlusion ignored), or None if not loaded.
        masks_visib: (N, H, W) bool visible masks, or None if not loaded.
        scene_id, im_id: BOP ids.
    """

    image: torch.Tensor
    K: torch.Tensor
    obj_ids: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor
    bbox_obj: torch.Tensor | None = None
    bbox_visib: torch.Tensor | None = None
    visib_fract: torch.Tensor | None = None
    px_count_visib: torch.Tensor | None = None
    depth: torch.Tensor | None = None
    masks: torch.Tensor | None = None
    masks_visib: torch.Tensor | None = None
    scene_id: int = 0
    im_id: int = 0

    @property
    def num_instances(self) -> int:
        return int(self.obj_ids.shape[0])

    @property
    def height(self) -> int:
        return int(self.image.shape[-2])

    @property
    def width(self) -> int:
        return int(self.image.shape[-1])


def find_models_dir(root: str | Path) -> Path:
    """The models folder of a BOP dataset (``models``, else ``models_eval``, else ``models_cad``)."""
    r = Path(root)
    for name in MODEL_DIRS:
        if (r / name / "models_info.json").is_file():
            return r / name
    raise BopFormatError(f"{r}: no models folder with models_info.json (looked for {', '.join(MODEL_DIRS)})")


def model_names(models_dir: str | Path) -> dict[int, str]:
    """``{obj_id: name}`` of a models folder: kspecpose's names file if present, else ``obj_{id:06d}``."""
    d = Path(models_dir)
    ids = sorted(load_models_info(d / "models_info.json"))
    names = {int(k): str(v) for k, v in load_json(d / MODEL_NAMES).items()} if (d / MODEL_NAMES).is_file() else {}
    return {i: names.get(i, f"obj_{i:06d}") for i in ids}


def resolve_obj_ids(objects: Iterable[str | int], models_dir: str | Path) -> list[int]:
    """obj_ids of a BOP dataset from ids or the names of its own models.

    Names are the dataset's (:func:`model_names`: what ``kspecpose generate`` wrote, or ``obj_000003``),
    never the built-in parts' ids: on T-LESS ``nut`` is no object, not object 3.

    Raises:
        ValueError: a name the dataset does not have, or an id missing from its ``models_info.json``.
    """
    d = Path(models_dir)
    names = model_names(d)
    by_name = {v: k for k, v in names.items()} | {f"obj_{k:06d}": k for k in names}
    out = []
    for o in objects:
        if isinstance(o, (int, np.integer)) or (isinstance(o, str) and o.isdigit()):
            i = int(o)
        elif isinstance(o, str) and o in by_name:
            i = by_name[o]
        else:
            listed = ", ".join(f"{k}: {v}" for k, v in names.items())
            note = "" if (d / MODEL_NAMES).is_file() else f" (it has no {MODEL_NAMES}, so its models are named obj_XXXXXX)"
            raise ValueError(f"objects: {o!r} is not a model of {d}{note}; its models are {{{listed}}}: give their names or obj_ids")
        if i not in names:
            raise ValueError(f"objects: obj_id {i} is not in {d / 'models_info.json'} (has {sorted(names)})")
        out.append(i)
    return out


def load_bop_models(models_dir: str | Path, obj_ids: Iterable[int] | None = None) -> dict[int, Any]:
    """Load ``obj_{id:06d}.ply`` meshes with their ``models_info`` symmetries as ObjectModels (mm).

    Raises:
        ObjectModelError: a mesh whose size is implausible in mm (e.g. a file in metres), or whose
            diameter disagrees with ``models_info.json`` (wrong units or the wrong file), naming the file.
    """
    from kspecpose.objects import ObjectModel, ObjectModelError, check_mm_size

    d = Path(models_dir)
    info = load_models_info(d / "models_info.json")
    names = model_names(d)
    wanted = sorted(info) if obj_ids is None else [int(i) for i in obj_ids]
    out = {}
    for obj_id in wanted:
        if obj_id not in info:
            raise BopFormatError(f"{d / 'models_info.json'}: key ['{obj_id}']: missing (object {obj_id} was requested)")
        path = d / f"obj_{obj_id:06d}.ply"
        m = ObjectModel.from_file(path, units="mm", obj_id=obj_id, name=names[obj_id], symmetries=models_info_symmetries(info[obj_id]))
        check_mm_size(m, str(path))
        ratio = m.diameter / info[obj_id]["diameter"] if info[obj_id]["diameter"] > 0 else float("inf")
        if not 1 / 1.5 <= ratio <= 1.5:
            raise ObjectModelError(
                f"{path}: diameter {m.diameter:g} mm, but {d / 'models_info.json'} says {info[obj_id]['diameter']:g} mm "
                f"(extent {' x '.join(f'{x:g}' for x in m.mesh.extents)}): the mesh is in other units or is the wrong file"
            )
        out[obj_id] = m
    return out


def _scene_dirs(split_dir: Path) -> list[Path]:
    return sorted(p for p in split_dir.iterdir() if p.is_dir() and p.name.isdigit())


class BopDataset(torch.utils.data.Dataset):
    """Lazy reader of one split of a BOP dataset (ours, T-LESS, ITODD, ...): one item per image.

    At construction only ``scene_camera.json`` of each scene is read (for the image
    ids); the other JSON files are parsed and validated on first use of a scene
    and images on ``__getitem__``. RGB or gray images (``rgb/`` or ``gray/``) in
    png, jpg or tif are accepted.

    Args:
        root: dataset folder (holding ``models/`` and the split folders).
        split: split folder name, e.g. ``'train'``, ``'test'``, ``'train_pbr'``, ``'test_primesense'``.
        scene_ids: restrict to these scenes.
        obj_ids: keep only GT instances of these objects (images are kept).
        load_depth: read ``depth/`` into :attr:`SceneImage.depth`.
        load_masks: read ``mask/`` and ``mask_visib/`` into :attr:`SceneImage.masks` / ``masks_visib``.
        models_dir: models folder, default: :func:`find_models_dir`.

    Example:
        >>> import tempfile
        >>> ds_root = tempfile.mkdtemp()
        >>> (Path(ds_root) / "test").mkdir()
        >>> len(BopDataset(ds_root, "test"))
        0
    """

    def __init__(
        self,
        root: str | Path,
        split: str = "train",
        scene_ids: Sequence[int] | None = None,
        obj_ids: Sequence[int] | None = None,
        load_depth: bool = False,
        load_masks: bool = False,
        models_dir: str | Path | None = None,
    ) -> None:
        self.root = Path(root)
        self.split = split
        self.split_dir = self.root / split
        if not self.split_dir.is_dir():
            raise BopFormatError(f"{self.split_dir}: split folder not found (root={self.root}, split={split!r})")
        self.obj_ids = None if obj_ids is None else {int(i) for i in obj_ids}
        self.load_depth = load_depth
        self.load_masks = load_masks
        self._models_dir = Path(models_dir) if models_dir is not None else None
        self._models: dict[int, Any] | None = None
        wanted = None if scene_ids is None else {int(s) for s in scene_ids}
        self.items: list[tuple[int, int]] = []
        self._cameras: dict[int, dict[int, dict[str, Any]]] = {}
        for d in _scene_dirs(self.split_dir):
            sid = int(d.name)
            if wanted is not None and sid not in wanted:
                continue
            cams = load_scene_camera(d / "scene_camera.json")
            self._cameras[sid] = cams
            self.items.extend((sid, im_id) for im_id in sorted(cams))
        # Per-process caches; the dataset object itself stays cheap to pickle into workers.
        self._gt_cache = lru_cache(maxsize=16)(self._load_scene_annotations)

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state.pop("_gt_cache", None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._gt_cache = lru_cache(maxsize=16)(self._load_scene_annotations)

    def __len__(self) -> int:
        return len(self.items)

    @property
    def scene_ids(self) -> list[int]:
        return sorted(self._cameras)

    @property
    def models_dir(self) -> Path:
        return self._models_dir if self._models_dir is not None else find_models_dir(self.root)

    @property
    def models(self) -> dict[int, Any]:
        """``{obj_id: ObjectModel}`` from the models folder (loaded once)."""
        if self._models is None:
            self._models = load_bop_models(self.models_dir, None if self.obj_ids is None else sorted(self.obj_ids))
        return self._models

    def scene_dir(self, scene_id: int) -> Path:
        return self.split_dir / f"{scene_id:06d}"

    def check_ground_truth(self, need_gt_info: bool = False) -> None:
        """Refuse a split that cannot be scored: every scene needs ``scene_gt.json`` (and ``scene_gt_info.json``).

        BOP challenge test splits ship without them; reading such a split gives images with no instances,
        so scoring it would report an empty table rather than fail.

        Args:
            need_gt_info: also require ``scene_gt_info.json`` (visible fractions and boxes).

        Raises:
            BopFormatError: naming the missing files.
        """
        names = ["scene_gt.json"] + (["scene_gt_info.json"] if need_gt_info else [])
        missing = [self.scene_dir(s) / n for s in self.scene_ids for n in names if not (self.scene_dir(s) / n).is_file()]
        if not missing:
            return
        shown = ", ".join(str(p) for p in missing[:3]) + (f" and {len(missing) - 3} more" if len(missing) > 3 else "")
        if any(p.name == "scene_gt.json" for p in missing):
            hint = (
                "no ground truth to score against (BOP challenge test splits ship without it; "
                "`kspecpose evaluate predict_only=true` writes results_bop19.csv without scoring)"
            )
        else:
            hint = "no visible fractions for min_visib_fract > 0 (set min_visib_fract=0 to use every instance)"
        raise BopFormatError(f"{self.split_dir}: {shown} not found: {hint}")

    def _load_scene_annotations(self, scene_id: int) -> tuple[dict, dict | None]:
        d = self.scene_dir(scene_id)
        gt = load_scene_gt(d / "scene_gt.json") if (d / "scene_gt.json").is_file() else {}
        info = load_scene_gt_info(d / "scene_gt_info.json") if (d / "scene_gt_info.json").is_file() else None
        if info is not None:
            for im_id, rows in gt.items():
                if len(info.get(im_id, [])) != len(rows):
                    raise BopFormatError(
                        f"{d / 'scene_gt_info.json'}: key ['{im_id}']: {len(info.get(im_id, []))} entries, "
                        f"but scene_gt.json has {len(rows)} instances for that image"
                    )
        return gt, info

    def _kept(self, rows: Sequence[Mapping[str, Any]]) -> list[int]:
        """Indices of an image's GT rows whose object this dataset keeps (``obj_ids``); SceneImage instance ``k`` is row ``[k]``."""
        return [g for g, row in enumerate(rows) if self.obj_ids is None or row["obj_id"] in self.obj_ids]

    def _image_path(self, scene_id: int, im_id: int) -> Path:
        d = self.scene_dir(scene_id)
        for sub in IMAGE_DIRS:
            for ext in IMAGE_EXTS:
                p = d / sub / f"{im_id:06d}{ext}"
                if p.is_file():
                    return p
        raise BopFormatError(f"{d}: no image {im_id:06d} in {'/ or '.join(IMAGE_DIRS)}/ with extension {', '.join(IMAGE_EXTS)}")

    def _depth_path(self, scene_id: int, im_id: int) -> Path:
        d = self.scene_dir(scene_id) / "depth"
        for ext in (".png", ".tif", ".tiff"):
            if (d / f"{im_id:06d}{ext}").is_file():
                return d / f"{im_id:06d}{ext}"
        raise BopFormatError(f"{d}: no depth image {im_id:06d}.png or .tif")

    def instances(self, min_visib_fract: float = 0.0, obj_ids: Iterable[int] | None = None) -> list[tuple[int, int]]:
        """``(item_index, gt_idx)`` of every GT instance of the kept objects with ``visib_fract >= min_visib_fract``.

        ``gt_idx`` indexes the instances of the returned :class:`SceneImage` (after the
        dataset's own ``obj_ids`` filter); ``obj_ids`` narrows the selection further.

        Reads ``scene_gt.json`` and ``scene_gt_info.json`` of every scene (needed to
        filter by visibility; a missing gt_info raises when ``min_visib_fract > 0``).
        """
        narrow = None if obj_ids is None else {int(i) for i in obj_ids}
        out = []
        for idx, (sid, im_id) in enumerate(self.items):
            gt, info = self._gt_cache(sid)
            kept = self._kept(gt.get(im_id, []))
            for k, g in enumerate(kept):
                if narrow is not None and gt[im_id][g]["obj_id"] not in narrow:
                    continue
                if min_visib_fract > 0:
                    if info is None:
                        raise BopFormatError(f"{self.scene_dir(sid) / 'scene_gt_info.json'}: file not found (needed for min_visib_fract)")
                    if info[im_id][g]["visib_fract"] < min_visib_fract:
                        continue
                out.append((idx, k))
        return out

    def __getitem__(self, index: int) -> SceneImage:
        if not 0 <= index < len(self.items):
            raise IndexError(f"BopDataset index {index} out of range [0, {len(self.items)})")
        sid, im_id = self.items[index]
        cam = self._cameras[sid][im_id]
        gt_all, info_all = self._gt_cache(sid)
        gts = gt_all.get(im_id, [])
        keep = self._kept(gts)
        img = torch.from_numpy(read_image(self._image_path(sid, im_id))).permute(2, 0, 1).contiguous()
        n = len(keep)
        out = SceneImage(
            image=img,
            K=torch.from_numpy(cam["cam_K"]).float(),
            obj_ids=torch.tensor([gts[g]["obj_id"] for g in keep], dtype=torch.long),
            R=torch.from_numpy(np.stack([gts[g]["cam_R_m2c"] for g in keep])).float() if n else torch.zeros(0, 3, 3),
            t=torch.from_numpy(np.stack([gts[g]["cam_t_m2c"] for g in keep])).float() if n else torch.zeros(0, 3),
            scene_id=sid,
            im_id=im_id,
        )
        if info_all is not None:
            info = info_all.get(im_id, [])
            rows = [info[g] for g in keep]
            out.bbox_obj = bop_bbox_to_box(torch.tensor(np.array([r["bbox_obj"] for r in rows]).reshape(-1, 4), dtype=torch.float32))
            out.bbox_visib = bop_bbox_to_box(torch.tensor(np.array([r["bbox_visib"] for r in rows]).reshape(-1, 4), dtype=torch.float32))
            out.visib_fract = torch.tensor([r["visib_fract"] for r in rows], dtype=torch.float32)
            out.px_count_visib = torch.tensor([r["px_count_visib"] for r in rows], dtype=torch.long)
        if self.load_depth:
            out.depth = torch.from_numpy(read_depth(self._depth_path(sid, im_id), cam["depth_scale"]))[None]
        if self.load_masks:
            d = self.scene_dir(sid)
            h, w = img.shape[-2:]
            for attr, sub in (("masks", "mask"), ("masks_visib", "mask_visib")):
                ms = [read_mask(d / sub / f"{im_id:06d}_{g:06d}.png") for g in keep]
                for g, m in zip(keep, ms):
                    if m.shape != (h, w):
                        raise BopFormatError(f"{d / sub / f'{im_id:06d}_{g:06d}.png'}: mask is {m.shape}, image is {(h, w)}")
                setattr(out, attr, torch.from_numpy(np.stack(ms)) if n else torch.zeros(0, h, w, dtype=torch.bool))
        return out

    def read_instance_mask(self, index: int, gt_idx: int, visible: bool = True) -> torch.Tensor:
        """One instance's mask of item ``index``, without reading the image or the other masks.

        A stage that uses one instance per sample (the refiner) reads one PNG instead of two per
        instance of the image (``load_masks=True``), which was most of its loading time.

        Args:
            index: item index, as in ``__getitem__``.
            gt_idx: the instance's index in that item's :class:`SceneImage` (after the ``obj_ids`` filter).
            visible: ``mask_visib/`` (True) or ``mask/`` (the whole silhouette).

        Returns:
            (H, W) bool.
        """
        if not 0 <= index < len(self.items):
            raise IndexError(f"BopDataset index {index} out of range [0, {len(self.items)})")
        sid, im_id = self.items[index]
        gt_all, _ = self._gt_cache(sid)
        keep = self._kept(gt_all.get(im_id, []))
        if not 0 <= gt_idx < len(keep):
            raise IndexError(f"scene {sid} image {im_id}: instance {gt_idx} out of range [0, {len(keep)})")
        path = self.scene_dir(sid) / ("mask_visib" if visible else "mask") / f"{im_id:06d}_{keep[gt_idx]:06d}.png"
        return torch.from_numpy(read_mask(path))
