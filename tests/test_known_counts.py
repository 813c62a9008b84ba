"""An image's known contents (BOP19's targets): the detector's boxes named jointly to fit them, and the evaluation
that passes them."""

import json

import pytest
import torch
from omegaconf import OmegaConf

from kspecpose.known_counts import assign_counted, check_counts, read_targets, scene_counts
from kspecpose.pipeline import PoseEstimator, PoseEstimatorInputError
from test_pipeline import SMALL_TEMPLATES, AgnosticDetector, _two_parts_image


def test_check_counts_drops_zeros_and_names_what_is_wrong():
    assert check_counts({"4": 1, 2: 0, 3: 2.0}, [2, 3, 4]) == {3: 2, 4: 1}
    for bad, match in (([1], "mapping"), ({9: 1}, r"unknown obj_ids \[9\]"), ({2: -1}, r"counts\[2\].*>= 0"),
                       ({2: 1.5}, r"counts\[2\]"), ({2: "x"}, "integer"), ({2: 0}, "no instance")):
        with pytest.raises(ValueError, match=match):
            check_counts(bad, [2, 3, 4])


def test_assign_counted_maximises_the_sum_within_the_counts():
    s = torch.tensor([[0.9, 0.8, -float("inf")], [0.7, 0.2, 0.6], [0.5, 0.45, 0.1]])
    ids = torch.tensor([[1, 5, -1], [1, 5, 3], [1, 5, 3]])
    # Unconstrained each box would be object 1; one of each object: box 0 keeps 1, box 1 takes 3, box 2 takes 5.
    assert assign_counted(s, ids, {1: 1, 3: 1, 5: 1}).tolist() == [0, 2, 1]
    # Two slots of object 1, none else: the two best boxes as object 1, the third without a slot.
    assert assign_counted(s, ids, {1: 2}).tolist() == [0, 0, -1]
    # An object a box was not verified as (box 0 and object 3) is not given to it.
    assert assign_counted(s[:1], ids[:1], {3: 1}).tolist() == [-1]
    assert assign_counted(torch.zeros(0, 2), torch.zeros(0, 2, dtype=torch.long), {1: 1}).tolist() == []
    with pytest.raises(Exception, match="cand_ids"):
        assign_counted(s, ids[:, :2], {1: 1})


def test_scene_counts_and_targets_file(tmp_path):
    assert scene_counts(torch.tensor([4, 2, 4, 7]), torch.tensor([0.5, 0.09, 0.1, 1.0]), [2, 4]) == {4: 2}
    assert scene_counts(torch.tensor([4, 2]), None, [2, 4]) == {2: 1, 4: 1}
    p = tmp_path / "test_targets_bop19.json"
    p.write_text(json.dumps([{"scene_id": 1, "im_id": 3, "obj_id": 4, "inst_count": 2}, {"scene_id": 1, "im_id": 3, "obj_id": 2, "inst_count": 1}]))
    assert read_targets(p) == {(1, 3): {4: 2, 2: 1}}
    p.write_text(json.dumps([{"scene_id": 1, "obj_id": 4}]))
    with pytest.raises(ValueError, match="test_targets_bop19.json.*inst_count"):
        read_targets(p)
    with pytest.raises(FileNotFoundError, match="no BOP targets file"):
        read_targets(tmp_path / "missing.json")


@pytest.fixture(scope="module")
def two_parts(tmp_path_factory):
    import os

    old = os.environ.get("KSPECPOSE_CACHE_DIR")
    os.environ["KSPECPOSE_CACHE_DIR"] = str(tmp_path_factory.mktemp("cache"))
    parts, image, boxes, Ki = _two_parts_image()
    det = AgnosticDetector(boxes, torch.tensor([0.9, 0.8]), torch.tensor([1, 1]))
    est = PoseEstimator(parts, detector=det, rough="template", device="cpu", template=SMALL_TEMPLATES)
    yield est, image, boxes, Ki
    if old is None:
        os.environ.pop("KSPECPOSE_CACHE_DIR")
    else:
        os.environ["KSPECPOSE_CACHE_DIR"] = old


def test_counts_name_the_boxes_jointly_and_drop_those_without_an_instance(two_parts):
    est, image, boxes, Ki = two_parts  # the housing (2) left, the shaft (4) right
    free = est.estimate(image, Ki)
    assert [p.obj_id for p in free] == [2, 4]
    # The counts the image really has: the same names and poses as without them.
    both = est.estimate(image, Ki, counts={2: 1, 4: 1})
    assert [p.obj_id for p in both] == [2, 4]
    for a, b in zip(free, both):
        torch.testing.assert_close(a.R, b.R, atol=1e-3, rtol=0)
        torch.testing.assert_close(a.t, b.t, atol=0.05, rtol=0)
    # Only a shaft: both boxes are verified as the shaft, and the shaft's own box keeps the one instance.
    shaft = est.estimate(image, Ki, counts={4: 1})
    assert [p.obj_id for p in shaft] == [4]
    torch.testing.assert_close(shaft[0].box, boxes[1])
    # The same pose within the batch's rounding (a box posed in a batch of other size aligns a hair differently).
    torch.testing.assert_close(shaft[0].t, free[1].t, atol=1.0, rtol=0)
    assert shaft[0].runner_up_id is None  # one candidate: nothing to be second to
    # Two housings: both boxes named housing, each with its verification as the housing.
    housings = est.estimate(image, Ki, counts={2: 2})
    assert [p.obj_id for p in housings] == [2, 2] and all(0.0 <= p.score <= 1.0 for p in housings)
    torch.testing.assert_close(housings[0].t, free[0].t, atol=1.0, rtol=0)


def test_counts_are_checked(two_parts):
    est, image, boxes, Ki = two_parts
    with pytest.raises(PoseEstimatorInputError, match="external boxes"):
        est.estimate(image, Ki, boxes=boxes, obj_ids=[2, 4], counts={2: 1})
    with pytest.raises(PoseEstimatorInputError, match=r"unknown obj_ids \[9\]"):
        est.estimate(image, Ki, counts={9: 1})


class _Recorder:
    """Stands in for a PoseEstimator: records the counts each image is estimated with."""

    def __init__(self):
        self.seen = []

    def estimate(self, image, K, counts=None):
        self.seen.append(counts)
        return []


def test_evaluate_passes_each_images_targets(tmp_path):
    from kspecpose.cli.evaluate import _counts_source
    from kspecpose.cli.main import main as kspecpose_main
    from kspecpose.data.bop import BopDataset
    from kspecpose.evaluation.runner import evaluate_cascade

    root = tmp_path / "data"
    assert kspecpose_main(["generate", f"output_dir={root}", "split=test", "num_scenes=2", "images_per_scene=2", "width=128", "height=96",
                           "objects=[nut,housing]", "seed=3", "progress=false", "scene.distance_range=[120,200]"]) == 0
    ds = BopDataset(root, "test")
    cfg = OmegaConf.create({"known_counts": True, "mode": "template", "boxes": "detector", "data_root": str(root), "predict_only": False})
    counts = _counts_source(cfg, ds.models)
    rec = _Recorder()
    evaluate_cascade(rec, ds, ds.models, boxes="detector", min_visib_fract=0.0, num_points=50, progress=False, counts=counts)
    want = [scene_counts(ds[i].obj_ids, ds[i].visib_fract, ds.models, 0.1) for i in range(len(ds))]
    assert [c for c in rec.seen if c] == [c for c in want if c] and sum(map(len, want)) > 0
    assert _counts_source(OmegaConf.create({"known_counts": False}), ds.models) is None
    with pytest.raises(ValueError, match="known_counts=true: names the detector's boxes"):
        _counts_source(OmegaConf.create({**cfg, "boxes": "gt"}), ds.models)
    with pytest.raises(ValueError, match="counts name the detector's boxes"):
        evaluate_cascade(rec, ds, ds.models, boxes="gt", progress=False, counts=counts)
    # A challenge split (predict_only) reads data_root/test_targets_bop19.json, known objects only.
    s0 = ds[0]
    (root / "test_targets_bop19.json").write_text(json.dumps(
        [{"scene_id": s0.scene_id, "im_id": s0.im_id, "obj_id": o, "inst_count": 1} for o in (*ds.models, 99)]))
    targets = _counts_source(OmegaConf.create({**cfg, "predict_only": True}), ds.models)
    assert targets(s0) == {o: 1 for o in sorted(ds.models)} and targets(ds[1]) == {}
