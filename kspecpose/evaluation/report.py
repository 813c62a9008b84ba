"""Tables of an evaluation: the paper's Table I per object, the iteration curve and the BOP19 results file."""

from __future__ import annotations

import csv
import io
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch

from kspecpose.atomic import atomic_write_text
from kspecpose.evaluation.errors import ObjectErrorTables
from kspecpose.evaluation.runner import CascadeEvaluation, ImageEstimates
from kspecpose.metrics import auc_curve, success_rate

# BOP19 thresholds: MSSD as fractions of the diameter, MSPD in pixels for a 640-px-wide image.
MSSD_FRACS = tuple(round(0.05 * i, 2) for i in range(1, 11))
MSPD_PIXELS = tuple(5.0 * i for i in range(1, 11))

TABLE_COLUMNS = (
    "object", "obj_id", "instances", "ADD@0.1d", "ADD-S@0.01d", "AUC_ADD", "AUC_ADD-S", "MSSD_recall", "MSPD_recall",
    "mean_re_deg", "mean_te_mm", "ADD-S@0.1d", "MSSD@0.1d", "ADD_ceiling",
)
# Apparent-size buckets (longer side of the GT visible box, px) of table_by_size; the last row is the issue's >= 60 px.
SIZE_BUCKETS = ((0.0, 40.0, "<40"), (40.0, 80.0, "40-80"), (80.0, 160.0, "80-160"), (160.0, float("inf"), ">160"), (60.0, float("inf"), ">=60"))
SIZE_COLUMNS = ("object", "size_px", "instances", "ADD@0.1d", "ADD-S@0.1d", "MSSD@0.1d", "ADD-S@0.01d", "median_re_deg", "median_te_mm")


@dataclass
class EvaluationReport:
    """What ``kspecpose evaluate`` measured. Percentages are 0..100.

    Attributes:
        rows: one dict per object (and a final ``mean`` row) with :data:`TABLE_COLUMNS`, and ``found``: the share
            of instances matched to an estimate (bop_toolkit's matching, within half a diameter; pooled over the
            instances in the ``mean`` row). ``ADD_ceiling`` is
            100 / (number of discrete symmetries + 1): the best plain ADD a method can reach when the GT
            rotation is any of the look-alike equivalents (plain ADD is not symmetry-aware; continuous
            symmetries give 0).
        size_rows: :data:`SIZE_COLUMNS` per object and apparent-size bucket (:data:`SIZE_BUCKETS`).
        iteration_rows: ``{"step", "obj_id", "object", "ADD@0.1d", "ADD-S@0.01d", "ADD-S@0.1d", "instances"}`` per
            step and object (step 0 is the initial pose; the last is the final one).
        add_threshold, add_s_threshold: fractions of the diameter used.
    """

    rows: list[dict[str, object]] = field(default_factory=list)
    size_rows: list[dict[str, object]] = field(default_factory=list)
    iteration_rows: list[dict[str, object]] = field(default_factory=list)
    add_threshold: float = 0.1
    add_s_threshold: float = 0.01

    def markdown(self) -> str:
        cols = list(TABLE_COLUMNS)
        cols[3] = f"ADD@{self.add_threshold:g}d"
        cols[4] = f"ADD-S@{self.add_s_threshold:g}d"
        lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
        for r in self.rows:
            lines.append("| " + " | ".join(_fmt(r[c]) for c in TABLE_COLUMNS) + " |")
        return "\n".join(lines) + "\n"

    def size_markdown(self) -> str:
        """Success rates by apparent size (longer side of the GT visible box)."""
        lines = ["| " + " | ".join(SIZE_COLUMNS) + " |", "|" + "---|" * len(SIZE_COLUMNS)]
        for r in self.size_rows:
            lines.append("| " + " | ".join(_fmt(r[c]) for c in SIZE_COLUMNS) + " |")
        return "\n".join(lines) + "\n"


def _fmt(v: object) -> str:
    return f"{v:.1f}" if isinstance(v, float) else str(v)


def _recall(errors: torch.Tensor, thresholds: torch.Tensor) -> float:
    """BOP average recall: the mean over thresholds of the fraction of errors below each."""
    return float((errors[None, :] < thresholds[:, None]).float().mean()) * 100.0


def build_report(tables: ObjectErrorTables, names: dict[int, str], add_threshold: float = 0.1, add_s_threshold: float = 0.01) -> EvaluationReport:
    """Aggregate per-instance errors into the per-object table and the iteration curve."""
    rep = EvaluationReport(add_threshold=add_threshold, add_s_threshold=add_s_threshold)
    acc: dict[str, list[float]] = {c: [] for c in TABLE_COLUMNS[3:]}
    for obj_id, e in tables.items():
        d = e.diameter
        add_f, adds_f = e.add[-1].double(), e.add_s[-1].double()
        row: dict[str, object] = {
            "object": names.get(obj_id, f"obj_{obj_id:06d}"),
            "obj_id": obj_id,
            "instances": e.num_instances,
            "ADD@0.1d": float(success_rate(add_f, d, add_threshold)) * 100.0,
            "ADD-S@0.01d": float(success_rate(adds_f, d, add_s_threshold)) * 100.0,
            "AUC_ADD": float(auc_curve(add_f, d, max_frac=add_threshold).auc) * 100.0,
            "AUC_ADD-S": float(auc_curve(adds_f, d, max_frac=add_threshold).auc) * 100.0,
            "MSSD_recall": _recall(e.mssd[-1].double(), torch.tensor(MSSD_FRACS, dtype=torch.float64) * d),
            "MSPD_recall": _mspd_recall(e),
            "mean_re_deg": float(e.re_deg[-1][e.found].mean()) if bool(e.found.any()) else float("nan"),
            "mean_te_mm": float(e.te[-1][e.found].mean()) if bool(e.found.any()) else float("nan"),
            "ADD-S@0.1d": float(success_rate(adds_f, d, 0.1)) * 100.0,
            "MSSD@0.1d": float(success_rate(e.mssd[-1].double(), d, 0.1)) * 100.0,
            "ADD_ceiling": add_ceiling(e.symmetries),
            # Not a table column: the share of instances matched to an estimate (within half a diameter).
            "found": float(e.found.float().mean()) * 100.0 if e.num_instances else float("nan"),
        }
        rep.rows.append(row)
        for c in acc:
            acc[c].append(float(row[c]))  # type: ignore[arg-type]
        for k in range(e.num_steps):
            rep.iteration_rows.append(
                {
                    "step": k,
                    "obj_id": obj_id,
                    "object": row["object"],
                    "ADD@0.1d": float(success_rate(e.add[k].double(), d, add_threshold)) * 100.0,
                    "ADD-S@0.01d": float(success_rate(e.add_s[k].double(), d, add_s_threshold)) * 100.0,
                    "ADD-S@0.1d": float(success_rate(e.add_s[k].double(), d, 0.1)) * 100.0,
                    "instances": e.num_instances,
                }
            )
    rep.size_rows = _size_rows(tables, names, add_threshold, add_s_threshold)
    if rep.rows:
        mean: dict[str, object] = {"object": "mean", "obj_id": "-", "instances": sum(int(r["instances"]) for r in rep.rows)}  # type: ignore[arg-type]
        mean.update({c: sum(v) / len(v) for c, v in acc.items()})
        mean["found"] = pooled(rep.rows, "found")
        rep.rows.append(mean)
    return rep


def pooled(rows: Sequence[Mapping[str, object]], column: str) -> float:
    """A percentage over every instance of ``rows`` (each row weighted by its ``instances``), not a mean of parts.

    Example:
        >>> pooled([{"instances": 3, "found": 100.0}, {"instances": 1, "found": 0.0}], "found")
        75.0
    """
    n = sum(int(r["instances"]) for r in rows if r.get("object") != "mean")  # type: ignore[call-overload]
    if n == 0:
        return float("nan")
    return sum(float(r[column]) * int(r["instances"]) for r in rows if r.get("object") != "mean") / n  # type: ignore[arg-type, call-overload]


def add_ceiling(symmetries: dict | None) -> float:
    """The highest plain ADD success rate (%) possible when the GT is any of the look-alike rotations.

    Example:
        >>> add_ceiling({"symmetries_discrete": [[1.0] * 16] * 3}), add_ceiling(None)
        (25.0, 100.0)
    """
    sym = symmetries or {}
    if sym.get("symmetries_continuous"):
        return 0.0
    return 100.0 / (1 + len(sym.get("symmetries_discrete") or []))


def _size_rows(tables: ObjectErrorTables, names: dict[int, str], add_threshold: float, add_s_threshold: float) -> list[dict[str, object]]:
    rows: list[dict[str, object]] = []
    for obj_id, e in tables.items():
        side, d = e.sides(), e.diameter
        for lo, hi, label in SIZE_BUCKETS:
            sel = (side >= lo) & (side < hi)
            n = int(sel.sum())
            if n == 0:
                continue
            pct = lambda err, frac: float(success_rate(err[-1][sel].double(), d, frac)) * 100.0  # noqa: E731
            found = sel & e.found
            rows.append({
                "object": names.get(obj_id, f"obj_{obj_id:06d}"), "size_px": label, "instances": n,
                "ADD@0.1d": pct(e.add, add_threshold), "ADD-S@0.1d": pct(e.add_s, 0.1), "MSSD@0.1d": pct(e.mssd, 0.1),
                "ADD-S@0.01d": pct(e.add_s, add_s_threshold),
                "median_re_deg": float(e.re_deg[-1][found].median()) if bool(found.any()) else float("nan"),
                "median_te_mm": float(e.te[-1][found].median()) if bool(found.any()) else float("nan"),
            })
    return rows


def _mspd_recall(e) -> float:
    # BOP scales the pixel thresholds by image width / 640.
    thr = torch.tensor(MSPD_PIXELS, dtype=torch.float64)[:, None] * (e.image_width.double()[None, :] / 640.0)
    return float((e.mspd[-1].double()[None, :] < thr).float().mean()) * 100.0


def _csv_text(rows: list[dict[str, object]], columns: list[str]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=columns, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({c: (f"{r[c]:.4f}" if isinstance(r[c], float) else r[c]) for c in columns})
    return buf.getvalue()


def _bop19_line(scene_id: int, im_id: int, obj_id: int, score: float, R: torch.Tensor, t: torch.Tensor, time_s: float) -> str:
    Rs = " ".join(f"{v:.6f}" for v in R.reshape(-1).tolist())
    ts = " ".join(f"{v:.4f}" for v in t.reshape(-1).tolist())
    return f"{int(scene_id)},{int(im_id)},{int(obj_id)},{float(score):.4f},{Rs},{ts},{float(time_s):.4f}"


def write_bop19_csv(path: str | Path, results: ObjectErrorTables | CascadeEvaluation | Sequence[ImageEstimates]) -> Path:
    """BOP19 results file ``scene_id,im_id,obj_id,score,R,t,time`` (R row-major, t mm, space-separated).

    Args:
        results: every estimate of a method, per image (:class:`~kspecpose.evaluation.runner.ImageEstimates`,
            or a :class:`~kspecpose.evaluation.runner.CascadeEvaluation`): written unfiltered, false positives
            included, with the image's wall time as ``time``, as the BOP format asks (bop_toolkit does the
            matching). Error tables (the noisy-init protocol, one estimate per GT instance) write their estimates.
    """
    if isinstance(results, CascadeEvaluation):
        results = results.images
    lines = ["scene_id,im_id,obj_id,score,R,t,time"]
    if isinstance(results, Mapping):
        for obj_id, e in results.items():
            for i in range(e.num_instances):
                if bool(e.found[i]):
                    lines.append(_bop19_line(int(e.scene_id[i]), int(e.im_id[i]), obj_id, float(e.score[i]), e.R[i], e.t[i], float(e.time_s[i])))
    else:
        for img in sorted(results, key=lambda r: (r.scene_id, r.im_id)):
            for est in sorted(img.estimates, key=lambda e: (e.obj_id, -e.score)):
                lines.append(_bop19_line(img.scene_id, img.im_id, est.obj_id, est.score, est.R, est.t, img.time_s))
    p = Path(path)
    atomic_write_text(p, "\n".join(lines) + "\n")
    return p


def write_per_instance_csv(path: str | Path, tables: ObjectErrorTables) -> Path:
    """One row per instance and step: errors for curves (ADD / ADD-S against threshold) in the notebook."""
    cols = ["obj_id", "scene_id", "im_id", "step", "found", "diameter", "add", "add_s", "mssd", "mspd", "re_deg", "te"]
    rows = []
    for obj_id, e in tables.items():
        for k in range(e.num_steps):
            for i in range(e.num_instances):
                rows.append(
                    {
                        "obj_id": obj_id, "scene_id": int(e.scene_id[i]), "im_id": int(e.im_id[i]), "step": k,
                        "found": int(bool(e.found[i])), "diameter": e.diameter,
                        **{n: float(getattr(e, n)[k, i]) for n in ("add", "add_s", "mssd", "mspd", "re_deg", "te")},
                    }
                )
    p = Path(path)
    atomic_write_text(p, _csv_text(rows, cols))
    return p


def write_report(
    output_dir: str | Path,
    results: ObjectErrorTables | CascadeEvaluation,
    names: dict[int, str],
    add_threshold: float = 0.1,
    add_s_threshold: float = 0.01,
    title: str = "",
) -> EvaluationReport:
    """Write ``table.md``, ``table.csv``, ``iterations.csv``, ``per_instance.csv`` and ``results_bop19.csv``.

    Args:
        results: a :class:`~kspecpose.evaluation.runner.CascadeEvaluation` (its every estimate goes to
            ``results_bop19.csv``) or error tables alone (their estimates go there).
    """
    tables = results.tables if isinstance(results, CascadeEvaluation) else results
    out = Path(output_dir)
    rep = build_report(tables, names, add_threshold, add_s_threshold)
    header = f"# {title}\n\n" if title else ""
    atomic_write_text(out / "table.md", header + rep.markdown())
    atomic_write_text(out / "table.csv", _csv_text(rep.rows, list(TABLE_COLUMNS)))
    atomic_write_text(out / "table_by_size.md", header + rep.size_markdown())
    atomic_write_text(out / "table_by_size.csv", _csv_text(rep.size_rows, list(SIZE_COLUMNS)))
    atomic_write_text(out / "iterations.csv", _csv_text(rep.iteration_rows, ["step", "obj_id", "object", "ADD@0.1d", "ADD-S@0.01d", "ADD-S@0.1d"]))
    write_per_instance_csv(out / "per_instance.csv", tables)
    write_bop19_csv(out / "results_bop19.csv", results)
    return rep
