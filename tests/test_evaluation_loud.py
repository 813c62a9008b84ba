"""Evaluation refuses what it cannot score and writes every estimate: issue 17 items 1, 2 and 7 (symmetry step)."""

from __future__ import annotations

import csv
import math
import shutil

import pytest
import torch
import trimesh

from kspecpose.data.bop import BopDataset, BopFormatError
from kspecpose.data.generate import generate_dataset
from kspecpose.evaluation import CascadeEvaluation, evaluate_cascade, evaluate_noisy_init, instance_errors, predict_split, write_report
from kspecpose.geometry import bop_symmetry_step_deg, symmetry_transforms
from kspecpose.objects import ObjectModel
from kspecpose.pipeline import PoseEstimate

W, H = 96, 72


@pytest.fixture(scope="module")
def split(tmp_path_factory):
    root = tmp_path_factory.mktemp("loud")
    generate_dataset(root, ["nut"], num_scenes=1, images_per_scene=2, params={"width": W, "height": H, "num_objects": [2, 2]}, progress=False)
    return root


class GtPlusJunk:
    """An estimator that finds each GT instance exactly, plus a far false positive and a duplicate of the first."""

    def __init__(self, dataset):
        self.gt = {(s.scene_id, s.im_id): s for s in (dataset[i] for i in range(len(dataset)))}
        self.calls = 0

    def estimate(self, image, K, boxes=None, obj_ids=None):
        self.calls += 1
        scene = next(s for s in self.gt.values() if torch.equal(s.image, image))
        box = torch.tensor([0.0, 0.0, 10.0, 10.0])
        out = [PoseEstimate(int(o), R, t, 0.9, box, R[None], t[None]) for o, R, t in zip(scene.obj_ids, scene.R, scene.t)]
        far = scene.t[0] + torch.tensor([0.0, 0.0, 5000.0])
        out.append(PoseEstimate(int(scene.obj_ids[0]), scene.R[0], far, 0.3, box, scene.R[0][None], far[None]))
        out.append(PoseEstimate(int(scene.obj_ids[0]), scene.R[0], scene.t[0] + 1.0, 0.2, box, scene.R[0][None], (scene.t[0] + 1.0)[None]))
        return out


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_results_file_holds_every_estimate_unfiltered(split, tmp_path):
    """Item 1: false positives and duplicates reach results_bop19.csv; only the matched ones are scored."""
    ds = BopDataset(split, "train")
    est = GtPlusJunk(ds)
    res = evaluate_cascade(est, ds, ds.models, min_visib_fract=0.0, num_points=50, progress=False)
    assert isinstance(res, CascadeEvaluation) and len(res.images) == len(ds) == est.calls
    n_gt = sum(ds[i].num_instances for i in range(len(ds)))
    assert res.num_estimates == n_gt + 2 * len(ds)
    assert res.tables[3].num_instances == n_gt and bool(res.tables[3].found.all())
    assert float(res.tables[3].add[-1].max()) < 1e-3  # each GT instance matched to its exact estimate
    write_report(tmp_path, res, {3: "nut"})
    rows = _rows(tmp_path / "results_bop19.csv")
    assert len(rows) == res.num_estimates
    assert sum(float(r["t"].split()[2]) > 4000 for r in rows) == len(ds)  # the false positives are there
    # BOP19: one time per image, the same for all its estimates.
    per_image = {}
    for r in rows:
        per_image.setdefault((r["scene_id"], r["im_id"]), set()).add(r["time"])
    assert all(len(v) == 1 for v in per_image.values())


def test_split_without_scene_gt_refuses_to_score_but_predicts(split, tmp_path):
    """Item 2: a BOP test split without scene_gt.json is an error for scoring, and predict_split still runs."""
    root = tmp_path / "ds"
    shutil.copytree(split, root)
    (root / "train" / "000000" / "scene_gt.json").unlink()
    ds = BopDataset(root, "train")
    with pytest.raises(BopFormatError, match=r"scene_gt\.json not found: no ground truth.*predict_only"):
        evaluate_cascade(GtPlusJunk(BopDataset(split, "train")), ds, ds.models, progress=False)
    with pytest.raises(BopFormatError, match=r"scene_gt\.json"):
        evaluate_noisy_init(lambda *a: None, ds, ds.models, progress=False)
    # No GT needed to predict: every image is run.
    images = predict_split(GtPlusJunk(BopDataset(split, "train")), ds, progress=False)
    assert len(images) == len(ds) and all(len(i.estimates) > 0 for i in images)


def test_missing_gt_info_refuses_min_visib_fract(split, tmp_path):
    """Item 2: without scene_gt_info.json, min_visib_fract > 0 is an error, not silently ignored."""
    root = tmp_path / "ds"
    shutil.copytree(split, root)
    (root / "train" / "000000" / "scene_gt_info.json").unlink()
    ds = BopDataset(root, "train")
    est = GtPlusJunk(BopDataset(split, "train"))
    with pytest.raises(BopFormatError, match=r"scene_gt_info\.json not found.*min_visib_fract"):
        evaluate_cascade(est, ds, ds.models, min_visib_fract=0.3, progress=False)
    res = evaluate_cascade(est, ds, ds.models, min_visib_fract=0.0, num_points=50, progress=False)
    assert res.tables[3].num_instances > 0


def test_nothing_to_score_is_an_error(split):
    """Item 2: a split whose GT holds none of the objects gives an error, not an empty table and exit 0."""
    ds = BopDataset(split, "train")
    with pytest.raises(ValueError, match="no GT instance"):
        evaluate_cascade(GtPlusJunk(ds), ds, ds.models, min_visib_fract=1.01, progress=False)


def test_continuous_symmetry_step_is_bop_toolkits():
    """Item 7: MSSD steps continuous symmetries so no point moves more than 1 % of the diameter (bop_toolkit)."""
    assert bop_symmetry_step_deg(0.01) == pytest.approx(360.0 / math.ceil(math.pi / 0.01))
    cyl = ObjectModel.from_trimesh(trimesh.creation.cylinder(radius=20.0, height=10.0, sections=64), obj_id=1)
    cyl.symmetries = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
    R, _ = symmetry_transforms(cyl.symmetries, bop_symmetry_step_deg(0.01))
    assert R.shape[0] == math.ceil(math.pi / 0.01)
    # A 2.5-degree turn about the axis is an exact symmetry: with 5-degree steps its MSSD was 0.87 mm (> 1 % d).
    a = math.radians(2.5)
    Rz = torch.tensor([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
    t = torch.tensor([[0.0, 0.0, 300.0]])
    K = torch.tensor([[500.0, 0.0, 48.0], [0.0, 500.0, 36.0], [0.0, 0.0, 1.0]])
    e = instance_errors(cyl, Rz[None, None], t[None], torch.eye(3)[None], t, K, points=cyl.sample_points(300))
    assert float(e.mssd[0, 0]) <= 0.01 * cyl.diameter


def test_noisy_init_gives_an_observed_crop_refiner_the_visible_boxes(split):
    """A refiner trained on crops that take in the part's box gets the GT visible boxes, as a detection stands in."""
    from kspecpose.refine import RefinerResult

    ds = BopDataset(split, "train")
    seen = []

    class Observed:
        crop_box = "observed"

        def __call__(self, image, K, ids, R, t, boxes=None):
            seen.append(boxes)
            return RefinerResult(R=R, t=t, R_iters=R[None], t_iters=t[None])

    evaluate_noisy_init(Observed(), ds, ds.models, max_images=1, num_points=50, progress=False)
    scene = ds[0]
    keep = [g for g in range(scene.num_instances) if float(scene.visib_fract[g]) >= 0.3]
    assert len(seen) == 1 and seen[0] is not None
    torch.testing.assert_close(seen[0], scene.bbox_visib[keep].float())


def test_observed_boxes_of_an_invisible_instance_fall_back_to_the_start(split):
    """BOP writes an invisible instance's visible box as -1s: its crop is then the start's own, not an error."""
    from kspecpose.evaluation.runner import _observed_boxes
    from kspecpose.geometry import crop_box_from_pose

    ds = BopDataset(split, "train")
    scene = ds[0]
    keep = list(range(scene.num_instances))
    scene.bbox_visib = scene.bbox_visib.clone()
    scene.bbox_visib[0] = torch.tensor([-1.5, -1.5, -1.5, -1.5])  # degenerate, as for an invisible instance
    boxes = _observed_boxes(scene, keep, scene.t[keep].float(), ds.models)
    d0 = float(ds.models[int(scene.obj_ids[0])].diameter)
    torch.testing.assert_close(boxes[0:1], crop_box_from_pose(scene.t[:1].float(), scene.K[None].float(), d0, pad=1.0))
    torch.testing.assert_close(boxes[1:], scene.bbox_visib[1:].float())
