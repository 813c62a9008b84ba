import pytest
import torch
import torchvision

from kspecpose.models import RoughPoseNet, RoughPoseOutput


@pytest.fixture(scope="module")
def net18() -> RoughPoseNet:
    torch.manual_seed(0)
    return RoughPoseNet("resnet18", crop_size=64).eval()


def test_output_shapes_and_dataclass(net18):
    out = net18(torch.rand(3, 3, 64, 64))
    assert isinstance(out, RoughPoseOutput)
    assert out.vp_logits.shape == (3, 64) and out.ipr_logits.shape == (3, 60) and out.offset.shape == (3, 2)
    assert out.vp.shape == (3,) and out.vp.dtype == torch.long and len(out) == 3
    # The offset head starts at zero: the crop centre is the first guess.
    assert torch.all(out.offset == 0)


@pytest.mark.parametrize("backbone, feat", [("resnet34", 512), ("resnet50", 2048)])
def test_backbones_selectable(backbone, feat):
    net = RoughPoseNet(backbone, crop_size=64, n_viewpoints=8, n_inplane=6).eval()
    assert net.vp_head.in_features == feat
    with torch.no_grad():
        out = net(torch.rand(1, 3, 64, 64))
    assert out.vp_logits.shape == (1, 8) and out.ipr_logits.shape == (1, 6)


def test_default_is_paper_config():
    net = RoughPoseNet()
    assert net.config == {
        "backbone": "resnet34", "n_viewpoints": 64, "n_inplane": 60, "crop_size": 240,
        "hidden": 0, "dropout": 0.0, "normalize": True,
    }


def test_config_rebuilds_architecture():
    net = RoughPoseNet("resnet18", crop_size=64, hidden=32, dropout=0.1, n_viewpoints=16, n_inplane=12)
    again = RoughPoseNet(**net.config)
    again.load_state_dict(net.state_dict())  # strict: same keys and shapes


def test_all_heads_get_gradients(net18):
    net = RoughPoseNet("resnet18", crop_size=64, hidden=16).train()
    out = net(torch.rand(2, 3, 64, 64))
    (out.vp_logits.sum() + out.ipr_logits.sum() + out.offset.sum()).backward()
    for name in ("vp_head", "ipr_head", "offset_head", "neck"):
        grads = [p.grad for p in getattr(net, name).parameters()]
        assert grads and all(g is not None and torch.isfinite(g).all() for g in grads), name
    assert net.backbone.conv1.weight.grad is not None


def test_wrong_input_size_and_type_rejected(net18):
    with pytest.raises(Exception, match="64x64"):
        net18(torch.rand(1, 3, 96, 96))
    with pytest.raises(Exception):
        net18(torch.rand(1, 1, 64, 64))
    with pytest.raises(Exception, match="float"):
        net18(torch.zeros(1, 3, 64, 64, dtype=torch.uint8))


def test_bad_settings_rejected():
    with pytest.raises(Exception, match="backbone"):
        RoughPoseNet("vgg16")
    with pytest.raises(ValueError, match="downloaded"):
        RoughPoseNet("resnet18", weights="IMAGENET1K_V1")
    with pytest.raises(FileNotFoundError, match="nope.pth"):
        RoughPoseNet("resnet18", weights="/nonexistent/nope.pth")


def test_local_torchvision_weights_load(tmp_path):
    torch.manual_seed(1)
    resnet = torchvision.models.resnet18(weights=None)
    path = tmp_path / "resnet18.pth"
    torch.save(resnet.state_dict(), path)
    net = RoughPoseNet("resnet18", weights=path, crop_size=64)
    assert torch.equal(net.backbone.conv1.weight, resnet.conv1.weight)
    assert torch.equal(net.backbone.layer4[1].bn2.running_var, resnet.layer4[1].bn2.running_var)


def test_whole_net_weights_load_and_mismatch_is_clear(tmp_path, net18):
    path = tmp_path / "rough.pth"
    torch.save(net18.state_dict(), path)
    again = RoughPoseNet("resnet18", weights=str(path), crop_size=64)
    assert torch.equal(again.vp_head.weight, net18.vp_head.weight)
    with pytest.raises(ValueError, match="does not fit a resnet34"):
        RoughPoseNet("resnet34", weights=path, crop_size=64)
    bad = tmp_path / "garbage.pth"
    bad.write_text("not a torch file")
    with pytest.raises(ValueError, match="garbage.pth"):
        RoughPoseNet("resnet18", weights=bad, crop_size=64)
