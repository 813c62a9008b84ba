"""Where a learned cascade's poses are lost: each stage measured on the same images, in a few lines a user can read.

The main job trains the learned stages for minutes on a CPU, and its Table I reads 0. A zero alone says nothing about
which stage failed, so :func:`diagnose_cascade` sets the evaluations it ran side by side: what the detector found,
what the rough net gets from exact boxes, what each refiner iteration does to the rough poses, and what the
training-free cascade gets from the same boxes with no training at all.

An instance counts as matched where an estimate of its object lies within half a diameter of it (bop_toolkit's
matching); an estimate farther off is a false positive. So the detector's share is read from how many poses the
cascade returned, and the matched share says how many of them were near any instance.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

from kspecpose.evaluation.report import EvaluationReport, pooled

# The mean angle between a rotation drawn uniformly and the truth is pi/2 + 2/pi rad: a rough net that has learnt
# nothing of the rotation scores about this.
RANDOM_ROTATION_DEG = math.degrees(math.pi / 2 + 2 / math.pi)


@dataclass
class CascadeDiagnosis:
    """The learned cascade's losses stage by stage. Percentages are 0..100 over every instance (not means of parts).

    Attributes:
        instances: GT instances scored.
        found: share of them matched to an estimate within half a diameter (bop_toolkit's matching).
        estimates: poses the cascade returned on those images (any error; false positives too), or None.
        cascade_steps: ADD-S@0.1d of the cascade after the rough net (step 0) and after each refiner iteration.
        cascade_add: plain ADD@0.1d of the cascade's final poses.
        rough_adds, rough_te_mm, rough_re_deg: the rough net alone from GT boxes: ADD-S@0.1d, mean translation and
            rotation error (not symmetry-aware: :data:`RANDOM_ROTATION_DEG` is chance). None where not measured.
        template_adds, template_add: the training-free cascade from GT boxes: ADD-S@0.1d and ADD@0.1d. None where
            not measured.
        train_s: seconds of training per stage (a stage kept from an earlier run is absent).
    """

    instances: int
    found: float
    cascade_steps: list[float]
    cascade_add: float
    rough_adds: float | None = None
    rough_te_mm: float | None = None
    rough_re_deg: float | None = None
    template_adds: float | None = None
    template_add: float | None = None
    train_s: dict[str, float] = field(default_factory=dict)
    estimates: int | None = None

    def first_loss(self) -> str:
        """The stage that loses most, in words: the one to train longer (or to replace by the training-free path)."""
        if self.estimates is not None and self.estimates < 0.5 * self.instances:
            return (f"the detector: its boxes gave {self.estimates} poses for {self.instances} instances, so most "
                    "instances have no pose at all")
        if self.estimates is None and self.found < 50.0:
            return f"the detector or the poses: only {self.found:.0f} % of the instances have an estimate within half a diameter"
        if self.rough_adds is not None and self.rough_adds < 10.0:
            return (f"the rough net: from exact boxes {self.rough_adds:.1f} % of its poses pass ADD-S@0.1d "
                    f"(rotation error {self.rough_re_deg:.0f} deg on average; {RANDOM_ROTATION_DEG:.0f} deg is chance)")
        if len(self.cascade_steps) > 1 and self.cascade_steps[-1] < self.cascade_steps[0]:
            return f"the refiner: it moves ADD-S@0.1d from {self.cascade_steps[0]:.1f} to {self.cascade_steps[-1]:.1f} %"
        return "no single stage: each is short of its trained accuracy"

    def text(self) -> str:
        """A few lines for the terminal."""
        lines = [f"where the learned cascade's poses are lost ({self.instances} instances of the same test images):"]
        returned = f"{self.estimates} poses returned; " if self.estimates is not None else ""
        lines.append(f"  detector: {returned}{self.found:.1f} % of the instances have one within half a diameter "
                     "(bop_toolkit's matching)")
        if self.rough_adds is not None:
            lines.append(f"  rough net from GT boxes: ADD-S@0.1d {self.rough_adds:.1f} %, mean translation error "
                         f"{self.rough_te_mm:.1f} mm, mean rotation error {self.rough_re_deg:.0f} deg "
                         f"(chance: {RANDOM_ROTATION_DEG:.0f} deg)")
        steps = " -> ".join(f"{v:.1f}" for v in self.cascade_steps)
        lines.append(f"  cascade ADD-S@0.1d, after the rough net -> each refiner iteration: {steps} % "
                     f"(plain ADD@0.1d {self.cascade_add:.1f} %)")
        if self.template_adds is not None:
            lines.append(f"  training-free cascade from GT boxes, no training: ADD-S@0.1d {self.template_adds:.1f} %, "
                         f"ADD@0.1d {self.template_add:.1f} %")
        if self.train_s:
            spent = ", ".join(f"{k} {v / 60:.1f}" for k, v in self.train_s.items())
            lines.append(f"  training: {spent} minutes ({sum(self.train_s.values()) / 60:.1f} in all)")
        lines.append(f"  the first loss: {self.first_loss()}.")
        lines.append("  docs/accuracy.md ('What would close the gap') measures what more minutes and a GPU give each stage.")
        return "\n".join(lines)


def _mean(rows: list[Mapping[str, object]], column: str) -> float:
    """An instance-weighted mean of a per-object column, over the objects that have a value (found instances)."""
    usable = [r for r in rows if r.get("object") != "mean" and not math.isnan(float(r[column]))]  # type: ignore[arg-type]
    return pooled(usable, column) if usable else float("nan")


def diagnose_cascade(
    cascade: EvaluationReport,
    rough: EvaluationReport | None = None,
    template: EvaluationReport | None = None,
    train_s: Mapping[str, float] | None = None,
    estimates: int | None = None,
) -> CascadeDiagnosis:
    """Set a ``mode=cascade`` evaluation beside the stages measured alone on the same images.

    Args:
        cascade: ``kspecpose evaluate mode=cascade boxes=detector``'s report.
        rough: ``mode=rough`` (GT boxes, the rough net alone), or None.
        template: ``mode=template boxes=gt`` (the training-free cascade), or None.
        train_s: seconds each stage trained.
        estimates: how many poses the cascade returned (the rows of its ``results_bop19.csv``).

    Example:
        >>> rows = [{"object": "nut", "instances": 4, "found": 50.0, "ADD@0.1d": 0.0, "ADD-S@0.1d": 25.0}]
        >>> steps = [{"step": 0, "object": "nut", "instances": 4, "ADD-S@0.1d": 25.0},
        ...          {"step": 1, "object": "nut", "instances": 4, "ADD-S@0.1d": 0.0}]
        >>> d = diagnose_cascade(EvaluationReport(rows=rows, iteration_rows=steps))
        >>> d.found, d.cascade_steps
        (50.0, [25.0, 0.0])
        >>> d.first_loss()
        'the refiner: it moves ADD-S@0.1d from 25.0 to 0.0 %'
    """
    objects = [r for r in cascade.rows if r.get("object") != "mean"]
    by_step: dict[int, list[Mapping[str, object]]] = {}
    for r in cascade.iteration_rows:
        by_step.setdefault(int(r["step"]), []).append(r)  # type: ignore[call-overload]
    diag = CascadeDiagnosis(
        instances=sum(int(r["instances"]) for r in objects),  # type: ignore[call-overload]
        found=pooled(objects, "found"),
        cascade_steps=[pooled(by_step[k], "ADD-S@0.1d") for k in sorted(by_step)],
        cascade_add=pooled(objects, "ADD@0.1d"),
        train_s=dict(train_s or {}),
        estimates=None if estimates is None else int(estimates),
    )
    if rough is not None:
        r_objects = [r for r in rough.rows if r.get("object") != "mean"]
        diag.rough_adds = pooled(r_objects, "ADD-S@0.1d")
        diag.rough_te_mm = _mean(r_objects, "mean_te_mm")
        diag.rough_re_deg = _mean(r_objects, "mean_re_deg")
    if template is not None:
        t_objects = [r for r in template.rows if r.get("object") != "mean"]
        diag.template_adds = pooled(t_objects, "ADD-S@0.1d")
        diag.template_add = pooled(t_objects, "ADD@0.1d")
    return diag
