"""Can the image tell a near-symmetric part's spin at all? Render each instance at its true pose and turned about the
part's near-symmetry axis, count the edge pixels that differ, and set the cascade's MSSD success beside it.

    python scripts/spin_observability.py DATA --split test --results eval/template/results_bop19.csv
    python scripts/spin_observability.py DATA --results R.csv --objects pulley pulley_with_screw --images 20

For every GT instance at least ``--min-visib`` visible of a part with a near-symmetry axis
(:func:`kspecpose.objects.near_symmetries`, as the cascade's spins use it), in the verification crop of its GT box
(``VerifySettings``: the resolution at which the cascade decides): the visible rendered edges at the true pose and at
every turn (``--step`` degrees) whose MSSD from the truth is at least 0.1 d (a turn the metric counts as wrong) are
compared, and the instance's **observability** is the smallest number of edge pixels, over those turns, that lie
more than 2 px (``--distance``) from the other render's edges, counted inside the instance's visible mask. An
instance near 0 px has a wrong turn that looks the same as the truth from this view (a set screw on the hidden
side): no edge-based method can choose its spin, and MSSD there is chance. The table puts the cascade's MSSD@0.1d
(from ``--results``) in bins of observability, and writes the per-instance figures to ``--csv``.

With ``--versus OTHER`` the look-alikes are the other part at the instance's pose, turned every step: can a box be
named at all (the pulley against the pulley_with_screw, whose only difference is the screw in the hole)?
"""

from __future__ import annotations

import argparse
import csv
import math
from pathlib import Path

import numpy as np
import torch

BINS = ((0, 5), (5, 15), (15, 40), (40, 10**9))


def _far_from(b: np.ndarray, distance: float) -> np.ndarray:
    # Pixels farther than distance from every edge pixel of b (all of them when b has none).
    from scipy.ndimage import distance_transform_edt

    return distance_transform_edt(~b) > distance if b.any() else np.ones_like(b)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data_root", type=Path)
    ap.add_argument("--split", default="test")
    ap.add_argument("--results", type=Path, required=True, help="results_bop19.csv of kspecpose evaluate mode=template")
    ap.add_argument("--objects", nargs="*", default=None, help="names or ids (default: every part with a near axis)")
    ap.add_argument("--images", type=int, default=None)
    ap.add_argument("--min-visib", type=float, default=0.3)
    ap.add_argument("--step", type=float, default=10.0, help="turns tested, degrees")
    ap.add_argument("--distance", type=float, default=2.0, help="px of the verification crop")
    ap.add_argument("--csv", type=Path, default=None)
    ap.add_argument("--versus", default=None, help="another part (name or id): compare each instance with that part at the "
                    "same pose, turned by every step (0 included): can the image tell the two parts apart at all?")
    a = ap.parse_args()
    from tqdm import tqdm

    from kspecpose.coarse import TemplateCascade
    from kspecpose.coarse.hypotheses import spin_poses
    from kspecpose.data.bop import BopDataset, resolve_obj_ids
    from kspecpose.edges import binary_dilation
    from kspecpose.evaluation.starts import match_to_instances, read_bop19_csv
    from kspecpose.geometry import bop_symmetry_step_deg, crop_and_resize, symmetry_transforms
    from kspecpose.metrics import mssd

    ds = BopDataset(a.data_root, a.split, load_masks=True)
    models = ds.models
    cascade = TemplateCascade(models)
    wanted = resolve_obj_ids(a.objects, a.data_root / "models") if a.objects else sorted(models)
    axes = {o: cascade.near_axis(o) for o in wanted}
    axes = {o: ax for o, ax in axes.items() if ax is not None}
    if not axes:
        raise SystemExit(f"none of the objects {wanted} has a near-symmetry axis")
    results = read_bop19_csv(a.results)
    other = resolve_obj_ids([a.versus], a.data_root / "models")[0] if a.versus else None
    if other is not None:
        axes.pop(other, None)
    ver = cascade.verifier
    angles = torch.arange(a.step, 360.0 - 1e-6, a.step) * math.pi / 180.0
    syms = {o: symmetry_transforms(models[o].symmetries, bop_symmetry_step_deg(0.01)) for o in axes}
    pts = {o: models[o].sample_points(1000) for o in axes}
    rows = []
    n_img = len(ds) if a.images is None else min(len(ds), a.images)
    for i in tqdm(range(n_img), desc="images", unit="image"):
        sc = ds[i]
        got = match_to_instances(results.get((int(sc.scene_id), int(sc.im_id)), []), sc.obj_ids, sc.t)
        for g in range(sc.num_instances):
            o = int(sc.obj_ids[g])
            if o not in axes or float(sc.visib_fract[g]) < a.min_visib:
                continue
            R, t = sc.R[g : g + 1].float(), sc.t[g : g + 1].float()
            # The look-alikes: this part turned (MSSD-wrong turns only), or the other part at every turn.
            turns = angles if other is None else torch.cat([torch.zeros(1), angles])
            Rs, ts = spin_poses(R, t, axes[o][0].float(), axes[o][1].float(), turns)
            Rs, ts = Rs[0], ts[0]
            d = float(models[o].diameter)
            sR, st = syms[o]
            if other is None:
                wrong = mssd(Rs, ts, R.expand_as(Rs), t.expand_as(ts), pts[o], sR, st) >= 0.1 * d
            else:
                wrong = torch.ones(len(turns), dtype=torch.bool)
            box = sc.bbox_visib[g : g + 1].float()
            view = ver.view(sc.image[None], sc.K[None], box)
            S = int(ver.settings.crop_size)
            vis = crop_and_resize(sc.masks_visib[g][None, None].float(), view.crop_box, S)[0, 0] > 0.5
            vis = binary_dilation(vis[None, None], 2)[0, 0].numpy()
            allR, allt = torch.cat([R, Rs]), torch.cat([t, ts])
            rendered = torch.full((len(allR),), o)
            if other is not None:
                rendered[1:] = other
            r = ver.renderer.render(ver.models, rendered, allR, allt, view.K_crop.expand(len(allR), 3, 3), edges=True)
            e = (r.edges[:, 0] > 0.5).numpy()
            far_truth = _far_from(e[0], a.distance)  # once, shared by every turn
            diffs = [
                int((_far_from(e[k + 1], a.distance) & e[0] & vis).sum()) + int((far_truth & e[k + 1] & vis).sum())
                for k in range(len(turns))
                if bool(wrong[k])
            ]
            obs = min(diffs) if diffs else -1  # -1: no turn is wrong by MSSD (nothing to tell apart)
            # Chance: the share of all turns (0 included) that MSSD counts as right, what a blind spin scores; a
            # blind choice between two parts that look the same is right half the time.
            chance = (1.0 + float((~wrong).sum())) / (1.0 + len(angles)) if other is None else 0.5
            est = got.get(g)
            ok = None
            if est is not None and other is None:
                ok = bool(mssd(est.R[None].float(), est.t[None].float(), R, t, pts[o], sR, st)[0] < 0.1 * d)
            box_px = float((box[0, 2:] - box[0, :2]).max())
            rows.append(dict(obj_id=o, scene_id=int(sc.scene_id), im_id=int(sc.im_id), inst=g, box_px=round(box_px, 1),
                             observability_px=obs, chance=round(chance, 3), cascade_mssd_ok=ok))
    if a.csv:
        from kspecpose.atomic import atomic_write

        def write(tmp: Path) -> None:
            with tmp.open("w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=list(rows[0]))
                w.writeheader()
                w.writerows(rows)

        atomic_write(a.csv, write)
    print(f"\nturns every {a.step:g}°, edge pixels more than {a.distance:g} px apart in the {ver.settings.crop_size}-px "
          "verification crop, inside the visible mask; MSSD@0.1d of --results per bin\n")
    head = " | ".join(f"{lo}-{hi - 1} px" if hi < 10**8 else f">= {lo} px" for lo, hi in BINS)
    if other is not None:
        print(f"--versus {getattr(models[other], 'name', other)}: each instance against that part at its pose turned every "
              f"{a.step:g}°; the ceilings are those of naming the part right (a look-alike is a coin flip)\n")
    print(f"| object | instances | {head} | MSSD@0.1d | ceiling if >= 5 px decide | ceiling if >= 15 px decide |\n|---|---|"
          + "---|" * (len(BINS) + 3))
    for o in axes:
        sel = [r for r in rows if r["obj_id"] == o and r["observability_px"] >= 0]
        cells = []
        for lo, hi in BINS:
            b = [r for r in sel if lo <= r["observability_px"] < hi]
            scored = [r for r in b if r["cascade_mssd_ok"] is not None]
            rate = f"{100.0 * sum(r['cascade_mssd_ok'] for r in scored) / len(scored):.0f} %" if scored else "-"
            cells.append(f"{len(b)} ({rate})")
        every = [r for r in rows if r["obj_id"] == o]
        ok = f"{100.0 * sum(bool(r['cascade_mssd_ok']) for r in every) / max(len(every), 1):.1f}" if other is None else "-"
        # An instance whose every wrong turn differs by at least k px is decidable; the rest score chance.
        ceil = [100.0 * sum(1.0 if r["observability_px"] >= k or r["observability_px"] < 0 else r["chance"] for r in every)
                / max(len(every), 1) for k in (5, 15)]
        print(f"| {getattr(models[o], 'name', o)} | {len(every)} | " + " | ".join(cells)
              + f" | {ok} | {ceil[0]:.1f} | {ceil[1]:.1f} |")
    print("\ncells: instances in the bin by observability (the cascade's MSSD@0.1d among them); ceilings: the best score "
          "an edge-based method can expect when the instances whose every look-alike is at least 5 (15) px apart are "
          "decided right and the others score chance (a turn MSSD accepts; with --versus, 0.5)")


if __name__ == "__main__":
    main()
