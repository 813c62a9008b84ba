"""Where the refiner's training starts come from: the paper's noise, a stage's measured errors, small nudges.

A refiner trained only from the paper's noisy-init protocol (17 deg, 10 mm, 80 mm standard deviations) has
never seen a start that is already within a millimetre, and it learns to move every pose by about the
protocol's size; in the cascade it then makes close poses worse. :class:`InitMixture` draws each
training start from a mixture of that noise, the errors measured on the stage before the refiner
(:class:`PoseErrorSamples`, e.g. the template path's), and small perturbations, so that it also learns
to leave a good pose alone.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from kornia.core.check import KORNIA_CHECK, KORNIA_CHECK_SHAPE
from kornia.geometry.conversions import axis_angle_to_rotation_matrix, rotation_matrix_to_axis_angle

INIT_KINDS = ("paper", "measured", "small")


@dataclass(frozen=True)
class PoseErrorSamples:
    """Measured pose errors of a stage, in a form that transfers to other poses and distances.

    Attributes:
        rotvec: (N, 3) axis-angle of ``R_est @ R_ref^T`` (camera frame, radians).
        t_rel: (N, 3) ``(t_est - t_ref) / z_ref``: the translation error in units of the depth.
        source: what was measured (e.g. ``'template cascade, calib split'``).

    Convention:
        ``R_ref, t_ref`` is the GT pose, or its exact-symmetry equivalent nearest to the estimate (so a
        symmetric part's equivalent answer counts as no error); ``R_init = R_err @ R_gt`` is the same
        camera-frame convention as :func:`~kspecpose.data.samples.perturb_pose`.

    Example:
        >>> R = torch.eye(3)[None].expand(4, 3, 3); t = torch.tensor([[0., 0., 500.]]).expand(4, 3)
        >>> e = PoseErrorSamples.measure(R, t + torch.tensor([1., 0., 5.]), R, t, source="test")
        >>> R0, t0 = e.sample(R[:1], torch.tensor([[0., 0., 250.]]), np.random.default_rng(0))
        >>> [round(float(v), 3) for v in t0[0]]
        [0.5, 0.0, 252.5]
    """

    rotvec: torch.Tensor
    t_rel: torch.Tensor
    source: str = ""

    def __post_init__(self) -> None:
        KORNIA_CHECK_SHAPE(self.rotvec, ["N", "3"])
        KORNIA_CHECK_SHAPE(self.t_rel, ["N", "3"])
        KORNIA_CHECK(self.rotvec.shape[0] == self.t_rel.shape[0] >= 1, "PoseErrorSamples: rotvec and t_rel need the same N >= 1")
        KORNIA_CHECK(
            bool(torch.isfinite(self.rotvec).all() and torch.isfinite(self.t_rel).all()), "PoseErrorSamples: non-finite errors"
        )

    def __len__(self) -> int:
        return int(self.rotvec.shape[0])

    @staticmethod
    def measure(R_est: torch.Tensor, t_est: torch.Tensor, R_ref: torch.Tensor, t_ref: torch.Tensor, source: str = "") -> "PoseErrorSamples":
        """The errors of estimates against their references.

        Args:
            R_est, R_ref: (N, 3, 3); t_est, t_ref: (N, 3) mm (``t_ref[:, 2] > 0``).
        """
        KORNIA_CHECK_SHAPE(R_est, ["N", "3", "3"])
        KORNIA_CHECK_SHAPE(t_est, ["N", "3"])
        KORNIA_CHECK(bool((t_ref[:, 2] > 0).all()), "PoseErrorSamples.measure: reference depths must be > 0")
        rotvec = rotation_matrix_to_axis_angle((R_est.double() @ R_ref.double().mT).float().contiguous())
        t_rel = (t_est.double() - t_ref.double()) / t_ref[:, 2:].double()
        return PoseErrorSamples(rotvec.float(), t_rel.float(), source)

    def sample(self, R: torch.Tensor, t: torch.Tensor, rng: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """Starts around GT poses with errors drawn (uniformly, with replacement) from the measured ones.

        Args:
            R: (B, 3, 3); t: (B, 3) mm.
            rng: numpy generator.

        Returns:
            R_init: (B, 3, 3), t_init: (B, 3).
        """
        idx = torch.from_numpy(rng.integers(0, len(self), size=R.shape[0]))
        dR = axis_angle_to_rotation_matrix(self.rotvec[idx].to(R)).to(R.device)
        t0 = t + self.t_rel[idx].to(t) * t[:, 2:]
        return dR @ R, t0

    def save(self, path: str | Path) -> Path:
        """Write JSON atomically (``{source, rotvec, t_rel}``)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        data = {"source": self.source, "rotvec": self.rotvec.tolist(), "t_rel": self.t_rel.tolist()}
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            json.dump(data, f)
        os.replace(tmp, path)
        return path

    @staticmethod
    def load(path: str | Path) -> "PoseErrorSamples":
        """Read what :meth:`save` wrote; a missing or malformed file is an error naming it."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"pose error samples {path}: no such file (write one with scripts/measure_init_errors.py)")
        try:
            data = json.loads(path.read_text())
            return PoseErrorSamples(
                torch.tensor(data["rotvec"], dtype=torch.float32).reshape(-1, 3),
                torch.tensor(data["t_rel"], dtype=torch.float32).reshape(-1, 3),
                str(data.get("source", "")),
            )
        except Exception as e:  # noqa: BLE001 - malformed JSON, shapes or values: all name the file
            raise ValueError(f"pose error samples {path}: expected JSON with 'rotvec' and 't_rel' lists of 3-vectors ({e})") from e


@dataclass(frozen=True)
class InitMixture:
    """Weights of the kinds of training start, and the size of the small ones.

    Attributes:
        paper: weight of the paper's noisy-init protocol (:func:`~kspecpose.data.samples.perturb_pose`
            with the dataset's sigmas).
        measured: weight of starts drawn from a stage's measured errors (needs :class:`PoseErrorSamples`).
        small: weight of small perturbations (``small_rot_sigma`` rad, ``small_xy_sigma`` and
            ``small_z_sigma`` mm), so that a pose that is already close is seen to stay close.

    Example:
        >>> InitMixture().kinds(), InitMixture(paper=0.5, small=0.5).kinds()
        (('paper',), ('paper', 'small'))
    """

    paper: float = 1.0
    measured: float = 0.0
    small: float = 0.0
    small_rot_sigma: float = 0.02
    small_xy_sigma: float = 1.0
    small_z_sigma: float = 5.0

    def __post_init__(self) -> None:
        w = (self.paper, self.measured, self.small)
        KORNIA_CHECK(min(w) >= 0 and sum(w) > 0, f"InitMixture: weights must be >= 0 with a positive sum, got {w}")
        KORNIA_CHECK(
            min(self.small_rot_sigma, self.small_xy_sigma, self.small_z_sigma) >= 0, "InitMixture: small sigmas must be >= 0"
        )

    def kinds(self) -> tuple[str, ...]:
        """The kinds with a positive weight, in :data:`INIT_KINDS` order."""
        return tuple(k for k in INIT_KINDS if getattr(self, k) > 0)

    def probabilities(self) -> np.ndarray:
        w = np.array([getattr(self, k) for k in INIT_KINDS], dtype=np.float64)
        return w / w.sum()


def shipped_init_errors(name: str) -> Path:
    """The path of a measurement shipped with the package (``kspecpose/data/init_errors/<name>.json``)."""
    return Path(__file__).with_name("init_errors") / f"{name}.json"


def load_init_errors(spec: str | Path) -> PoseErrorSamples:
    """:class:`PoseErrorSamples` from a JSON path, or a shipped measurement's name (``'template'``)."""
    shipped = shipped_init_errors(str(spec))
    if not str(spec).endswith(".json") and shipped.is_file():
        return PoseErrorSamples.load(shipped)
    return PoseErrorSamples.load(spec)


__all__ = ["INIT_KINDS", "InitMixture", "PoseErrorSamples", "load_init_errors", "shipped_init_errors"]
