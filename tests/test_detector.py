"""Detector stage: box convention at the torchvision boundary, builder options and errors, module checks, mAP."""

import pytest
import torch

from kspecpose.data.bop import mask_bbox_xywh
from kspecpose.geometry import bop_bbox_to_box
from kspecpose.lit.detector_module import DetectorModule, check_images, detector_num_classes
from kspecpose.models.detector import (
    DETECTOR_ARCHS,
    Detections,
    boxes_from_torchvision,
    boxes_to_torchvision,
    build_detector,
)

TINY = dict(min_size=64, max_size=96)


MOBILE = "fasterrcnn_mobilenet_v3_large_320_fpn"


@pytest.fixture(scope="module")
def net():
    torch.manual_seed(0)
    return build_detector(MOBILE, num_classes=4, **TINY)


def _fake_forward(module: DetectorModule, boxes_tv: torch.Tensor, label: int = 2):
    """Replace the torchvision forward: record what it is given, return fixed torchvision-convention boxes."""
    seen = {}

    def forward(images, targets=None):
        seen["images"], seen["targets"] = images, targets
        if targets is not None:
            return {"loss_a": torch.tensor(1.0, requires_grad=True), "loss_b": torch.tensor(0.5, requires_grad=True)}
        n = boxes_tv.shape[0]
        return [{"boxes": boxes_tv.clone(), "scores": torch.linspace(0.9, 0.5, n), "labels": torch.full((n,), label)} for _ in images]

    module.net.forward = forward
    return seen


# ------------------------------------------------------------------------------ conventions
def test_box_conversion_round_trip_and_whole_image():
    box = torch.tensor([[-0.5, -0.5, 127.5, 95.5], [10.0, 20.0, 30.5, 40.25]])
    assert torch.equal(boxes_to_torchvision(box)[0], torch.tensor([0.0, 0.0, 128.0, 96.0]))
    assert torch.allclose(boxes_from_torchvision(boxes_to_torchvision(box)), box)


def test_mask_box_becomes_torchvision_pixel_edges():
    """Pixels 2..4 x 1..2 of a mask: kspecpose [1.5, 0.5, 4.5, 2.5], torchvision's pixel edges [2, 1, 5, 3]."""
    import numpy as np

    m = np.zeros((6, 8), bool)
    m[1:3, 2:5] = True
    box = bop_bbox_to_box(torch.tensor([mask_bbox_xywh(m)], dtype=torch.float32))
    assert torch.equal(box[0], torch.tensor([1.5, 0.5, 4.5, 2.5]))
    assert torch.equal(boxes_to_torchvision(box)[0], torch.tensor([2.0, 1.0, 5.0, 3.0]))


def test_module_shifts_targets_in_and_detections_out(net):
    module = DetectorModule(net)
    seen = _fake_forward(module, torch.tensor([[0.0, 0.0, 64.0, 48.0], [4.0, 6.0, 20.0, 30.0]]))
    image = torch.rand(3, 48, 64)
    losses = module.compute_loss([image], [{"boxes": torch.tensor([[-0.5, -0.5, 63.5, 47.5]]), "labels": torch.tensor([3])}])
    assert set(losses) == {"loss_a", "loss_b"}
    assert torch.equal(seen["targets"][0]["boxes"], torch.tensor([[0.0, 0.0, 64.0, 48.0]]))
    assert seen["targets"][0]["labels"].dtype == torch.long
    det = module.detect([image], score_threshold=0.0)[0]
    assert torch.equal(det.boxes, torch.tensor([[-0.5, -0.5, 63.5, 47.5], [3.5, 5.5, 19.5, 29.5]]))
    assert det.labels.tolist() == [2, 2] and det.scores[0] >= det.scores[1]
    assert len(module.detect([image], score_threshold=0.7)[0]) == 1


def test_real_detections_stay_inside_the_image(net):
    torch.manual_seed(0)
    module = DetectorModule(net)
    dets = module.detect([torch.rand(3, 48, 64), torch.rand(3, 64, 80)], score_threshold=0.0)
    for det, (h, w) in zip(dets, [(48, 64), (64, 80)]):
        assert len(det) > 0  # a random net still scores something above the net's 0.05
        assert float(det.boxes[:, 0::2].min()) >= -0.5 - 1e-4 and float(det.boxes[:, 0::2].max()) <= w - 0.5 + 1e-4
        assert float(det.boxes[:, 1::2].min()) >= -0.5 - 1e-4 and float(det.boxes[:, 1::2].max()) <= h - 0.5 + 1e-4
        assert ((det.labels >= 1) & (det.labels < 4)).all()
    # detect() restores the mode it found.
    net.train()
    module.detect([torch.rand(3, 48, 64)])
    assert net.training
    net.eval()
    module.detect([torch.rand(3, 48, 64)])
    assert not net.training


def test_class_agnostic_nms_removes_look_alike_duplicates(net):
    module = DetectorModule(net)
    _fake_forward(module, torch.tensor([[10.0, 10.0, 40.0, 40.0], [11.0, 10.0, 41.0, 40.0], [50.0, 5.0, 60.0, 20.0]]))
    image = torch.rand(3, 48, 64)
    assert len(module.detect([image], score_threshold=0.0)[0]) == 3
    det = module.detect([image], score_threshold=0.0, nms_iou=0.5)[0]
    assert len(det) == 2 and torch.allclose(det.boxes[0], torch.tensor([9.5, 9.5, 39.5, 39.5]))


# ------------------------------------------------------------------------------ Detections
def test_detections_validation():
    det = Detections.from_boxes(torch.tensor([[0.0, 0.0, 5.0, 5.0]]), [4])
    assert det.scores.tolist() == [1.0] and det.labels.tolist() == [4]
    assert len(Detections.empty()) == 0 and len(det.select(det.scores > 2)) == 0
    with pytest.raises(Exception, match="boxes"):
        Detections(torch.zeros(3, 5), torch.zeros(3), torch.zeros(3, dtype=torch.long))
    with pytest.raises(Exception, match="scores"):
        Detections(torch.zeros(3, 4), torch.zeros(2), torch.zeros(3, dtype=torch.long))
    with pytest.raises(Exception, match="labels"):
        Detections(torch.zeros(3, 4), torch.zeros(3), torch.zeros(3))


# ------------------------------------------------------------------------------ builder
@pytest.mark.parametrize("arch", DETECTOR_ARCHS)
def test_every_arch_builds_offline_and_reports_its_classes(arch):
    torch.manual_seed(0)
    model = build_detector(arch, num_classes=3, **TINY)
    assert detector_num_classes(model) == 3 and model.build_config["arch"] == arch


def test_builder_errors(tmp_path):
    with pytest.raises(Exception, match="arch must be one of"):
        build_detector("yolo")
    with pytest.raises(Exception, match="unknown keyword"):
        build_detector(MOBILE, batch_size_per_image=64)  # torchvision would silently ignore this misspelling
    with pytest.raises(Exception, match="set \\['box_score_thresh'\\] through"):
        build_detector(MOBILE, box_score_thresh=0.3)
    with pytest.raises(Exception, match="needs weights"):
        build_detector(trainable_backbone_layers=2)
    with pytest.raises(Exception, match="Faster R-CNN only"):
        build_detector("fcos_resnet18_fpn", anchor_sizes=[16, 32])
    with pytest.raises(Exception, match="num_classes"):
        build_detector(num_classes=1)
    with pytest.raises(FileNotFoundError, match="nowhere.pt"):
        build_detector(weights=tmp_path / "nowhere.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="cannot read weights file"):
        build_detector(weights=bad)


def test_anchor_sizes_flat_and_per_level():
    flat = build_detector(MOBILE, anchor_sizes=[16, 32, 64, 128, 256], **TINY)
    assert flat.rpn.anchor_generator.sizes[0] == (16, 32, 64, 128, 256)
    per_level = build_detector(MOBILE, anchor_sizes=[[16, 32], [32, 64], [64, 128]], **TINY)
    assert per_level.rpn.anchor_generator.sizes == ((16, 32), (32, 64), (64, 128))
    assert per_level.rpn.head.cls_logits.out_channels == 6  # 2 sizes x 3 aspect ratios
    per_level.eval()([torch.rand(3, 48, 64)])
    with pytest.raises(Exception, match="anchor_sizes"):
        build_detector(MOBILE, anchor_sizes=[[16], [32]], **TINY)


def test_weights_file_round_trip_other_class_count_and_frozen_backbone(tmp_path, net):
    from torchvision.ops.misc import FrozenBatchNorm2d

    path = tmp_path / "det.pt"
    torch.save(net.state_dict(), path)
    same = build_detector(MOBILE, num_classes=4, weights=path, **TINY)
    for (k, a), b in zip(net.state_dict().items(), same.state_dict().values()):
        assert torch.equal(a, b), k
    # A Lightning checkpoint of DetectorModule and a class head of another size (COCO-style fine-tuning).
    torch.save({"state_dict": {f"net.{k}": v for k, v in net.state_dict().items()}}, tmp_path / "det.ckpt")
    other = build_detector(MOBILE, num_classes=9, weights=tmp_path / "det.ckpt", trainable_backbone_layers=2, **TINY)
    assert detector_num_classes(other) == 9
    assert torch.equal(other.state_dict()["rpn.head.conv.0.0.weight"], net.state_dict()["rpn.head.conv.0.0.weight"])
    body = other.backbone.body
    assert not any(p.requires_grad for p in body["0"].parameters()) and all(p.requires_grad for p in body["16"].parameters())
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in body.modules())
    assert any(isinstance(m, FrozenBatchNorm2d) for m in body.modules())
    # Weights of another architecture are refused, naming the file.
    with pytest.raises(ValueError, match="det.pt"):
        build_detector("fcos_resnet18_fpn", num_classes=4, weights=path, **TINY)


def test_resnet_stages_freeze_for_fine_tuning(tmp_path):
    torch.manual_seed(0)
    fcos = build_detector("fcos_resnet18_fpn", num_classes=4, **TINY)
    torch.save(fcos.state_dict(), tmp_path / "fcos.pt")
    tuned = build_detector("fcos_resnet18_fpn", num_classes=4, weights=tmp_path / "fcos.pt", trainable_backbone_layers=3, **TINY)
    grad = {name.split(".")[0]: p.requires_grad for name, p in tuned.backbone.body.named_parameters()}
    assert grad == {"conv1": False, "layer1": False, "layer2": True, "layer3": True, "layer4": True}
    assert all(p.requires_grad for p in tuned.head.parameters())
    with pytest.raises(Exception, match="unknown keyword"):
        build_detector("fcos_resnet18_fpn", box_batch_size_per_image=64)  # a Faster R-CNN keyword


# ------------------------------------------------------------------------------ module checks
def test_module_checks_labels_images_and_objects(net):
    module = DetectorModule(net)
    image = torch.rand(3, 48, 64)
    with pytest.raises(Exception, match="obj_ids must be in \\[1, 3\\]"):
        module.compute_loss([image], [{"boxes": torch.tensor([[1.0, 1.0, 9.0, 9.0]]), "labels": torch.tensor([4])}])
    with pytest.raises(Exception, match="num_classes >= 8"):
        DetectorModule(net, objects={1: None, 7: None})
    with pytest.raises(Exception, match="uint8 / 255"):
        check_images([(image * 255).to(torch.uint8)])
    with pytest.raises(Exception, match="expected \\[0, 1\\]"):
        check_images([image * 255])
    with pytest.raises(Exception, match="RGB"):
        check_images([image[:1]])
    with pytest.raises(Exception, match="NaN"):
        check_images([image.clone().fill_(float("nan"))])
    with pytest.raises(KeyError, match="DetectionBatch"):
        module.training_step(object(), 0)


def test_degenerate_boxes_are_dropped_not_fatal(net):
    module = DetectorModule(net, min_box_size=2.0)
    seen = _fake_forward(module, torch.zeros(0, 4))
    boxes = torch.tensor([[5.0, 5.0, 25.0, 25.0], [10.0, 10.0, 10.5, 30.0], [30.0, 30.0, 30.0, 30.0]])
    module.compute_loss([torch.rand(3, 48, 64)], [{"boxes": boxes, "labels": torch.tensor([1, 2, 3])}])
    assert seen["targets"][0]["labels"].tolist() == [1]


def test_map_per_split_from_perfect_and_from_no_detections(net):
    """Perfect detections give mAP@0.5 = 1 on val; test has its own accumulator."""
    module = DetectorModule(net, class_metrics=True)
    gt_box = torch.tensor([[9.5, 9.5, 39.5, 29.5]])
    _fake_forward(module, boxes_to_torchvision(gt_box), label=2)
    batch = ([torch.rand(3, 48, 64)] * 2, [{"boxes": gt_box, "labels": torch.tensor([2])}] * 2)
    module._eval_step(batch, "val")
    _fake_forward(module, torch.zeros(0, 4))
    module._eval_step(batch, "test")
    val, test = module.split_metrics["val"].compute(), module.split_metrics["test"].compute()
    assert float(val["map_50"]) == pytest.approx(1.0) and float(val["map"]) == pytest.approx(1.0)
    assert float(test["map_50"]) == pytest.approx(0.0)


def test_optimizer_sees_only_trainable_parameters(tmp_path, net):
    path = tmp_path / "det.pt"
    torch.save(net.state_dict(), path)
    frozen = build_detector(MOBILE, num_classes=4, weights=path, trainable_backbone_layers=0, **TINY)
    opt = DetectorModule(frozen).configure_optimizers()
    n_opt = sum(p.numel() for g in opt.param_groups for p in g["params"])
    assert n_opt == sum(p.numel() for p in frozen.parameters() if p.requires_grad) < sum(p.numel() for p in frozen.parameters())


def test_from_checkpoints_sets_a_centernets_test_time_settings_and_refuses_them_for_others(tmp_path):
    import pytorch_lightning as pl

    from kspecpose.objects import builtin_models
    from kspecpose.pipeline import PoseEstimator

    def save(net, name):
        path = tmp_path / name
        trainer = pl.Trainer(logger=False, enable_checkpointing=False, accelerator="cpu", enable_progress_bar=False, enable_model_summary=False)
        trainer.strategy.connect(DetectorModule(net, objects=builtin_models(["nut"])))
        trainer.save_checkpoint(path)
        return path

    centre = save(build_detector("centernet_s4", num_classes=6, width=16, **TINY), "centernet.ckpt")
    est = PoseEstimator.from_checkpoints(detector=centre, rough="template", objects=["nut"],
                                         detector_inference={"box_voting": False, "test_scales": [1.0, 2.0]})
    assert est.detector.net.box_voting is False and est.detector.net.test_scales == (1.0, 2.0)
    assert PoseEstimator.from_checkpoints(detector=centre, rough="template", objects=["nut"]).detector.net.box_voting
    with pytest.raises(Exception, match="unknown setting 'stride'"):
        PoseEstimator.from_checkpoints(detector=centre, rough="template", objects=["nut"], detector_inference={"stride": 8})
    mobile = save(build_detector(MOBILE, num_classes=6, **TINY), "mobile.ckpt")
    with pytest.raises(Exception, match="detector_inference is for a CenterNet"):
        PoseEstimator.from_checkpoints(detector=mobile, rough="template", objects=["nut"], detector_inference={"box_voting": False})


def test_evaluate_passes_only_the_detector_settings_that_are_set():
    from kspecpose.cli.evaluate import _detector_inference
    from kspecpose.training import compose_config

    assert _detector_inference(compose_config([], config_name="evaluate")) is None  # the checkpoint's own
    cfg = compose_config(["detector_inference.box_voting=false", "detector_inference.test_scales=[1,2]"], config_name="evaluate")
    assert _detector_inference(cfg) == {"box_voting": False, "test_scales": [1, 2]}
