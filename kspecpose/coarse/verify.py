"""``PoseVerifier``: how well a pose hypothesis explains an image crop, as one score in [0, 1].

Every hypothesis is scored the same way at its own pose, so scores of different templates, spins and
refinement stages compare directly:

- **forward** (model -> image): the rendered visible sharp edges and contours, each pixel read in the
  image's oriented distance maps (Canny edges split by orientation); a model edge counts when an image
  edge of the same orientation lies within the tolerance;
- **backward** (image -> model): the image edge pixels inside the rendered silhouette (slightly grown)
  that a model edge of the same orientation explains. This is the term that tells near-symmetric twins
  apart: a set-screw hole or a flat shows as image edges that only the right spin explains;
- **silhouette**: the rendered contour alone, read like the forward term (a pose can explain interior
  edges yet have the wrong outline).

``raw = forward^wf * backward^wb * silhouette^ws / (wf + wb + ws)``-th root (a weighted geometric mean,
in [0, 1]), times the **box term** where the box is exact (:func:`box_term`: how far the box reaches past the
rendered silhouette; 1 for a pose whose outline fills its box); ``score = sigmoid(a * (raw - b))`` (shifted and scaled to span [0, 1], :func:`calibrated`), a logistic map whose two numbers are fitted on
generated data with known poses (``scripts/calibrate_verifier.py``, a split apart from the test split) so that
``score`` estimates the probability that the pose is right up to the part's look-alike rotations (ADD-S within
10 % of the diameter). It does not know the spin that a hidden set screw leaves open: docs/accuracy.md gives its
reliability for both ADD-S and MSSD.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from kornia.core.check import KORNIA_CHECK, KORNIA_CHECK_SHAPE

from kspecpose.coarse.crop_memo import CropMemo, crop_keys
from kspecpose.coarse.templates import settings_from_dict
from kspecpose.edges import (
    binary_dilation,
    edge_orientation,
    image_edges,
    orientation_channel,
    oriented_distance_at,
    oriented_distance_maps,
    subpixel_edge_offsets,
)
from kspecpose.geometry import box_in_crop, crop_and_resize, crop_intrinsics, crop_scale, square_box
from kspecpose.geometry.camera import check_intrinsics
from kspecpose.geometry.crops import check_boxes


@dataclass(frozen=True)
class VerifySettings:
    """How hypotheses are verified.

    Args:
        crop_size: side in px of the verification crop; the crop is ``square_box(box, pad)``, so a
            60-px part spans about ``crop_size / pad`` px: small features become several px wide.
        pad: crop side as a multiple of the box's longer side.
        n_orientations: orientation channels of the edge maps.
        tolerance: edge distance scale in px of the crop: an edge counts fully within half of it, then
            linearly less, down to 0 at twice it (:func:`edge_weight`).
        grow: px by which the rendered silhouette is grown before collecting image edges for the
            backward term (edges on the true contour fall just outside a slightly small render).
        weight_forward, weight_backward, weight_silhouette: exponents of the weighted geometric mean.
        canny_low, canny_high, canny_sigma: kornia Canny settings of the image edges.
        color_edges: Canny on the crop's colour gradient instead of its grey level
            (:func:`~kspecpose.edges.color.color_canny`: an outline that differs from its background in hue only).
        min_brightness: a crop whose 99th-percentile grey level is below this is brightened to it before Canny
            (:func:`~kspecpose.edges.exposure_gain`): an underexposed photo gives the edges of a well-exposed one. 0: off.
        blur_reference: a crop whose edges are blurrier than a sharp image's of this blur (px of the image) has its gradients
            raised to a sharp edge's peak before Canny (:func:`~kspecpose.edges.blur.blur_gain`): a soft photo keeps the
            inner edges a sharp render shows. 0: off.
        deblur_nsr: with ``blur_reference``, a crop whose blur is round (a defocus, not a motion) is deconvolved by the blur
            beyond the reference instead (:func:`~kspecpose.edges.blur.deblur_round`, a Wiener filter of this
            noise-to-signal ratio): nearby edges that a wide blur merges part again. 0: the gain only.
        calibration: ``(a, b)`` of ``score = sigmoid(a * (raw - b))``; the default was fitted by
            ``python scripts/calibrate_verifier.py DATA --split calib`` on 106 poses of a generated split (seed 2000).
        box_tolerance: how far an exact box (ground truth, ``exact=True`` in :meth:`PoseVerifier.view`) may reach
            past the hypothesis's rendered silhouette, as a fraction of the box's longer side ``L``: ``raw`` is
            multiplied by ``exp(-reach / (box_tolerance * L))``, ``reach`` in px summed over the four sides beyond a
            1-px slack (:func:`box_term`). The box holds
            what the edges may not show (a lit side as bright as the background behind it): a pose farther away or
            turned, that fits the edges it can see, falls short of it. One-sided, so occlusion and truncation (a
            box smaller than the whole silhouette) cost nothing. 0: no box term.
        found_box_tolerance: the same for boxes that are not exact (a detector's); 0: no box term.
        working_range: ``(z_min, z_max)`` in mm, the depths at which the camera can see the parts (the working
            distance of the cell), or ``None``. A pose whose depth lies outside verifies 0 (``raw`` and ``score``):
            the box of a small part far away is filled as well by a larger part farther still, and nothing in the
            crop tells the two apart (docs/accuracy.md, "A working range").

    Convention:
        ``working_range`` bounds ``t[:, 2]``, the depth of the model's origin in the camera frame (OpenCV, mm).
    """

    crop_size: int = 160
    pad: float = 1.3
    n_orientations: int = 8
    tolerance: float = 1.5
    grow: int = 2
    weight_forward: float = 1.0
    weight_backward: float = 1.0
    weight_silhouette: float = 1.0
    canny_low: float = 0.1
    canny_high: float = 0.2
    canny_sigma: float = 1.0
    color_edges: bool = False
    min_brightness: float = 0.7
    blur_reference: float = 0.5
    deblur_nsr: float = 0.0
    calibration: tuple[float, float] = (4.34, 0.456)
    box_tolerance: float = 0.2
    found_box_tolerance: float = 0.0
    working_range: tuple[float, float] | None = None

    def __post_init__(self) -> None:
        KORNIA_CHECK(int(self.crop_size) >= 16, f"VerifySettings.crop_size must be >= 16 px, got {self.crop_size}")
        KORNIA_CHECK(float(self.pad) >= 1.0, f"VerifySettings.pad must be >= 1, got {self.pad}")
        KORNIA_CHECK(float(self.tolerance) > 0, f"VerifySettings.tolerance must be > 0, got {self.tolerance}")
        KORNIA_CHECK(float(self.blur_reference) >= 0, f"VerifySettings.blur_reference must be >= 0 px (0: off), got {self.blur_reference}")
        KORNIA_CHECK(float(self.deblur_nsr) >= 0, f"VerifySettings.deblur_nsr must be >= 0 (0: off), got {self.deblur_nsr}")
        w = (self.weight_forward, self.weight_backward, self.weight_silhouette)
        KORNIA_CHECK(min(w) >= 0 and sum(w) > 0, f"VerifySettings: weights must be >= 0 and not all 0, got {w}")
        KORNIA_CHECK(
            float(self.box_tolerance) >= 0 and float(self.found_box_tolerance) >= 0,
            f"VerifySettings.box_tolerance and found_box_tolerance must be >= 0 (0: off), got {self.box_tolerance}, {self.found_box_tolerance}",
        )
        KORNIA_CHECK(len(self.calibration) == 2, f"VerifySettings.calibration must be (a, b), got {self.calibration}")
        if self.working_range is not None:
            r = tuple(self.working_range)
            KORNIA_CHECK(
                len(r) == 2 and all(isinstance(z, (int, float)) and math.isfinite(z) for z in r) and 0 < r[0] < r[1],
                f"VerifySettings.working_range must be (z_min, z_max) in mm with 0 < z_min < z_max, or None; got {self.working_range}",
            )
            object.__setattr__(self, "working_range", (float(r[0]), float(r[1])))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "VerifySettings":
        return settings_from_dict(cls, d)


@dataclass
class VerifyView:
    """The image side of verification for B boxes, computed once and shared by all their hypotheses.

    Attributes:
        K_crop: (B, 3, 3) intrinsics of the verification crops.
        edges: (B, 1, S, S) binary image edges; theta: (B, 1, S, S) their normal angles.
        dist: (B, O, S, S) oriented distance maps of the image edges, px.
        valid: (B, 1, S, S) bool, where the crop lies inside its source image.
        crop_box: (B, 4) the crops in the image.
        box_crop: (B, 4) the boxes in crop pixels (continuous, pixel centres at integers).
        box_tolerance: (B,) the box term's tolerance of each box (:class:`VerifySettings`), 0 where it has none.
    """

    K_crop: torch.Tensor
    edges: torch.Tensor
    theta: torch.Tensor
    dist: torch.Tensor
    valid: torch.Tensor
    crop_box: torch.Tensor
    box_crop: torch.Tensor
    box_tolerance: torch.Tensor

    def __len__(self) -> int:
        return int(self.K_crop.shape[0])


@dataclass
class Verification:
    """Scores of N hypotheses, all (N,) in [0, 1], higher is better.

    Attributes:
        score: the calibrated score (an estimate of the probability that the pose is right).
        raw: the weighted geometric mean of the three terms.
        forward, backward, silhouette: the terms (see the module docstring).
    """

    score: torch.Tensor
    raw: torch.Tensor
    forward: torch.Tensor
    backward: torch.Tensor
    silhouette: torch.Tensor

    def select(self, rows: torch.Tensor) -> "Verification":
        """The entries of some hypotheses."""
        return Verification(*(getattr(self, f.name)[rows] for f in dataclasses.fields(self)))

    @staticmethod
    def where(condition: torch.Tensor, a: "Verification", b: "Verification") -> "Verification":
        """Per hypothesis, ``a``'s entries where ``condition`` (N,) holds, else ``b``'s."""
        return Verification(*(torch.where(condition.to(getattr(a, f.name).device), getattr(a, f.name), getattr(b, f.name))
                              for f in dataclasses.fields(Verification)))

    @staticmethod
    def cat(parts: list["Verification"]) -> "Verification":
        """Several verifications' hypotheses in one, in order."""
        return Verification(*(torch.cat([getattr(p, f.name) for p in parts]) for f in dataclasses.fields(Verification)))


def keep_better(
    start: Verification, refined: Verification, R_start: torch.Tensor, t_start: torch.Tensor, R: torch.Tensor, t: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The refiners' guard: a refined pose is kept only where it verifies better than its start.

    A tie keeps the start: it means the two poses draw the same edges at the verification's resolution (a small
    part moved in depth), which is no evidence for the move, and on the calib split such moves were more often
    worse than better (docs/accuracy.md, "How much a verification gain says": 17 against 6 of 32 ties).

    Args:
        start, refined: the verification of the N starts and of the N refined poses.
        R_start, R: (N, 3, 3); t_start, t: (N, 3).

    Returns:
        R: (N, 3, 3), t: (N, 3) the kept poses; worse: (N,) bool, True where the start was kept.

    Example:
        >>> v = lambda x: Verification(*(torch.tensor(x),) * 5)
        >>> R, t, worse = keep_better(v([0.5, 0.5, 0.5]), v([0.4, 0.6, 0.5]), torch.zeros(3, 3, 3), torch.zeros(3, 3),
        ...                           torch.ones(3, 3, 3), torch.ones(3, 3))
        >>> worse.tolist(), t[:, 0].tolist()
        ([True, False, True], [0.0, 1.0, 0.0])
    """
    worse = (refined.raw <= start.raw).to(R.device)
    return torch.where(worse[:, None, None], R_start, R), torch.where(worse[:, None], t_start, t), worse


def edge_weight(d: torch.Tensor, tolerance: float) -> torch.Tensor:
    """Soft count of an edge ``d`` px away: 1 within ``tolerance / 2``, 0 beyond ``2 * tolerance``.

    Example:
        >>> [round(x, 3) for x in edge_weight(torch.tensor([0.0, 1.5, 3.0, 9.0]), 1.5).tolist()]
        [1.0, 0.667, 0.0, 0.0]
    """
    lo, hi = 0.5 * tolerance, 2.0 * tolerance
    return ((hi - d) / (hi - lo)).clamp(0.0, 1.0)


def _read_oriented(dist: torch.Tensor, index: torch.Tensor, theta: torch.Tensor, where: torch.Tensor) -> torch.Tensor:
    # The (B, O, S, S) distance maps of the boxes read for each of N hypotheses (box ``index``) at its ``where``
    # pixels, in the channel of the pixel's own orientation (``theta`` (N, 1, S, S)): (N, S, S), 0 elsewhere. Only
    # those pixels are gathered: a copy of the maps per hypothesis was a third of the verification's time.
    n, v, u = where.nonzero(as_tuple=True)
    out = torch.zeros(where.shape, dtype=dist.dtype, device=dist.device)
    out[n, v, u] = dist[index[n], orientation_channel(theta[n, 0, v, u], dist.shape[1]), v, u]
    return out


def _masked_mean(w: torch.Tensor, where: torch.Tensor, min_count: int) -> torch.Tensor:
    n = where.flatten(1).sum(1)
    s = (w * where).flatten(1).sum(1)
    # No pixels to count (an empty render, a crop of zeros): nothing is explained, the term is 0.
    return torch.where(n >= min_count, s / n.clamp(min=1), torch.zeros_like(s))


class PoseVerifier:
    """Score pose hypotheses against image edges, batched over boxes and hypotheses.

    Args:
        models: ``obj_id -> ObjectModel``.
        settings: :class:`VerifySettings` or a dict of its fields.
        render_backend: ``'torch'`` or ``'gl'`` for the renders of the hypotheses.
        renderer: an existing renderer of ``crop_size`` (default: one made on first use).

    Convention:
        Poses object-to-camera in the camera of the image ``K`` (BOP), mm; boxes ``(x1, y1, x2, y2)``.

    Example:
        >>> import trimesh
        >>> from kspecpose.objects import ObjectModel
        >>> from kspecpose.render import Renderer
        >>> cube = ObjectModel.from_trimesh(trimesh.creation.box((20., 20., 30.)), obj_id=1)
        >>> K = torch.tensor([[500., 0., 63.5], [0., 500., 63.5], [0., 0., 1.]])
        >>> R = torch.tensor([[[0.8, 0., 0.6], [0., 1., 0.], [-0.6, 0., 0.8]]]); t = torch.tensor([[0., 0., 300.]])
        >>> img = Renderer(128, 128, backend="torch").render([cube], [1], R, t, K).mask.float().expand(1, 3, -1, -1)
        >>> v = PoseVerifier({1: cube}, VerifySettings(crop_size=64))
        >>> view = v.view(img, K[None], torch.tensor([[30., 30., 98., 98.]]))
        >>> good = v(view, torch.tensor([0]), torch.tensor([1]), R, t).raw
        >>> bad = v(view, torch.tensor([0]), torch.tensor([1]), torch.eye(3)[None], t + 8.0).raw
        >>> bool(good > 0.8), bool(bad < good)
        (True, True)
    """

    def __init__(
        self,
        models: Mapping[int, Any],
        settings: VerifySettings | Mapping[str, Any] | None = None,
        render_backend: str = "torch",
        renderer: Any | None = None,
    ) -> None:
        from kspecpose.refine.refiner import LazyRenderer, model_lookup

        self.models = model_lookup(models)
        if isinstance(settings, Mapping):
            settings = VerifySettings.from_dict(settings)
        self.settings = settings or VerifySettings()
        S = int(self.settings.crop_size)
        self.renderer = LazyRenderer(S, S, render_backend, 1.0, 40.0, renderer)

    def view(
        self, image: torch.Tensor, K: torch.Tensor, box: torch.Tensor, exact: bool = False, memo: CropMemo | None = None
    ) -> VerifyView:
        """Image edges and their distance maps in the verification crop of each box.

        Args:
            image: (B, 3, H, W) RGB (or (B, 1, H, W) grey) in [0, 1], one per box.
            K: (B, 3, 3) intrinsics of the images.
            box: (B, 4) object boxes in image pixels.
            exact: the boxes are the parts' exact visible boxes (ground truth): their box term uses
                ``box_tolerance``, else ``found_box_tolerance``.
            memo: an active :class:`~kspecpose.coarse.crop_memo.CropMemo` reads back the edges of crops it has seen
                (the cascade's, for one call); ``None``: computed.
        """
        KORNIA_CHECK_SHAPE(image, ["B", "C", "H", "W"])
        check_boxes(box)
        B = box.shape[0]
        KORNIA_CHECK(image.shape[0] == B, f"PoseVerifier.view: {image.shape[0]} images for {B} boxes")
        check_intrinsics(K, B)
        st = self.settings
        S = int(st.crop_size)
        box = box.to(image.dtype)
        crop_box = square_box(box, st.pad)
        crop = crop_and_resize(image, crop_box, S)
        valid = crop_and_resize(torch.ones_like(image[:, :1]), crop_box, S) > 0.5
        scale = crop_scale(crop_box, S)

        def image_side(r: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
            c = crop[r]
            edges = image_edges(c, st.canny_low, st.canny_high, st.canny_sigma, color=bool(st.color_edges),
                                min_brightness=float(st.min_brightness), blur_reference=float(st.blur_reference),
                                deblur_nsr=float(st.deblur_nsr), scale=scale[r])
            # Canny fires on the step into the zero padding of a crop that leaves the image: drop those edges.
            edges = edges * ~binary_dilation(~valid[r], 2)
            theta = edge_orientation(edges, where=edges > 0.5)
            offsets = subpixel_edge_offsets(c, edges, st.canny_sigma, bool(st.color_edges))
            return edges, theta, oriented_distance_maps(edges, theta, st.n_orientations, offsets=offsets)

        # The crop's pixels and where it lies in its image (the valid mask, the blur gain's scale) decide the edges.
        edges, theta, dist = (memo or CropMemo()).rows(("verify", id(self), st, S), crop, image_side, crop_keys(image, crop_box))
        box_crop = box_in_crop(box, crop_box, S)
        tol = float(st.box_tolerance if exact else st.found_box_tolerance)
        return VerifyView(crop_intrinsics(K.to(crop_box), crop_box, S), edges, theta, dist, valid, crop_box, box_crop,
                          torch.full((B,), tol, dtype=box.dtype, device=box.device))

    @torch.no_grad()
    def __call__(self, view: VerifyView, index: torch.Tensor, obj_ids: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> Verification:
        """Scores of N hypotheses.

        Args:
            view: the :meth:`view` of B boxes.
            index: (N,) long, the box of each hypothesis.
            obj_ids: (N,) long.
            R: (N, 3, 3), t: (N, 3) hypotheses, object-to-camera in the image's camera, mm.
        """
        KORNIA_CHECK_SHAPE(R, ["N", "3", "3"])
        KORNIA_CHECK_SHAPE(t, ["N", "3"])
        N = R.shape[0]
        index = torch.as_tensor(index, dtype=torch.long, device=R.device).reshape(-1)
        obj_ids = torch.as_tensor(obj_ids, dtype=torch.long).reshape(-1)
        KORNIA_CHECK(index.numel() == N and obj_ids.numel() == N, f"PoseVerifier: {N} poses need {N} box indices and ids")
        KORNIA_CHECK(bool(((index >= 0) & (index < len(view))).all()), f"PoseVerifier: box index out of range 0..{len(view) - 1}")
        st = self.settings
        empty = torch.zeros(N, device=R.device)
        finite = torch.isfinite(R).flatten(1).all(1) & torch.isfinite(t).all(1) & (t[:, 2] > 1e-3)
        if not bool(finite.any()):
            return Verification(empty, empty, empty, empty, empty)
        R_ok = torch.where(finite[:, None, None], R, torch.eye(3, device=R.device, dtype=R.dtype).expand(N, 3, 3))
        t_ok = torch.where(finite[:, None], t, torch.tensor([0.0, 0.0, 1e6], device=t.device, dtype=t.dtype))
        r = self.renderer.render(self.models, obj_ids, R_ok.float(), t_ok.float(), view.K_crop[index].float(), edges=True)
        m_edges = r.edges > 0.5
        inner = r.mask.bool()
        contour = inner & binary_dilation(~inner, 1)
        # The contour term reads the edges' orientation at the mask's outline, about half of which lies a pixel off
        # the rendered lines, where the structure tensor of the lines still holds their direction.
        m_theta = edge_orientation(m_edges.float(), where=m_edges | contour)
        valid = view.valid[index, 0]
        tol = float(st.tolerance)
        min_count = 4
        # Forward: model edge pixels explained by image edges of their orientation (inside the image only).
        fwd_where = m_edges[:, 0] & valid
        w = edge_weight(_read_oriented(view.dist, index, m_theta, fwd_where), tol)
        forward = _masked_mean(w, fwd_where, min_count)
        sil_where = contour[:, 0] & valid
        silhouette = _masked_mean(edge_weight(_read_oriented(view.dist, index, m_theta, sil_where), tol), sil_where, min_count)
        # Backward: image edge pixels inside the grown silhouette explained by model edges of their orientation.
        g = int(st.grow)
        grown = binary_dilation(inner, g)
        img_edges = view.edges[index, 0] > 0.5
        bwd_where = img_edges & grown[:, 0]
        # Only distances below 2 * tolerance count, so the model edges are searched that far around each image
        # edge pixel instead of distance-transformed whole (the same numbers, a tenth of the time).
        m_dist = oriented_distance_at(m_edges.float(), m_theta, bwd_where[:, None], view.theta[index], st.n_orientations, 2.0 * tol)
        backward = _masked_mean(edge_weight(m_dist[:, 0], tol), bwd_where, min_count)
        wf, wb, ws = float(st.weight_forward), float(st.weight_backward), float(st.weight_silhouette)
        eps = 1e-6
        log_raw = (wf * forward.clamp_min(eps).log() + wb * backward.clamp_min(eps).log() + ws * silhouette.clamp_min(eps).log()) / (wf + wb + ws)
        # The terms stay as measured; only the verdict knows the working range.
        ok = finite
        if st.working_range is not None:
            ok = finite & (t[:, 2] >= st.working_range[0]) & (t[:, 2] <= st.working_range[1])
        raw = torch.where(ok, log_raw.exp() * box_term(inner[:, 0], view.box_crop[index], view.box_tolerance[index]), empty)
        score = torch.where(ok, calibrated(raw, st.calibration), empty)
        return Verification(score, raw, forward * finite, backward * finite, silhouette * finite)


def box_term(mask: torch.Tensor, box: torch.Tensor, tolerance: torch.Tensor, slack: float = 1.0) -> torch.Tensor:
    """How well rendered silhouettes fill their boxes: ``exp(-reach / (tolerance * L))`` in (0, 1].

    ``reach`` is the sum over the four sides of how far the box reaches past the silhouette's extent, beyond
    ``slack`` px; ``L`` the box's longer side. A silhouette larger than its box costs nothing.

    Args:
        mask: (N, S, S) bool rendered silhouettes.
        box: (N, 4) ``(x1, y1, x2, y2)`` in the mask's pixels (continuous, pixel centres at integers).
        tolerance: (N,) fraction of ``L``; 0 gives 1 (no term).

    Example:
        >>> m = torch.zeros(1, 32, 32, dtype=torch.bool); m[0, 8:24, 8:20] = True   # extent [7.5, 23.5] x [7.5, 19.5]
        >>> box = torch.tensor([[7.5, 7.5, 23.5, 23.5]])                              # 4 px wider on the right
        >>> round(float(box_term(m, box, torch.tensor([0.1]))), 3)                   # exp(-(4 - 1) / (0.1 * 16))
        0.153
        >>> float(box_term(m, torch.tensor([[9.5, 9.5, 17.5, 19.5]]), torch.tensor([0.1])))
        1.0
    """
    N, H, W = mask.shape
    rows, cols = mask.any(2), mask.any(1)
    iv = torch.arange(H, device=mask.device, dtype=box.dtype)
    iu = torch.arange(W, device=mask.device, dtype=box.dtype)
    big = float(max(H, W)) * 4.0
    u0 = torch.where(cols, iu, big).amin(1) - 0.5
    u1 = torch.where(cols, iu, -big).amax(1) + 0.5
    v0 = torch.where(rows, iv, big).amin(1) - 0.5
    v1 = torch.where(rows, iv, -big).amax(1) + 0.5
    reach = torch.stack([u0 - box[:, 0], v0 - box[:, 1], box[:, 2] - u1, box[:, 3] - v1], 1)
    reach = (reach - slack).clamp_min(0).sum(1)
    L = (box[:, 2:] - box[:, :2]).amax(1).clamp_min(1.0)
    on = tolerance > 0
    out = torch.exp(-reach / (tolerance.clamp_min(1e-12) * L))
    # An empty silhouette has no extent: its terms are 0 already, and the box term must not be NaN.
    return torch.where(on & mask.flatten(1).any(1), out, torch.ones_like(out))


def calibrated(raw: torch.Tensor, calibration: tuple[float, float]) -> torch.Tensor:
    """The score of raw verifications: ``sigmoid(a * (raw - b))``, shifted and scaled so that a pose that explains
    nothing (``raw = 0``) scores 0 and ``raw = 1`` scores 1.

    Example:
        >>> [round(x, 3) for x in calibrated(torch.tensor([0.0, 0.456, 1.0]), (4.34, 0.456)).tolist()]
        [0.0, 0.478, 1.0]
    """
    a, b = float(calibration[0]), float(calibration[1])
    lo, hi = torch.sigmoid(torch.tensor(-a * b)), torch.sigmoid(torch.tensor(a * (1.0 - b)))
    return ((torch.sigmoid(a * (raw - b)) - lo) / (hi - lo)).clamp(0.0, 1.0)


def calibrate(raw: torch.Tensor, correct: torch.Tensor, steps: int = 500) -> tuple[float, float]:
    """Fit ``(a, b)`` of ``sigmoid(a * (raw - b))`` to binary outcomes by logistic regression (Newton-free, Adam).

    Args:
        raw: (N,) raw verification scores; correct: (N,) bool, whether each pose was right.

    Returns:
        ``(a, b)``.

    Example:
        >>> raw = torch.linspace(0, 1, 200); ok = raw > 0.5
        >>> a, b = calibrate(raw, ok)
        >>> a > 5, abs(b - 0.5) < 0.05
        (True, True)
    """
    KORNIA_CHECK(raw.numel() == correct.numel() and raw.numel() >= 2, "calibrate: raw and correct need the same N >= 2")
    x = raw.detach().double().reshape(-1)
    y = correct.detach().double().reshape(-1)
    a = torch.tensor(5.0, dtype=torch.float64, requires_grad=True)
    b = torch.tensor(float(x.mean()), dtype=torch.float64, requires_grad=True)
    opt = torch.optim.Adam([a, b], lr=0.05)
    for _ in range(int(steps)):
        opt.zero_grad()
        # A weak prior on a keeps a separable set from driving the slope to infinity.
        loss = F.binary_cross_entropy_with_logits(a * (x - b), y) + 1e-4 * a.square()
        loss.backward()
        opt.step()
    return float(a.detach()), float(b.detach())


__all__ = ["PoseVerifier", "Verification", "VerifySettings", "VerifyView", "box_term", "calibrate", "calibrated", "edge_weight", "keep_better"]
