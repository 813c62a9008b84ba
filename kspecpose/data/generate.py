"""Synthetic dataset generator: specular table-top scenes written in the BOP format.

Seeded and reproducible (scene ``s`` depends only on ``(seed, s)``, not on the worker
count or order), parallel (one lazily created renderer per worker process),
resumable and atomic: each scene is written into a hidden temporary folder and
renamed into place when complete, so a killed run leaves no half-written scene
and a rerun only renders the missing ones.
"""

from __future__ import annotations

import json
import logging
import multiprocessing as mp
import os
import shutil
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from kspecpose.atomic import atomic_write_text
from kspecpose.data.bop import (
    MODEL_NAMES,
    save_json,
    scene_camera_entry,
    scene_gt_entry,
    write_depth,
    write_image,
    write_mask,
)
from kspecpose.data.scene_render import SceneRenderer
from kspecpose.data.scenes import SceneParams, resolve_models, scene_rng

log = logging.getLogger(__name__)

MANIFEST = "kspecpose_generate.json"
# Settings that must match for a rerun to resume an existing dataset (num_scenes may grow).
_RESUME_KEYS = ("seed", "split", "images_per_scene", "image_format", "obj_ids", "scene_params")


@dataclass
class SceneWriteResult:
    """What :func:`write_scene` wrote: images, annotated instances, and those of them with no visible pixel."""

    images: int
    instances: int
    invisible: int


@dataclass
class GenerateResult:
    """What a generator run did.

    Attributes:
        output_dir: dataset root; split: split folder name.
        num_scenes: scenes in the split after the run; generated: scenes rendered by this run;
        skipped: complete scenes found and kept.
        images: images rendered by this run; seconds: wall time of the rendering.
        instances: annotated instances rendered by this run; invisible: those with no visible pixel
            (``px_count_visib`` 0: occluded, outside the image, or too small to cover a pixel).
    """

    output_dir: Path
    split: str
    num_scenes: int
    generated: int
    skipped: int
    images: int
    seconds: float
    instances: int = 0
    invisible: int = 0

    @property
    def images_per_second(self) -> float:
        return self.images / self.seconds if self.seconds > 0 else 0.0


def write_models(models_dir: Path, models: Mapping[int, Any]) -> None:
    """Write ``obj_{id:06d}.ply`` and ``models_info.json`` atomically (temp folder, then rename).

    An existing models folder (a resumed run) must hold the same objects with the same meshes.

    Raises:
        ValueError: other object ids, or a different mesh under an id (named, with both mesh hashes).
    """
    if (models_dir / "models_info.json").is_file():
        from kspecpose.data.bop import load_bop_models, load_models_info
        from kspecpose.objects import mesh_hash

        have = set(load_models_info(models_dir / "models_info.json"))
        if have != set(models):
            raise ValueError(f"{models_dir}: holds objects {sorted(have)} but this run uses {sorted(models)}; use another output_dir")
        old = load_bop_models(models_dir)
        diff = [
            f"{k} ({models[k].name!r}{' from ' + models[k].source if models[k].source else ''}: mesh {mesh_hash(models[k])[:12]}, "
            f"the dataset's {mesh_hash(old[k])[:12]})"
            for k in sorted(models)
            if mesh_hash(models[k]) != mesh_hash(old[k])
        ]
        if diff:
            raise ValueError(
                f"{models_dir}: this run's meshes differ from the dataset's for objects {', '.join(diff)}; "
                "resuming would mix scenes of other parts. Use another output_dir"
            )
        return
    tmp = models_dir.with_name(f".{models_dir.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    info, names = {}, {}
    for obj_id, m in sorted(models.items()):
        m.mesh.export(tmp / f"obj_{obj_id:06d}.ply", encoding="binary")
        info[obj_id] = m.models_info
        names[obj_id] = m.name
    save_json(tmp / "models_info.json", info)
    # Not a BOP file: human-readable part names for reports (BOP readers ignore it).
    save_json(tmp / MODEL_NAMES, names)
    shutil.rmtree(models_dir, ignore_errors=True)
    os.rename(tmp, models_dir)


def _manifest(seed: int, split: str, images_per_scene: int, image_format: str, models: Mapping[int, Any], params: SceneParams) -> dict[str, Any]:
    return {
        "seed": int(seed),
        "split": split,
        "images_per_scene": int(images_per_scene),
        "image_format": image_format,
        "obj_ids": sorted(int(i) for i in models),
        "scene_params": params.to_dict(),
    }


def _check_manifest(root: Path, manifest: dict[str, Any]) -> None:
    path = root / MANIFEST
    runs = {}
    if path.is_file():
        runs = json.loads(path.read_text())
        old = runs.get(manifest["split"])
        if old is not None:
            diff = [k for k in _RESUME_KEYS if json.dumps(old.get(k), sort_keys=True) != json.dumps(manifest[k], sort_keys=True)]
            if diff:
                raise ValueError(
                    f"{path}: split {manifest['split']!r} was generated with other settings ({', '.join(diff)} differ); "
                    "resuming would mix datasets. Use another output_dir or split."
                )
            return
    runs[manifest["split"]] = manifest
    atomic_write_text(path, json.dumps(runs, indent=2, sort_keys=True))


# How far past the generated camera distances a part may lie (see generated_working_range).
WORKING_RANGE_MARGIN = 1.5


def generated_working_range(root: str | Path, split: str, margin: float = WORKING_RANGE_MARGIN) -> tuple[float, float] | None:
    """The depths (mm) at which the camera of a generated split sees its parts, from its ``kspecpose_generate.json``.

    The scenes were rendered from ``scene.distance_range`` (camera to look-at point); the parts lie around that point
    on a tilted table, some lifted, so their depths spread past it. The range is that distance range divided and
    multiplied by ``margin``: wide enough for every part the generator places (the built-in test and calib splits,
    200-600 mm: parts at 167-614 mm), narrow enough to void a part several times too far or too near (a larger part
    placed in a small part's box). This is the camera's setup, as a user states a cell's working distance, not the
    ground truth of any image.

    Args:
        root: a dataset folder written by ``kspecpose generate``; split: one of its splits.
        margin: > 1.

    Returns:
        ``(z_min, z_max)`` for :class:`~kspecpose.coarse.VerifySettings`, or ``None`` when the folder has no manifest
        or the manifest has no such split (a dataset not generated here: state the range yourself).

    Example:
        >>> generated_working_range("/nonexistent", "test") is None
        True
    """
    if not float(margin) > 1.0:
        raise ValueError(f"generated_working_range: margin must be > 1, got {margin}")
    path = Path(root) / MANIFEST
    if not path.is_file():
        return None
    try:
        run = json.loads(path.read_text()).get(split)
    except (json.JSONDecodeError, AttributeError) as e:
        raise ValueError(f"{path}: not a kspecpose generate manifest ({e})") from e
    if run is None:
        return None
    dr = (run.get("scene_params") or {}).get("distance_range")
    if not (isinstance(dr, (list, tuple)) and len(dr) == 2 and 0 < float(dr[0]) <= float(dr[1])):
        raise ValueError(f"{path}: split {split!r} has no valid scene_params.distance_range (expected [min, max] mm, got {dr!r})")
    return float(dr[0]) / float(margin), float(dr[1]) * float(margin)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _remove_stale_temp(split_dir: Path) -> None:
    for p in split_dir.glob(".*.tmp-*"):
        try:
            pid = int(p.name.rsplit("-", 1)[1])
        except ValueError:
            continue
        if pid == os.getpid() or not _pid_alive(pid):
            shutil.rmtree(p, ignore_errors=True)


def write_scene(sr: SceneRenderer, split_dir: Path, scene_id: int, seed: int, images_per_scene: int, image_format: str = "jpg") -> SceneWriteResult:
    """Render scene ``scene_id`` and move it into ``split_dir/{scene_id:06d}`` when complete.

    Returns:
        :class:`SceneWriteResult` (images, instances, instances with no visible pixel).
    """
    final = split_dir / f"{scene_id:06d}"
    tmp = split_dir / f".{scene_id:06d}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    for sub in ("rgb", "depth", "mask", "mask_visib"):
        (tmp / sub).mkdir(parents=True)
    layout = sr.sample_layout(scene_rng(seed, scene_id))
    scene_gt, scene_camera, scene_gt_info = {}, {}, {}
    ext = "jpg" if image_format in ("jpg", "jpeg") else "png"
    instances = invisible = 0
    for im_id in range(images_per_scene):
        cam = sr.sample_camera(layout, scene_rng(seed, scene_id, im_id))
        render_seed = int(scene_rng(seed, scene_id, im_id, 1).integers(2**31))
        out = sr.render(layout, cam, seed=render_seed, scene_id=scene_id, im_id=im_id)
        s = out.scene
        write_image(tmp / "rgb" / f"{im_id:06d}.{ext}", s.image.permute(1, 2, 0).numpy())
        write_depth(tmp / "depth" / f"{im_id:06d}.png", s.depth[0].numpy(), sr.params.depth_scale)
        for g in range(s.num_instances):
            write_mask(tmp / "mask" / f"{im_id:06d}_{g:06d}.png", s.masks[g].numpy())
            write_mask(tmp / "mask_visib" / f"{im_id:06d}_{g:06d}.png", s.masks_visib[g].numpy())
        scene_gt[im_id] = [scene_gt_entry(int(o), R, t) for o, R, t in zip(s.obj_ids.tolist(), s.R.double().numpy(), s.t.double().numpy())]
        scene_camera[im_id] = scene_camera_entry(cam.K, sr.params.depth_scale, cam.R_w2c, cam.t_w2c)
        scene_gt_info[im_id] = out.gt_info
        instances += len(out.gt_info)
        invisible += sum(1 for g in out.gt_info if int(g["px_count_visib"]) == 0)
    save_json(tmp / "scene_gt.json", scene_gt)
    save_json(tmp / "scene_camera.json", scene_camera)
    save_json(tmp / "scene_gt_info.json", scene_gt_info)
    try:
        os.rename(tmp, final)
    except OSError:
        if not final.is_dir():
            raise
        # Another run finished this scene first; its copy is identical (same seed), keep it.
        shutil.rmtree(tmp, ignore_errors=True)
    return SceneWriteResult(images_per_scene, instances, invisible)


# ------------------------------------------------------------------------------ worker processes
_WORKER: dict[str, Any] = {}


def _init_worker(models: Mapping[int, Any], params: SceneParams, backend: str, split_dir: str, seed: int, images_per_scene: int, image_format: str) -> None:
    import torch

    # Workers share the machine's cores: one intra-op thread each.
    torch.set_num_threads(1)
    _WORKER.update(
        sr=SceneRenderer(models, params, backend=backend),
        split_dir=Path(split_dir),
        seed=seed,
        images_per_scene=images_per_scene,
        image_format=image_format,
    )


def _worker_scene(scene_id: int) -> SceneWriteResult:
    w = _WORKER
    return write_scene(w["sr"], w["split_dir"], scene_id, w["seed"], w["images_per_scene"], w["image_format"])


def generate_dataset(
    output_dir: str | Path,
    objects: Sequence[str | int] | Mapping[int, Any] | None = None,
    num_scenes: int = 10,
    images_per_scene: int = 5,
    split: str = "train",
    seed: int = 0,
    params: SceneParams | Mapping[str, Any] | None = None,
    image_format: str = "jpg",
    num_workers: int = 0,
    backend: str = "gl",
    progress: bool = True,
    start_method: str | None = None,
    units: str = "auto",
) -> GenerateResult:
    """Write (or finish) a synthetic BOP dataset.

    Args:
        output_dir: dataset root; gets ``models/``, ``{split}/{scene_id:06d}/`` and a
            ``kspecpose_generate.json`` manifest (settings checked on resume).
        objects: built-in part names or ids, mesh files, or ``{obj_id: ObjectModel}``;
            ``None`` = all built-in parts.
        num_scenes: scenes ``0 .. num_scenes - 1`` in the split.
        images_per_scene: camera views per scene.
        split: split folder name.
        seed: base seed.
        params: :class:`~kspecpose.data.scenes.SceneParams` or a dict of its fields.
        image_format: ``'jpg'`` or ``'png'`` for ``rgb/``.
        num_workers: processes; ``0`` or ``1`` renders in this process.
        backend: mask/depth renderer backend.
        progress: show a tqdm bar (images).
        start_method: multiprocessing start method of the workers; default ``'fork'`` where
            available (fast start; the renderer makes its GL context lazily in each worker and
            this process renders nothing), else ``'spawn'``.
        units: the units of the mesh files in ``objects``: ``'auto'`` (mm or m, detected), ``'mm'``, ``'cm'``,
            ``'in'`` or ``'m'``.

    Returns:
        :class:`GenerateResult` (with ``images_per_second``).
    """
    from tqdm.auto import tqdm

    if num_scenes < 0 or images_per_scene < 1:
        raise ValueError(f"generate_dataset: need num_scenes >= 0 and images_per_scene >= 1, got {num_scenes}, {images_per_scene}")
    if image_format not in ("jpg", "jpeg", "png"):
        raise ValueError(f"generate_dataset: image_format must be 'jpg' or 'png', got {image_format!r}")
    params = params if isinstance(params, SceneParams) else SceneParams(**dict(params or {}))
    models = resolve_models(objects, units=units)
    root = Path(output_dir)
    split_dir = root / split
    split_dir.mkdir(parents=True, exist_ok=True)
    # Meshes first: a refused resume must not record the split in the manifest.
    write_models(root / "models", models)
    _check_manifest(root, _manifest(seed, split, images_per_scene, image_format, models, params))
    _remove_stale_temp(split_dir)
    todo = [s for s in range(num_scenes) if not (split_dir / f"{s:06d}").is_dir()]
    skipped = num_scenes - len(todo)
    bar = tqdm(total=len(todo) * images_per_scene, unit="img", desc=f"generate {split}", disable=not progress, initial=0)
    t0 = time.perf_counter()
    done: list[SceneWriteResult] = []
    try:
        if num_workers <= 1 or len(todo) <= 1:
            sr = SceneRenderer(models, params, backend=backend)
            for s in todo:
                done.append(write_scene(sr, split_dir, s, seed, images_per_scene, image_format))
                bar.update(images_per_scene)
        else:
            method = start_method or ("fork" if "fork" in mp.get_all_start_methods() else "spawn")
            ctx = mp.get_context(method)
            init = (models, params, backend, str(split_dir), seed, images_per_scene, image_format)
            with ctx.Pool(min(num_workers, len(todo)), initializer=_init_worker, initargs=init) as pool:
                for r in pool.imap_unordered(_worker_scene, todo):
                    done.append(r)
                    bar.update(r.images)
    finally:
        bar.close()
    seconds = time.perf_counter() - t0
    images, instances, invisible = (sum(getattr(r, k) for r in done) for k in ("images", "instances", "invisible"))
    if invisible:
        log.warning(
            "%s: %d of %d generated instances have no visible pixel (px_count_visib 0); training skips them, "
            "but if most are invisible check the parts' size (units) and scene.distance_range",
            split_dir, invisible, instances,
        )
    return GenerateResult(root, split, num_scenes, len(todo), skipped, images, seconds, instances, invisible)


def scene_is_complete(split_dir: str | Path, scene_id: int) -> bool:
    """A scene folder exists only once complete (atomic rename), so existence is completeness."""
    d = Path(split_dir) / f"{scene_id:06d}"
    return d.is_dir() and (d / "scene_gt_info.json").is_file()

