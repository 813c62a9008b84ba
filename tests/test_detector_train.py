"""Detector training: a CPU overfit on drawn shapes, and ``stage=detect`` through the real entry point."""

import pytest
import torch
from torchvision.ops import box_iou

from kspecpose.lit.detector_module import DetectorModule
from kspecpose.models.detector import build_detector
from kspecpose.training import compose_config, train


def drawn_scene(seed: int, height: int = 96, width: int = 128) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """A noisy grey image with a yellow rectangle (obj_id 1) on the left and a blue ellipse (obj_id 2) on the right.

    Boxes hug the drawn pixels in kspecpose's convention: pixels ``x0 .. x0 + w - 1`` give ``[x0 - .5, x0 + w - .5]``.
    """
    g = torch.Generator().manual_seed(seed)
    image = 0.3 + 0.1 * torch.rand(3, height, width, generator=g)
    yy, xx = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    boxes = []
    for k, colour in enumerate(([0.9, 0.8, 0.2], [0.1, 0.2, 0.9])):
        w, h = (int(v) for v in torch.randint(18, 36, (2,), generator=g))
        x0 = int(torch.randint(k * width // 2, (k + 1) * width // 2 - w, (1,), generator=g))
        y0 = int(torch.randint(0, height - h, (1,), generator=g))
        if k == 0:
            inside = (xx >= x0) & (xx < x0 + w) & (yy >= y0) & (yy < y0 + h)
        else:
            inside = ((xx - (x0 + (w - 1) / 2)) / (w / 2)) ** 2 + ((yy - (y0 + (h - 1) / 2)) / (h / 2)) ** 2 <= 1
        image[:, inside] = torch.tensor(colour)[:, None]
        ys, xs = torch.nonzero(inside, as_tuple=True)
        boxes.append([float(xs.min()) - 0.5, float(ys.min()) - 0.5, float(xs.max()) + 0.5, float(ys.max()) + 0.5])
    return image, {"boxes": torch.tensor(boxes, dtype=torch.float32), "labels": torch.tensor([1, 2])}


def test_overfit_drawn_shapes_on_cpu():
    """A few dozen steps on fixed images: the loss falls and both objects are found with the right obj_id.

    The default arch, FCOS; the module's code path is the same for every arch (Faster R-CNN: the DetectorModule tests).
    """
    torch.manual_seed(0)
    scenes = [drawn_scene(s) for s in range(2)]
    images, targets = [s[0] for s in scenes], [s[1] for s in scenes]
    module = DetectorModule(build_detector("fcos_resnet18_fpn", num_classes=3, min_size=96, max_size=128))
    opt = module.configure_optimizers()
    losses = []
    for _ in range(30):
        loss = sum(module.compute_loss(images, targets).values())
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert sum(losses[-5:]) / 5 < 0.75 * losses[0]
    for det, target in zip(module.detect(images, score_threshold=0.2), targets):
        iou = box_iou(target["boxes"], det.boxes)
        for j, label in enumerate(target["labels"].tolist()):
            assert bool(((iou[j] > 0.5) & (det.labels == label)).any()), (j, det)


TINY = [
    "stage=detect",
    "debug=fast_dev_run",
    "data.image_size=[96,128]",
    "data.num_train=2",
    "data.num_val=2",
    "data.num_test=2",
    "data.batch_size=2",
    "data.objects=[nut,shaft]",
    # LearningRateMonitor needs a logger, which fast_dev_run runs without.
    "~callbacks.lr_monitor",
    # The default recipe composites sprites: a handful of small ones.
    "++data.sprites={n_views: 2, n_views_distractor: 0, size: 48}",
    "++data.composite={size_range: [10, 40], n_backgrounds: 1}",
]
PER_CLASS = ["data.detect_images=render", "data.detect_class_agnostic=false", "model.net.num_classes=6"]


@pytest.fixture(autouse=True)
def _sprite_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("KSPECPOSE_CACHE_DIR", str(tmp_path / "cache"))


def test_fast_dev_run_stage_detect_writes_a_reloadable_checkpoint(tmp_path):
    cfg = compose_config([*TINY, *PER_CLASS, f"paths.output_dir={tmp_path}", f"checkpoint_dir={tmp_path / 'ckpt'}"])
    assert cfg.stage_name == "detect" and cfg.monitor == "val/map_50" and cfg.data.stage == "detect"
    result = train(cfg)
    assert cfg.model.net.arch == "fcos_resnet18_fpn" and cfg.model.net.min_size == 96 and cfg.model.net.max_size == 128
    for key in ("train/loss", "train/loss_classification", "train/loss_bbox_regression", "train/loss_bbox_ctrness", "val/map", "val/map_50"):
        assert key in result.metrics, key
    assert result.checkpoint is not None and result.checkpoint.name == "detect.ckpt"
    # What the pipeline does: reload without a net (rebuilt from the saved net_config) and detect.
    checkpoint = torch.load(result.checkpoint, map_location="cpu", weights_only=True)
    assert checkpoint["hyper_parameters"]["net_config"]["min_size"] == 96
    module = DetectorModule.load_from_checkpoint(result.checkpoint)
    dets = module.detect([torch.rand(3, 96, 128)], score_threshold=0.0)
    assert len(dets) == 1 and dets[0].boxes.shape[1] == 4
    # The checkpoint is also a weights file for build_detector (fine-tuning, other class counts).
    net = build_detector(num_classes=9, weights=result.checkpoint, min_size=96, max_size=128)
    assert net.head.classification_head.num_classes == 9


def test_fast_dev_run_default_recipe_is_class_agnostic_on_composites(tmp_path):
    cfg = compose_config([*TINY, f"paths.output_dir={tmp_path}", f"checkpoint_dir={tmp_path / 'ckpt'}"])
    assert cfg.data.detect_images == "composite" and cfg.data.detect_class_agnostic and cfg.model.class_agnostic
    assert cfg.model.net.num_classes == 2
    result = train(cfg)
    assert result.checkpoint is not None and "val/map_50" in result.metrics
    assert list((tmp_path / "cache" / "sprites").glob("*/views_*.npz"))
    module = DetectorModule.load_from_checkpoint(result.checkpoint)
    assert module.class_agnostic and module.num_classes == 2
    dets = module.detect([torch.rand(3, 96, 128)], score_threshold=0.0)
    assert bool((dets[0].labels == 1).all())


def test_class_agnostic_data_with_a_per_class_model_is_refused(tmp_path):
    cfg = compose_config([*TINY, f"paths.output_dir={tmp_path}", "model.class_agnostic=false", "model.net.num_classes=6"])
    with pytest.raises(Exception, match="detect_class_agnostic"):
        train(cfg)
    with pytest.raises(Exception, match="num_classes=2"):
        DetectorModule(build_detector(num_classes=6, min_size=64, max_size=96), class_agnostic=True)


def test_fast_dev_run_cpu_quick_detect_is_the_centernet_and_reloads(tmp_path):
    cfg = compose_config([*TINY, "experiment=cpu_quick", "model.net.min_size=48", "model.net.max_size=64",
                          f"paths.output_dir={tmp_path}", f"checkpoint_dir={tmp_path / 'ckpt'}"])
    assert cfg.model.net.arch == "centernet_s4" and cfg.model.net.identity_head and not cfg.model.class_agnostic
    assert cfg.model.net.num_classes is None and cfg.model.scheduler is None and "budget_lr" in cfg.callbacks
    result = train(cfg)
    # num_classes: null is filled in from the data's objects (nut = 3, shaft = 4).
    assert cfg.model.net.num_classes == 5
    assert result.checkpoint is not None and "val/map_50" in result.metrics and "train/loss_identity" in result.metrics
    module = DetectorModule.load_from_checkpoint(result.checkpoint)
    from kspecpose.models import CenterNet

    assert isinstance(module.net, CenterNet) and module.net.identity_head and module.num_classes == 5 and module.net.max_size == 64
    assert not module.class_agnostic and 0.0 < float(module.hparams.score_threshold) < 1.0
    dets = module.detect([torch.rand(3, 96, 128)], score_threshold=0.0)
    det = dets[0]
    assert bool(torch.isfinite(det.boxes).all()) and det.label_scores is not None and det.label_scores.shape == (len(det), 4)
    assert torch.allclose(det.label_scores.sum(1), torch.ones(len(det)), atol=1e-4)
    assert bool((det.labels == det.label_scores.argmax(1) + 1).all())


def test_num_classes_null_needs_objects():
    from kspecpose.training import _fill_num_classes

    cfg = compose_config([*TINY, "experiment=cpu_quick"])
    with pytest.raises(ValueError, match="num_classes"):
        _fill_num_classes(cfg, {})
    _fill_num_classes(cfg, {2: None, 7: None})
    assert cfg.model.net.num_classes == 8
