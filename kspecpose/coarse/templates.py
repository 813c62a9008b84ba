"""Edge templates of an object for every (viewpoint, in-plane) bin, rendered at a canonical distance.

One view per viewpoint is rendered with the model centre on the optical axis; the in-plane bins are
that view's edge points rotated about the principal point, which is exact for a rotation about the
optical axis (the image of ``Rz(a) @ R`` with the object on the axis is the image of ``R`` rotated by
``a``), so a 64 x 60 grid costs 64 renders, not 3840. Each template keeps ``n_points`` edge points
(visible sharp edges and the silhouette, farthest-point sampled) with their line-normal angles, its
tight 2D box and where the model centre projects, all in units of the box side: the matcher places
a template into any detection box by scale and shift alone.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from kornia.core.check import KORNIA_CHECK

from kspecpose.edges import edge_orientation, orientation_channel
from kspecpose.geometry import ViewpointBins, canonical_pose

TEMPLATE_FORMAT_VERSION = 2


def settings_from_dict(cls: type, d: Mapping[str, Any]) -> Any:
    """A settings dataclass from a mapping (e.g. a Hydra config node); unknown keys are an error."""
    unknown = sorted(set(d) - {f.name for f in dataclasses.fields(cls)})
    KORNIA_CHECK(not unknown, f"{cls.__name__}: unknown field(s) {unknown}")
    # Config lists (crop sizes, a calibration pair) become the tuples that frozen settings hold.
    return cls(**{k: tuple(v) if isinstance(v, (list, tuple)) else v for k, v in dict(d).items()})


@dataclass(frozen=True)
class TemplateSettings:
    """What a template set is made of; every field is part of the cache key.

    Args:
        n_viewpoints: viewpoint bins (Fibonacci sphere) of the template grid; 64 as in the paper.
        n_inplane: in-plane bins; 60 as in the paper. A grid finer than the rough net's is fine:
            the match returns rotations, which any :class:`~kspecpose.geometry.ViewpointBins` can encode.
        template_size: side of the rendered template image in px.
        fill: fraction of the template side that the model's bounding sphere (about its centre) spans.
        distance_ratio: canonical depth of the model centre in diameters (sets the perspective).
        n_points: edge points kept per template.
        sharp_angle_deg: dihedral angle from which a mesh edge counts as sharp (renderer setting).
        edge_width: rendered line width in px.
        deduplicate: bins whose canonical poses (:func:`~kspecpose.geometry.canonical_pose`) fall into
            one bin share that bin's template (:func:`deduplicate_bins`); False keeps every bin.
    """

    n_viewpoints: int = 64
    n_inplane: int = 60
    template_size: int = 128
    fill: float = 0.8
    distance_ratio: float = 10.0
    n_points: int = 64
    sharp_angle_deg: float = 40.0
    edge_width: float = 1.0
    deduplicate: bool = True

    def __post_init__(self) -> None:
        KORNIA_CHECK(int(self.n_viewpoints) >= 1, f"TemplateSettings.n_viewpoints must be >= 1, got {self.n_viewpoints}")
        KORNIA_CHECK(int(self.n_inplane) >= 1, f"TemplateSettings.n_inplane must be >= 1, got {self.n_inplane}")
        KORNIA_CHECK(int(self.template_size) >= 16, f"TemplateSettings.template_size must be >= 16 px, got {self.template_size}")
        KORNIA_CHECK(0.1 <= float(self.fill) <= 1.0, f"TemplateSettings.fill must be in [0.1, 1], got {self.fill}")
        KORNIA_CHECK(float(self.distance_ratio) >= 2.0, f"TemplateSettings.distance_ratio must be >= 2, got {self.distance_ratio}")
        KORNIA_CHECK(int(self.n_points) >= 4, f"TemplateSettings.n_points must be >= 4, got {self.n_points}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "TemplateSettings":
        return settings_from_dict(cls, d)

    @property
    def num_bins(self) -> int:
        return int(self.n_viewpoints) * int(self.n_inplane)


@dataclass
class EdgeTemplates:
    """The edge templates of one object; T unique templates of P points each.

    Convention:
        Template coordinates are image pixels (``u`` right, ``v`` down) relative to the centre of the
        template's tight 2D box and divided by its side ``max(w, h)``: a template is placed into a box
        of side ``s`` centred at ``c`` as ``c + s * points``. The template camera looks at the model
        centre from ``settings.distance_ratio * diameter``; ``R`` is object-to-camera (BOP).

    Attributes:
        points: (T, P, 2) float32 edge points, box-normalised (padding where ``valid`` is False).
        normals: (T, P) float32 line-normal angle ``atan2(n_v, n_u)`` in ``[0, pi)``.
        valid: (T, P) bool.
        box_wh: (T, 2) float32 tight box ``(w, h) / max(w, h)``.
        center_offset: (T, 2) float32 (projected model centre - box centre) / side.
        extent_mm: (T,) float32 the box side's size at the model centre's depth, mm: the depth of
            a match is ``f * extent_mm / side_px`` (SSD-6D style, as ``translation_from_box``).
        R: (T, 3, 3) float32 rotation of each template: its bin centre, a canonical bin (the bin of
            a canonical pose) when symmetric equivalents were deduplicated.
        vp: (T,) long, ipr: (T,) long, the template's bin in ``ViewpointBins(n_viewpoints, n_inplane)``.
        bin_template: (n_viewpoints * n_inplane,) long, the template standing for bin ``vp * n_inplane + ipr``.
        model_center: (3,) float32 model centre (bounding-box centre), mm, model frame.
        settings: the :class:`TemplateSettings` they were built with.
        key: cache key (hash of mesh, symmetries and settings).
        origin: where they came from: ``'built'``, ``'cache'`` or ``'rebuilt: <reason>'`` (not stored).
    """

    points: torch.Tensor
    normals: torch.Tensor
    valid: torch.Tensor
    box_wh: torch.Tensor
    center_offset: torch.Tensor
    extent_mm: torch.Tensor
    R: torch.Tensor
    vp: torch.Tensor
    ipr: torch.Tensor
    bin_template: torch.Tensor
    model_center: torch.Tensor
    settings: TemplateSettings
    key: str = ""
    origin: str = "built"
    _tables: dict = dataclasses.field(default_factory=dict, init=False, repr=False, compare=False)

    TENSOR_FIELDS = (
        "points",
        "normals",
        "valid",
        "box_wh",
        "center_offset",
        "extent_mm",
        "R",
        "vp",
        "ipr",
        "bin_template",
        "model_center",
    )

    @property
    def num_templates(self) -> int:
        return int(self.points.shape[0])

    @property
    def device(self) -> torch.device:
        return self.points.device

    def lookup_tables(self, n_orientations: int, channel_stride: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-point gather offsets and weights for the chamfer score, cached per setting.

        Returns:
            offsets: (T, P) float32 ``channel * channel_stride`` of each point's nearest orientation
            channel; weights: (T, P) float32 ``valid / number of valid points``.
        """
        key = (int(n_orientations), int(channel_stride))
        if key not in self._tables:
            ch = orientation_channel(self.normals, key[0]).float() * key[1]
            w = self.valid.float()
            self._tables[key] = (ch, w / w.sum(-1, keepdim=True).clamp(min=1.0))
        return self._tables[key]

    def to(self, device: torch.device | str) -> "EdgeTemplates":
        moved = {name: getattr(self, name).to(device) for name in self.TENSOR_FIELDS}
        return dataclasses.replace(self, **moved)


def farthest_point_sampling(points: torch.Tensor, n: int) -> torch.Tensor:
    """Indices of ``min(n, N)`` points spread over ``points`` (greedy farthest-point order).

    Starts from the point farthest from the centroid, so the result is deterministic.

    Args:
        points: (N, D) points, N >= 1.

    Returns:
        (min(n, N),) long indices.

    Example:
        >>> farthest_point_sampling(torch.tensor([[0., 0.], [1., 0.], [10., 0.]]), 2).tolist()
        [2, 0]
    """
    KORNIA_CHECK(points.dim() == 2 and points.shape[0] >= 1, "farthest_point_sampling: expected (N, D) points, N >= 1")
    N = points.shape[0]
    m = min(int(n), N)
    idx = torch.empty(m, dtype=torch.long, device=points.device)
    d = (points - points.mean(0)).square().sum(1)
    i = int(d.argmax())
    dmin = torch.full((N,), float("inf"), dtype=points.dtype, device=points.device)
    for j in range(m):
        idx[j] = i
        dmin = torch.minimum(dmin, (points - points[i]).square().sum(1))
        i = int(dmin.argmax())
    return idx


def template_camera(model: Any, settings: TemplateSettings) -> tuple[torch.Tensor, float]:
    """Template intrinsics ``K (3, 3)`` float64 and the canonical depth ``z0`` (mm) of the model centre.

    ``z0 = distance_ratio * diameter``; the focal length makes the model's bounding sphere about its
    centre span ``fill * template_size``, so no view is clipped (the sphere's image is at most
    ``fill / sqrt(1 - 1 / (2 distance_ratio)^2)`` of the side).
    """
    S = int(settings.template_size)
    v = np.asarray(model.vertices, dtype=np.float64)
    radius = float(np.linalg.norm(v - np.asarray(model.center, dtype=np.float64), axis=1).max())
    KORNIA_CHECK(radius > 0, f"template_camera: model {getattr(model, 'name', '')!r} has zero size")
    z0 = float(settings.distance_ratio) * float(model.diameter)
    f = float(settings.fill) * 0.5 * S * z0 / radius
    c = 0.5 * (S - 1)
    K = torch.tensor([[f, 0.0, c], [0.0, f, c], [0.0, 0.0, 1.0]], dtype=torch.float64)
    return K, z0


def _rot2(alpha: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(alpha), torch.sin(alpha)
    return torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)  # (I, 2, 2)


def canonical_bins(R: torch.Tensor, bins: ViewpointBins, symmetries: Mapping[str, Any] | None) -> torch.Tensor:
    """Flat bin index ``vp * n_inplane + ipr`` of each rotation's canonical pose (the rough stage's target).

    Args:
        R: (N, 3, 3) rotations; bins: the grid; symmetries: BOP entry or None.

    Returns:
        (N,) long.
    """
    t = torch.zeros(R.shape[0], 3, dtype=R.dtype, device=R.device)
    t[:, 2] = 1.0
    Rc, _ = canonical_pose(R, t, symmetries)
    vp, ipr = bins.encode(Rc)
    return vp * bins.num_inplane + ipr


def deduplicate_bins(
    bins: ViewpointBins,
    symmetries: Mapping[str, Any] | None,
    oversample: int = 2,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Bins that symmetric equivalents share: every bin is served by the bin of its canonical pose.

    Bin ``b`` maps to ``c(b) = encode(canonical_pose(decode(b)))``, the class the rough stage is
    trained on, so bins whose canonical poses coincide (fall into one bin) share that bin's template.
    The kept set also holds every canonical bin reached from a grid ``oversample`` times finer in each
    direction, so that poses near the border of the canonical region still find their bin.

    Args:
        bins: the template grid.
        symmetries: BOP ``models_info`` symmetry entry of the object, or None (nothing is shared).
        oversample: refinement of the probing grid (0 = bin centres only).

    Returns:
        representatives: (T,) long flat bin indices ``vp * n_inplane + ipr``, ascending.
        assignment: (n_bins,) long, position in ``representatives`` of the template serving each bin.

    Example:
        >>> sym = {"symmetries_discrete": [[-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]]}  # 2-fold about z
        >>> reps, assign = deduplicate_bins(ViewpointBins(16, 12), sym)
        >>> 96 <= len(reps) < 192, assign.shape
        (True, torch.Size([192]))
        >>> len(deduplicate_bins(ViewpointBins(16, 12), None)[0])
        192
    """
    V, I = bins.num_viewpoints, bins.num_inplane
    vp = torch.arange(V).repeat_interleave(I)
    ipr = torch.arange(I).repeat(V)
    own = canonical_bins(bins.decode(vp, ipr).double(), bins, symmetries)
    kept = [own]
    if oversample > 0 and symmetries:
        fine = ViewpointBins(V * (oversample + 1) ** 2, I * (oversample + 1))
        fvp = torch.arange(fine.num_viewpoints).repeat_interleave(fine.num_inplane)
        fipr = torch.arange(fine.num_inplane).repeat(fine.num_viewpoints)
        for a in range(0, len(fvp), 65536):
            kept.append(canonical_bins(fine.decode(fvp[a : a + 65536], fipr[a : a + 65536]).double(), bins, symmetries))
    reps = torch.unique(torch.cat(kept))
    pos = torch.full((V * I,), -1, dtype=torch.long)
    pos[reps] = torch.arange(len(reps))
    return reps, pos[own]


def _view_templates(
    edges: torch.Tensor,
    theta: torch.Tensor,
    centre: float,
    alphas: torch.Tensor,
    n_points: int,
    where: str,
) -> dict[str, torch.Tensor]:
    """Box-normalised point sets of one rendered view, for every in-plane angle in ``alphas``."""
    on = edges > 0.5
    vv, uu = torch.nonzero(on, as_tuple=True)
    KORNIA_CHECK(
        len(uu) >= 3,
        f"{where}: the rendered view has {len(uu)} edge pixels; is the model empty or too thin for "
        f"template_size? (expected at least 3)",
    )
    q = torch.stack([uu, vv], 1).double() - centre  # (N, 2) relative to the principal point
    th = theta[vv, uu].double()
    sel = farthest_point_sampling(q, n_points)
    P = int(n_points)
    valid = torch.zeros(P, dtype=torch.bool)
    valid[: len(sel)] = True
    sel = torch.cat([sel, sel[:1].expand(P - len(sel))])
    rot = _rot2(alphas.double())  # (I, 2, 2)
    q_all = torch.einsum("iab,nb->ina", rot, q)  # (I, N, 2)
    lo = q_all.amin(1) - 0.5  # pixels cover +-0.5 around their centres
    hi = q_all.amax(1) + 0.5
    bc = 0.5 * (lo + hi)
    wh = hi - lo
    side = wh.amax(1, keepdim=True)
    pts = (q_all[:, sel] - bc[:, None]) / side[:, None]
    normals = torch.remainder(th[sel][None] + alphas.double()[:, None], math.pi)
    return {
        "points": pts.float(),
        "normals": normals.float(),
        "valid": valid[None].expand(len(alphas), P),
        "box_wh": (wh / side).float(),
        "center_offset": (-bc / side).float(),
        "side_px": side[:, 0],
    }


def build_templates(
    model: Any,
    settings: TemplateSettings | None = None,
    backend: str = "gl",
    chunk: int = 64,
) -> EdgeTemplates:
    """Render and sample the edge templates of one object (no cache; see :func:`load_or_build_templates`).

    Args:
        model: an :class:`~kspecpose.objects.ObjectModel`.
        settings: :class:`TemplateSettings` (default: the paper's 64 x 60 grid).
        backend: renderer backend, ``'gl'`` or ``'torch'``.
        chunk: views per render call.

    Returns:
        :class:`EdgeTemplates` on the CPU, ``key`` left empty.

    Example:
        >>> import trimesh
        >>> from kspecpose.objects import ObjectModel
        >>> cube = ObjectModel.from_trimesh(trimesh.creation.box((20., 20., 20.)), obj_id=1)
        >>> tpl = build_templates(cube, TemplateSettings(4, 6, template_size=32, n_points=16), backend="torch")
        >>> tpl.points.shape[1:], tpl.bin_template.shape
        (torch.Size([16, 2]), torch.Size([24]))
    """
    from kspecpose.render import Renderer

    settings = settings or TemplateSettings()
    V, I, S = int(settings.n_viewpoints), int(settings.n_inplane), int(settings.template_size)
    bins = ViewpointBins(V, I)
    K, z0 = template_camera(model, settings)
    centre = torch.as_tensor(np.asarray(model.center, dtype=np.float64))
    R0 = bins.bin_rotations.double()
    t0 = torch.tensor([0.0, 0.0, z0], dtype=torch.float64) - R0 @ centre
    renderer = Renderer(S, S, backend=backend, edge_width=settings.edge_width, sharp_angle_deg=settings.sharp_angle_deg)
    alphas = torch.arange(I, dtype=torch.float64) * (2.0 * math.pi / I)
    name = getattr(model, "name", None) or f"obj_id {getattr(model, 'obj_id', '?')}"
    per_view: list[dict[str, torch.Tensor]] = []
    for a in range(0, V, chunk):
        b = min(V, a + chunk)
        out = renderer.render([model], [int(model.obj_id)] * (b - a), R0[a:b], t0[a:b], K)
        edges = out.edges.cpu()
        theta = edge_orientation(edges)
        for j in range(b - a):
            per_view.append(
                _view_templates(edges[j, 0], theta[j, 0], 0.5 * (S - 1), alphas, settings.n_points, f"{name}, viewpoint {a + j}")
            )
    full = {key: torch.cat([pv[key] for pv in per_view]) for key in per_view[0]}  # bin order vp * I + ipr
    vp_all = torch.arange(V).repeat_interleave(I)
    ipr_all = torch.arange(I).repeat(V)
    R_all = bins.decode(vp_all, ipr_all)
    reps, assign = deduplicate_bins(bins, getattr(model, "symmetries", None) if settings.deduplicate else None)
    return EdgeTemplates(
        points=full["points"][reps].contiguous(),
        normals=full["normals"][reps].contiguous(),
        valid=full["valid"][reps].contiguous(),
        box_wh=full["box_wh"][reps].contiguous(),
        center_offset=full["center_offset"][reps].contiguous(),
        extent_mm=(full["side_px"][reps] * z0 / K[0, 0]).float(),
        R=R_all[reps].float().contiguous(),
        vp=vp_all[reps].clone(),
        ipr=ipr_all[reps].clone(),
        bin_template=assign,
        model_center=centre.float(),
        settings=settings,
    )


__all__ = [
    "TEMPLATE_FORMAT_VERSION",
    "EdgeTemplates",
    "TemplateSettings",
    "build_templates",
    "canonical_bins",
    "deduplicate_bins",
    "farthest_point_sampling",
    "template_camera",
]
