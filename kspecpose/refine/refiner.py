"""``Refiner``: the DeepIM-style iterative loop around :class:`~kspecpose.models.RefineNet`.

Each iteration crops the image around the current pose, renders the sharp edges and the mask at
that pose in the crop's camera, runs the network on ``RGB || edges || mask`` and applies the
predicted delta with :func:`~kspecpose.geometry.apply_pose_delta` (paper §III-D, §V).
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from kornia.core.check import KORNIA_CHECK, KORNIA_CHECK_SHAPE

from kspecpose.geometry import CROP_BOXES, crop_and_resize, crop_intrinsics, crop_scale, refine_crop_box
from kspecpose.geometry.camera import check_intrinsics, check_pose


@dataclass
class RefinerResult:
    """Poses before and after each refinement iteration.

    Attributes:
        R: (B, 3, 3) final rotation; t: (B, 3) final translation, mm (object-to-camera).
        R_iters: (N + 1, B, 3, 3) the rotation after each iteration, index 0 the initial pose.
        t_iters: (N + 1, B, 3) likewise for the translation.
        outputs: the network's output per iteration (kept when ``keep_outputs``), else empty.
        boxes: (N, B, 4) the crop box of each iteration in the full image (``None`` for crop-only
            refinement, where the crop is fixed).
        cost: (N + 1, B) the alignment cost per iteration, for refiners that have one
            (:class:`~kspecpose.refine.EdgeAlignRefiner`), else ``None``.
    """

    R: torch.Tensor
    t: torch.Tensor
    R_iters: torch.Tensor
    t_iters: torch.Tensor
    outputs: list[Any] = field(default_factory=list)
    boxes: torch.Tensor | None = None
    cost: torch.Tensor | None = None

    @property
    def n_iter(self) -> int:
        """Number of iterations run."""
        return int(self.R_iters.shape[0]) - 1


def as_obj_ids(obj_ids: torch.Tensor | Sequence[int] | int, batch: int, device: torch.device) -> torch.Tensor:
    """``obj_ids`` as a (B,) long tensor; a single id is broadcast."""
    ids = torch.as_tensor(obj_ids, dtype=torch.long, device=device).reshape(-1)
    if ids.numel() == 1 and batch != 1:
        ids = ids.expand(batch)
    KORNIA_CHECK(ids.numel() == batch, f"obj_ids: expected {batch} ids (one per pose), got {ids.numel()}")
    return ids


def check_initial_pose(
    R: torch.Tensor, t: torch.Tensor, obj_ids: torch.Tensor | Sequence[int] | int, models: Mapping[int, Any]
) -> torch.Tensor:
    """Validate initial poses (finite, in front of the camera) and their obj_ids; returns the ids as (B,) long."""
    check_pose(R, t, "initial pose")
    KORNIA_CHECK(bool((t[:, 2] > 0).all()), "initial pose: the object centre must be in front of the camera (t_z > 0)")
    ids = as_obj_ids(obj_ids, R.shape[0], R.device)
    model_diameters(models, ids, t)  # raises on unknown ids
    return ids


def broadcast_intrinsics(K: torch.Tensor, batch: int) -> torch.Tensor:
    """(3, 3), (1, 3, 3) or (B, 3, 3) intrinsics as a validated (B, 3, 3) tensor."""
    if K.dim() == 2 or (K.dim() == 3 and K.shape[0] == 1):
        K = K.reshape(1, 3, 3).expand(batch, 3, 3)
    check_intrinsics(K, batch)
    return K


def model_lookup(models: Mapping[int, Any] | Sequence[Any]) -> dict[int, Any]:
    """``obj_id -> ObjectModel`` from a mapping or a sequence of models (keyed by ``.obj_id``)."""
    if isinstance(models, Mapping):
        return {int(k): v for k, v in models.items()}
    return {int(m.obj_id): m for m in models}


def model_diameters(models: Mapping[int, Any], obj_ids: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """(B,) diameters, mm, of the models named by ``obj_ids``; unknown ids raise a clear error."""
    missing = sorted({int(i) for i in obj_ids.tolist()} - set(models))
    KORNIA_CHECK(not missing, f"obj_ids {missing} are not among the models' ids {sorted(models)}")
    return torch.tensor([float(models[int(i)].diameter) for i in obj_ids.tolist()], dtype=like.dtype, device=like.device)


def refine_in_boxes(
    refine: Callable[..., Any],
    image: torch.Tensor,
    K: torch.Tensor,
    obj_ids: torch.Tensor,
    R: torch.Tensor,
    t: torch.Tensor,
    boxes: torch.Tensor | None,
) -> Any:
    """Call a refiner with the boxes the parts were found in, where it crops by them.

    A :class:`Refiner` trained with ``crop_box='observed'`` must see the detection box at test time as its
    training crops did; any other refiner (``EdgeAlignRefiner``, a user's callable) is called without it, so a
    callable of the plain ``(image, K, obj_ids, R, t)`` form keeps working.

    Args:
        refine: a refiner, called as ``refine(image, K, obj_ids, R, t[, boxes=])``.
        image: (B, 3, H, W); K: (B, 3, 3); obj_ids: (B,); R: (B, 3, 3); t: (B, 3), mm.
        boxes: (B, 4) ``x1, y1, x2, y2`` boxes, px (the detector's, or the GT visible box standing in for it);
            ``None`` where there are none, which only a refiner that crops by the pose accepts.

    Returns:
        Whatever ``refine`` returns (a :class:`RefinerResult` for the library's refiners).

    Example:
        >>> def plain(image, K, obj_ids, R, t):  # a refiner that knows no boxes
        ...     return t + 1.0
        >>> box = torch.tensor([[10.0, 10.0, 50.0, 40.0]])
        >>> out = refine_in_boxes(plain, torch.zeros(1, 3, 64, 64), torch.eye(3)[None], torch.tensor([1]), torch.eye(3)[None],
        ...                       torch.zeros(1, 3), box)
        >>> torch.allclose(out, torch.ones(1, 3))
        True
    """
    if getattr(refine, "crop_box", "pose") == "observed":
        KORNIA_CHECK(boxes is not None, "refine_in_boxes: this refiner crops by the observed box (crop_box='observed'), and no boxes were given")
        return refine(image, K, obj_ids, R, t, boxes=boxes.to(t.device).float())
    return refine(image, K, obj_ids, R, t)


class LazyRenderer:
    """Creates a :class:`kspecpose.render.Renderer` on first use (no GL context at construction).

    Args:
        height, width: crop size.
        backend: ``'torch'`` (batched on the inputs' device, for in-loop rendering) or ``'gl'``.
        edge_width: edge line width, pixels.
        sharp_angle_deg: dihedral angle above which a mesh edge is drawn.
        renderer: an existing renderer (anything with ``.render(models, obj_ids, R, t, K)``) to use instead.
    """

    def __init__(
        self,
        height: int,
        width: int,
        backend: str = "torch",
        edge_width: float = 1.0,
        sharp_angle_deg: float = 40.0,
        renderer: Any | None = None,
    ) -> None:
        self.height, self.width = int(height), int(width)
        self.backend = backend
        self.edge_width = float(edge_width)
        self.sharp_angle_deg = float(sharp_angle_deg)
        self._renderer = renderer

    @property
    def renderer(self) -> Any:
        if self._renderer is None:
            from kspecpose.render import Renderer

            self._renderer = Renderer(
                self.height, self.width, backend=self.backend, edge_width=self.edge_width, sharp_angle_deg=self.sharp_angle_deg
            )
        return self._renderer

    def render(
        self, models: Mapping[int, Any], obj_ids: torch.Tensor, R: torch.Tensor, t: torch.Tensor, K: torch.Tensor, edges: bool = True
    ):
        """Render at the given poses; returns the renderer's ``RenderOutput`` (``edges=False`` skips the edge image)."""
        return self.renderer.render(models, obj_ids, R, t, K, edges=edges)

    def __getstate__(self) -> dict[str, Any]:
        # A GL context cannot cross processes; the copy makes its own on first use.
        state = dict(self.__dict__)
        state["_renderer"] = None
        return state


class Refiner:
    """Iterative pose refinement with a learned network.

    Args:
        net: a :class:`~kspecpose.models.RefineNet` (or any callable ``(B, 5, S, S) -> RefineOutput``).
        models: ``obj_id -> ObjectModel`` mapping, or a sequence of models.
        n_iter: iterations (the paper and DeepIM use 4).
        crop_size: crop side ``S`` (240 in the paper).
        pad: crop box side = ``pad`` times the projected diameter (as the refine data uses).
        renderer: a renderer to use (``.render(models, obj_ids, R, t, K) -> RenderOutput``); by
            default a :class:`kspecpose.render.Renderer` with ``render_backend`` made on first use.
        render_backend: ``'torch'`` or ``'gl'``.
        edge_width, sharp_angle_deg: the renderer's edge settings (must match the training data).
        post: an optional post-step with a ``refine_crop(crop, K_crop, obj_ids, R, t, valid=None)`` method
            (e.g. :class:`~kspecpose.refine.EdgeAlignRefiner`; ``valid`` is where the crop lies inside the
            image, given in full-image refinement, and so is ``scale``, the crop's px per image px, where the
            method takes it), run once on the last crop; its pose is
            appended as one more entry of ``R_iters`` / ``t_iters``.
        keep_outputs: keep each iteration's :class:`~kspecpose.models.RefineOutput`.
        crop_box: ``'pose'`` (the crop around the current pose alone) or ``'observed'`` (grown to take in the box
            the part was seen in, where :meth:`__call__` is given ``boxes``): as the net's training data were cut.

    Convention:
        Poses are object-to-camera, mm; ``K`` is the full image's intrinsics. The crops and their
        ``K_crop`` follow :func:`~kspecpose.geometry.refine_crop_box`,
        :func:`~kspecpose.geometry.crop_and_resize` and :func:`~kspecpose.geometry.crop_intrinsics`.

    Example:
        >>> import trimesh
        >>> from kspecpose.models import RefineNet
        >>> from kspecpose.objects import ObjectModel
        >>> cube = ObjectModel.from_trimesh(trimesh.creation.box((30.0, 30.0, 30.0)), obj_id=1)
        >>> refiner = Refiner(RefineNet(width=0.125).eval(), {1: cube}, n_iter=2, crop_size=32)
        >>> K = torch.tensor([[300.0, 0.0, 63.5], [0.0, 300.0, 63.5], [0.0, 0.0, 1.0]])
        >>> res = refiner(torch.rand(1, 3, 128, 128), K, [1], torch.eye(3)[None], torch.tensor([[0.0, 0.0, 300.0]]))
        >>> res.R_iters.shape, res.boxes.shape
        (torch.Size([3, 1, 3, 3]), torch.Size([2, 1, 4]))
    """

    def __init__(
        self,
        net: Callable[[torch.Tensor], Any],
        models: Mapping[int, Any] | Sequence[Any],
        n_iter: int = 4,
        crop_size: int = 240,
        pad: float = 1.5,
        renderer: Any | None = None,
        render_backend: str = "torch",
        edge_width: float = 1.0,
        sharp_angle_deg: float = 40.0,
        post: Any | None = None,
        keep_outputs: bool = False,
        crop_box: str = "pose",
    ) -> None:
        KORNIA_CHECK(int(n_iter) >= 0, f"Refiner: n_iter must be >= 0, got {n_iter}")
        KORNIA_CHECK(crop_box in CROP_BOXES, f"Refiner: crop_box must be one of {CROP_BOXES}, got {crop_box!r}")
        KORNIA_CHECK(int(crop_size) >= 8, f"Refiner: crop_size must be >= 8, got {crop_size}")
        KORNIA_CHECK(float(pad) > 0, f"Refiner: pad must be > 0, got {pad}")
        self.net = net
        self.models = model_lookup(models)
        self.n_iter = int(n_iter)
        self.crop_size = int(crop_size)
        self.pad = float(pad)
        self.renderer = LazyRenderer(self.crop_size, self.crop_size, render_backend, edge_width, sharp_angle_deg, renderer)
        self.post = post
        self.keep_outputs = bool(keep_outputs)
        self.crop_box = crop_box

    def render(self, obj_ids: torch.Tensor, R: torch.Tensor, t: torch.Tensor, K_crop: torch.Tensor):
        """Render edges, mask and depth at ``(R, t)`` in the crop camera ``K_crop`` (S x S)."""
        return self.renderer.render(self.models, obj_ids, R, t, K_crop)

    def step(
        self,
        crop: torch.Tensor,
        K_crop: torch.Tensor,
        R: torch.Tensor,
        t: torch.Tensor,
        edges: torch.Tensor,
        mask: torch.Tensor,
    ) -> tuple[Any, torch.Tensor, torch.Tensor]:
        """One network step on a crop whose edges and mask were rendered at ``(R, t)``.

        Args:
            crop: (B, 3, S, S) RGB in [0, 1]; K_crop: (B, 3, 3).
            R: (B, 3, 3), t: (B, 3) the pose the edges and mask were rendered at.
            edges, mask: (B, 1, S, S).

        Returns:
            ``(output, R_new, t_new)``; gradients flow into ``output`` and the new pose (not into ``R, t``).
        """
        x = torch.cat([crop, edges.to(crop.dtype), mask.to(crop.dtype)], dim=1)
        out = self.net(x)
        R_new, t_new = out.apply(R.detach(), t.detach(), K_crop)
        return out, R_new, t_new

    @torch.no_grad()
    def refine_crop(
        self,
        crop: torch.Tensor,
        K_crop: torch.Tensor,
        obj_ids: torch.Tensor | Sequence[int] | int,
        R: torch.Tensor,
        t: torch.Tensor,
        n_iter: int | None = None,
        edges: torch.Tensor | None = None,
        mask: torch.Tensor | None = None,
    ) -> RefinerResult:
        """Refine on a fixed crop (the training-data layout): re-render, never re-crop.

        Args:
            crop: (B, 3, S, S) RGB crop in [0, 1]; K_crop: (B, 3, 3) its intrinsics.
            obj_ids: (B,) object ids.
            R: (B, 3, 3), t: (B, 3) initial pose, mm.
            n_iter: iterations (default ``self.n_iter``).
            edges, mask: (B, 1, S, S) renders at the initial pose, if already at hand (else rendered).

        Returns:
            :class:`RefinerResult` (``boxes`` is ``None``).
        """
        KORNIA_CHECK_SHAPE(crop, ["B", "3", "H", "W"])
        ids = check_initial_pose(R, t, obj_ids, self.models)
        check_intrinsics(K_crop, R.shape[0])
        KORNIA_CHECK(
            tuple(crop.shape[-2:]) == (self.crop_size, self.crop_size),
            f"Refiner.refine_crop: crop must be {self.crop_size}x{self.crop_size}, got {tuple(crop.shape[-2:])}",
        )
        n = self.n_iter if n_iter is None else int(n_iter)
        Rs, ts, outs = [R], [t], []
        for k in range(n):
            if k > 0 or edges is None or mask is None:
                r = self.render(ids, R, t, K_crop)
                edges, mask = r.edges, r.mask
            out, R, t = self.step(crop, K_crop, R, t, edges, mask)
            Rs.append(R)
            ts.append(t)
            if self.keep_outputs:
                outs.append(out)
        if self.post is not None:
            p = self.post.refine_crop(crop, K_crop, ids, R, t)
            R, t = p.R, p.t
            Rs.append(R)
            ts.append(t)
        return RefinerResult(R=R, t=t, R_iters=torch.stack(Rs), t_iters=torch.stack(ts), outputs=outs)

    @torch.no_grad()
    def __call__(
        self,
        image: torch.Tensor,
        K: torch.Tensor,
        obj_ids: torch.Tensor | Sequence[int] | int,
        R: torch.Tensor,
        t: torch.Tensor,
        n_iter: int | None = None,
        boxes: torch.Tensor | None = None,
    ) -> RefinerResult:
        """Refine poses in full images, re-cropping around the current pose every iteration.

        Args:
            image: (B, 3, H, W) RGB in [0, 1] (one image per pose; repeat an image for several objects).
            K: (B, 3, 3), (1, 3, 3) or (3, 3) intrinsics of ``image``.
            obj_ids: (B,) object ids (or one id for all).
            R: (B, 3, 3), t: (B, 3) initial poses, mm.
            n_iter: iterations (default ``self.n_iter``).
            boxes: optional (B, 4) boxes the parts were detected in; with ``crop_box='observed'`` every crop takes
                them in (a ``'pose'`` refiner crops around the pose alone and ignores them).

        Returns:
            :class:`RefinerResult` with the crop box of each iteration.
        """
        KORNIA_CHECK_SHAPE(image, ["B", "3", "H", "W"])
        ids = check_initial_pose(R, t, obj_ids, self.models)
        B = R.shape[0]
        K = broadcast_intrinsics(K, B)
        KORNIA_CHECK(image.shape[0] == B, f"Refiner: {image.shape[0]} images for {B} poses")
        image, K, R, t = image.float(), K.float(), R.float(), t.float()
        diam = model_diameters(self.models, ids, t)
        n = self.n_iter if n_iter is None else int(n_iter)
        observed = None
        if boxes is not None:
            KORNIA_CHECK_SHAPE(boxes, ["B", "4"])
            KORNIA_CHECK(boxes.shape[0] == B, f"Refiner: {boxes.shape[0]} boxes for {B} poses")
            observed = boxes.to(t) if self.crop_box == "observed" else None
        Rs, ts, crop_boxes, outs = [R], [t], [], []
        crop = K_crop = None
        for _ in range(n):
            box = refine_crop_box(t, K, diam, self.pad, observed)
            crop = crop_and_resize(image, box, self.crop_size)
            K_crop = crop_intrinsics(K, box, self.crop_size)
            r = self.render(ids, R, t, K_crop)
            out, R, t = self.step(crop, K_crop, R, t, r.edges, r.mask)
            Rs.append(R)
            ts.append(t)
            crop_boxes.append(box)
            if self.keep_outputs:
                outs.append(out)
        if self.post is not None:
            box = refine_crop_box(t, K, diam, self.pad, observed)
            crop = crop_and_resize(image, box, self.crop_size)
            K_crop = crop_intrinsics(K, box, self.crop_size)
            valid = crop_and_resize(torch.ones_like(image[:, :1]), box, self.crop_size)
            # The crop's enlargement, for a post-step that reads it (EdgeAlign's blur gain); a user's post may not.
            kw = {"scale": crop_scale(box, self.crop_size)} if "scale" in inspect.signature(self.post.refine_crop).parameters else {}
            p = self.post.refine_crop(crop, K_crop, ids, R, t, valid=valid, **kw)
            R, t = p.R, p.t
            Rs.append(R)
            ts.append(t)
        return RefinerResult(
            R=R,
            t=t,
            R_iters=torch.stack(Rs),
            t_iters=torch.stack(ts),
            outputs=outs,
            boxes=torch.stack(crop_boxes) if crop_boxes else None,
        )
