import csv

import pytest
import torch
import trimesh

from kspecpose.evaluation import instance_errors, write_report
from kspecpose.evaluation.errors import InstanceErrors, group_by_object
from kspecpose.evaluation.report import build_report
from kspecpose.objects import ObjectModel

K = torch.tensor([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])


def _cube():
    return ObjectModel.from_trimesh(trimesh.creation.box((40.0, 40.0, 40.0)), obj_id=7, name="cube")


def _errors(model, offsets_mm, steps=3):
    I = len(offsets_mm)
    R_gt = torch.eye(3).expand(I, 3, 3)
    t_gt = torch.tensor([[0.0, 0.0, 400.0]]).expand(I, 3)
    # Each step halves the offset: the iteration curve must rise.
    off = torch.tensor(offsets_mm, dtype=torch.float32)
    t_iters = torch.stack([t_gt + torch.stack([off / 2**k, torch.zeros(I), torch.zeros(I)], 1) for k in range(steps)])
    R_iters = R_gt.expand(steps, I, 3, 3)
    return instance_errors(model, R_iters, t_iters, R_gt, t_gt, K, points=model.sample_points(300))


def test_translation_offsets_give_exact_add_and_success():
    m = _cube()
    d = m.diameter
    e = _errors(m, [0.05 * d, 0.2 * d, 0.5 * d, 0.0], steps=1)
    assert torch.allclose(e.add[0], torch.tensor([0.05 * d, 0.2 * d, 0.5 * d, 0.0]), atol=1e-3)
    rep = build_report({7: e}, {7: "cube"})
    row = rep.rows[0]
    assert row["instances"] == 4
    assert row["ADD@0.1d"] == pytest.approx(50.0)  # offsets 0.05 d and 0 pass, 0.2 d and 0.5 d fail
    assert rep.rows[-1]["object"] == "mean"


def test_missing_estimates_count_as_failures():
    m = _cube()
    I = 2
    R = torch.eye(3).expand(1, I, 3, 3)
    t = torch.tensor([[0.0, 0.0, 400.0]]).expand(1, I, 3)
    e = instance_errors(m, R, t, R[0], t[0], K, found=torch.tensor([True, False]), points=m.sample_points(200))
    assert torch.isinf(e.add[0, 1]) and e.add[0, 0] == 0
    rep = build_report({7: e}, {7: "cube"})
    assert rep.rows[0]["ADD@0.1d"] == pytest.approx(50.0)


def test_write_report_files(tmp_path):
    m = _cube()
    tables = group_by_object({7: [_errors(m, [1.0, 30.0]), _errors(m, [80.0], steps=2)]})
    assert tables[7].num_instances == 3 and tables[7].num_steps == 3
    write_report(tmp_path, tables, {7: "cube"})
    for name in ("table.md", "table.csv", "iterations.csv", "per_instance.csv", "results_bop19.csv"):
        assert (tmp_path / name).is_file()
    with open(tmp_path / "results_bop19.csv") as f:
        rows = list(csv.DictReader(f))
    assert rows[0].keys() == {"scene_id", "im_id", "obj_id", "score", "R", "t", "time"}
    assert len(rows[0]["R"].split()) == 9 and len(rows[0]["t"].split()) == 3
    with open(tmp_path / "iterations.csv") as f:
        it = [float(r["ADD@0.1d"]) for r in csv.DictReader(f)]
    assert it == sorted(it)  # accuracy does not drop as the offsets halve


def test_concat_pads_steps():
    m = _cube()
    a, b = _errors(m, [1.0], steps=1), _errors(m, [2.0], steps=3)
    c = InstanceErrors.concat([a, b])
    assert c.add.shape == (3, 2)
    assert torch.allclose(c.add[:, 0], a.add[0].expand(3))


def test_found_share_and_the_diagnosis_of_a_cascade():
    """The demo's diagnosis reads what the detector found and each step's ADD-S from real report rows."""
    from kspecpose.evaluation.diagnosis import RANDOM_ROTATION_DEG, diagnose_cascade

    m = _cube()
    d = m.diameter
    I = 4
    R = torch.eye(3).expand(2, I, 3, 3)
    t_gt = torch.tensor([[0.0, 0.0, 400.0]]).expand(I, 3)
    # Step 0 (the rough pose) is right for two instances; the refiner's step 1 moves them 0.5 d off.
    off = torch.tensor([[0.0, 0.0, 0.5 * d, 0.5 * d], [0.5 * d, 0.5 * d, 0.5 * d, 0.5 * d]])
    t = t_gt + torch.stack([off, torch.zeros_like(off), torch.zeros_like(off)], -1)
    found = torch.tensor([True, True, True, False])
    e = instance_errors(m, R, t, R[0], t_gt, K, found=found, points=m.sample_points(200))
    cascade = build_report({7: e}, {7: "cube"})
    assert cascade.rows[0]["found"] == pytest.approx(75.0) and cascade.rows[-1]["found"] == pytest.approx(75.0)
    rough = build_report({7: _errors(m, [0.0, 0.5 * d], steps=1)}, {7: "cube"})
    diag = diagnose_cascade(cascade, rough, None, {"rough": 90.0, "refine": 30.0}, estimates=4)
    assert diag.instances == 4 and diag.found == pytest.approx(75.0)
    assert diag.cascade_steps == pytest.approx([50.0, 0.0])
    assert diag.rough_adds == pytest.approx(50.0) and diag.rough_te_mm == pytest.approx(0.25 * d, rel=1e-3)
    assert diag.first_loss().startswith("the refiner")
    text = diag.text()
    assert "75.0 %" in text and "50.0 -> 0.0" in text and "2.0 in all" in text
    assert f"{RANDOM_ROTATION_DEG:.0f} deg" in text and RANDOM_ROTATION_DEG == pytest.approx(126.47, abs=0.01)
    assert "4 poses returned; 75.0 %" in text
    # A detector that returns few poses is named first, whatever the later stages do; without the count, the few
    # matches are the detector's or the poses'.
    lost = build_report({7: instance_errors(m, R[:1], t[:1], R[0], t_gt, K, found=torch.tensor([True, False, False, False]),
                                            points=m.sample_points(200))}, {7: "cube"})
    assert diagnose_cascade(lost, estimates=1).first_loss().startswith("the detector: its boxes gave 1 poses for 4")
    assert diagnose_cascade(lost).first_loss().startswith("the detector or the poses")
    assert diagnose_cascade(lost, rough, estimates=9).first_loss().startswith("no single stage")  # many poses, all off


def test_a_blank_frame_in_a_split_scores_as_misses_and_the_run_goes_on(caplog):
    import logging
    from types import SimpleNamespace

    from kspecpose.estimator_inputs import BlankImageError, image_to_tensor
    from kspecpose.evaluation.runner import _estimate_image

    class Estimator:
        def estimate(self, image, K, **kw):
            image_to_tensor(image)  # the estimator's own check refuses the frame
            raise AssertionError("not reached")

    scene = SimpleNamespace(scene_id=3, im_id=7, image=torch.full((3, 32, 32), 0.5), K=K, bbox_visib=None, obj_ids=None)
    with pytest.raises(BlankImageError):
        image_to_tensor(scene.image)
    with caplog.at_level(logging.WARNING):
        out = _estimate_image(Estimator(), scene, [], "detector")
    assert out.estimates == [] and "scene 3 image 7" in caplog.text and "flat value" in caplog.text
