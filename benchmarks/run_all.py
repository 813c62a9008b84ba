"""Run every benchmark script and keep their printed figures: ``python benchmarks/run_all.py [--quick] [--out FILE]``.

``--quick`` (under 10 minutes on 2 cores) shortens each script's timing windows and workloads. Each script
prints the machine it ran on; the combined log goes to ``--out`` (default ``benchmarks/last_run.txt``).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent

# (script, arguments for --quick, arguments for a full run)
SCRIPTS = [
    ("render.py", ["--quick"], []),
    ("data.py", ["--quick"], []),
    ("metrics.py", ["--min-seconds", "0.3", "--poses", "8"], []),
    ("detector.py", ["--archs", "fasterrcnn_mobilenet_v3_large_320_fpn", "--iters", "2"], ["--train"]),
    ("rough.py", ["--iters", "3", "--warmup", "1"], []),
    ("refine.py", ["--quick"], []),
    ("cascade.py", ["--quick"], []),
    ("template_cascade.py", ["--quick"], []),
    ("template_matching.py", ["--quick"], []),
    ("cascade_memory.py", ["--boxes", "8", "--max-boxes", "0", "4"], []),
    ("occlusion.py", ["--images", "10"], []),
]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--only", nargs="*", default=None, help="script names to run (default: all)")
    ap.add_argument("--out", default=str(HERE / "last_run.txt"))
    args = ap.parse_args()
    log = []
    failed = []
    start = time.perf_counter()
    for script, quick, full in SCRIPTS:
        if args.only and script not in args.only and script.removesuffix(".py") not in args.only:
            continue
        cmd = [sys.executable, str(HERE / script), *(quick if args.quick else full)]
        print(f"\n=== {' '.join(cmd[1:])}", flush=True)
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True)
        out = proc.stdout + (proc.stderr if proc.returncode else "")
        print(out, end="", flush=True)
        print(f"--- {script}: {time.perf_counter() - t0:.0f} s, exit {proc.returncode}")
        log.append(f"=== {' '.join(cmd[1:])}\n{out}")
        if proc.returncode:
            failed.append(script)
    Path(args.out).write_text("\n".join(log))
    print(f"\nall benchmarks: {(time.perf_counter() - start) / 60:.1f} min; log in {args.out}" + (f"; FAILED: {', '.join(failed)}" if failed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
