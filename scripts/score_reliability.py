"""How far a robot can trust ``PoseEstimate.score`` on whole images: every estimate of a results file, false
positives included, binned by its score, with the share that is right.

    python scripts/score_reliability.py DATA_ROOT RESULTS_CSV [--split test] [--cuts 0.5,0.6,0.7,0.8,0.9]

An estimate is *right* when :func:`kspecpose.evaluation.match_estimates` (bop_toolkit's matching, as
``kspecpose evaluate``) gives it a GT instance and its pose passes ADD-S@0.1d (right up to the part's look-alike
rotations), or also MSSD@0.1d (the spin too). An estimate that takes no instance (a false positive, a duplicate, one
beyond an image's ``n`` best-scored, or one more than half a diameter off) is wrong. Every GT instance at least 10 %
visible counts (BOP19's targets). Per score cut it prints what a robot that accepts the poses above the cut gets:
how many, the share right (precision), and the share of the GT instances it recovers (recall). Nothing is tuned.
"""

from __future__ import annotations

import argparse

from results_common import adds_in_diameters, match_scene, open_split

from kspecpose.evaluation.runner import TARGET_VISIB_FRACT
from kspecpose.geometry import bop_symmetry_step_deg, symmetry_transforms
from kspecpose.metrics import mssd


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("data_root")
    ap.add_argument("results", help="a BOP19 results CSV (kspecpose evaluate's results_bop19.csv)")
    ap.add_argument("--split", default="test")
    ap.add_argument("--cuts", default="0.3,0.5,0.6,0.7,0.8,0.9")
    ap.add_argument("--points", type=int, default=500)
    args = ap.parse_args()

    ds, (replay,), points, diameters = open_split(args.data_root, args.split, [args.results], args.points)
    models = ds.models
    syms = {i: symmetry_transforms(m.symmetries, bop_symmetry_step_deg(0.01)) for i, m in models.items()}
    rows: list[tuple[float, bool, bool]] = []  # (score, right by ADD-S, right by MSSD)
    n_gt = 0
    for i in range(len(ds)):
        s = ds[i]
        ests = [e for e in replay.estimate_scene(s) if e.obj_id in models]
        matched = match_scene(ests, s, points, diameters, TARGET_VISIB_FRACT)
        n_gt += sum(1 for g in range(s.num_instances) if int(s.obj_ids[g]) in models and float(s.visib_fract[g]) >= TARGET_VISIB_FRACT)
        of = {id(e): g for g, e in matched.items()}
        for e in ests:
            g = of.get(id(e))
            if g is None:
                rows.append((float(e.score), False, False))
                continue
            o, d = int(s.obj_ids[g]), diameters[int(s.obj_ids[g])]
            ok_s = adds_in_diameters(e, s, g, points, diameters) < 0.1
            sR, st = syms[o]
            ok_m = float(mssd(e.R[None], e.t[None], s.R[g : g + 1].float(), s.t[g : g + 1].float(), points[o], sR, st)) < 0.1 * d
            rows.append((float(e.score), ok_s, ok_m))

    print(f"{len(rows)} estimates, {n_gt} GT instances at least 10 % visible\n")
    print("| score | estimates | right by ADD-S < 0.1 d | right by MSSD < 0.1 d |")
    print("|---|---|---|---|")
    for lo in (0.0, 0.2, 0.4, 0.6, 0.8):
        b = [r for r in rows if lo <= r[0] < lo + 0.2 or (lo == 0.8 and r[0] >= 1.0)]
        if b:
            print(f"| {lo:.1f}-{lo + 0.2:.1f} | {len(b)} | {sum(r[1] for r in b)} ({100 * sum(r[1] for r in b) / len(b):.0f} %) "
                  f"| {sum(r[2] for r in b)} ({100 * sum(r[2] for r in b) / len(b):.0f} %) |")
    print("\n| accept score >= | poses | precision, ADD-S | recall, ADD-S | precision, MSSD | recall, MSSD |")
    print("|---|---|---|---|---|---|")
    for cut in [float(c) for c in args.cuts.split(",")]:
        a = [r for r in rows if r[0] >= cut]
        if not a:
            continue
        ks, km = sum(r[1] for r in a), sum(r[2] for r in a)
        print(f"| {cut:.2f} | {len(a)} | {100 * ks / len(a):.1f} % | {100 * ks / n_gt:.1f} % | {100 * km / len(a):.1f} % | {100 * km / n_gt:.1f} % |")


if __name__ == "__main__":
    main()
