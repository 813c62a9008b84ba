"""Camera degradations of a split (kspecpose.data.degrade): each step's effect, reproducibility, and a whole copy."""

import json

import numpy as np
import pytest
import torch
from PIL import Image

from kspecpose.data.degrade import DEGRADATIONS, Degradation, degrade_image, degrade_split, jpeg_roundtrip


def _step(size: int = 32) -> torch.Tensor:
    img = torch.full((1, 3, size, size), 0.2)
    img[..., size // 2 :] = 0.8
    return img


def test_exposure_scales_then_clips():
    y = degrade_image(_step(), Degradation(gain=2.0))
    assert torch.allclose(y[..., 0], torch.full_like(y[..., 0], 0.4))
    assert torch.allclose(y[..., -1], torch.ones_like(y[..., -1]))  # 1.6 clipped
    g = degrade_image(_step(), Degradation(gamma=2.0))
    assert torch.allclose(g[..., -1], torch.full_like(g[..., -1], 0.64), atol=1e-6)


def test_blur_softens_the_step_and_keeps_the_mean():
    x = _step()
    y = degrade_image(x, Degradation(blur_sigma=2.0))
    assert float(y.diff(dim=-1).abs().max()) < 0.5 * float(x.diff(dim=-1).abs().max())
    assert float(y.mean()) == pytest.approx(float(x.mean()), abs=1e-4)


def test_motion_spreads_a_dot_along_a_line():
    x = torch.zeros(1, 1, 33, 33)
    x[..., 16, 16] = 0.9
    y = degrade_image(x, Degradation(motion_px=9), torch.Generator().manual_seed(0))
    assert float(y.sum()) == pytest.approx(0.9, rel=1e-4)
    assert float(y.max()) < 0.9 / 5  # spread over about 9 px, whatever the angle
    assert int((y > 1e-3).sum()) >= 7


def test_noise_has_its_std_and_is_reproducible():
    x = torch.full((1, 3, 64, 64), 0.5)
    d = Degradation(noise_std=0.05)
    a = degrade_image(x, d, torch.Generator().manual_seed(3))
    b = degrade_image(x, d, torch.Generator().manual_seed(3))
    assert torch.equal(a, b)
    assert float((a - x).std()) == pytest.approx(0.05, rel=0.1)
    assert 0.0 <= float(a.min()) and float(a.max()) <= 1.0


def test_jpeg_roundtrip_loses_detail_at_low_quality():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (32, 32, 3), dtype=np.uint8)
    low, high = jpeg_roundtrip(rgb, 10), jpeg_roundtrip(rgb, 95)
    assert low.shape == rgb.shape and low.dtype == np.uint8
    err = lambda a: float(np.abs(a.astype(float) - rgb).mean())  # noqa: E731
    assert err(low) > err(high)


@pytest.mark.parametrize(
    "kwargs, field",
    [({"gain": 0.0}, "gain"), ({"gamma": -1.0}, "gamma"), ({"blur_sigma": -1.0}, "blur_sigma"),
     ({"motion_px": 4}, "motion_px"), ({"noise_std": -0.1}, "noise_std"), ({"jpeg_quality": 100}, "jpeg_quality"),
     ({"clutter": 1.5}, "clutter")],
)
def test_bad_settings_name_the_field(kwargs, field):
    with pytest.raises(Exception, match=field):
        Degradation(**kwargs)


def _tiny_split(root, n=2):
    scene = root / "test" / "000000"
    (scene / "rgb").mkdir(parents=True)
    (scene / "mask_visib").mkdir()
    for i in range(n):
        Image.fromarray(np.full((24, 32, 3), 100 + 50 * i, np.uint8)).save(scene / "rgb" / f"{i:06d}.png")
        Image.fromarray(np.zeros((24, 32), np.uint8)).save(scene / "mask_visib" / f"{i:06d}_000000.png")
    (scene / "scene_gt.json").write_text(json.dumps({str(i): [] for i in range(n)}))


def test_degrade_split_copies_the_split_and_degrades_only_its_images(tmp_path):
    _tiny_split(tmp_path)
    out = degrade_split(tmp_path, "test", "test_dark", DEGRADATIONS["dark"], progress=False)
    assert out == tmp_path / "test_dark"
    src = np.asarray(Image.open(tmp_path / "test/000000/rgb/000001.png"))
    dst = np.asarray(Image.open(out / "000000/rgb/000001.png"))
    assert dst.shape == src.shape
    assert np.abs(dst.astype(float) - src.astype(float) * 0.33).max() <= 1.0
    assert (out / "000000/scene_gt.json").read_text() == (tmp_path / "test/000000/scene_gt.json").read_text()
    assert (out / "000000/mask_visib/000000_000000.png").is_file()
    assert json.loads((out / "degradation.json").read_text())["gain"] == pytest.approx(0.33)
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())  # no partial copy left behind
    # A finished split is left as it is.
    mtime = (out / "000000/rgb/000001.png").stat().st_mtime_ns
    degrade_split(tmp_path, "test", "test_dark", DEGRADATIONS["dark"], progress=False)
    assert (out / "000000/rgb/000001.png").stat().st_mtime_ns == mtime


def test_degrade_split_errors(tmp_path):
    with pytest.raises(Exception, match="no split folder"):
        degrade_split(tmp_path, "test", "test_x", Degradation(), progress=False)
    _tiny_split(tmp_path)
    with pytest.raises(Exception, match="new folder name"):
        degrade_split(tmp_path, "test", "test", Degradation(), progress=False)
    (tmp_path / "test_y").mkdir()
    with pytest.raises(Exception, match="not a finished degraded split"):
        degrade_split(tmp_path, "test", "test_y", Degradation(), progress=False)


def _edge_share(img: torch.Tensor) -> float:
    from kornia.filters import canny

    return float(canny(img.mean(1, keepdim=True), 0.1, 0.2)[1].mean())


def test_clutter_keeps_the_parts_and_fills_the_rest_with_sharp_edges():
    x = torch.full((2, 3, 96, 128), 0.5)
    fg = torch.zeros(2, 1, 96, 128)
    fg[..., 30:60, 40:90] = 1.0
    y = degrade_image(x, Degradation(clutter=1.0), torch.Generator().manual_seed(1), foreground=fg)
    inside = fg.expand_as(x) > 0.5
    assert torch.equal(y[inside], x[inside])  # the parts' visible pixels are untouched
    assert float((y - x).abs()[~inside].mean()) > 0.05
    assert _edge_share(y) > 0.03 > _edge_share(x)  # a flat image has no edges; the clutter has many
    assert not torch.equal(y[0], y[1])  # each image draws its own clutter
    again = degrade_image(x, Degradation(clutter=1.0), torch.Generator().manual_seed(1), foreground=fg)
    assert torch.equal(y, again)
    half = degrade_image(x, Degradation(clutter=0.5), torch.Generator().manual_seed(1), foreground=fg)
    assert torch.allclose(half, 0.5 * (x + y), atol=1e-6)  # opacity blends the clutter over the render


def test_clutter_needs_the_masks():
    x = torch.full((1, 3, 32, 32), 0.5)
    with pytest.raises(Exception, match="visible masks"):
        degrade_image(x, Degradation(clutter=1.0))
    with pytest.raises(Exception, match="does not match"):
        degrade_image(x, Degradation(clutter=1.0), foreground=torch.zeros(1, 1, 16, 16))


def test_degrade_split_lays_clutter_outside_the_visible_masks(tmp_path):
    _tiny_split(tmp_path)
    mask = np.zeros((24, 32), np.uint8)
    mask[4:12, 6:20] = 255
    Image.fromarray(mask).save(tmp_path / "test/000000/mask_visib/000001_000001.png")
    out = degrade_split(tmp_path, "test", "test_clutter", DEGRADATIONS["clutter"], progress=False)
    src = np.asarray(Image.open(tmp_path / "test/000000/rgb/000001.png")).astype(int)
    dst = np.asarray(Image.open(out / "000000/rgb/000001.png")).astype(int)
    part = mask > 0
    assert np.array_equal(dst[part], src[part])
    assert np.abs(dst[~part] - src[~part]).mean() > 10
    # A split without visible masks is refused by name, and nothing half-written is left.
    (tmp_path / "other" / "000000" / "rgb").mkdir(parents=True)
    Image.fromarray(np.full((24, 32, 3), 90, np.uint8)).save(tmp_path / "other/000000/rgb/000000.png")
    with pytest.raises(Exception, match="no mask_visib folder"):
        degrade_split(tmp_path, "other", "other_clutter", DEGRADATIONS["clutter"], progress=False)
    assert not (tmp_path / "other_clutter").exists() and not (tmp_path / ".other_clutter.partial").exists()


def _script(name):
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(name, Path(__file__).resolve().parents[1] / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_degrade_split_script_writes_a_custom_strength(tmp_path, capsys):
    _tiny_split(tmp_path)
    _script("degrade_split").main([str(tmp_path), "--split", "test", "--as", "blur1", "blur_sigma=1.0", "noise_std=0.01"])
    meta = json.loads((tmp_path / "test_blur1" / "degradation.json").read_text())
    assert meta["blur_sigma"] == 1.0 and meta["noise_std"] == 0.01 and meta["source_split"] == "test"
    with pytest.raises(SystemExit):
        _script("degrade_split").main([str(tmp_path), "--as", "x", "sharpness=2"])
    assert "KEY one of" in capsys.readouterr().err


def _eval_dir(root, name, passes):
    d = root / name
    d.mkdir()
    (d / "table.csv").write_text("object,ADD@0.1d,ADD-S@0.1d,MSSD@0.1d\nmean,10.0,%.1f,20.0\n" % (100.0 * sum(passes) / len(passes)))
    (d / "table_by_size.csv").write_text("object,size_px,ADD-S@0.1d\npulley,>=60,50.0\n")
    rows = ["obj_id,scene_id,im_id,step,found,diameter,add,add_s,mssd,mspd,re_deg,te"]
    rows += [f"1,0,{i},0,1,100.0,50.0,{5.0 if ok else 50.0},1,1,1,1" for i, ok in enumerate(passes)]
    (d / "per_instance.csv").write_text("\n".join(rows) + "\n")
    return d


def test_robustness_table_pairs_runs_instance_by_instance(tmp_path, capsys):
    ref = _eval_dir(tmp_path, "clean", [True, True, False, False])
    run = _eval_dir(tmp_path, "dark", [True, False, True, True])
    _script("robustness_table").main(["--ref", f"clean={ref}", f"dark={run}"])
    out = capsys.readouterr().out.splitlines()
    assert out[-1].startswith("| dark | 10.0 | 75.0 | 20.0 | 50.0 / - / - / - / - | 2 / 1 |")
