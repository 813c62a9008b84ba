"""Measure a pose stage's errors on a BOP split, for the refiner's training starts (``data.init_errors``).

Reads the ``results_bop19.csv`` of a ``kspecpose evaluate`` run (e.g. ``mode=template boxes=gt`` for the
training-free path, or ``mode=cascade`` without a refiner for the rough net), matches each estimate to the
GT instance of its object nearest in translation, takes the exact-symmetry equivalent of the GT nearest in
rotation as the reference, and writes :class:`kspecpose.data.PoseErrorSamples` JSON.

Use a split that is not the one you report on (the shipped ``template`` errors come from the ``calib``
split, seed 2000, never from the test split):

    kspecpose evaluate mode=template boxes=gt data_root=D split=calib output_dir=E
    python scripts/measure_init_errors.py --results E/results_bop19.csv --data_root D --split calib \\
        --out kspecpose/data/init_errors/template.json --source "template cascade, calib split"
"""

from __future__ import annotations

import argparse
import numpy as np
import torch


def main(argv: list[str] | None = None) -> None:
    from kspecpose.data import BopDataset, PoseErrorSamples, load_bop_models
    from kspecpose.data.bop import find_models_dir
    from kspecpose.evaluation.starts import match_to_instances, read_bop19_csv
    from kspecpose.lit.object_tensors import ObjectTensors, symmetric_rotation_error_deg

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--results", required=True, help="results_bop19.csv of a kspecpose evaluate run")
    ap.add_argument("--data_root", required=True)
    ap.add_argument("--split", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--source", default="")
    ap.add_argument("--max_te_rel", type=float, default=0.5, help="estimates further than this x depth from every GT are not matched")
    a = ap.parse_args(argv)

    est = read_bop19_csv(a.results)
    if not est:
        raise SystemExit(f"{a.results}: no estimates")
    models = load_bop_models(find_models_dir(a.data_root))
    objs = ObjectTensors(models, sym_step_deg=1.0, owner="measure_init_errors")
    ds = BopDataset(a.data_root, a.split, obj_ids=sorted(models), load_masks=False)
    R_est, t_est, R_ref, t_ref = [], [], [], []
    for i in range(len(ds)):
        scene = ds[i]
        matched = match_to_instances(est.get((scene.scene_id, scene.im_id), []), scene.obj_ids, scene.t, a.max_te_rel)
        for g, e in sorted(matched.items()):
            rows = objs.rows(torch.tensor([e.obj_id]))
            _, best = symmetric_rotation_error_deg(e.R[None], scene.R[g][None].float(), objs.sym_R[rows], objs.sym_mask[rows])
            S_R, S_t = objs.sym_R[rows, best][0], objs.sym_t[rows, best][0]
            R_est.append(e.R), t_est.append(e.t)
            R_ref.append(scene.R[g].float() @ S_R), t_ref.append(scene.R[g].float() @ S_t + scene.t[g].float())
    if not R_est:
        raise SystemExit(f"{a.results}: no estimate matched a GT instance of {a.data_root}/{a.split}")
    e = PoseErrorSamples.measure(torch.stack(R_est), torch.stack(t_est), torch.stack(R_ref), torch.stack(t_ref), a.source)
    e.save(a.out)
    ang = np.degrees(e.rotvec.norm(dim=1).numpy())
    te = (e.t_rel.norm(dim=1) * 100).numpy()
    print(f"{len(e)} errors -> {a.out}: rotation median {np.median(ang):.1f} deg (90 % {np.percentile(ang, 90):.1f}), "
          f"translation median {np.median(te):.2f} % of depth (90 % {np.percentile(te, 90):.2f})")


if __name__ == "__main__":
    main()
