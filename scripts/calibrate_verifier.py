"""Fit the verification score's calibration on generated data with known poses, and print its reliability.

    python scripts/calibrate_verifier.py DATA_ROOT [--split calib] [--max-images 40]

Runs the training-free cascade (``PoseEstimator(models, rough="template")``) from GT visible boxes on a BOP split,
records each final pose's raw verification score and whether it is right (``--target adds``: ADD-S < 0.1 d, the
pose right up to the part's look-alike rotations, what the image can show; ``--target mssd``: MSSD < 0.1 d, which
also needs the spin that only a visible set screw or flat decides), fits ``score = sigmoid(a * (raw - b))`` by
logistic regression, and prints ``(a, b)`` (for ``VerifySettings.calibration`` / ``conf/template/default.yaml``) with
a reliability table for both targets: per score bin, how many poses and how many were right.
Use a split that is not the test split (e.g. ``kspecpose generate split=calib seed=2000``).
"""

from __future__ import annotations

import argparse

import torch
from tqdm.auto import tqdm

from kspecpose.coarse import calibrate, calibrated
from kspecpose.data.bop import BopDataset
from kspecpose.geometry import bop_symmetry_step_deg, symmetry_transforms
from kspecpose.metrics import add_s, mssd
from kspecpose.pipeline import PoseEstimator


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data_root")
    ap.add_argument("--split", default="calib")
    ap.add_argument("--max-images", type=int, default=40)
    ap.add_argument("--min-visib-fract", type=float, default=0.3)
    ap.add_argument("--target", choices=("adds", "mssd"), default="adds")
    args = ap.parse_args()
    ds = BopDataset(args.data_root, args.split)
    models = ds.models
    est = PoseEstimator(models, rough="template")
    raw, ok, ok_adds = [], [], []
    for idx in tqdm(range(min(len(ds), args.max_images)), desc="calibrate"):
        sc = ds[idx]
        keep = [g for g in range(sc.num_instances) if int(sc.obj_ids[g]) in models and float(sc.visib_fract[g]) >= args.min_visib_fract]
        if not keep:
            continue
        b, ids = sc.bbox_visib[keep], sc.obj_ids[keep]
        x = sc.image[None].expand(len(keep), -1, -1, -1)
        res = est.rough(x, sc.K[None].expand(len(keep), 3, 3), b, ids, exact_boxes=True)
        for j, g in enumerate(keep):
            m = models[int(ids[j])]
            sR, st = symmetry_transforms(m.symmetries, bop_symmetry_step_deg(0.01))
            e = mssd(res.R[j : j + 1], res.t[j : j + 1], sc.R[g : g + 1].float(), sc.t[g : g + 1].float(), m.sample_points(500), sR, st)
            ea = add_s(res.R[j : j + 1], res.t[j : j + 1], sc.R[g : g + 1].float(), sc.t[g : g + 1].float(), m.sample_points(500))
            raw.append(float(res.verification.raw[j]))
            ok.append(bool(float(e) < 0.1 * m.diameter))
            ok_adds.append(bool(float(ea) < 0.1 * m.diameter))
    r = torch.tensor(raw)
    targets = {"adds": torch.tensor(ok_adds), "mssd": torch.tensor(ok)}
    a, b = calibrate(r, targets[args.target])
    print(f"{len(r)} poses; right: {int(targets['adds'].sum())} by ADD-S < 0.1 d, {int(targets['mssd'].sum())} by MSSD < 0.1 d")
    print(f"calibration on {args.target}: [{a:.3f}, {b:.4f}]   # VerifySettings.calibration (conf/template/default.yaml verify.calibration)")
    # The fit's own reliability, and the shipped calibration's on the same poses (on a part it was not fitted on,
    # the second is what a user's robot would see).
    shipped = tuple(est.verifier.settings.calibration)
    for title, cal in ((f"fitted here {a:.3f}, {b:.4f}", (a, b)), (f"shipped {shipped[0]:g}, {shipped[1]:g}", shipped)):
        s = calibrated(r, cal)
        print(f"\nscores with the calibration {title}")
        print("| score | poses | right by ADD-S | right by MSSD |\n|---|---|---|---|")
        for lo in (0.0, 0.2, 0.4, 0.6, 0.8):
            sel = (s >= lo) & (s < lo + 0.2 + (1e-6 if lo == 0.8 else 0))
            n = int(sel.sum())
            pct = lambda y: f"{int(y[sel].sum())} ({100.0 * float(y[sel].float().mean()):.0f} %)" if n else "-"  # noqa: E731
            print(f"| {lo:.1f}-{lo + 0.2:.1f} | {n} | {pct(targets['adds'])} | {pct(targets['mssd'])} |")

if __name__ == "__main__":
    main()
