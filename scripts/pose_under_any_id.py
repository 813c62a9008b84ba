"""How much of a results file's loss is identity: instances posed right, but under another part's id.

    python scripts/pose_under_any_id.py DATA_ROOT RESULTS_CSV [--split test] [--min-visib 0.3]

For every GT instance at least ``--min-visib`` visible: *right* if the estimate that
:func:`kspecpose.evaluation.match_estimates` gives it (bop_toolkit's matching, as ``kspecpose evaluate``) passes
ADD-S@0.1d; *right under some id* if that holds, or if any estimate of the image, whatever its ``obj_id``, lies within
half the instance's diameter and passes ADD-S@0.1d when scored with the GT part's points. The second count is what
the poses would score with a perfect identity; the estimates it takes under another id are tallied by that id.
Nothing is tuned by this script.
"""

from __future__ import annotations

import argparse
from collections import Counter, defaultdict

from results_common import adds_in_diameters, match_scene, open_split


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("data_root")
    ap.add_argument("results", help="a BOP19 results CSV (kspecpose evaluate's results_bop19.csv)")
    ap.add_argument("--split", default="test")
    ap.add_argument("--min-visib", type=float, default=0.3)
    ap.add_argument("--points", type=int, default=1000)
    args = ap.parse_args()

    ds, (replay,), points, diameters = open_split(args.data_root, args.split, [args.results], args.points)
    total, right, any_id = Counter(), Counter(), Counter()
    taken_as: dict[int, Counter] = defaultdict(Counter)

    def passes(e, s, g) -> bool:
        return adds_in_diameters(e, s, g, points, diameters) < 0.1

    for i in range(len(ds)):
        s = ds[i]
        ests = replay.estimate_scene(s)
        matched = match_scene(ests, s, points, diameters, args.min_visib)
        for g in range(s.num_instances):
            o = int(s.obj_ids[g])
            if o not in points or float(s.visib_fract[g]) < args.min_visib:
                continue
            total[o] += 1
            if g in matched and passes(matched[g], s, g):
                right[o] += 1
                any_id[o] += 1
                continue
            near = [e for e in ests if float((e.t - s.t[g]).norm()) < 0.5 * diameters[o] and passes(e, s, g)]
            if near:
                any_id[o] += 1
                taken_as[o][int(near[0].obj_id)] += 1
    names = {i: getattr(m, "name", str(i)) for i, m in ds.models.items()}
    print("| object | instances | ADD-S@0.1d | right under some id | posed right as (id: count) |")
    print("|---|---|---|---|---|")
    for o in sorted(total):
        print(f"| {names[o]} | {total[o]} | {100 * right[o] / total[o]:.1f} | {100 * any_id[o] / total[o]:.1f} | {dict(taken_as[o])} |")
    mean = lambda c: sum(100 * c[o] / total[o] for o in total) / len(total)  # noqa: E731
    print(f"| mean of parts | {sum(total.values())} | {mean(right):.1f} | {mean(any_id):.1f} | |")


if __name__ == "__main__":
    main()
