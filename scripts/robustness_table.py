"""A markdown table of accuracy against image degradation, from ``kspecpose evaluate`` folders of degraded copies of
one split (``scripts/degrade_split.py``), with each run's paired wins and losses against a reference run.

    python scripts/robustness_table.py --ref clean=/work/eval/base dark=/work/eval/dark noise=/work/eval/noise ...

Columns: ADD, ADD-S and MSSD recall at 0.1 d over all instances (the ``mean`` row of ``table.csv``), ADD-S@0.1d per
part on the instances at least 60 px on their longer side (``table_by_size.csv``), and the instances whose ADD-S
pass/fail differs from the reference run's (``+`` now right, ``-`` now wrong; the splits share their GT, so
``per_instance.csv`` rows pair up one to one).
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

OBJECTS = ("pulley", "housing", "nut", "shaft", "pulley_with_screw")


def _rows(path: Path) -> list[dict[str, str]]:
    if not path.is_file():
        sys.exit(f"robustness_table: no {path} (run kspecpose evaluate with output_dir={path.parent})")
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _passes(run: Path, metric: str = "add_s") -> list[tuple[tuple[str, str, str], bool]]:
    """Each instance's key and whether it passes, at the run's last refinement step (its answer)."""
    rows = _rows(run / "per_instance.csv")
    last = max((r["step"] for r in rows if r.get("step")), key=int, default="")
    return [
        ((r["obj_id"], r["scene_id"], r["im_id"]), r["found"] == "1" and float(r[metric]) < 0.1 * float(r["diameter"]))
        for r in rows
        if not r.get("step") or r["step"] == last
    ]


def mean_row(run: Path) -> dict[str, str]:
    """The ``mean`` row of a run's ``table.csv``."""
    return next(r for r in _rows(run / "table.csv") if r["object"] == "mean")


def paired(ref: Path, run: Path) -> tuple[int, int]:
    a, b = _passes(ref), _passes(run)
    if [k for k, _ in a] != [k for k, _ in b]:
        sys.exit(f"robustness_table: {ref} and {run} do not hold the same instances in the same order")
    return sum(1 for (_, x), (_, y) in zip(a, b) if y and not x), sum(1 for (_, x), (_, y) in zip(a, b) if x and not y)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", help="NAME=EVAL_DIR, in the table's order")
    p.add_argument("--ref", required=True, help="NAME=EVAL_DIR of the run the others are paired against")
    args = p.parse_args(argv)
    ref_name, ref_dir = args.ref.split("=", 1)
    runs = [(ref_name, Path(ref_dir))] + [(n, Path(d)) for n, d in (r.split("=", 1) for r in args.runs)]
    print("| images | ADD@0.1d | ADD-S@0.1d | MSSD@0.1d | ADD-S >= 60 px: " + " / ".join(OBJECTS) + f" | ADD-S against {ref_name} (+ / -) |")
    print("|---|---|---|---|---|---|")
    for name, d in runs:
        mean = mean_row(d)
        big = {r["object"]: r for r in _rows(d / "table_by_size.csv") if r["size_px"] == ">=60"}
        per = " / ".join(f"{float(big[o]['ADD-S@0.1d']):.1f}" if o in big else "-" for o in OBJECTS)
        pm = "" if name == ref_name else "%d / %d" % paired(Path(ref_dir), d)
        print(f"| {name} | {float(mean['ADD@0.1d']):.1f} | {float(mean['ADD-S@0.1d']):.1f} | {float(mean['MSSD@0.1d']):.1f} | {per} | {pm} |")


if __name__ == "__main__":
    main()
