"""Synthetic table-top scenes of specular parts: layout and camera sampling (their rendering: :mod:`kspecpose.data.scene_render`).

A scene is a set of parts (and distractor primitives) resting on a table plane,
seen by a RealSense-like camera on a hemisphere at working distance. The same
code serves the on-disk generator (:mod:`kspecpose.data.generate`) and the
on-the-fly training source :class:`~kspecpose.data.scene_render.SyntheticScenes`.

Convention:
    World frame: the table top is ``z = 0``, ``z`` up, mm. Poses written out are
    object-to-camera (``R_m2c = R_w2c @ R_obj2w``), OpenCV camera, mm.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from kspecpose.data.bop import SceneImage

log = logging.getLogger(__name__)

# Render-only meshes (never annotated) get ids far above any dataset's objects.
DISTRACTOR_ID0 = 900_001
TABLE_ID = 999_999
NUM_DISTRACTOR_SHAPES = 24


@dataclass
class SceneParams:
    """Everything that shapes a synthetic scene and its images (plain values, Hydra-friendly).

    Attributes:
        width, height: image size in pixels.
        fx, fy: focal lengths at a 640-pixel-wide image (a RealSense D4xx colour camera);
            scaled with ``width / 640``; jittered by ``focal_jitter`` (relative std).
        principal_jitter: std of the principal point around the image centre, pixels at 640 wide.
        distance_range: camera-to-look-at distance range, mm.
        elevation_range_deg: camera elevation above the table, degrees.
        roll_deg: camera roll is uniform in ``[-roll_deg, roll_deg]``.
        look_at_jitter: std of the look-at point around the scene centre, mm.
        num_objects: inclusive range of annotated part instances per scene (drawn with repeats).
        num_distractors: inclusive range of distractor primitives per scene.
        placement_radius: radius of the table region where things are placed, mm (grows with clutter).
        min_spacing: resting things keep their footprint circles this fraction of the sum of
            their radii apart (< 1 lets them touch and overlap in view, for occlusion).
        stable_pose_prob: probability that a part lies in a physically stable pose (else any
            rotation, resting on its lowest point).
        floating_prob: probability that a distractor hovers above the table (an occluder).
        table_prob: probability that the scene has a visible table plane.
        depth_scale: BOP ``depth_scale`` (mm per depth unit) of written depth images.
        supersample: anti-aliasing factor of the RGB render (3 = 9 shading samples per pixel;
            1 is about 3x faster, for quick on-the-fly training).
        augment: apply :class:`~kspecpose.data.augment.PhotometricAugment` to the RGB.
        augment_params: keyword arguments of the augmentation.
    """

    width: int = 640
    height: int = 480
    fx: float = 615.0
    fy: float = 615.0
    focal_jitter: float = 0.01
    principal_jitter: float = 2.0
    distance_range: tuple[float, float] = (200.0, 600.0)
    elevation_range_deg: tuple[float, float] = (20.0, 85.0)
    roll_deg: float = 30.0
    look_at_jitter: float = 15.0
    num_objects: tuple[int, int] = (2, 5)
    num_distractors: tuple[int, int] = (1, 4)
    placement_radius: float = 60.0
    min_spacing: float = 0.6
    stable_pose_prob: float = 0.5
    floating_prob: float = 0.2
    table_prob: float = 0.8
    depth_scale: float = 0.1
    supersample: int = 3
    augment: bool = True
    augment_params: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.distance_range = tuple(float(x) for x in self.distance_range)  # type: ignore[assignment]
        self.elevation_range_deg = tuple(float(x) for x in self.elevation_range_deg)  # type: ignore[assignment]
        self.num_objects = tuple(int(x) for x in self.num_objects)  # type: ignore[assignment]
        self.num_distractors = tuple(int(x) for x in self.num_distractors)  # type: ignore[assignment]
        self.augment_params = dict(self.augment_params or {})
        checks = [
            (self.width >= 8 and self.height >= 8, f"width/height must be >= 8, got {self.width}x{self.height}"),
            (0 < self.distance_range[0] <= self.distance_range[1], f"distance_range must be 0 < min <= max, got {self.distance_range}"),
            (0 < self.elevation_range_deg[0] <= self.elevation_range_deg[1] <= 90, f"elevation_range_deg must be within (0, 90], got {self.elevation_range_deg}"),
            (1 <= self.num_objects[0] <= self.num_objects[1], f"num_objects must be 1 <= min <= max, got {self.num_objects}"),
            (0 <= self.num_distractors[0] <= self.num_distractors[1], f"num_distractors must be 0 <= min <= max, got {self.num_distractors}"),
            (self.depth_scale > 0, f"depth_scale must be > 0, got {self.depth_scale}"),
            (1 <= self.supersample <= 8, f"supersample must be in 1..8, got {self.supersample}"),
            (self.fx > 0 and self.fy > 0, f"fx, fy must be > 0, got {self.fx}, {self.fy}"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(f"SceneParams: {msg}")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        for k, v in d.items():
            if isinstance(v, tuple):
                d[k] = list(v)
        return d


@dataclass
class SceneLayout:
    """Where everything sits on the table (world frame, mm). N annotated parts, D render-only meshes.

    Attributes:
        obj_ids: N annotated object ids.
        R_w, t_w: (N, 3, 3), (N, 3) object-to-world poses.
        extra_ids: D render-only ids (distractors, the table).
        extra_R_w, extra_t_w: (D, 3, 3), (D, 3).
        centre: (3,) point the cameras look at.
    """

    obj_ids: list[int]
    R_w: np.ndarray
    t_w: np.ndarray
    extra_ids: list[int]
    extra_R_w: np.ndarray
    extra_t_w: np.ndarray
    centre: np.ndarray


@dataclass
class CameraSample:
    """One camera: ``R_w2c (3, 3)``, ``t_w2c (3,)`` mm, intrinsics ``K (3, 3)``."""

    R_w2c: np.ndarray
    t_w2c: np.ndarray
    K: np.ndarray


@dataclass
class RenderedImage:
    """A rendered, annotated image: the :class:`SceneImage` plus what BOP files need.

    Attributes:
        scene: the image with depth, masks and visible masks set.
        gt_info: BOP ``scene_gt_info`` rows (one per instance).
        camera: the camera that took it.
    """

    scene: SceneImage
    gt_info: list[dict[str, Any]]
    camera: CameraSample


# ------------------------------------------------------------------------------ random geometry
def scene_rng(seed: int, *keys: int) -> np.random.Generator:
    """Generator for (seed, scene_id[, im_id]): independent of worker count and processing order."""
    return np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, *[int(k) for k in keys]]))


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random rotation matrix (3, 3) from a random unit quaternion."""
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotation_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


_STABLE_POSES: dict[tuple[int, int, int], tuple[np.ndarray, np.ndarray]] = {}


def stable_poses(model: Any) -> tuple[np.ndarray, np.ndarray]:
    """Stable resting rotations of a model on a plane and their probabilities (cached per process).

    Returns:
        R: (P, 3, 3) rotations (z up), p: (P,) probabilities summing to 1; ``P = 0`` when trimesh finds
        none (e.g. a mesh it cannot analyse): callers then draw any rotation.
    """
    key = (int(model.obj_id), len(model.vertices), len(model.faces))
    if key not in _STABLE_POSES:
        try:
            T, p = trimesh.poses.compute_stable_poses(model.mesh, n_samples=1, threshold=0.02)
        except Exception as exc:  # trimesh raises many types on meshes it cannot analyse
            log.warning("%s: no stable poses (%s: %s); its 'stable' placements use random rotations", model.name, type(exc).__name__, exc)
            T, p = np.zeros((0, 4, 4)), np.zeros(0)
        p = np.asarray(p, dtype=np.float64)
        if len(T) == 0 or not p.sum() > 0:
            T, p = np.zeros((0, 4, 4)), np.zeros(0)
        _STABLE_POSES[key] = (np.asarray(T).reshape(-1, 4, 4)[:, :3, :3], p / p.sum() if len(p) else p)
    return _STABLE_POSES[key]


def distractor_library() -> dict[int, Any]:
    """A fixed set of primitive meshes (boxes, cylinders, prisms, spheres, cones, tori, capsules), ids from 900001.

    Fixed ids and shapes let renderers cache their buffers; variety comes from poses and materials.
    """
    from kspecpose.objects import ObjectModel

    rng = np.random.default_rng(1234)
    out = {}
    for i in range(NUM_DISTRACTOR_SHAPES):
        kind = i % 7
        if kind == 0:
            m = trimesh.creation.box(extents=rng.uniform(6, 40, size=3))
        elif kind == 1:
            m = trimesh.creation.cylinder(radius=rng.uniform(3, 14), height=rng.uniform(5, 45), sections=32)
        elif kind == 2:
            m = trimesh.creation.cylinder(radius=rng.uniform(4, 14), height=rng.uniform(3, 20), sections=int(rng.choice([3, 4, 6, 8])))
        elif kind == 3:
            m = trimesh.creation.icosphere(subdivisions=2, radius=rng.uniform(4, 14))
        elif kind == 4:
            m = trimesh.creation.cone(radius=rng.uniform(4, 14), height=rng.uniform(6, 30), sections=32)
        elif kind == 5:
            r = rng.uniform(6, 15)
            m = trimesh.creation.torus(major_radius=r, minor_radius=r * rng.uniform(0.15, 0.4), major_sections=32, minor_sections=12)
        else:
            m = trimesh.creation.capsule(height=rng.uniform(5, 30), radius=rng.uniform(3, 9), count=[16, 16])
        obj_id = DISTRACTOR_ID0 + i
        out[obj_id] = ObjectModel.from_trimesh(m, obj_id=obj_id, name=f"distractor_{i:02d}")
    return out


def table_model() -> Any:
    """A 1.5 m square, 10 mm thick slab centred at the origin (placed with its top at z = 0)."""
    from kspecpose.objects import ObjectModel

    return ObjectModel.from_trimesh(trimesh.creation.box(extents=(1500.0, 1500.0, 10.0)), obj_id=TABLE_ID, name="table")


def _footprint(vertices: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Centre offset of the rotated xy footprint, its radius and the lowest z."""
    v = vertices @ R.T
    lo, hi = v.min(axis=0), v.max(axis=0)
    return 0.5 * (lo[:2] + hi[:2]), 0.5 * float(np.linalg.norm(hi[:2] - lo[:2])), float(lo[2])


def _hull_vertices(model: Any) -> np.ndarray:
    try:
        return np.asarray(model.mesh.convex_hull.vertices, dtype=np.float64)
    except Exception:
        return model.vertices


def sample_layout(models: Mapping[int, Any], distractors: Mapping[int, Any], rng: np.random.Generator, params: SceneParams) -> SceneLayout:
    """Drop parts and distractors on the table without (much) overlap.

    Args:
        models: ``{obj_id: ObjectModel}`` annotated parts to draw from (with repeats).
        distractors: ``{id: ObjectModel}`` primitives to draw from.
        rng: the scene's generator.
        params: scene settings.
    """
    ids = sorted(models)
    n = int(rng.integers(params.num_objects[0], params.num_objects[1] + 1))
    obj_ids = [int(ids[k]) for k in rng.integers(0, len(ids), size=n)]
    d_ids = sorted(distractors)
    nd = int(rng.integers(params.num_distractors[0], params.num_distractors[1] + 1)) if d_ids else 0
    extra = [int(d_ids[k]) for k in rng.integers(0, len(d_ids), size=nd)]
    floating = [bool(rng.random() < params.floating_prob) for _ in extra]

    things = [(models[i], False) for i in obj_ids] + [(distractors[i], f) for i, f in zip(extra, floating)]
    rots, feet = [], []
    for k, (model, _) in enumerate(things):
        Rs, p = stable_poses(model) if k < n and rng.random() < params.stable_pose_prob else (None, None)
        if Rs is not None and len(Rs):
            R = rotation_z(rng.uniform(0, 2 * math.pi)) @ Rs[rng.choice(len(p), p=p)]
        else:
            R = random_rotation(rng)
        rots.append(R)
        feet.append(_footprint(_hull_vertices(model), R))
    area = sum(r * r for _, r, _ in feet)
    radius = max(params.placement_radius, 1.3 * math.sqrt(area))
    placed: list[tuple[np.ndarray, float]] = []
    t_all = []
    for k, ((model, float_), (off, r, zmin)) in enumerate(zip(things, feet)):
        xy = np.zeros(2)
        for _ in range(60):
            a, s = rng.uniform(0, 2 * math.pi), radius * math.sqrt(rng.random())
            xy = np.array([s * math.cos(a), s * math.sin(a)])
            if float_ or all(np.linalg.norm(xy - c) >= params.min_spacing * (r + rc) for c, rc in placed):
                break
        if not float_:
            placed.append((xy, r))
        # Lift by 0.2 mm so that resting parts do not z-fight with the table top.
        z = -zmin + 0.2 + (rng.uniform(15.0, 60.0) if float_ else 0.0)
        t_all.append(np.array([xy[0] - off[0], xy[1] - off[1], z]))
    R_all = np.stack(rots) if rots else np.zeros((0, 3, 3))
    T_all = np.stack(t_all) if t_all else np.zeros((0, 3))
    extra_R, extra_t = list(R_all[n:]), list(T_all[n:])
    if rng.random() < params.table_prob:
        extra.append(TABLE_ID)
        extra_R.append(np.eye(3))
        extra_t.append(np.array([0.0, 0.0, -5.0]))
    # Where the parts' bounding-box centres lie, not their mesh origins: a CAD origin far from its part would pull
    # the camera off the scene (for a centred mesh, the built-in parts', the two are the same).
    mids = _part_centres([m for m, _ in things[:n]], R_all[:n], T_all[:n])
    centre = np.array([*mids[:, :2].mean(axis=0), 0.0]) if n else np.zeros(3)
    return SceneLayout(
        obj_ids=obj_ids,
        R_w=R_all[:n],
        t_w=T_all[:n],
        extra_ids=extra,
        extra_R_w=np.stack(extra_R) if extra_R else np.zeros((0, 3, 3)),
        extra_t_w=np.stack(extra_t) if extra_t else np.zeros((0, 3)),
        centre=centre,
    )


def intrinsics(params: SceneParams, rng: np.random.Generator | None = None) -> np.ndarray:
    """RealSense-like K scaled to the image width (principal point near the centre)."""
    s = params.width / 640.0
    fx, fy = params.fx * s, params.fy * s
    cx, cy = 0.5 * params.width - 0.5, 0.5 * params.height - 0.5
    if rng is not None:
        j = 1.0 + params.focal_jitter * rng.normal()
        fx, fy = fx * j, fy * j
        cx += params.principal_jitter * s * rng.normal()
        cy += params.principal_jitter * s * rng.normal()
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def look_at(eye: np.ndarray, target: np.ndarray, roll: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV world-to-camera pose of a camera at ``eye`` looking at ``target`` with world ``+z`` up in the image.

    Returns:
        R_w2c (3, 3), t_w2c (3,).

    Example:
        >>> R, t = look_at(np.array([300., 0., 400.]), np.zeros(3))
        >>> [abs(round(float(x), 6)) for x in R @ np.zeros(3) + t]  # the target sits on the optical axis
        [0.0, 0.0, 500.0]
    """
    zc = target - eye
    zc = zc / np.linalg.norm(zc)
    up = np.array([0.0, 0.0, 1.0])
    if abs(zc @ up) > 0.999:
        up = np.array([0.0, 1.0, 0.0])
    xc = np.cross(zc, up)
    xc /= np.linalg.norm(xc)
    yc = np.cross(zc, xc)
    R = np.stack([xc, yc, zc])
    R = rotation_z(roll) @ R
    return R, -R @ eye


def sample_camera(layout: SceneLayout, rng: np.random.Generator, params: SceneParams, models: Mapping[int, Any] | None = None) -> CameraSample:
    """A camera on the hemisphere above the scene, aimed near its centre.

    With ``models`` given, up to 20 draws are tried until at least one part's
    centre projects into the image (the last draw is kept otherwise).
    """
    K = intrinsics(params, rng)
    cam = None
    for _ in range(20):
        d = rng.uniform(*params.distance_range)
        el = math.radians(rng.uniform(*params.elevation_range_deg))
        az = rng.uniform(0, 2 * math.pi)
        target = layout.centre + np.array([*rng.normal(0, params.look_at_jitter, 2), 0.0])
        eye = target + d * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        R, t = look_at(eye, target, math.radians(rng.uniform(-params.roll_deg, params.roll_deg)))
        cam = CameraSample(R_w2c=R, t_w2c=t, K=K)
        if models is None or not layout.obj_ids:
            break
        pc = _part_centres([models.get(i) for i in layout.obj_ids], layout.R_w, layout.t_w) @ R.T + t
        uv = pc[:, :2] / pc[:, 2:3] * np.array([K[0, 0], K[1, 1]]) + K[:2, 2]
        inside = (pc[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= params.width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= params.height - 1)
        if inside.any():
            break
    assert cam is not None
    return cam


def _part_centres(models: Sequence[Any], R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(N, 3) points of N posed parts' bounding-box centres (``R c + t``; their origins ``t`` for centred meshes)."""
    c = np.stack([np.asarray(getattr(m, "center", np.zeros(3)), dtype=np.float64) for m in models]) if len(models) else np.zeros((0, 3))
    return np.einsum("nij,nj->ni", R, c) + t


def poses_in_camera(R_w: np.ndarray, t_w: np.ndarray, cam: CameraSample) -> tuple[np.ndarray, np.ndarray]:
    """Object-to-world poses (N, 3, 3), (N, 3) -> object-to-camera."""
    R = np.einsum("ij,njk->nik", cam.R_w2c, R_w)
    t = t_w @ cam.R_w2c.T + cam.t_w2c
    return R, t


# ------------------------------------------------------------------------------------ rendering
def scene_materials(ids: Sequence[int], rng: np.random.Generator) -> list[Any]:
    """One material per instance: machined metal for the parts, metal or plastic for distractors, a matte or brushed table."""
    from kspecpose.render.shading import Material, random_material

    out = []
    for i in ids:
        if i < DISTRACTOR_ID0 or (i != TABLE_ID and rng.random() < 0.5):
            out.append(random_material(rng))
        elif i == TABLE_ID and rng.random() < 0.3:
            m = random_material(rng)
            out.append(Material(base_color=m.base_color, roughness=float(rng.uniform(0.35, 0.7)), metallic=m.metallic))
        else:
            grey = rng.random() < 0.5 if i == TABLE_ID else rng.random() < 0.2
            c = np.full(3, rng.uniform(0.05, 0.7)) if grey else rng.uniform(0.02, 0.9, 3)
            out.append(Material(base_color=tuple(float(x) for x in c), roughness=float(rng.uniform(0.3, 0.95)), metallic=0.0))
    return out


MESH_SUFFIXES = (".ply", ".obj", ".stl")


def resolve_models(objects: Sequence[str | int] | Mapping[int, Any] | None, units: str = "auto") -> dict[int, Any]:
    """``{obj_id: ObjectModel}`` from built-in part names or ids, mesh files, a BOP models folder (or a dataset
    root holding one), or a ready mapping.

    ``None`` means all built-in parts. Mesh files get the ids after the built-in ones, in the
    order given, and their symmetries from :func:`kspecpose.objects.detect_symmetries`, so a
    user's part works like a built-in. Their units are detected (``units='auto'``: a part in
    metres is scaled to mm, with a warning; an implausible size raises, naming the file), or as ``units`` names
    them (``'mm'``, ``'cm'``, ``'in'``, ``'m'``).

    Example:
        >>> sorted(resolve_models(["nut", 1]))
        [1, 3]
    """
    if isinstance(objects, Mapping):
        return {int(k): v for k, v in objects.items()}
    from kspecpose.objects import BUILTIN_NAMES, ObjectModel, builtin, builtin_models, detect_symmetries

    if objects is None:
        return dict(builtin_models(None))
    from kspecpose.objects.model import UNIT_SCALE

    if units not in (*UNIT_SCALE, "auto"):
        raise ValueError(f"units: expected one of {', '.join(UNIT_SCALE)} or 'auto', got {units!r}")
    if isinstance(objects, (str, Path)) and Path(objects).is_dir():
        from kspecpose.data.bop import find_models_dir, load_bop_models

        folder = Path(objects)
        return load_bop_models(folder if (folder / "models_info.json").is_file() else find_models_dir(folder))
    if isinstance(objects, (str, int, Path)):
        objects = [objects]
    out: dict[int, Any] = {}
    files = []
    for o in objects:
        o = str(o) if isinstance(o, Path) else o
        if isinstance(o, (int, np.integer)) or (isinstance(o, str) and o.isdigit()):
            idx = int(o)
            if not 1 <= idx <= len(BUILTIN_NAMES):
                raise ValueError(f"objects: built-in obj_id {idx} does not exist (1..{len(BUILTIN_NAMES)}: {', '.join(BUILTIN_NAMES)})")
            m = builtin(BUILTIN_NAMES[idx - 1])
        elif isinstance(o, str) and o.lower().endswith(MESH_SUFFIXES):
            files.append(o)
            continue
        elif isinstance(o, str) and (Path(o).suffix or "/" in o or "\\" in o):
            # A path, not a built-in name: say what is wrong with the file rather than list the built-in parts.
            path = Path(o)
            if path.is_dir():
                raise ValueError(f"objects: {o} is a folder; pass a BOP models folder as the objects themselves, or mesh files")
            if not path.exists():
                raise ValueError(f"objects: {o}: no such file")
            raise ValueError(f"objects: {o}: unsupported mesh format {path.suffix!r}; expected one of {', '.join(MESH_SUFFIXES)}")
        else:
            m = builtin(str(o))
        out[int(m.obj_id)] = m
    next_id = len(BUILTIN_NAMES) + 1
    for f in files:
        m = ObjectModel.from_file(f, units=units, obj_id=next_id)
        m.symmetries = detect_symmetries(m)
        out[next_id] = m
        next_id += 1
    if not out:
        raise ValueError("objects: the list is empty")
    return out


def __getattr__(name: str) -> Any:
    # The renderers moved to kspecpose.data.scene_render (which imports this module); the old path keeps working.
    if name in ("SceneRenderer", "SyntheticScenes"):
        from kspecpose.data import scene_render

        return getattr(scene_render, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
