"""Write degraded copies of a BOP split (kspecpose.data.degrade): each of the named camera degradations at its fixed
strength, as a new split ``<split>_<name>`` beside it, with the same GT.

    python scripts/degrade_split.py /work/data/acc --split test                 # all of them
    python scripts/degrade_split.py /work/data/acc --split test dark defocus    # some
    python scripts/degrade_split.py /work/data/acc --split test --as defocus1 blur_sigma=1.0   # your own, as test_defocus1
    python scripts/degrade_split.py /work/data/acc --split test clutter         # a bench dense in edges around the parts
    kspecpose evaluate mode=template boxes=gt data_root=/work/data/acc split=test_dark
    python scripts/robustness_table.py --ref clean=EVAL/test dark=EVAL/test_dark ...

A generated split's working range (``template.verify.working_range=auto``) is read by split name, so give the
degraded splits the source's range by hand, e.g. ``"template.verify.working_range=[133.33,900]"`` for the
built-in test split (``kspecpose.data.generate.generated_working_range``).
"""

from __future__ import annotations

import argparse
import dataclasses

from kspecpose.data.degrade import DEGRADATIONS, Degradation, degrade_split


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("data_root")
    p.add_argument("--split", default="test")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--as", dest="custom", metavar="NAME", help="write one split <split>_NAME of the Degradation fields "
                   "given as KEY=VALUE instead of presets")
    p.add_argument("names", nargs="*", help=f"degradations (default: all of {', '.join(DEGRADATIONS)}), or with --as KEY=VALUE fields")
    args = p.parse_intermixed_args(argv)
    if args.custom:
        fields = {f.name: f.type for f in dataclasses.fields(Degradation)}
        kw = {}
        for item in args.names:
            key, sep, value = item.partition("=")
            if not sep or key not in fields:
                p.error(f"--as {args.custom}: expected KEY=VALUE with KEY one of {list(fields)}, got {item!r}")
            kw[key] = int(value) if key in ("motion_px", "jpeg_quality") else float(value)
        degradation = Degradation(**kw)
        out = degrade_split(args.data_root, args.split, f"{args.split}_{args.custom}", degradation, seed=args.seed)
        print(f"{args.custom}: {degradation} -> {out}")
        return
    names = args.names or list(DEGRADATIONS)
    unknown = [n for n in names if n not in DEGRADATIONS]
    if unknown:
        p.error(f"unknown degradation(s) {unknown}; expected some of {list(DEGRADATIONS)}")
    for name in names:
        out = degrade_split(args.data_root, args.split, f"{args.split}_{name}", DEGRADATIONS[name], seed=args.seed)
        print(f"{name}: {DEGRADATIONS[name]} -> {out}")


if __name__ == "__main__":
    main()
