"""``Renderer``: mask, depth and edge images of object models at given poses."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from kornia.core.check import KORNIA_CHECK

from kspecpose.geometry.camera import check_intrinsics, check_pose
from kspecpose.render.instances import instance_params
from kspecpose.render.mesh_data import MeshData, RenderInputError, mesh_data_cache
from kspecpose.render.output import RenderOutput

BACKENDS = ("gl", "torch")


def lookup_models(models: Any, obj_ids: Any) -> tuple[list[Any], list[int]]:
    """Resolve ``obj_ids`` to models from a ``Mapping[int, ObjectModel]`` or a sequence (matched by ``.obj_id``).

    Raises:
        RenderInputError: an id with no model, or a models argument of the wrong type.
    """
    if isinstance(obj_ids, torch.Tensor):
        KORNIA_CHECK(obj_ids.dim() <= 1, f"obj_ids: expected a (B,) tensor, got shape {tuple(obj_ids.shape)}")
        ids = [int(i) for i in obj_ids.reshape(-1).tolist()]
    elif isinstance(obj_ids, (int, np.integer)):
        ids = [int(obj_ids)]
    else:
        ids = [int(i) for i in obj_ids]
    if isinstance(models, Mapping):
        table = dict(models)
    elif isinstance(models, Sequence) and not isinstance(models, (str, bytes)):
        table = {}
        for m in models:
            table.setdefault(int(m.obj_id), m)
    elif hasattr(models, "mesh") and hasattr(models, "obj_id"):
        table = {int(models.obj_id): models}
    else:
        raise RenderInputError(
            f"models: expected a Mapping[int, ObjectModel] or a sequence of ObjectModel, got {type(models).__name__}"
        )
    missing = sorted({i for i in ids if i not in table})
    if missing:
        raise RenderInputError(f"obj_ids: no model for obj_id(s) {missing}; models has {sorted(table)}")
    return [table[i] for i in ids], ids


def check_render_inputs(
    R: torch.Tensor, t: torch.Tensor, K: torch.Tensor, n: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Validate and broadcast poses and intrinsics; returns float64 ``R (n,3,3)``, ``t (n,3)``, ``K (n,3,3)``."""
    R = torch.as_tensor(R)
    t = torch.as_tensor(t, device=R.device)
    K = torch.as_tensor(K, device=R.device)
    if R.dim() == 2:
        R, t = R[None], t.reshape(1, -1)
    check_pose(R, t, "R, t")
    KORNIA_CHECK(R.shape[0] == n, f"R: batch size {R.shape[0]} does not match the {n} obj_ids")
    if K.dim() == 2:
        K = K[None].expand(n, 3, 3)
    check_intrinsics(K, n)
    return R.double(), t.double(), K.double()


class Renderer:
    """Renders mask, depth and the sharp-edge image (the refiner's input) of posed models.

    Args:
        height, width: image size in px.
        backend: ``'gl'`` (moderngl + headless EGL; one lazily created context per
            process, safe in DataLoader workers) or ``'torch'`` (pure PyTorch, on the
            poses' device).
        edge_width: edge line width in px.
        sharp_angle_deg: dihedral angle from which a mesh edge counts as sharp.

    Convention:
        Poses are object-to-camera (BOP ``m2c``) in mm; K is OpenCV with pixel
        centres at integers; depth is camera z in mm (0 = empty).

    Example:
        >>> import trimesh
        >>> from kspecpose.objects import ObjectModel
        >>> model = ObjectModel.from_trimesh(trimesh.creation.box((20., 20., 20.)), obj_id=1)
        >>> r = Renderer(32, 32, backend="torch")
        >>> K = torch.tensor([[40., 0., 15.5], [0., 40., 15.5], [0., 0., 1.]])
        >>> out = r.render([model], [1], torch.eye(3)[None], torch.tensor([[0., 0., 100.]]), K)
        >>> out.mask.shape, round(float(out.depth[0, 0, 16, 16]), 3)
        (torch.Size([1, 1, 32, 32]), 90.0)
    """

    def __init__(
        self,
        height: int,
        width: int,
        backend: str = "gl",
        edge_width: float = 1.0,
        sharp_angle_deg: float = 40.0,
    ) -> None:
        KORNIA_CHECK(int(height) > 0 and int(width) > 0, f"Renderer: height and width must be > 0, got {height}x{width}")
        KORNIA_CHECK(backend in BACKENDS, f"Renderer: backend must be one of {BACKENDS}, got {backend!r}")
        KORNIA_CHECK(0 < float(edge_width) <= 16, f"Renderer: edge_width must be in (0, 16] px, got {edge_width}")
        KORNIA_CHECK(0 <= float(sharp_angle_deg) <= 180, f"Renderer: sharp_angle_deg must be in [0, 180], got {sharp_angle_deg}")
        self.height = int(height)
        self.width = int(width)
        self.backend = backend
        self.edge_width = float(edge_width)
        self.sharp_angle_deg = float(sharp_angle_deg)

    def __repr__(self) -> str:
        return (
            f"Renderer(height={self.height}, width={self.width}, backend={self.backend!r}, "
            f"edge_width={self.edge_width}, sharp_angle_deg={self.sharp_angle_deg})"
        )

    def mesh_data(self, model: Any) -> MeshData:
        """The cached render arrays of ``model`` (edges classified at this renderer's sharp angle)."""
        return mesh_data_cache.get(model, self.sharp_angle_deg)

    def _run(self, meshes: list[MeshData], R, t, K, scene: bool, num_images: int, edges: bool) -> RenderOutput:
        p = instance_params(meshes, R, t, K, scene=scene)
        dev = R.device
        if self.backend == "gl":
            from kspecpose.render.gl_backend import gl_render

            z, lab, e = gl_render(meshes, p, num_images, self.height, self.width, self.edge_width, edges, labels=scene)
            # Derived images are made in numpy (single-threaded, no per-op thread wake-ups) and
            # handed to torch without copies.
            mask_np = z > 0
            e_np = e.astype(np.float32) if e is not None else np.zeros_like(z)
            mask, z_t, e_t = (torch.from_numpy(a).to(dev) for a in (mask_np, z, e_np))
            ids = None
            if scene:
                ids = torch.from_numpy(np.where(mask_np, np.rint(lab).astype(np.int64) - 1, -1)).to(dev)
        else:
            from kspecpose.render.torch_backend import torch_render

            z_t, lab_t, e_t = torch_render(meshes, p, num_images, self.height, self.width, self.edge_width, edges)
            mask = z_t > 0
            e_t = torch.zeros_like(z_t) if e_t is None else e_t.float()
            ids = torch.where(mask, lab_t.round().long() - 1, torch.full_like(z_t, -1, dtype=torch.long)) if scene else None
        return RenderOutput(
            mask=mask[:, None],
            depth=z_t[:, None],
            edges=e_t[:, None],
            instance_ids=None if ids is None else ids[:, None],
        )

    def render(self, models: Any, obj_ids: Any, R: torch.Tensor, t: torch.Tensor, K: torch.Tensor, edges: bool = True) -> RenderOutput:
        """Render one object per image.

        Args:
            models: ``Mapping[int, ObjectModel]`` (obj_id -> model) or a sequence of models
                (looked up by ``.obj_id``).
            obj_ids: (B,) tensor or list of obj_ids, one per image.
            R: (B, 3, 3) object-to-camera rotations.
            t: (B, 3) translations, mm.
            K: (B, 3, 3) or (3, 3) intrinsics.
            edges: compute the edge image (skip for mask/depth only).

        Returns:
            :class:`RenderOutput` with (B, 1, H, W) fields on ``R``'s device;
            ``instance_ids`` is None.

        Raises:
            RenderInputError: unknown obj_id or empty model. kornia's ``BaseError`` /
            ``ShapeError``: wrong shapes, non-finite poses or K.
        """
        objs, ids = lookup_models(models, obj_ids)
        R, t, K = check_render_inputs(R, t, K, len(ids))
        meshes = [self.mesh_data(m) for m in objs]
        return self._run(meshes, R, t, K, scene=False, num_images=len(ids), edges=edges)

    def render_scene(self, models: Any, obj_ids: Any, R: torch.Tensor, t: torch.Tensor, K: torch.Tensor, edges: bool = True) -> RenderOutput:
        """Render several objects into one image, with mutual occlusion.

        Args:
            obj_ids: (N,) obj_ids; R: (N, 3, 3); t: (N, 3) mm; K: (3, 3) or (1, 3, 3).

        Returns:
            :class:`RenderOutput` with B = 1 and ``instance_ids`` (1, 1, H, W): the index
            ``0..N-1`` of the visible object, -1 for background. Edges are those of
            every object, hidden where another object is in front.
        """
        objs, ids = lookup_models(models, obj_ids)
        n = len(ids)
        K = torch.as_tensor(K)
        KORNIA_CHECK(K.dim() == 2 or K.shape[0] == 1, f"render_scene: K must be (3, 3) or (1, 3, 3), got {tuple(K.shape)}")
        K = K.reshape(3, 3)
        if n == 0:
            z = torch.zeros(1, 1, self.height, self.width)
            return RenderOutput(z > 0, z, z.clone(), torch.full_like(z, -1, dtype=torch.long))
        R, t, K = check_render_inputs(R, t, K, n)
        meshes = [self.mesh_data(m) for m in objs]
        return self._run(meshes, R, t, K, scene=True, num_images=1, edges=edges)


__all__ = ["BACKENDS", "Renderer", "RenderInputError", "check_render_inputs", "lookup_models"]
