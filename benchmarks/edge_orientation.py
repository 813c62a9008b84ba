"""``edge_orientation`` over a whole map against at its edge pixels only (``where=``), on the verifier's renders.

    python benchmarks/edge_orientation.py                 # 22 hypotheses of each built-in part, 96 / 160 / 256 px
    python benchmarks/edge_orientation.py --threads 1 --repeats 20

Renders each built-in part's sharp edges and contour at ``--n`` random poses in a crop of each size (as the
verification and EdgeAlign see their hypotheses), then times ``edge_orientation(edges)`` and
``edge_orientation(edges, where=edges | contour)`` (what the verifier asks for) and prints the median ms per call,
the speed-up and the share of wanted pixels whose angles differ by more than 1e-3 rad (modulo pi; the two sum in
another order, which moves only the angle of a nearly isotropic tensor, at a crossing).
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine_info, wall_times  # noqa: E402

from kspecpose.edges import binary_dilation, edge_orientation  # noqa: E402
from kspecpose.data.scenes import random_rotation  # noqa: E402
from kspecpose.objects.builtin import builtin_models  # noqa: E402
from kspecpose.render import Renderer  # noqa: E402


def _median_ms(fn, repeats: int) -> float:
    return 1e3 * statistics.median(wall_times(fn, torch.device("cpu"), warmup=1, iters=repeats))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=22, help="hypotheses per call")
    ap.add_argument("--sizes", type=int, nargs="+", default=[96, 160, 256])
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(machine_info("cpu"), f"threads {torch.get_num_threads()}")
    models = builtin_models()
    print("| part | crop px | edge + contour px per map | dense ms | where= ms | speed-up | pixels > 1e-3 rad apart, % |")
    print("|---|---|---|---|---|---|---|")
    rng = np.random.default_rng(0)
    for obj_id, model in models.items():
        for S in args.sizes:
            f = 2.0 * S
            K = torch.tensor([[f, 0.0, (S - 1) / 2], [0.0, f, (S - 1) / 2], [0.0, 0.0, 1.0]])
            z = f * float(model.diameter) / (S / 1.3)  # the diameter spans the crop over the verifier's pad 1.3
            R = torch.from_numpy(np.stack([random_rotation(rng) for _ in range(args.n)])).float()
            t = torch.tensor([0.0, 0.0, z]).expand(args.n, 3)
            r = Renderer(S, S, backend="torch").render(models, [obj_id] * args.n, R, t, K[None].expand(args.n, 3, 3), edges=True)
            edges = r.edges > 0.5
            inner = r.mask.bool()
            where = edges | (inner & binary_dilation(~inner, 1))
            e = edges.float()
            dense_ms = _median_ms(lambda: edge_orientation(e), args.repeats)
            where_ms = _median_ms(lambda: edge_orientation(e, where=where), args.repeats)
            d, w = edge_orientation(e), edge_orientation(e, where=where)
            diff = (torch.remainder(d - w + 0.5 * math.pi, math.pi) - 0.5 * math.pi).abs()[where]
            px = float(where.flatten(1).sum(1).float().mean())
            far = 100.0 * float((diff > 1e-3).float().mean()) if diff.numel() else 0.0
            print(f"| {model.name} | {S} | {px:.0f} | {dense_ms:.1f} | {where_ms:.1f} | {dense_ms / where_ms:.2f}x | {far:.2f} |")


if __name__ == "__main__":
    main()
