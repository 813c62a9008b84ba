"""What a detector's boxes cost the training-free cascade: their size, their centre, or the boxes it misses.

    python scripts/box_errors.py DATA_ROOT CHECKPOINT_DIR [--split test] [--score 0.3] [--variants gt det size centre]
        [--object NAME] [--boxes-only] [template.GROUP.KEY=VALUE ...]

For every GT instance at least ``--min-visib`` visible, the detector's box of highest IoU with its GT visible box
(at least ``--iou``, score at least ``--score``) is its *found* box. On the found instances the cascade runs with the
GT object id from several boxes, so that identity and matching play no part:

- ``gt``: the GT visible box, taken as exact (as ``kspecpose evaluate mode=template boxes=gt``: no placement search);
- ``det``: the detector's box;
- ``size``: the GT box's centre with the detector box's width and height (the detector's size error alone);
- ``centre``: the detector box's centre with the GT box's width and height (its centre error alone);
- ``rebox``: the detector's box, then the box of the cascade's answer (its projected model, clipped to the
  image) as the box of a second run (``kspecpose.coarse.TemplateCascade.answer_boxes``); ``rebox_best``: whichever
  of the two runs verifies better.

It prints the box errors by part (each side's ratio to the GT box's: the longer side of a thin part sets its depth)
and by apparent size (size ratio, centre offset in box sides), and ADD-S / MSSD recall at
0.1 d for each variant on the same instances. Every variant but ``gt`` is searched around as a detector's box
(``MatchSettings.search_shift`` / ``search_scale``; ``template.match.search_shift=0`` turns that off); none has the
cascade's own second look (``rebox`` is that second search, made here). Nothing is
tuned by this script. ``--boxes-only`` prints the box errors alone (the detector only: a minute for 80 images).
"""

from __future__ import annotations

import argparse
from collections import defaultdict
from pathlib import Path

import torch
from torchvision.ops import box_iou
from tqdm.auto import tqdm

from kspecpose.data.bop import BopDataset, resolve_obj_ids
from kspecpose.geometry import symmetry_transforms
from kspecpose.metrics import add_s, mssd
from kspecpose.models.centernet import inference_settings_from_pairs
from kspecpose.pipeline import PoseEstimator
from miss_causes import parse_overrides

SIZES = ((0, 40, "<40"), (40, 80, "40-80"), (80, 160, "80-160"), (160, 1e9, ">160"))


def variant_boxes(gt: torch.Tensor, det: torch.Tensor, kind: str) -> torch.Tensor:
    """(N, 4) boxes of one variant from the GT and the found boxes (both (N, 4) ``x1, y1, x2, y2``)."""
    if kind in ("gt", "det"):
        return gt if kind == "gt" else det
    c_gt, c_det = (gt[:, :2] + gt[:, 2:]) / 2, (det[:, :2] + det[:, 2:]) / 2
    wh_gt, wh_det = gt[:, 2:] - gt[:, :2], det[:, 2:] - det[:, :2]
    c, wh = (c_gt, wh_det) if kind == "size" else (c_det, wh_gt)
    return torch.cat([c - wh / 2, c + wh / 2], dim=1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data_root")
    ap.add_argument("checkpoint_dir", help="holds detect.ckpt")
    ap.add_argument("--split", default="test")
    ap.add_argument("--max-images", type=int, default=80)
    ap.add_argument("--min-visib", type=float, default=0.3)
    ap.add_argument("--score", type=float, default=0.3, help="detector score threshold")
    ap.add_argument("--iou", type=float, default=0.5)
    ap.add_argument("--rows", type=Path, default=None, help="also write every found instance's row here (JSON)")
    ap.add_argument("--variants", nargs="+", default=["gt", "det", "size", "centre"],
                    choices=["gt", "det", "size", "centre", "rebox"])
    ap.add_argument("--boxes-only", action="store_true", help="the box errors only (no cascade runs)")
    ap.add_argument("--object", default=None, help="only the instances of this obj_id or name")
    ap.add_argument("--inference", action="append", default=[], metavar="KEY=VALUE",
                    help="a CenterNet.set_inference setting, e.g. box_voting=false or test_scales=[1,1.5,2] (repeat for "
                         "more), as benchmarks/detector_curve.py takes them")
    ap.add_argument("overrides", nargs="*", help="template.GROUP.KEY=VALUE settings of the cascade")
    a = ap.parse_args()
    ds = BopDataset(a.data_root, a.split)
    models = ds.models
    only = resolve_obj_ids([a.object], ds.root / "models")[0] if a.object else None
    est = PoseEstimator.from_checkpoints(detector=Path(a.checkpoint_dir) / "detect.ckpt", rough="template", objects=models,
                                         score_threshold=a.score, template=parse_overrides(a.overrides))
    cascade = est.rough
    if a.inference:
        est.detector.net.set_inference(**inference_settings_from_pairs(a.inference))
    points = {i: m.sample_points(500, seed=0) for i, m in models.items()}
    syms = {i: symmetry_transforms(m.symmetries or {}, 10.0) for i, m in models.items()}
    n_inst = 0
    rows: list[dict] = []
    for idx in tqdm(range(min(len(ds), a.max_images)), desc="box errors"):
        sc = ds[idx]
        keep = [g for g in range(sc.num_instances) if int(sc.obj_ids[g]) in models and float(sc.visib_fract[g]) >= a.min_visib
                and (only is None or int(sc.obj_ids[g]) == only)]
        if not keep:
            continue
        n_inst += len(keep)
        det_b, _, det_ids = est.detect(sc.image)
        gt_b = sc.bbox_visib[keep].float()
        if det_b.shape[0] == 0:
            continue
        iou = box_iou(gt_b, det_b.float())
        best, arg = iou.max(dim=1)
        found = (best >= a.iou).nonzero().flatten()
        if found.numel() == 0:
            continue
        g_idx = torch.tensor(keep)[found]
        gt_f, det_f = gt_b[found], det_b[arg[found]].float()
        det_label = det_ids[arg[found]]
        ids = sc.obj_ids[g_idx]
        n = found.numel()
        x = sc.image[None].expand(n, -1, -1, -1)
        K = sc.K[None].expand(n, 3, 3).float()
        R_gt, t_gt = sc.R[g_idx].float(), sc.t[g_idx].float()
        poses = {}
        for kind in [] if a.boxes_only else a.variants:
            if kind == "rebox":
                first = cascade(x, K, det_f, ids, second_look=False)
                boxes2 = cascade.answer_boxes(first.R, first.t, K, ids, x.shape[-2], x.shape[-1], fallback=det_f)
                res = cascade(x, K, boxes2, ids, second_look=False)
                # Whichever of the two verifies better (each in the view of its own box: the library's second look,
                # TemplateCascade.second_look, verifies both in the given box's view instead).
                better = (res.score >= first.score)[:, None]
                poses["rebox_best"] = (torch.where(better[:, :, None], res.R, first.R), torch.where(better, res.t, first.t))
                poses["first"] = (first.R, first.t)
                scores = (first.score, res.score)
            else:
                res = cascade(x, K, variant_boxes(gt_f, det_f, kind), ids, exact_boxes=kind == "gt", second_look=False)
            poses[kind] = (res.R, res.t)
        for j in range(n):
            oid = int(ids[j])
            m = models[oid]
            wh_gt, wh_det = gt_f[j, 2:] - gt_f[j, :2], det_f[j, 2:] - det_f[j, :2]
            side = float(wh_gt.max())
            long_side = int(wh_gt.argmax())
            row = dict(side=side, iou=float(best[found[j]]), size_ratio=float((wh_det.prod() / wh_gt.prod()).sqrt()),
                       obj_id=oid, long_ratio=float(wh_det[long_side] / wh_gt[long_side]),
                       short_ratio=float(wh_det[1 - long_side] / wh_gt[1 - long_side]),
                       offset=float((((det_f[j, :2] + det_f[j, 2:]) - (gt_f[j, :2] + gt_f[j, 2:])) / 2).norm() / side),
                       label_right=int(det_label[j]) == oid)
            sR, st = syms[oid]
            if "rebox" in poses:
                row["score_first"], row["score_rebox"] = float(scores[0][j]), float(scores[1][j])
            for kind, (R, t) in poses.items():
                e_s = add_s(R[j : j + 1], t[j : j + 1], R_gt[j : j + 1], t_gt[j : j + 1], points[oid])
                e_m = mssd(R[j : j + 1], t[j : j + 1], R_gt[j : j + 1], t_gt[j : j + 1], points[oid], sR, st)
                row[kind] = (float(e_s) < 0.1 * m.diameter, float(e_m) < 0.1 * m.diameter)
            rows.append(row)
    if a.rows is not None:
        import json

        a.rows.write_text(json.dumps(rows))
    print(f"\n{n_inst} instances >= {a.min_visib:.0%} visible; {len(rows)} found (IoU >= {a.iou}, score >= {a.score})\n")
    def q3(v: list[float]) -> str:
        q = torch.quantile(torch.tensor(v), torch.tensor([0.1, 0.5, 0.9])).tolist()
        return f"{q[1]:.3f} ({q[0]:.3f}-{q[2]:.3f})"

    print("| part | found | longer side ratio, median (10-90 %) | mean abs log longer ratio | shorter side ratio | IoU | label right |")
    print("|---|---|---|---|---|---|---|")
    for oid in sorted({r["obj_id"] for r in rows}):
        g = [r for r in rows if r["obj_id"] == oid]
        name = getattr(models[oid], "name", str(oid))
        spread = float(torch.tensor([r["long_ratio"] for r in g]).log().abs().mean())
        right = 100.0 * sum(r["label_right"] for r in g) / len(g)
        print(f"| {name} | {len(g)} | {q3([r['long_ratio'] for r in g])} | {spread:.3f} | {q3([r['short_ratio'] for r in g])} "
              f"| {q3([r['iou'] for r in g])} | {right:.1f} % |")
    print()
    # The pose columns are the variants run (with "rebox": its first run and the better of the two too).
    kinds = [k for k in ["first"] + a.variants + ["rebox_best"] if rows and k in rows[0]]
    head = "".join(f" {k} ADD-S / MSSD |" for k in kinds)
    print(f"| size | found | median size ratio | size ratio 10-90 % | median centre offset (sides) |{head}")
    print("|---|---|---|---|---|" + "---|" * len(kinds))
    groups = defaultdict(list)
    for r in rows:
        for lo, hi, name in SIZES:
            if lo <= r["side"] < hi:
                groups[name].append(r)
        groups["all"].append(r)
    for name in [s[2] for s in SIZES] + ["all"]:
        g = groups.get(name, [])
        if not g:
            continue
        ratio = torch.tensor([r["size_ratio"] for r in g])
        q = torch.quantile(ratio, torch.tensor([0.1, 0.5, 0.9])).tolist()
        cen = float(torch.tensor([r["offset"] for r in g]).median())
        cells = "".join(
            f" {100.0 * sum(r[k][0] for r in g) / len(g):.1f} / {100.0 * sum(r[k][1] for r in g) / len(g):.1f} |" for k in kinds
        )
        print(f"| {name} | {len(g)} | {q[1]:.3f} | {q[0]:.3f}-{q[2]:.3f} | {cen:.3f} |{cells}")
    if rows and "score_first" in rows[0]:
        # The second search only where the first answer's calibrated score is below a cut, kept where it verifies better.
        print("\n| second search where the first score < | boxes searched twice | ADD-S@0.1d | MSSD@0.1d |\n|---|---|---|---|")
        for cut in (0.0, 0.5, 0.6, 0.7, 0.8, 0.9, 1.01):
            pick = [r["score_first"] < cut and r["score_rebox"] >= r["score_first"] for r in rows]
            twice = sum(r["score_first"] < cut for r in rows)
            ok = [[(r["rebox"] if p else r["first"])[m] for r, p in zip(rows, pick)] for m in (0, 1)]
            print(f"| {cut:.2f} | {100.0 * twice / len(rows):.0f} % | {100.0 * sum(ok[0]) / len(rows):.1f} | {100.0 * sum(ok[1]) / len(rows):.1f} |")


if __name__ == "__main__":
    main()
