"""Markdown tables for docs/accuracy.md from the ``kspecpose evaluate`` folders of ``scripts/accuracy_report.sh``.

    python scripts/accuracy_tables.py accuracy_run/eval > tables.md

Each table puts the paper's figures (its own real-image data set) beside ours; missing runs are skipped.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

OBJECTS = ("pulley", "housing", "nut", "shaft", "pulley_with_screw")
# ADD % from the paper (its Tables I-III), keyed by our built-in part names.
PAPER_T1 = {"pulley": (52.0, 95.0), "housing": (87.6, 99.0), "nut": (2.2, 61.0), "shaft": (25.1, 89.8), "pulley_with_screw": (33.4, 99.0)}
PAPER_T2 = {
    "refine_cosine": {"pulley": 49.52, "housing": 62.38, "shaft": 21.31, "pulley_with_screw": 29.69},
    "refine_no_flow": {"pulley": 45.78, "housing": 55.92, "shaft": 17.64, "pulley_with_screw": 29.07},
    "refine_no_mask": {"pulley": 49.02, "housing": 61.36, "shaft": 20.01, "pulley_with_screw": 27.92},
    "refine_no_both": {"pulley": 46.62, "housing": 59.61, "shaft": 15.10, "pulley_with_screw": 17.10},
}
PAPER_T3 = {
    "refine_l1": {"pulley": 47.75, "housing": 59.61, "nut": 3.13, "shaft": 16.85, "pulley_with_screw": 29.55},
    "refine_cosine": {"pulley": 49.52, "housing": 62.38, "nut": 3.38, "shaft": 21.31, "pulley_with_screw": 29.68},
}


def read(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def table(eval_dir: Path, run: str) -> dict[str, dict[str, str]] | None:
    p = eval_dir / run / "table.csv"
    return {r["object"]: r for r in read(p)} if p.is_file() else None


def f1(v: str | float | None) -> str:
    if v is None or v == "":
        return "-"
    x = float(v)
    return "-" if x != x else f"{x:.1f}"


def md(header: list[str], rows: list[list[str]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out) + "\n"


def table_one(ev: Path) -> str:
    runs = [(r, table(ev, r)) for r in ("cascade", "cascade_gt_boxes", "cascade_gt_boxes_edge_align", "rough")]
    runs = [(r, t) for r, t in runs if t]
    if not runs:
        return ""
    header = ["object", "instances"]
    for r, _ in runs:
        header += [f"{r} ADD@0.1d", f"{r} ADD-S@0.01d"]
    header += ["paper ADD", "paper ADD-S"]
    rows = []
    for o in (*OBJECTS, "mean"):
        row = [o, runs[0][1].get(o, {}).get("instances", "-")]
        for _, t in runs:
            row += [f1(t.get(o, {}).get("ADD@0.1d")), f1(t.get(o, {}).get("ADD-S@0.01d"))]
        p = PAPER_T1.get(o)
        if o == "mean":
            p = tuple(sum(v[i] for v in PAPER_T1.values()) / len(PAPER_T1) for i in range(2))
        row += [f1(p[0]), f1(p[1])]
        rows.append(row)
    return md(header, rows)


def ablation(ev: Path, runs: list[tuple[str, str]], paper: dict[str, dict[str, float]], extra: str = "AUC_ADD-S") -> str:
    have = [(r, label, table(ev, r)) for r, label in runs]
    have = [(r, label, t) for r, label, t in have if t]
    if not have:
        return ""
    header = ["object"] + [f"{label} ADD@0.1d" for _, label, _ in have] + [f"{label} {extra}" for _, label, _ in have]
    header += [f"paper: {label}" for r, label, _ in have if r in paper]
    rows = []
    objects = [o for o in OBJECTS if any(o in t for _, _, t in have)]
    for o in objects:
        row = [o] + [f1(t.get(o, {}).get("ADD@0.1d")) for _, _, t in have] + [f1(t.get(o, {}).get(extra)) for _, _, t in have]
        row += [f1(paper[r].get(o)) for r, _, _ in have if r in paper]
        rows.append(row)
    # Means over the same parts on both sides: all of ours, and (when the paper's table lacks some) the paper's parts.
    paper_parts = sorted(set().union(*[paper[r].keys() for r, _, _ in have if r in paper]), key=OBJECTS.index) if paper else []
    groups = [("mean", objects)]
    if paper_parts and set(paper_parts) != set(objects):
        groups.append(("mean over " + ", ".join(paper_parts), [o for o in objects if o in paper_parts]))
    for name, parts in groups:
        def avg(t: dict, col: str) -> float | None:
            vals = [float(t[o][col]) for o in parts if o in t]
            return sum(vals) / len(vals) if vals else None
        row = [name] + [f1(avg(t, "ADD@0.1d")) for _, _, t in have] + [f1(avg(t, extra)) for _, _, t in have]
        for r, _, _ in have:
            if r in paper:
                vals = [paper[r][o] for o in parts if o in paper[r]]
                row.append(f1(sum(vals) / len(vals)) if len(vals) == len(parts) else "-")
        rows.append(row)
    return md(header, rows)


def errors(ev: Path, runs: list[str]) -> str:
    rows = []
    for r in runs:
        t = table(ev, r)
        if t and "mean" in t:
            m = t["mean"]
            rows.append([r, m["instances"], f1(m["ADD@0.1d"]), f1(m["ADD-S@0.01d"]), f1(m["AUC_ADD"]), f1(m["AUC_ADD-S"]), f1(m["MSSD_recall"]), f1(m["MSPD_recall"]), f1(m["mean_re_deg"]), f1(m["mean_te_mm"])])
    if not rows:
        return ""
    return md(["run", "instances", "ADD@0.1d", "ADD-S@0.01d", "AUC ADD", "AUC ADD-S", "MSSD recall", "MSPD recall", "mean rot. err. (deg)", "mean transl. err. (mm)"], rows)


def iterations(ev: Path, runs: list[str]) -> str:
    curves = {}
    for r in runs:
        p = ev / r / "iterations.csv"
        if not p.is_file():
            continue
        rows = read(p)
        steps = sorted({int(x["step"]) for x in rows})
        curves[r] = [
            (
                sum(float(x["ADD@0.1d"]) for x in rows if int(x["step"]) == s) / max(1, sum(1 for x in rows if int(x["step"]) == s)),
                sum(float(x["ADD-S@0.01d"]) for x in rows if int(x["step"]) == s) / max(1, sum(1 for x in rows if int(x["step"]) == s)),
            )
            for s in steps
        ]
    if not curves:
        return ""
    n = max(len(c) for c in curves.values())
    header = ["run"] + [f"step {k}" for k in range(n)]
    rows = [[r] + [f"{a:.1f} / {b:.1f}" for a, b in c] + ["-"] * (n - len(c)) for r, c in curves.items()]
    return md(header, rows)


def iteration_errors(ev: Path, runs: list[str]) -> str:
    """Median ADD-S (% of the diameter) / translation error (mm) after each step, from per_instance.csv (found instances).

    ADD-S rather than the rotation error: per_instance.csv's ``re_deg`` is not symmetry-aware, and every part is symmetric.
    """
    import statistics

    rows = []
    width = 0
    for r in runs:
        p = ev / r / "per_instance.csv"
        if not p.is_file():
            continue
        inst = [x for x in read(p) if x["found"] == "1"]
        steps = sorted({int(x["step"]) for x in inst})
        cells = []
        for k in steps:
            at = [x for x in inst if int(x["step"]) == k]
            adds = statistics.median(100.0 * float(x["add_s"]) / float(x["diameter"]) for x in at)
            cells.append(f"{adds:.1f} / {statistics.median(float(x['te']) for x in at):.1f}")
        width = max(width, len(cells))
        rows.append([r, *cells])
    if not rows:
        return ""
    rows = [row + ["-"] * (width + 1 - len(row)) for row in rows]
    return md(["run"] + [f"step {k}" for k in range(width)], rows)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("eval_dir", type=Path)
    args = ap.parse_args()
    ev = args.eval_dir
    if not ev.is_dir():
        print(f"accuracy_tables: {ev} is not a folder of kspecpose evaluate runs", file=sys.stderr)
        return 2
    # The cascade's refiner: the longer-trained cosine run when there is one (scripts/accuracy_report.sh).
    casc = "refine_cosine_long" if (ev / "refine_cosine_long" / "table.csv").is_file() else "refine_cosine"
    runs_it = ["refine_cosine", "refine_l1", "refine_no_flow", "refine_no_mask", "refine_no_both", "refine_cosine_long", "edge_align", f"{casc}+edge_align", "cascade_gt_boxes"]
    sections = [
        ("Table I: full cascade (ADD@0.1d / ADD-S@0.01d, %)", table_one(ev)),
        ("Table II: auxiliary heads, noisy init (ADD@0.1d and AUC of ADD-S up to 0.1 d, %)", ablation(
            ev, [("refine_cosine", "original"), ("refine_no_flow", "- optical flow"), ("refine_no_mask", "- segmentation"), ("refine_no_both", "- both")], PAPER_T2)),
        ("Table III: pose loss, noisy init", ablation(ev, [("refine_l1", "L1 point matching"), ("refine_cosine", "cosine point matching")], PAPER_T3)),
        ("Iteration curve: mean over objects of ADD@0.1d / ADD-S@0.01d (%) after each step (0 = start)", iterations(ev, runs_it)),
        ("Iteration curve: median ADD-S (% of the diameter) / median translation error (mm) after each step", iteration_errors(ev, runs_it)),
        ("EdgeAlignRefiner alone and as a post-step (per object)", ablation(
            ev, [("edge_align", "EdgeAlign alone"), (casc, "refiner"), (f"{casc}+edge_align", "refiner + EdgeAlign")], {})),
        ("Every run: mean over objects", errors(ev, sorted(p.name for p in ev.iterdir() if (p / "table.csv").is_file()))),
    ]
    for title, body in sections:
        if body:
            print(f"### {title}\n\n{body}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
