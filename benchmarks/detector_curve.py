"""Detector checkpoints scored on a BOP split: recall@IoU0.5 with the right object id and mAP@0.5 (the learning curve).

    python benchmarks/detector_curve.py --data /work/data/acc --split test ckpts/cpu_03.0min.ckpt ckpts/cpu_06.0min.ckpt
    python benchmarks/detector_curve.py --data /work/data/acc --identify ckpts/agnostic/cpu_15.0min.ckpt

Scored instances are those at least ``--min-visib`` visible (30 %, docs/accuracy.md); a detection whose best match
(IoU >= 0.5) is a less visible instance is left out, neither a hit nor a false positive. Columns per checkpoint:

* ``recall@0.5`` with the right id at the pipeline's score threshold (``--score-threshold``, 0.5) and at any score
  (up to 100 detections per image);
* ``mAP@0.5`` over the objects (COCO, torchmetrics) with the detector's labels;
* with ``--sweep 0.2,0.3,...``: recall and precision at each score threshold (to choose ``model.score_threshold`` on a
  split that is not the test split);
* for a class-agnostic checkpoint, without ``--identify``: the same with every id counted as right ("any id"); with
  ``--identify``: each detection at or above ``--identify-threshold`` is identified by
  :meth:`kspecpose.pipeline.PoseEstimator.identify` (the template cascade of every object), then scored per object
  (detections below that threshold are dropped, so the mAP is a lower bound);
* for a checkpoint whose boxes carry label probabilities (a CenterNet with ``identity_head``): ``--any-id`` scores it
  as class-agnostic, and ``--identify`` keeps the labels the detector is sure of (``--label-trust``) and verifies the
  others among its best two, as :class:`~kspecpose.pipeline.PoseEstimator` does;
* with ``--identifier identify.ckpt``: the box classifier's labels replace the detector's
  (:class:`~kspecpose.models.part_classifier.IdentifiedDetector`; ``--combine product`` multiplies both, and boxes
  above ``--no-part-threshold`` "no part" probability are dropped); with ``--identify`` too, the unsure ones are
  verified as above;
* ``identity_accuracy``: of the detections that hit a scored instance (IoU >= 0.5), the share labelled with its id.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch
from torchvision.ops import box_iou

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine_info  # noqa: E402

from kspecpose.evaluation.report import SIZE_BUCKETS  # noqa: E402


def _match(boxes: torch.Tensor, scores: torch.Tensor, labels: torch.Tensor, gt_boxes: torch.Tensor, gt_labels: torch.Tensor) -> torch.Tensor:
    """(G,) bool: GT instances matched (IoU >= 0.5, same label) by a detection, greedily by falling score."""
    hit = torch.zeros(len(gt_boxes), dtype=torch.bool)
    if len(boxes) == 0 or len(gt_boxes) == 0:
        return hit
    iou = box_iou(boxes, gt_boxes)
    for d in torch.argsort(scores, descending=True).tolist():
        ok = (iou[d] >= 0.5) & (gt_labels == labels[d]) & ~hit
        if bool(ok.any()):
            hit[int(torch.argmax(torch.where(ok, iou[d], torch.zeros_like(iou[d]))))] = True
    return hit


def evaluate(ckpt: Path, data: list, models: dict, a: argparse.Namespace) -> dict:
    from torchmetrics.detection import MeanAveragePrecision

    from kspecpose.lit import DetectorModule
    from kspecpose.pipeline import PoseEstimator, known_label_probs

    module = DetectorModule.load_from_checkpoint(str(ckpt), map_location="cpu").eval()
    if a.inference:
        from kspecpose.models.centernet import inference_settings_from_pairs

        module.net.set_inference(**inference_settings_from_pairs(a.inference))
    detector = module
    labelled = getattr(module.net, "identity_head", False)
    if a.identifier is not None:
        from kspecpose.lit import IdentityModule
        from kspecpose.models.part_classifier import IdentifiedDetector

        classifier = IdentityModule.load_from_checkpoint(str(a.identifier), map_location="cpu").net.eval()
        detector = IdentifiedDetector(module, classifier, combine=a.combine, no_part_threshold=a.no_part_threshold)
        labelled = True
    agnostic = (module.class_agnostic and a.identifier is None) or a.any_id
    template = {"cascade": {"label_trust": a.label_trust, "identify_top": a.identify_top, "reidentify_below": a.reidentify_below}}
    est = PoseEstimator(models, rough="template", device="cpu", template=template) if a.identify and (agnostic or labelled) else None
    metric = MeanAveragePrecision(box_format="xyxy", iou_type="bbox", iou_thresholds=[0.5], backend="pycocotools")
    thr_default = float(module.hparams.score_threshold) if a.score_threshold is None else float(a.score_threshold)
    sweep = [float(x) for x in a.sweep.split(",")] if a.sweep else []
    sweep_hits = [0] * len(sweep)
    sweep_dets = [0] * len(sweep)
    by_obj: dict[int, list[int]] = {}  # obj_id -> [instances, found at any score, found at the threshold]
    by_size: dict[str, list[int]] = {}
    n_gt = hit_thr = hit_any = 0
    t_det = t_id = 0.0
    id_right = id_total = 0
    trust_rows: list[tuple[float, bool, bool]] = []
    for scene in data:
        t0 = time.perf_counter()
        det = detector.detect([scene.image], score_threshold=0.0)[0]
        t_det += time.perf_counter() - t0
        vis = scene.visib_fract >= a.min_visib
        seen = scene.visib_fract > 0
        gt_b, gt_l = scene.bbox_visib[vis], scene.obj_ids[vis]
        gt_obj = gt_l  # gt_l is relabelled below for class-agnostic scoring; the true ids stay here
        ign_b = scene.bbox_visib[seen & ~vis]
        if len(ign_b) and len(det):
            # Left out: detections of an instance too occluded to score, unless they fit a scored one better.
            iou_i = box_iou(det.boxes, ign_b).amax(1)
            iou_s = box_iou(det.boxes, gt_b).amax(1) if len(gt_b) else torch.zeros(len(det))
            det = det.select(~((iou_i >= 0.5) & (iou_i > iou_s)))
        boxes, scores, labels = det.boxes, det.scores, det.labels
        if est is not None:
            det = det.select(det.scores >= a.identify_threshold)
            boxes, scores, labels = det.boxes, det.scores, det.labels
            probs = None
            if labelled:  # the detector's probabilities over the known objects, as the pipeline reads them
                probs, labels, _ = known_label_probs(det.label_scores, sorted(models))
            if len(boxes):
                t0 = time.perf_counter()
                det_labels = labels
                ident = est._identify_detections(scene.image, scene.K, boxes, labels, probs) if labelled else est.identify(scene.image, scene.K, boxes)
                if ident is not None:
                    labels = ident.obj_ids
                t_id += time.perf_counter() - t0
                if labelled and len(gt_b):
                    # For --trust-sweep: each hitting box's label confidence, and whether the label / the verified id is right.
                    iou = box_iou(boxes, gt_b)
                    for d in range(len(boxes)):
                        if float(iou[d].max()) >= 0.5:
                            truth = int(gt_l[int(torch.argmax(iou[d]))])
                            trust_rows.append((float(probs[d].max()), int(det_labels[d]) == truth, int(labels[d]) == truth))
        elif agnostic:
            gt_l = torch.ones_like(gt_l)
            labels = torch.ones_like(labels)
        if not agnostic or est is not None:
            iou = box_iou(boxes, gt_b) if len(gt_b) and len(boxes) else torch.zeros(len(boxes), 0)
            for d in range(len(boxes)):
                if iou.shape[1] and float(iou[d].max()) >= 0.5 and (est is not None or float(scores[d]) >= thr_default):
                    id_total += 1
                    id_right += int(labels[d] == gt_l[int(torch.argmax(iou[d]))])
        metric.update([{"boxes": boxes, "scores": scores, "labels": labels}], [{"boxes": gt_b, "labels": gt_l}])
        n_gt += len(gt_b)
        found_any = _match(boxes, scores, labels, gt_b, gt_l)
        hit_any += int(found_any.sum())
        thr = scores >= thr_default
        found_thr = _match(boxes[thr], scores[thr], labels[thr], gt_b, gt_l)
        hit_thr += int(found_thr.sum())
        side = (gt_b[:, 2:] - gt_b[:, :2]).amax(1) if len(gt_b) else torch.zeros(0)
        for g in range(len(gt_b)):
            # Every bucket the box falls in (the pose tables' SIZE_BUCKETS, whose last one overlaps the others).
            keys = [(by_obj, int(gt_obj[g]))] + [(by_size, label) for lo, hi, label in SIZE_BUCKETS if lo <= float(side[g]) < hi]
            for table, key in keys:
                row = table.setdefault(key, [0, 0, 0])
                row[0] += 1
                row[1] += int(found_any[g])
                row[2] += int(found_thr[g])
        for j, s_min in enumerate(sweep):
            k = scores >= s_min
            sweep_hits[j] += int(_match(boxes[k], scores[k], labels[k], gt_b, gt_l).sum())
            sweep_dets[j] += int(k.sum())
    res = metric.compute()
    out = {
        "checkpoint": str(ckpt),
        "class_agnostic": agnostic,
        "ids": ("identified" if not labelled else f"labels, verified below {a.label_trust:g}, others tried below {a.reidentify_below:g}")
        if est is not None else ("any id" if agnostic else "detector labels"),
        "identifier": None if a.identifier is None else f"{a.identifier} (combine {a.combine}, no part above {a.no_part_threshold:g})",
        "instances": n_gt,
        "score_threshold": thr_default,
        f"recall@0.5 (score >= {thr_default:g})": hit_thr / max(n_gt, 1),
        "recall@0.5 (any score)": hit_any / max(n_gt, 1),
        "mAP@0.5": float(res["map_50"]),
        "detect_ms_per_image": 1e3 * t_det / len(data),
    }
    def recall_rows(table: dict, keys: list) -> dict:
        return {str(k): {"instances": v[0], "recall_any_score": v[1] / v[0], "recall_at_threshold": v[2] / v[0]} for k in keys if (v := table.get(k))}

    out["recall_by_object"] = {(getattr(models.get(int(k)), "name", None) or k): v for k, v in recall_rows(by_obj, sorted(by_obj)).items()}
    out["recall_by_size"] = recall_rows(by_size, [label for _, _, label in SIZE_BUCKETS])
    if sweep:
        # Precision: detections at or above the threshold that found an instance (each instance counted once).
        out["sweep"] = [
            {"score_threshold": s_min, "recall": h / max(n_gt, 1), "precision": h / max(d, 1), "detections": d}
            for s_min, h, d in zip(sweep, sweep_hits, sweep_dets)
        ]
    if not agnostic or est is not None:
        out["identity_accuracy"] = id_right / max(id_total, 1)
        out["identity_boxes"] = id_total
    if est is not None:
        out["identify_ms_per_image"] = 1e3 * t_id / len(data)
    if trust_rows and a.trust_sweep:
        # With --label-trust 1 every box was verified: any other trust level is read off the same boxes, the label
        # where it is at least that sure and the verified id elsewhere.
        out["trust_sweep"] = [
            {"label_trust": tau, "identity_accuracy": sum(dr if p >= tau else vr for p, dr, vr in trust_rows) / len(trust_rows),
             "verified_share": sum(p < tau for p, _, _ in trust_rows) / len(trust_rows)}
            for tau in (float(x) for x in a.trust_sweep.split(","))
        ]
    return out


def _cpu_minutes(ckpt: Path) -> float | None:
    """CPU-minutes of a ``CpuTimeCheckpoints`` file (``cpu_06.0min.ckpt``), else None."""
    import re

    m = re.fullmatch(r"cpu_([0-9.]+)min\.ckpt", ckpt.name)
    return float(m.group(1)) if m else None


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoints", nargs="+", type=Path)
    p.add_argument("--data", type=Path, required=True, help="BOP dataset root (models/ and the split)")
    p.add_argument("--split", default="test")
    p.add_argument("--min-visib", type=float, default=0.3)
    p.add_argument("--score-threshold", type=float, default=None, help="default: the checkpoint's own (model.score_threshold)")
    p.add_argument("--sweep", default="", help="comma-separated score thresholds: recall and precision at each")
    p.add_argument("--identify", action="store_true", help="class-agnostic checkpoints: identify boxes by template verification")
    p.add_argument("--identify-threshold", type=float, default=0.3)
    p.add_argument("--any-id", action="store_true", help="score a labelling checkpoint as class-agnostic (every id right)")
    p.add_argument("--label-trust", type=float, default=0.6, help="--identify on a labelling checkpoint: labels at least this sure are kept")
    p.add_argument("--identify-top", type=int, default=2, help="--identify: candidates verified per box (template.cascade.identify_top)")
    p.add_argument("--reidentify-below", type=float, default=0.0,
                   help="--identify on a labelling checkpoint: a box whose answer verifies below this is also tried as the other parts "
                        "(template.cascade.reidentify_below)")
    p.add_argument("--trust-sweep", default="", help="with --identify --label-trust 1: identity accuracy at each of these label_trust levels")
    p.add_argument("--identifier", type=Path, default=None, help="an identify.ckpt (stage=identify): its labels replace the detector's")
    p.add_argument("--combine", default="classifier", choices=["classifier", "product"], help="--identifier: IdentifiedDetector.combine")
    p.add_argument("--no-part-threshold", type=float, default=1.0, help="--identifier: boxes above this 'no part' probability are dropped")
    p.add_argument("--max-images", type=int, default=None)
    p.add_argument("--inference", action="append", default=[], metavar="KEY=VALUE",
                   help="a CenterNet.set_inference setting, e.g. box_voting=false or test_scales=[1,1.5,2] (repeat for more)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", type=Path, default=None, help="append one JSON line per checkpoint here")
    p.add_argument("--label", default="", help="the candidate's name, written into the JSON lines")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    from kspecpose.data.bop import BopDataset, find_models_dir, load_bop_models

    print(machine_info(), flush=True)
    ds = BopDataset(a.data, a.split)
    n = len(ds) if a.max_images is None else min(len(ds), a.max_images)
    data = [ds[i] for i in range(n)]
    models = load_bop_models(find_models_dir(a.data))
    for ckpt in a.checkpoints:
        r = {"label": a.label, "cpu_min": _cpu_minutes(ckpt), **evaluate(ckpt, data, models, a)}
        print(json.dumps(r), flush=True)
        if a.json is not None:
            with open(a.json, "a") as f:
                f.write(json.dumps(r) + "\n")


if __name__ == "__main__":
    main()
