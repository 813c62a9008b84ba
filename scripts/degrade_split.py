"""Write degraded copies of a BOP split (kspecpose.data.degrade): each of the named camera degradations at its fixed
strength, as a new split ``<split>_<name>`` beside it, with the same GT.

    python scripts/degrade_split.py /work/data/acc --split test                 # all of them
    python scripts/degrade_split.py /work/data/acc --split test dark defocus    # some
    kspecpose evaluate mode=template boxes=gt data_root=/work/data/acc split=test_dark
    python scripts/robustness_table.py --ref clean=EVAL/test dark=EVAL/test_dark ...

A generated split's working range (``template.verify.working_range=auto``) is read by split name, so give the
degraded splits the source's range by hand, e.g. ``"template.verify.working_range=[133.33,900]"`` for the
built-in test split (``kspecpose.data.generate.generated_working_range``).
"""

from __future__ import annotations

import argparse

from kspecpose.data.degrade import DEGRADATIONS, degrade_split


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("data_root")
    p.add_argument("--split", default="test")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("names", nargs="*", help=f"degradations (default: all of {', '.join(DEGRADATIONS)})")
    args = p.parse_intermixed_args(argv)
    names = args.names or list(DEGRADATIONS)
    unknown = [n for n in names if n not in DEGRADATIONS]
    if unknown:
        p.error(f"unknown degradation(s) {unknown}; expected some of {list(DEGRADATIONS)}")
    for name in names:
        out = degrade_split(args.data_root, args.split, f"{args.split}_{name}", DEGRADATIONS[name], seed=args.seed)
        print(f"{name}: {DEGRADATIONS[name]} -> {out}")


if __name__ == "__main__":
    main()
