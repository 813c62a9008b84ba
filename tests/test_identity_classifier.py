"""The box classifier (stage 1b): crops, training boxes, a learning check, the detector wrapper and ``stage=identify``."""

from __future__ import annotations

import pytest
import torch

from kspecpose.lit.identity_module import IdentityModule, background_boxes, jitter_boxes
from kspecpose.models.detector import Detections
from kspecpose.models.part_classifier import IdentifiedDetector, PartClassifier, box_crops, square_boxes
from kspecpose.training import compose_config, train


def test_box_crops_convention_square_about_the_centre_and_black_outside():
    img = torch.zeros(3, 60, 80)
    img[0, 20:30, 40:50] = 1.0  # a 10x10 red square: pixels 40..49, 20..29
    box = torch.tensor([[39.5, 19.5, 49.5, 29.5]])  # hugs it (pixel centres at integers)
    c = box_crops(img, box, size=20, pad=2.0)
    assert c.shape == (1, 3, 20, 20)
    # pad 2: the square fills the crop's middle half, 5..14 of 20 pixels.
    assert torch.allclose(c[0, 0, 6:14, 6:14], torch.ones(8, 8), atol=1e-4)
    assert float(c[0, 0, :4].abs().max()) < 1e-4 and float(c[0, 0, 16:].abs().max()) < 1e-4
    assert torch.allclose(c[0, 0], c[0, 0].flip(0), atol=1e-4) and torch.allclose(c[0, 0], c[0, 0].flip(1), atol=1e-4)
    # A box at the image corner: what lies outside is zero, not smeared border pixels.
    img2 = torch.ones(3, 60, 80)
    c2 = box_crops(img2, torch.tensor([[-10.5, -10.5, 9.5, 9.5]]), size=20, pad=1.0)
    assert float(c2[0, :, :8, :8].max()) < 1e-4 and float(c2[0, :, 14:, 14:].min()) > 1 - 1e-4
    # A wide box keeps its aspect ratio: the crop is the longer side's square.
    assert torch.allclose(square_boxes(torch.tensor([[0.0, 10.0, 40.0, 20.0]]), 1.0), torch.tensor([[0.0, -5.0, 40.0, 35.0]]))
    assert box_crops(img, torch.zeros(0, 4), size=16).shape == (0, 3, 16, 16)


def test_crops_and_classifier_refuse_bad_input():
    with pytest.raises(Exception, match="size"):
        box_crops(torch.zeros(3, 20, 20), torch.zeros(1, 4), size=4)
    with pytest.raises(Exception):
        box_crops(torch.zeros(20, 20), torch.zeros(1, 4), size=16)
    with pytest.raises(Exception, match="obj_ids"):
        PartClassifier([1, 1])
    with pytest.raises(Exception, match="pad"):
        PartClassifier([1], pad=0.5)
    with pytest.raises(Exception, match="no classifier"):
        PartClassifier([1], arch="not_a_net")
    with pytest.raises(Exception, match="among the classifier"):
        IdentityModule(PartClassifier([1, 2], crop_size=32), objects={3: None})


def test_training_boxes_jitter_and_background_keep_clear_of_parts():
    g = torch.Generator().manual_seed(0)
    b = torch.tensor([[100.0, 100.0, 140.0, 180.0]]).repeat(2000, 1)
    j = jitter_boxes(b, 0.1, 0.2, generator=g)
    wh = j[:, 2:] - j[:, :2]
    centre_shift = 0.5 * (j[:, :2] + j[:, 2:]) - torch.tensor([120.0, 140.0])
    assert torch.allclose(centre_shift.std(0) / torch.tensor([40.0, 80.0]), torch.tensor([0.1, 0.1]), atol=0.01)
    assert torch.allclose(torch.log(wh / torch.tensor([40.0, 80.0])).std(0), torch.tensor([0.2, 0.2]), atol=0.02)
    gt = torch.tensor([[10.0, 10.0, 60.0, 60.0], [200.0, 100.0, 300.0, 220.0]])
    neg = background_boxes(gt, 240, 320, 50, max_iou=0.1, size_range=(16, 80), generator=g)
    from torchvision.ops import box_iou

    assert 0 < neg.shape[0] <= 50 and float(box_iou(neg, gt).max()) <= 0.1
    assert bool((neg[:, :2] >= -0.5 - 1e-4).all()) and bool((neg[:, 2] <= 319.5 + 1e-3).all()) and bool((neg[:, 3] <= 239.5 + 1e-3).all())


def _shape_scene(seed: int) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """A grey image with a bright disc (obj_id 1) and a bright square (obj_id 2) at random places and sizes."""
    g = torch.Generator().manual_seed(seed)
    img = torch.full((3, 64, 96), 0.3) + 0.05 * torch.rand(3, 64, 96, generator=g)
    yy, xx = torch.meshgrid(torch.arange(64.0), torch.arange(96.0), indexing="ij")
    boxes, labels = [], []
    for k, oid in enumerate((1, 2)):
        r = float(6 + 6 * torch.rand(1, generator=g))
        cx = 24.0 + 48.0 * k + float(torch.rand(1, generator=g) * 8 - 4)
        cy = 32.0 + float(torch.rand(1, generator=g) * 8 - 4)
        inside = ((xx - cx) ** 2 + (yy - cy) ** 2 <= r * r) if oid == 1 else (((xx - cx).abs() <= r) & ((yy - cy).abs() <= r))
        img[:, inside] = 0.9
        ys, xs = torch.nonzero(inside, as_tuple=True)
        boxes.append([float(xs.min()) - 0.5, float(ys.min()) - 0.5, float(xs.max()) + 0.5, float(ys.max()) + 0.5])
        labels.append(oid)
    return img, {"boxes": torch.tensor(boxes), "labels": torch.tensor(labels)}


def test_classifier_learns_to_tell_a_disc_from_a_square_and_background():
    torch.manual_seed(0)
    module = IdentityModule(PartClassifier([1, 2], crop_size=32, arch="resnet18"), negatives_per_image=1)
    opt = module.configure_optimizers()
    scenes = [_shape_scene(s) for s in range(8)]
    images, targets = [s[0] for s in scenes], [s[1] for s in scenes]
    for _ in range(40):
        loss = module.training_step((images, targets), 0)
        opt.zero_grad()
        loss.backward()
        opt.step()
    module.net.eval()
    test = [_shape_scene(100 + s) for s in range(6)]
    right = 0
    for img, t in test:
        probs = module.net.classify(img, t["boxes"])
        right += int((probs.argmax(1) == t["labels"]).sum())
    assert right >= 10, right  # of 12
    # A float64 image and boxes are classified by the float32 net as the float32 ones are.
    img, t = test[0]
    assert torch.allclose(module.net.classify(img.double(), t["boxes"].double()), module.net.classify(img, t["boxes"]), atol=1e-5)


class _FixedDetector(torch.nn.Module):
    def __init__(self, det: Detections) -> None:
        super().__init__()
        self.det = det

    def detect(self, images, score_threshold=None):
        return [self.det for _ in images]


class _FixedClassifier(PartClassifier):
    def __init__(self, probs: torch.Tensor) -> None:
        super().__init__([2, 4], crop_size=16)
        self.fixed = probs

    def classify(self, image, boxes):
        return self.fixed[: boxes.shape[0]]


def test_identified_detector_relabels_drops_no_part_and_combines():
    det = Detections(torch.tensor([[0.0, 0, 10, 10], [5, 5, 20, 20], [1, 1, 8, 8]]), torch.tensor([0.9, 0.8, 0.7]), torch.tensor([2, 2, 2]),
                     torch.tensor([[0.0, 0.9, 0.0, 0.1], [0.0, 0.5, 0.0, 0.5], [0.0, 0.5, 0.0, 0.5]]))
    probs = torch.tensor([[0.1, 0.2, 0.7], [0.05, 0.9, 0.05], [0.9, 0.05, 0.05]])  # no part, obj 2, obj 4
    wrapped = IdentifiedDetector(_FixedDetector(det), _FixedClassifier(probs), no_part_threshold=0.5)
    out = wrapped.detect([torch.rand(3, 32, 32)])[0]
    assert len(out) == 2 and out.labels.tolist() == [4, 2]
    assert out.label_scores.shape == (2, 4) and torch.allclose(out.label_scores.sum(1), torch.ones(2))
    assert torch.allclose(out.label_scores[0], torch.tensor([0.0, 2 / 9, 0.0, 7 / 9]), atol=1e-5)
    prod = IdentifiedDetector(_FixedDetector(det), _FixedClassifier(probs), combine="product").detect([torch.rand(3, 32, 32)])[0]
    assert len(prod) == 3
    # (2/9 * 0.9, 7/9 * 0.1) renormalised: the detector's confidence in obj 2 outweighs the classifier's lean to obj 4.
    assert prod.labels.tolist()[0] == 2 and abs(float(prod.label_scores[0, 1]) - (0.2 / (0.2 + 7 / 90))) < 1e-4
    with pytest.raises(Exception, match="combine"):
        IdentifiedDetector(_FixedDetector(det), _FixedClassifier(probs), combine="vote")


TINY = [
    "stage=identify",
    "debug=fast_dev_run",
    "data.image_size=[96,128]",
    "data.num_train=2",
    "data.num_val=2",
    "data.num_test=2",
    "data.batch_size=2",
    "data.objects=[nut,shaft]",
    "model.crop_size=32",
    "~callbacks.lr_monitor",
    "++data.sprites={n_views: 2, n_views_distractor: 0, size: 48}",
    "++data.composite={size_range: [10, 40], n_backgrounds: 1}",
]


def test_fast_dev_run_stage_identify_writes_a_checkpoint_the_pipeline_uses(tmp_path, monkeypatch):
    monkeypatch.setenv("KSPECPOSE_CACHE_DIR", str(tmp_path / "cache"))
    cfg = compose_config([*TINY, f"paths.output_dir={tmp_path}", f"checkpoint_dir={tmp_path / 'ckpt'}"])
    assert cfg.stage_name == "identify" and cfg.data.stage == "identify" and cfg.monitor == "val/acc"
    assert cfg.data.detect_images == "composite" and not cfg.data.detect_class_agnostic
    result = train(cfg)
    assert result.checkpoint is not None and result.checkpoint.name == "identify.ckpt"
    assert "train/loss" in result.metrics and "val/acc" in result.metrics
    module = IdentityModule.load_from_checkpoint(result.checkpoint)
    assert module.net.obj_ids == [3, 4] and module.net.crop_size == 32
    probs = module.net.eval().classify(torch.rand(3, 96, 128), torch.tensor([[10.0, 10.0, 40.0, 30.0]]))
    assert probs.shape == (1, 3) and bool(torch.isfinite(probs).all())
    # Beside a detector, PoseEstimator.from_checkpoint_dir labels the detector's boxes with it.
    det_cfg = compose_config([*[o for o in TINY if not o.startswith(("stage=", "model."))], "stage=detect", "experiment=cpu_quick",
                              "model.net.min_size=48", "model.net.max_size=64", f"paths.output_dir={tmp_path / 'det'}",
                              f"checkpoint_dir={tmp_path / 'ckpt'}"])
    train(det_cfg)
    from kspecpose.pipeline import PoseEstimator

    est = PoseEstimator.from_checkpoint_dir(tmp_path / "ckpt", objects=["nut", "shaft"], rough="template")
    assert isinstance(est.detector, IdentifiedDetector) and not est.class_agnostic
    dets = est.detector.detect([torch.rand(3, 96, 128)], score_threshold=0.0)[0]
    assert dets.label_scores is not None and dets.label_scores.shape[1] == 4 and set(dets.labels.tolist()) <= {3, 4}
