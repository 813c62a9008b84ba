"""What :class:`~kspecpose.pipeline.PoseEstimator` returns: one pose per found part, and the identity of a box."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import torch


@dataclass
class PoseEstimate:
    """One object's pose in one image.

    Attributes:
        obj_id: BOP object id.
        R: (3, 3) object-to-camera rotation; t: (3,) translation in mm (BOP ``cam_R_m2c`` / ``cam_t_m2c``).
        score: verification score in [0, 1] of the final pose (:class:`~kspecpose.coarse.PoseVerifier`: image
            edges explained by the model and the model by the image, calibrated as an estimate of the
            probability that the pose is right up to the part's look-alike rotations, ADD-S < 10 % of the
            diameter); reject poses below a threshold before grasping (docs/accuracy.md: its reliability).
        detection_score: the detector's score (1.0 for given boxes, unless scores were given).
        box: (4,) the detection box ``(x1, y1, x2, y2)`` in image pixels (pixel centres at integers).
        R_iters: (N + 1, 3, 3) rotation after each stage step: index 0 the rough pose, then one per
            refiner iteration (and the edge-alignment post-step, if any); t_iters: (N + 1, 3) likewise.
        time_s: wall time of the cascade for this image, divided among its detections.
        runner_up_id, runner_up_score: where the identity was verified (a class-agnostic detector's boxes, or a
            label the detector was unsure of, ``cascade.label_trust``), the object that verified second best in
            this box and its verification score (the winner's is the identity's margin over it); ``None`` otherwise
            or with a single candidate.
        label_prob: where the boxes came with label probabilities (a detector's identity head or the box classifier,
            ``Detections.label_scores``), their probability of ``obj_id`` among the known objects, whether the
            label was taken or verified: near 0.5 for two parts the image cannot tell apart (docs/accuracy.md: the
            pulley pair); ``None`` for given boxes and class-agnostic detectors.
        visible_fraction: the share of this pose's silhouette in front of the image's other poses
            (:mod:`kspecpose.occlusion`; 1.0 alone in the image); poses below the estimator's ``hidden_below`` are
            not returned. ``None`` where the check is off.
    """

    obj_id: int
    R: torch.Tensor
    t: torch.Tensor
    score: float
    box: torch.Tensor
    R_iters: torch.Tensor = field(default_factory=lambda: torch.zeros(0, 3, 3))
    t_iters: torch.Tensor = field(default_factory=lambda: torch.zeros(0, 3))
    time_s: float = 0.0
    detection_score: float = 1.0
    runner_up_id: int | None = None
    runner_up_score: float | None = None
    label_prob: float | None = None
    visible_fraction: float | None = None

    def to_json(self) -> dict[str, Any]:
        """Plain values for JSON output (BOP-style keys, mm)."""
        out = {
            "obj_id": int(self.obj_id),
            "score": float(self.score),
            "detection_score": float(self.detection_score),
            "cam_R_m2c": [float(v) for v in self.R.reshape(-1).tolist()],
            "cam_t_m2c": [float(v) for v in self.t.reshape(-1).tolist()],
            "box_xyxy": [float(v) for v in self.box.reshape(-1).tolist()],
        }
        if self.runner_up_id is not None:
            out.update(runner_up_id=int(self.runner_up_id), runner_up_score=float(self.runner_up_score or 0.0))
        if self.label_prob is not None:
            out["label_prob"] = float(self.label_prob)
        if self.visible_fraction is not None:
            out["visible_fraction"] = float(self.visible_fraction)
        return out


@dataclass
class Identity:
    """Which object each of N class-agnostic boxes holds, by template verification.

    Attributes:
        obj_ids: (N,) long, the object whose verified pose scored best; scores: (N,) its verification score (1.0 for
            a detector label that was trusted without verification, where ``result`` is ``None``).
        runner_up_ids: (N,) long, the second best (-1 with one known object); runner_up_scores: (N,) (0 then).
        result: the :class:`~kspecpose.coarse.CascadeResult` of the winners (poses, verification, per-stage poses);
            ``None`` where only the detector's unsure boxes were verified (a learned rough stage then poses them).
        runner_up_result: the :class:`~kspecpose.coarse.CascadeResult` of the runner-ups (rows of boxes without one
            repeat the winner's); kept where the image's counts may rename a box (:mod:`kspecpose.known_counts`),
            ``None`` otherwise.
    """

    obj_ids: torch.Tensor
    scores: torch.Tensor
    runner_up_ids: torch.Tensor
    runner_up_scores: torch.Tensor
    result: Any
    runner_up_result: Any = None


def known_label_probs(label_scores: torch.Tensor, obj_ids: Sequence[int]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A detector's label probabilities restricted to the known objects, renormalised over them.

    Args:
        label_scores: (N, C) probabilities, column ``k`` for obj_id ``k + 1`` (``Detections.label_scores``).
        obj_ids: the M known obj_ids, sorted; an id without a column gets probability 0.

    Returns:
        probs: (N, M) over ``obj_ids``; labels: (N,) the most probable known obj_id; has_known: (N,) bool, the box
        gives some known object a probability above 0 (otherwise its row of ``probs`` is 0).

    Example:
        >>> probs, labels, ok = known_label_probs(torch.tensor([[0.2, 0.6, 0.2]]), [1, 3])
        >>> labels.tolist(), [round(v, 2) for v in probs[0].tolist()], ok.tolist()
        ([1], [0.5, 0.5], [True])
    """
    N, C = label_scores.shape
    probs = label_scores.new_zeros(N, len(obj_ids), dtype=torch.float32)
    for j, i in enumerate(obj_ids):
        if 1 <= int(i) <= C:
            probs[:, j] = label_scores[:, int(i) - 1].float()
    mass = probs.sum(1, keepdim=True)
    labels = torch.as_tensor(list(obj_ids), dtype=torch.long, device=probs.device)[probs.argmax(1)]
    return probs / mass.clamp(min=1e-12), labels, mass[:, 0] > 0
