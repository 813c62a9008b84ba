"""Lens distortion (kspecpose.geometry.distortion): smoke, exceptions, gradcheck, conventions."""

import numpy as np
import pytest
import torch
from kornia.core.exceptions import BaseError
from kornia.geometry.calibration import distort_points

from kspecpose.geometry.distortion import check_distortion, distort_image, undistort_boxes, undistort_image

K = torch.tensor([[[120.0, 0.0, 47.5], [0.0, 120.0, 35.5], [0.0, 0.0, 1.0]]])
BARREL = torch.tensor([[-0.3, 0.1, 0.001, -0.002, 0.0]])  # a wide webcam's: 2-4 px at this image's corners


def _smooth(H=72, W=96):
    v, u = torch.meshgrid(torch.arange(float(H)), torch.arange(float(W)), indexing="ij")
    return (0.5 + 0.4 * torch.sin(u / 5.0) * torch.cos(v / 6.0)).expand(1, 3, H, W).contiguous()


def test_no_distortion_is_the_identity():
    img = _smooth()
    for n in (4, 5, 8, 12, 14):
        d = torch.zeros(1, n)
        assert torch.allclose(undistort_image(img, K, d), img, atol=1e-5)
        assert torch.allclose(distort_image(img, K, d), img, atol=1e-5)


def test_round_trip_and_the_distortion_moves_pixels():
    img = _smooth()
    bent = distort_image(img, K, BARREL)
    back = undistort_image(bent, K, BARREL)
    inner = (..., slice(6, -6), slice(6, -6))
    moved = (bent - img)[inner].abs().mean()
    assert moved > 0.02
    assert (back - img)[inner].abs().mean() < moved / 5


def test_convention_a_dot_goes_back_where_K_projects_it():
    # An ideal point at (88, 64), near a corner: the distorted camera sees it at distort_points' position; undistorting
    # that photo puts it back at the pinhole's pixel.
    ideal = torch.tensor([[[88.0, 64.0]]])
    seen = distort_points(ideal, K, BARREL)[0, 0]
    assert (seen - ideal[0, 0]).norm() > 2.0  # the lens moves it by pixels
    photo = torch.zeros(1, 1, 72, 96)
    u, v = (int(round(float(c))) for c in seen)
    photo[..., v - 1 : v + 2, u - 1 : u + 2] = 1.0
    out = undistort_image(photo, K, BARREL)[0, 0]
    vv, uu = torch.meshgrid(torch.arange(72.0), torch.arange(96.0), indexing="ij")
    centre = torch.stack([(out * uu).sum(), (out * vv).sum()]) / out.sum()
    shift = seen - torch.tensor([float(u), float(v)])  # the dot was drawn at the nearest pixel
    assert torch.allclose(centre, ideal[0, 0] - shift, atol=0.5)


def test_matches_opencv():
    cv2 = pytest.importorskip("cv2")
    img = (_smooth()[0].permute(1, 2, 0).numpy() * 255).astype(np.uint8)
    ref = cv2.undistort(img, K[0].double().numpy(), BARREL[0].double().numpy()).astype(np.float32) / 255
    ours = undistort_image(torch.from_numpy(img).permute(2, 0, 1)[None].float() / 255, K, BARREL)[0].permute(1, 2, 0).numpy()
    assert np.abs(ours - ref)[4:-4, 4:-4].mean() < 2.0 / 255


def test_undistort_boxes_give_the_undistorted_parts_box():
    # A disc near a corner seen through the lens: its box in the photo, undistorted, is the box of the disc.
    v, u = torch.meshgrid(torch.arange(72.0), torch.arange(96.0), indexing="ij")
    disc = (((u - 78.0) ** 2 + (v - 56.0) ** 2) < 11.0**2).float()[None, None]
    ys, xs = torch.nonzero(disc[0, 0] > 0.5, as_tuple=True)
    truth = torch.tensor([[xs.min() - 0.5, ys.min() - 0.5, xs.max() + 0.5, ys.max() + 0.5]])
    seen = distort_image(disc, K, BARREL, mode="nearest")
    ys, xs = torch.nonzero(seen[0, 0] > 0.5, as_tuple=True)
    box = torch.tensor([[xs.min() - 0.5, ys.min() - 0.5, xs.max() + 0.5, ys.max() + 0.5]])
    assert (box - truth).abs().max() >= 1.5  # the lens had moved it
    assert torch.allclose(undistort_boxes(box, K, BARREL), truth, atol=1.0)


def test_gradcheck():
    img = torch.rand(1, 1, 6, 7, dtype=torch.float64, requires_grad=True)
    Kd = torch.tensor([[[8.0, 0.0, 3.0], [0.0, 8.0, 2.5], [0.0, 0.0, 1.0]]], dtype=torch.float64)
    d = torch.tensor([[-0.1, 0.02, 0.0, 0.0]], dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda x: undistort_image(x, Kd, d), (img,))


@pytest.mark.parametrize("dist, match", [
    (torch.zeros(1, 3), "coefficients"),
    (torch.tensor([[0.1, float("nan"), 0.0, 0.0]]), "finite"),
    (torch.zeros(2, 4), "2 coefficient sets for 1"),
])
def test_bad_coefficients_are_refused_by_name(dist, match):
    with pytest.raises(BaseError, match=match):
        undistort_image(_smooth(), K, dist)


def test_bad_images_are_refused():
    with pytest.raises(BaseError, match="float"):
        undistort_image(torch.zeros(1, 3, 8, 8, dtype=torch.uint8), K, torch.zeros(1, 4))
    with pytest.raises(BaseError, match="mode"):
        distort_image(_smooth(), K, torch.zeros(1, 4), mode="cubic")
    with pytest.raises(BaseError):
        check_distortion(torch.zeros(4))  # unbatched


def test_distortion_accuracy_script_scores_the_four_ways(tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path

    from kspecpose.data.generate import generate_dataset

    generate_dataset(tmp_path / "d", ["nut"], num_scenes=1, images_per_scene=1, params={"width": 96, "height": 72, "num_objects": [2, 2]}, progress=False)
    script = Path(__file__).resolve().parents[1] / "scripts" / "distortion_accuracy.py"
    out = tmp_path / "pair.png"
    run = subprocess.run([sys.executable, str(script), str(tmp_path / "d"), "--split", "train", "--max-images", "1", "--min-visib", "0",
                          "--working-range", "none", "--dist=-0.3,0.1,0,0", "--overlay", str(out)], capture_output=True, text=True,
                         timeout=600, env={**os.environ, "KSPECPOSE_CACHE_DIR": str(tmp_path / "cache")})
    assert run.returncode == 0, run.stderr[-2000:]
    for mode in ("| clean |", "| round trip |", "| distorted |", "| dist given |"):
        assert mode in run.stdout
    assert out.is_file()
