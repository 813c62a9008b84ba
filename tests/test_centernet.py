"""CenterNet: targets, loss, decoding conventions, the torchvision API and a tiny overfit."""

import pytest
import torch

from kspecpose.lit.detector_module import DetectorModule, detector_num_classes
from kspecpose.models.centernet import CenterNet, centre_focal_loss, centre_heatmap_targets, inference_settings_from_pairs
from kspecpose.models.detector import build_detector


def test_targets_put_each_centre_in_its_cell_with_its_size_and_offset():
    boxes = [torch.tensor([[10.0, 6.0, 30.0, 14.0], [0.0, 0.0, 4.0, 4.0]]), torch.zeros(0, 4)]
    labels = [torch.tensor([2, 1]), torch.zeros(0, dtype=torch.long)]
    heat, index, log_size, offset = centre_heatmap_targets(boxes, labels, 2, (6, 10), 4)
    assert heat.shape == (2, 2, 6, 10) and float(heat[1].max()) == 0.0
    # Centre (20, 10) px -> (5.0, 2.5) cells: cell x 5, y 2, offset (0, 0.5).
    assert index.tolist() == [[0, 1, 2, 5], [0, 0, 0, 0]]
    torch.testing.assert_close(offset[0], torch.tensor([0.0, 0.5]))
    torch.testing.assert_close(log_size[0].exp(), torch.tensor([5.0, 2.0]))
    assert float(heat[0, 1, 2, 5]) == pytest.approx(1.0) and float(heat[0, 0, 0, 0]) == pytest.approx(1.0)
    assert 0.0 < float(heat[0, 1, 2, 6]) < 1.0  # the Gaussian around it


def test_focal_loss_is_lowest_for_the_target_peaks_and_finite_without_boxes():
    heat, index, _, _ = centre_heatmap_targets([torch.tensor([[8.0, 8.0, 24.0, 24.0]])], [torch.tensor([1])], 1, (8, 8), 4)
    right = torch.full((1, 1, 8, 8), -6.0)
    right[0, 0, 4, 4] = 6.0
    wrong = torch.full((1, 1, 8, 8), -6.0)
    wrong[0, 0, 0, 7] = 6.0
    assert float(centre_focal_loss(right, heat, index)) < float(centre_focal_loss(wrong, heat, index))
    empty = centre_focal_loss(torch.zeros(1, 1, 8, 8), torch.zeros(1, 1, 8, 8), torch.zeros(0, 4, dtype=torch.long))
    assert torch.isfinite(empty)


def test_focal_loss_gradcheck():
    heat, index, _, _ = centre_heatmap_targets([torch.tensor([[2.0, 2.0, 10.0, 10.0]])], [torch.tensor([1])], 1, (4, 4), 4)
    logits = torch.randn(1, 1, 4, 4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: centre_focal_loss(x, heat.double(), index), (logits,))


@pytest.mark.parametrize("arch", ["centernet_s4", "centernet_s8"])
def test_builds_through_build_detector_and_speaks_torchvision(arch):
    net = build_detector(arch, num_classes=3, min_size=48, max_size=64)
    assert isinstance(net, CenterNet) and detector_num_classes(net) == 3 and net.stride == int(arch[-1])
    out = net.eval()([torch.rand(3, 48, 64), torch.rand(3, 40, 50)])
    assert len(out) == 2
    for o, (h, w) in zip(out, [(48, 64), (40, 50)]):
        assert set(o) == {"boxes", "scores", "labels"} and o["boxes"].shape[1] == 4
        assert bool(torch.isfinite(o["boxes"]).all())  # the voted boxes of an untrained net too (degenerate boxes)
        assert bool((o["boxes"][:, 0::2] <= w).all() and (o["boxes"][:, 1::2] <= h).all() and (o["boxes"] >= 0).all())
        assert bool(((o["labels"] >= 1) & (o["labels"] <= 2)).all())


def test_decoding_inverts_the_targets_at_any_input_scale():
    # Write the targets into the net's outputs by hand: the decoded box must be the box given, in the input's pixels.
    net = CenterNet(num_classes=2, min_size=96, max_size=128).eval()  # a 48x64 image is scaled by 2
    box = torch.tensor([[13.0, 9.0, 37.0, 29.0]])
    heat, index, log_size, offset = centre_heatmap_targets([box * 2], [torch.tensor([1])], 1, (24, 32), 4)
    logits = torch.logit(heat.clamp(1e-4, 1 - 1e-4)) - 0.5 * (heat < 1)  # a single clear peak
    maps = torch.zeros(1, 4, 24, 32)
    b, _, y, x = index[0]
    maps[b, :2, y, x] = log_size[0]
    maps[b, 2:, y, x] = torch.logit(offset[0].clamp(1e-4, 1 - 1e-4))
    out = net._decode(logits, maps, None, [2.0], [(48, 64)])[0]
    torch.testing.assert_close(out["boxes"][0], box[0], atol=1e-2, rtol=0)
    assert float(out["scores"][0]) > 0.99 and int(out["labels"][0]) == 1


def test_test_scales_merge_each_scales_detections_by_the_nms():
    from torchvision.ops import batched_nms

    torch.manual_seed(0)
    net = CenterNet(num_classes=3, min_size=48, max_size=64, width=16, identity_head=True, score_thresh=0.0).eval()
    image = torch.rand(3, 48, 64)
    net.test_scales, net.box_voting = (1.0, 1.5), False
    merged = net([image])[0]
    singles = []
    for f in (1.0, 1.5):
        net.test_scales = (f,)
        singles.append(net([image])[0])
    union = {k: torch.cat([d[k] for d in singles]) for k in singles[0]}
    order = batched_nms(union["boxes"], union["scores"], torch.zeros_like(union["labels"]), net.nms_thresh)[: net.detections_per_img]
    assert sorted(merged) == ["boxes", "label_scores", "labels", "scores"]
    torch.testing.assert_close(merged["boxes"], union["boxes"][order])
    torch.testing.assert_close(merged["label_scores"], union["label_scores"][order])
    # Boxes are in the input image's pixels whatever the scale.
    assert float(merged["boxes"][:, 0::2].max()) <= 64 and float(merged["boxes"][:, 1::2].max()) <= 48
    with pytest.raises(Exception, match="test_scales"):
        CenterNet(test_scales=())


def _fixed_decodes(net, per_call):
    # net._decode returns per_call[i] on its i-th call (one call per test scale, and per mirror), whatever the image.
    calls = iter(per_call)
    net.features = lambda batch: (None, None, None)
    net._decode = lambda *args: [next(calls)]


def test_box_voting_averages_the_boxes_and_labels_that_the_kept_box_suppressed():
    net = CenterNet(num_classes=3, min_size=48, max_size=64, width=16, identity_head=True, test_scales=(1.0, 1.5)).eval()
    assert net.box_voting  # the default
    a, b, c = [10.0, 10.0, 30.0, 30.0], [11.0, 10.0, 31.0, 31.0], [40.0, 5.0, 60.0, 25.0]  # IoU(a, b) ~ 0.86; c apart
    probs = [[0.8, 0.2], [0.4, 0.6], [0.1, 0.9]]

    def dets(rows):
        return {"boxes": torch.tensor([rows[i][0] for i in range(len(rows))]),
                "scores": torch.tensor([rows[i][1] for i in range(len(rows))]),
                "labels": torch.tensor([int(torch.tensor(rows[i][2]).argmax()) + 1 for i in range(len(rows))]),
                "label_scores": torch.tensor([rows[i][2] for i in range(len(rows))])}

    _fixed_decodes(net, [dets([(a, 0.9, probs[0])]), dets([(b, 0.3, probs[1]), (c, 0.5, probs[2])])])
    out = net([torch.rand(3, 48, 64)])[0]
    assert out["boxes"].shape == (2, 4)
    w = torch.tensor([0.9, 0.3]) / 1.2
    torch.testing.assert_close(out["boxes"][0], w @ torch.tensor([a, b]))
    torch.testing.assert_close(out["label_scores"][0], w @ torch.tensor(probs[:2]))
    torch.testing.assert_close(out["boxes"][1], torch.tensor(c))  # nothing overlaps it: as it was
    assert out["scores"].tolist() == pytest.approx([0.9, 0.5]) and out["labels"].tolist() == [1, 2]
    # Off, the kept boxes are the NMS's own.
    net.box_voting = False
    _fixed_decodes(net, [dets([(a, 0.9, probs[0])]), dets([(b, 0.3, probs[1]), (c, 0.5, probs[2])])])
    torch.testing.assert_close(net([torch.rand(3, 48, 64)])[0]["boxes"], torch.tensor([a, c]))
    with pytest.raises(Exception, match="vote_iou"):
        CenterNet(vote_iou=0.0)


def test_test_flip_mirrors_the_mirrored_images_boxes_back():
    torch.manual_seed(0)
    net = CenterNet(num_classes=2, min_size=48, max_size=64, width=16, score_thresh=0.0, test_scales=(1.0,)).eval()
    image = torch.rand(3, 48, 64)
    plain = net([image])[0]
    mirrored = net([image.flip(-1)])[0]
    net.test_flip, net.box_voting = True, False
    both = net([image])[0]
    from torchvision.ops import batched_nms

    back = mirrored["boxes"][:, [2, 1, 0, 3]] * torch.tensor([-1.0, 1.0, -1.0, 1.0]) + torch.tensor([64.0, 0.0, 64.0, 0.0])
    boxes, scores = torch.cat([plain["boxes"], back]), torch.cat([plain["scores"], mirrored["scores"]])
    labels = torch.cat([plain["labels"], mirrored["labels"]])
    order = batched_nms(boxes, scores, labels, net.nms_thresh)[: net.detections_per_img]
    torch.testing.assert_close(both["boxes"], boxes[order])
    assert bool((both["boxes"][:, 2] >= both["boxes"][:, 0]).all())


def test_training_needs_targets_with_valid_labels():
    net = CenterNet(num_classes=2, min_size=48, max_size=64).train()
    with pytest.raises(Exception, match="one target dict per image"):
        net([torch.rand(3, 48, 64)])
    with pytest.raises(Exception, match="labels"):
        net([torch.rand(3, 48, 64)], [{"boxes": torch.tensor([[1.0, 1.0, 9.0, 9.0]]), "labels": torch.tensor([2])}])
    with pytest.raises(Exception, match="stride"):
        CenterNet(stride=16)
    losses = net([torch.rand(3, 48, 64)], [{"boxes": torch.zeros(0, 4), "labels": torch.zeros(0, dtype=torch.long)}])
    assert all(torch.isfinite(v) for v in losses.values())


def test_overfits_one_image_and_finds_the_part():
    torch.manual_seed(0)
    image = torch.full((3, 64, 96), 0.2)
    image[:, 20:44, 30:62] = 0.9  # one bright part on a dark table
    module = DetectorModule(CenterNet(num_classes=2, min_size=64, max_size=96, width=16), class_agnostic=True)
    target = [{"boxes": torch.tensor([[29.5, 19.5, 61.5, 43.5]]), "labels": torch.tensor([1])}]  # kspecpose boxes
    opt = torch.optim.Adam(module.net.parameters(), lr=3e-3)
    first = None
    for _ in range(150):
        loss = sum(module.compute_loss([image], target).values())
        first = float(loss.detach()) if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(loss.detach()) < 0.3 * first
    det = module.detect([image], score_threshold=0.0)[0]
    from torchvision.ops import box_iou

    assert float(box_iou(det.boxes[:1], target[0]["boxes"])[0, 0]) > 0.7


def test_identity_head_shares_one_heat_map_and_labels_each_part():
    """Two parts of two labels: one "part" heat map finds both, the identity head names each."""
    torch.manual_seed(0)
    net = CenterNet(num_classes=4, min_size=64, max_size=64, width=16, identity_head=True)
    assert net.heat_head[-1].out_channels == 1 and net.id_head[-1].out_channels == 3
    image = torch.full((3, 64, 64), 0.15)
    image[:, 10:30, 10:30] = 0.9
    image[:, 40:56, 36:60] = 0.5
    image[0, 40:56, 36:60] = 0.1
    target = [{"boxes": torch.tensor([[10.0, 10.0, 30.0, 30.0], [36.0, 40.0, 60.0, 56.0]]), "labels": torch.tensor([2, 3])}]
    losses = net.train()([image], target)
    assert sorted(losses) == ["loss_heatmap", "loss_identity", "loss_offset", "loss_size"]
    # Untrained, the identity is a guess among 3 labels: cross-entropy near log(3).
    assert float(losses["loss_identity"].detach()) == pytest.approx(float(torch.log(torch.tensor(3.0))), abs=0.3)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    for _ in range(120):
        loss = sum(net([image], target).values())
        opt.zero_grad()
        loss.backward()
        opt.step()
    out = net.eval()([image])[0]
    keep = out["scores"] > 0.3
    assert int(keep.sum()) == 2
    order = out["boxes"][keep, 0].argsort()
    assert out["labels"][keep][order].tolist() == [2, 3]
    probs = out["label_scores"][keep]
    assert probs.shape == (2, 3) and torch.allclose(probs.sum(1), torch.ones(2), atol=1e-5) and float(probs.max(1).values.min()) > 0.9
    # No part in the image: an empty list, with a label_scores of matching shape.
    empty = net([torch.full((3, 64, 64), 0.15)])[0]
    assert empty["label_scores"].shape == (empty["boxes"].shape[0], 3)


def test_identity_head_reloads_through_build_detector(tmp_path):
    net = build_detector("centernet_s4", num_classes=6, min_size=48, max_size=64, identity_head=True)
    assert net.build_config["identity_head"] is True
    path = tmp_path / "w.pt"
    torch.save(net.state_dict(), path)
    # Another class count: the identity classifier is left at random, the rest loads.
    other = build_detector("centernet_s4", num_classes=9, min_size=48, max_size=64, identity_head=True, weights=path)
    assert other.id_head[-1].out_channels == 8
    torch.testing.assert_close(other.heat_head[-1].weight, net.heat_head[-1].weight)


def test_set_inference_changes_the_test_time_settings_and_refuses_unknown_ones():
    net = CenterNet(num_classes=2, min_size=48, max_size=64, width=16)
    assert net.set_inference(test_scales=[1, 2], box_voting=False, vote_iou=0.7, test_flip=True, nms_thresh=0.4) is net
    assert (net.test_scales, net.box_voting, net.vote_iou, net.test_flip, net.nms_thresh) == ((1.0, 2.0), False, 0.7, True, 0.4)
    with pytest.raises(Exception, match="unknown setting 'width'"):
        net.set_inference(width=8)
    with pytest.raises(Exception, match="test_scales"):
        net.set_inference(test_scales=[])
    with pytest.raises(Exception, match="vote_iou"):
        net.set_inference(vote_iou=1.5)


def test_command_line_pairs_become_inference_settings_and_bad_ones_are_refused_by_name():
    net = CenterNet(num_classes=2, min_size=48, max_size=64, width=16)
    net.set_inference(**inference_settings_from_pairs(["test_scales=[1,1.5,2]", "box_voting=false", "vote_iou=0.5"]))
    assert (net.test_scales, net.box_voting, net.vote_iou) == ((1.0, 1.5, 2.0), False, 0.5)
    with pytest.raises(Exception, match="expected KEY=VALUE"):
        inference_settings_from_pairs(["box_voting"])
    with pytest.raises(Exception, match="'width'"):
        inference_settings_from_pairs(["width=8"])
