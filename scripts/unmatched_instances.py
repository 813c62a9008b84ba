"""Why GT instances get no estimate from a results file, and how the matched ones compare with another run's.

    python scripts/unmatched_instances.py DATA_ROOT RESULTS_CSV [--split test] [--compare GT_BOX_RESULTS_CSV]

Estimates are matched as ``kspecpose evaluate`` matches them (:func:`kspecpose.evaluation.match_estimates`,
bop_toolkit's rule). Every instance at least ``--min-visib`` visible that none takes is put in one class:

- *no estimate within 0.5 d*: no estimate of its part has ADD-S below half its diameter (noted: whether one lies
  within 2 diameters in translation, a neighbour's or one posed far off in depth);
- *outside the n best-scored*: one has, but more than ``n`` estimates of the part scored above it (``n``: the
  image's instances at least 10 % visible), so bop_toolkit does not count it;
- *given to another instance*: one has, and a closer instance took it.

With ``--compare`` (e.g. the same split's GT-box run), the instances are also counted by whether each run poses them
right (ADD-S@0.1d), so a gap between the two splits into instances without an estimate and worse poses.
Nothing is tuned by this script.
"""

from __future__ import annotations

import argparse
from collections import Counter

from results_common import adds_in_diameters, count_visib_fract, match_scene, open_split


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("data_root")
    ap.add_argument("results")
    ap.add_argument("--split", default="test")
    ap.add_argument("--compare", default=None, help="another results CSV of the same split (e.g. from GT boxes)")
    ap.add_argument("--min-visib", type=float, default=0.3)
    ap.add_argument("--points", type=int, default=500)
    args = ap.parse_args()

    ds, runs, pts, dia = open_split(args.data_root, args.split, [args.results] + ([args.compare] if args.compare else []), args.points)
    why, paired = Counter(), Counter()

    def err(e, s, g) -> float:
        return adds_in_diameters(e, s, g, pts, dia)

    for i in range(len(ds)):
        s = ds[i]
        ests = [r.estimate_scene(s) for r in runs]
        matched = [match_scene(E, s, pts, dia, args.min_visib) for E in ests]
        for g in range(s.num_instances):
            o = int(s.obj_ids[g])
            if o not in pts or float(s.visib_fract[g]) < args.min_visib:
                continue
            right = [g in m and err(m[g], s, g) < 0.1 for m in matched]
            if args.compare:
                paired[(g in matched[0], right[0], right[1])] += 1
            if g in matched[0]:
                continue
            own = [e for e in ests[0] if e.obj_id == o]
            near = sorted((x for x in ((err(e, s, g), e) for e in own) if x[0] < 0.5), key=lambda x: x[0])
            if not near:
                close = any(float((e.t - s.t[g]).norm()) < 2 * dia[o] for e in own)
                why["no estimate within 0.5 d" + (" (one within 2 d)" if close else "")] += 1
                continue
            n = sum(1 for h in range(s.num_instances) if int(s.obj_ids[h]) == o and float(s.visib_fract[h]) >= count_visib_fract(args.min_visib))
            # Its place in the score order match_estimates uses (stable, so ties keep the file's order).
            rank = [id(e) for e in sorted(own, key=lambda e: -float(e.score))].index(id(near[0][1]))
            where = "outside the n best-scored" if rank >= n else "given to another instance"
            why[f"{where}, {'right' if near[0][0] < 0.1 else 'wrong'} at 0.1 d"] += 1
    print("| unmatched instance | count |\n|---|---|")
    for k, v in sorted(why.items()):
        print(f"| {k} | {v} |")
    if args.compare:
        print("\n| matched in RESULTS | right in RESULTS | right in --compare | instances |\n|---|---|---|---|")
        for k, v in sorted(paired.items()):
            print(f"| {k[0]} | {k[1]} | {k[2]} | {v} |")


if __name__ == "__main__":
    main()
