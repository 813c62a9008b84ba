"""The box refiner (stage 1c): side read-out, box frames, a learning check, the detector wrapper and ``stage=box_refine``."""

from __future__ import annotations

import pytest
import torch

from kspecpose.lit.box_refiner_module import BoxRefinerModule, side_errors
from kspecpose.models.box_refiner import BoxRefiner, RefinedBoxDetector, crop_to_image_boxes, edge_soft_argmax, image_to_crop_boxes
from kspecpose.models.detector import Detections
from kspecpose.models.part_classifier import IdentifiedDetector, PartClassifier
from kspecpose.training import compose_config, train


def test_edge_soft_argmax_convention_and_gradcheck():
    s = torch.full((2, 4, 6, 8), -30.0, dtype=torch.float64)
    s[0, 0, :, 2] = 0.0  # left side in column 2 of 8: (2 + 0.5) / 8
    s[0, 2, :, 5] = 0.0
    s[0, 1, 1, :] = 0.0  # top side in row 1 of 6
    s[0, 3, 4, :] = 0.0
    out = edge_soft_argmax(s)
    assert torch.allclose(out[0], torch.tensor([2.5 / 8, 1.5 / 6, 5.5 / 8, 4.5 / 6], dtype=torch.float64), atol=1e-9)
    # Flat maps read the middle; every read-out lies inside the map.
    assert torch.allclose(out[1], torch.full((4,), 0.5, dtype=torch.float64))
    r = edge_soft_argmax(torch.randn(5, 4, 3, 7) * 10)
    assert bool(((r > 0) & (r < 1)).all())
    x = torch.randn(1, 4, 3, 5, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(edge_soft_argmax, (x,))
    with pytest.raises(Exception):
        edge_soft_argmax(torch.zeros(1, 3, 4, 4))


def test_crop_frames_round_trip_and_side_errors():
    sq = torch.tensor([[10.0, 20.0, 50.0, 60.0], [-5.0, -5.0, 15.0, 15.0]])
    b = torch.tensor([[12.0, 25.0, 40.0, 58.0], [0.0, 1.0, 10.0, 14.0]])
    assert torch.allclose(crop_to_image_boxes(image_to_crop_boxes(b, sq), sq), b, atol=1e-5)
    e = side_errors(torch.tensor([[0.0, 0.0, 22.0, 10.0]]), torch.tensor([[0.0, 0.0, 20.0, 10.0]]))
    assert torch.allclose(e, torch.tensor([[0.0, 0.0, 0.1, 0.0]]))


def test_box_refiner_refuses_bad_settings():
    with pytest.raises(Exception, match="multiple of 16"):
        BoxRefiner(crop_size=40)
    assert BoxRefiner(crop_size=48).eval()(torch.rand(1, 3, 48, 48)).shape == (1, 4)
    with pytest.raises(Exception, match="pad"):
        BoxRefiner(crop_size=32, pad=1.0)
    with pytest.raises(Exception, match="arch"):
        BoxRefiner(crop_size=32, arch="vgg11")
    with pytest.raises(Exception, match="samples_per_box"):
        BoxRefinerModule(BoxRefiner(crop_size=32), samples_per_box=0)
    with pytest.raises(Exception, match="jitter_scale"):
        BoxRefinerModule(BoxRefiner(crop_size=32), jitter_scale=-0.1)
    with pytest.raises(Exception, match="min_score"):
        RefinedBoxDetector(_FixedDetector(None), BoxRefiner(crop_size=32), min_score=2.0)


def _square_scene(seed: int) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """A noisy grey image with one bright rectangle of random size and place, and its hugging box."""
    g = torch.Generator().manual_seed(seed)
    img = torch.full((3, 64, 64), 0.25) + 0.05 * torch.rand(3, 64, 64, generator=g)
    w, h = (int(10 + 16 * float(torch.rand(1, generator=g))) for _ in range(2))
    x0, y0 = int(8 + (40 - w) * float(torch.rand(1, generator=g))), int(8 + (40 - h) * float(torch.rand(1, generator=g)))
    img[:, y0 : y0 + h, x0 : x0 + w] = 0.9
    return img, {"boxes": torch.tensor([[x0 - 0.5, y0 - 0.5, x0 + w - 0.5, y0 + h - 0.5]]), "labels": torch.tensor([1])}


def test_box_refiner_learns_to_move_jittered_boxes_onto_a_rectangle():
    torch.manual_seed(0)
    module = BoxRefinerModule(BoxRefiner(crop_size=32, pad=1.5, width=16), samples_per_box=8, jitter_shift=0.08, jitter_scale=0.15)
    opt = torch.optim.Adam(module.net.parameters(), lr=3e-3)
    scenes = [_square_scene(s) for s in range(8)]
    images, targets = [s[0] for s in scenes], [s[1] for s in scenes]
    for _ in range(80):
        loss = module.training_step((images, targets), 0)
        opt.zero_grad()
        loss.backward()
        opt.step()
    module.net.eval()
    g = torch.Generator().manual_seed(5)
    before, after = [], []
    from kspecpose.lit.identity_module import jitter_boxes

    for s in range(6):
        img, t = _square_scene(100 + s)
        start = jitter_boxes(t["boxes"].repeat(4, 1), 0.08, 0.15, generator=g)
        before.append(side_errors(start, t["boxes"].repeat(4, 1)).mean())
        after.append(side_errors(module.net.refine(img, start), t["boxes"].repeat(4, 1)).mean())
    b, a = float(torch.stack(before).mean()), float(torch.stack(after).mean())
    assert a < 0.6 * b, (b, a)


class _FixedDetector(torch.nn.Module):
    class_agnostic = True

    def __init__(self, det: Detections) -> None:
        super().__init__()
        self.det = det

    def detect(self, images, score_threshold=None):
        return [self.det for _ in images]


class _ShiftRefiner(BoxRefiner):
    """Moves every box 2 px right."""

    def __init__(self) -> None:
        super().__init__(crop_size=32)

    def refine(self, image, boxes, mirrored=False, min_iou=0.5):
        return boxes + torch.tensor([2.0, 0.0, 2.0, 0.0])


def test_refined_box_detector_moves_boxes_and_keeps_labels_scores_and_agnosticism():
    det = Detections(torch.tensor([[0.0, 0, 10, 10], [5, 5, 20, 20]]), torch.tensor([0.9, 0.8]), torch.tensor([1, 1]),
                     torch.tensor([[0.2, 0.8], [0.6, 0.4]]))
    wrapped = RefinedBoxDetector(_FixedDetector(det), _ShiftRefiner())
    assert wrapped.class_agnostic
    out = wrapped.detect([torch.rand(3, 32, 32)])[0]
    assert torch.allclose(out.boxes, det.boxes + torch.tensor([2.0, 0.0, 2.0, 0.0]))
    assert torch.equal(out.scores, det.scores) and torch.equal(out.labels, det.labels) and torch.equal(out.label_scores, det.label_scores)
    empty = Detections(torch.zeros(0, 4), torch.zeros(0), torch.zeros(0, dtype=torch.long), None)
    assert len(RefinedBoxDetector(_FixedDetector(empty), _ShiftRefiner()).detect([torch.rand(3, 32, 32)])[0]) == 0


def test_refine_keeps_a_box_whose_sides_cross():
    net = BoxRefiner(crop_size=32).eval()
    with torch.no_grad():
        for p in net.head[-1].parameters():
            p.zero_()
    box = torch.tensor([[10.0, 10.0, 20.0, 30.0]])
    out = net.refine(torch.rand(3, 48, 48), box)
    assert out.shape == (1, 4) and bool(torch.isfinite(out).all())
    w = net(net.crops(torch.rand(3, 48, 48), box))
    # A flat head reads every side at the crop's middle, so the sides collapse onto one point and the box is kept.
    assert torch.allclose(w, torch.full((1, 4), 0.5), atol=1e-6) and torch.equal(out, box)


TINY = [
    "stage=box_refine",
    "debug=fast_dev_run",
    "data.image_size=[96,128]",
    "data.num_train=2",
    "data.num_val=2",
    "data.num_test=2",
    "data.batch_size=2",
    "data.objects=[nut,shaft]",
    "model.crop_size=32",
    "model.width=16",
    "~callbacks.lr_monitor",
    "++data.sprites={n_views: 2, n_views_distractor: 0, size: 48}",
    "++data.composite={size_range: [10, 40], n_backgrounds: 1}",
]


def test_fast_dev_run_stage_box_refine_writes_a_checkpoint_the_pipeline_uses(tmp_path, monkeypatch):
    monkeypatch.setenv("KSPECPOSE_CACHE_DIR", str(tmp_path / "cache"))
    cfg = compose_config([*TINY, f"paths.output_dir={tmp_path}", f"checkpoint_dir={tmp_path / 'ckpt'}"])
    assert cfg.stage_name == "box_refine" and cfg.data.stage == "box_refine" and cfg.monitor == "val/side_err"
    result = train(cfg)
    assert result.checkpoint is not None and result.checkpoint.name == "box_refine.ckpt"
    assert "train/loss" in result.metrics and "val/side_err" in result.metrics and "val/side_err_in" in result.metrics
    module = BoxRefinerModule.load_from_checkpoint(result.checkpoint)
    assert module.net.crop_size == 32 and module.net.width == 16
    det_cfg = compose_config([*[o for o in TINY if not o.startswith(("stage=", "model."))], "stage=detect", "experiment=cpu_quick",
                              "model.net.min_size=48", "model.net.max_size=64", f"paths.output_dir={tmp_path / 'det'}",
                              f"checkpoint_dir={tmp_path / 'ckpt'}"])
    train(det_cfg)
    from kspecpose.pipeline import PoseEstimator

    est = PoseEstimator.from_checkpoint_dir(tmp_path / "ckpt", objects=["nut", "shaft"], rough="template")
    assert isinstance(est.detector, RefinedBoxDetector)
    image = torch.rand(3, 96, 128)
    raw = est.detector.detector.detect([image], score_threshold=0.0)[0]
    dets = est.detector.detect([image], score_threshold=0.0)[0]
    assert len(raw) > 0 and len(dets) == len(raw) and torch.equal(dets.scores, raw.scores)
    # The boxes at or above the estimator's threshold are the refiner's reads, the rest the detector's own.
    assert est.detector.min_score == pytest.approx(est.score_threshold)
    sel = raw.scores >= est.detector.min_score
    expected = raw.boxes.clone()
    if bool(sel.any()):
        expected[sel] = est.detector.refiner.refine(image, raw.boxes[sel].float()).to(expected)
    assert torch.allclose(dets.boxes, expected, atol=1e-4)
    from kspecpose.cli.evaluate import _box_stage

    ecfg = compose_config(["boxes=detector"], config_name="evaluate")
    assert _box_stage(ecfg, tmp_path / "ckpt", "box_refiner") == tmp_path / "ckpt" / "box_refine.ckpt"
    ecfg.box_refiner = False
    assert _box_stage(ecfg, tmp_path / "ckpt", "box_refiner") is None
    # Without it, the detector's boxes as they are.
    plain = PoseEstimator.from_checkpoint_dir(tmp_path / "ckpt", objects=["nut", "shaft"], rough="template", box_refiner=None)
    assert not isinstance(plain.detector, RefinedBoxDetector)


class _ThresholdRefiner(BoxRefiner):
    """Reads the extent of the crop's bright pixels exactly: a net that commutes with the crop's mirrors."""

    def __init__(self) -> None:
        super().__init__(crop_size=32)

    def forward(self, crops):
        out = []
        for c in crops:
            ys, xs = torch.nonzero(c[0] > 0.5, as_tuple=True)
            s = c.shape[-1]
            if xs.numel() == 0:  # nothing bright: every side at the middle, a collapsed read
                out.append(torch.full((4,), 0.5))
                continue
            out.append(torch.tensor([float(xs.min()), float(ys.min()), float(xs.max()) + 1, float(ys.max()) + 1]) / s)
        return torch.stack(out)


def test_mirrored_reads_map_back_onto_the_plain_read():
    net = _ThresholdRefiner()
    crops = torch.zeros(2, 3, 32, 32)
    crops[0, :, 4:10, 3:20] = 1.0  # an off-centre rectangle: each mirror moves it
    crops[1, :, 20:30, 12:14] = 1.0
    plain, mirrored = net.read_sides(crops), net.read_sides(crops, mirrored=True)
    assert torch.allclose(plain, torch.tensor([[3 / 32, 4 / 32, 20 / 32, 10 / 32], [12 / 32, 20 / 32, 14 / 32, 30 / 32]]))
    assert torch.allclose(mirrored, plain, atol=1e-6)
    img = torch.zeros(3, 40, 40)
    img[:, 10:20, 5:30] = 1.0
    box = torch.tensor([[6.0, 12.0, 26.0, 19.0]])  # too small: the refiner reads the rectangle's extent back
    # Pixels 5..29 x 10..19 hug [4.5, 9.5, 29.5, 19.5]; the crop's pixels are 30 / 32 of the image's.
    assert float((net.refine(img, box) - torch.tensor([[4.5, 9.5, 29.5, 19.5]])).abs().max()) < 1.0
    assert torch.allclose(net.refine(img, box, mirrored=True), net.refine(img, box), atol=1e-4)


def test_refine_keeps_collapsed_and_jumping_reads_per_box_and_clips_to_the_image():
    net = _ThresholdRefiner()
    img = torch.zeros(3, 60, 60)
    img[:, 10:20, 5:30] = 1.0  # a bright bar
    img[:, 40:60, 50:60] = 1.0  # a block at the image's corner
    boxes = torch.tensor([
        [6.0, 12.0, 26.0, 19.0],   # on the bar, too small: read onto it
        [35.0, 30.0, 45.0, 36.0],  # on nothing: the read collapses, the box is kept
        [20.0, 20.5, 26.0, 26.5],  # beside the bar: the read jumps onto it (IoU < 0.5), the box is kept
        [48.0, 42.0, 58.0, 58.0],  # on the corner block: the read is clipped to the image
    ])
    out = net.refine(img, boxes)
    assert float((out[0] - torch.tensor([4.5, 9.5, 29.5, 19.5])).abs().max()) < 1.0
    assert torch.equal(out[1], boxes[1]) and torch.equal(out[2], boxes[2])
    assert float(out[3, 2]) <= 59.5 + 1e-6 and float(out[3, 3]) <= 59.5 + 1e-6 and float((out[3, :2] - torch.tensor([49.5, 39.5])).abs().max()) < 1.0
    # float64 boxes come back as float64 from the float32 net.
    assert net.refine(img.double(), boxes.double()).dtype == torch.float64


class _RecordingClassifier(PartClassifier):
    def __init__(self) -> None:
        super().__init__([1, 2], crop_size=16)
        self.seen = []

    def classify(self, image, boxes):
        self.seen.append(boxes.clone())
        return torch.tensor([[0.0, 0.9, 0.1]]).expand(boxes.shape[0], 3)


def test_the_box_classifier_labels_the_refined_boxes_and_low_scores_are_not_read():
    det = Detections(torch.tensor([[0.0, 0, 10, 10], [5, 5, 20, 20]]), torch.tensor([0.9, 0.2]), torch.tensor([1, 1]), None)
    refined = RefinedBoxDetector(_FixedDetector(det), _ShiftRefiner(), min_score=0.3)
    clf = _RecordingClassifier()
    out = IdentifiedDetector(refined, clf).detect([torch.rand(3, 32, 32)], score_threshold=0.0)[0]
    moved = torch.tensor([[2.0, 0, 12, 10], [5, 5, 20, 20]])  # the second box scores below min_score: as detected
    assert torch.allclose(clf.seen[0], moved) and torch.allclose(out.boxes, moved) and out.labels.tolist() == [1, 1]


def test_predict_passes_the_box_refiner_beside_the_detector(tmp_path, monkeypatch):
    """``kspecpose predict`` reads the detector's boxes with box_refine.ckpt where it exists (as evaluate does)."""
    import numpy as np
    from PIL import Image

    from kspecpose.cli import predict
    from kspecpose.pipeline import PoseEstimator

    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    for name in ("detect.ckpt", "box_refine.ckpt"):
        (ckpt / name).write_bytes(b"")
    Image.fromarray(np.zeros((48, 64, 3), dtype=np.uint8)).save(tmp_path / "im.png")
    seen = {}

    class _Stop(Exception):
        pass

    def fake(**kwargs):
        seen.update(kwargs)
        raise _Stop

    monkeypatch.setattr(PoseEstimator, "from_checkpoints", staticmethod(fake))
    argv = [str(tmp_path / "im.png"), "--K", "500,500,32,24", "--checkpoint-dir", str(ckpt), "--rough", "template"]
    with pytest.raises(_Stop):
        predict.main(argv)
    assert seen["box_refiner"] == ckpt / "box_refine.ckpt" and seen["detector"] == ckpt / "detect.ckpt"
    (ckpt / "box_refine.ckpt").unlink()
    with pytest.raises(_Stop):
        predict.main(argv)
    assert seen["box_refiner"] is None


def test_a_validation_with_no_box_to_read_says_so():
    """Every validation box under min_side: a message naming model.min_side, not a checkpoint monitor error."""
    from types import SimpleNamespace

    module = BoxRefinerModule(BoxRefiner(crop_size=32), min_side=100.0)
    module._trainer = SimpleNamespace(sanity_checking=False)
    img, target = _square_scene(0)
    module.on_validation_epoch_start()
    module.validation_step(([img], [target]), 0)
    with pytest.raises(ValueError, match="model.min_side=100"):
        module.on_validation_epoch_end()
    module._val_crops = 1  # a box read: the epoch ends quietly
    module.on_validation_epoch_end()
