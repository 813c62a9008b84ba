"""kspecpose.edges.maps: the blur behind edge_orientation against kornia's, and orientation conventions."""

from __future__ import annotations

import math

import pytest
import torch
from kornia.filters import gaussian_blur2d

from kspecpose.edges import edge_orientation
from kspecpose.edges.maps import _BANDED_MAX_SIDE, _gaussian_blur, _kernel


@pytest.mark.parametrize("shape", [(3, 1, 37, 53), (2, 3, 40, 40), (1, 2, 1, 5), (1, 1, 7, 3)])
@pytest.mark.parametrize("sigma", [1.0, 1.5])
def test_banded_blur_is_kornias_replicate_gaussian(shape, sigma):
    x = torch.rand(*shape, generator=torch.Generator().manual_seed(0))
    k = _kernel(sigma)
    torch.testing.assert_close(_gaussian_blur(x, sigma), gaussian_blur2d(x, (k, k), (sigma, sigma), border_type="replicate"),
                               atol=1e-6, rtol=1e-5)


def test_large_images_fall_back_to_kornia():
    x = torch.rand(1, 1, 8, _BANDED_MAX_SIDE + 1)
    torch.testing.assert_close(_gaussian_blur(x, 1.0), gaussian_blur2d(x, (7, 7), (1.0, 1.0), border_type="replicate"))


def test_banded_blur_gradcheck():
    x = torch.rand(1, 2, 9, 11, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda v: _gaussian_blur(v, 1.5), (x,))


def test_orientation_of_a_diagonal_line():
    e = torch.zeros(1, 1, 21, 21)
    idx = torch.arange(21)
    e[0, 0, idx, idx] = 1.0  # the line v = u: its normal is at -45 deg, i.e. 135 deg modulo 180
    theta = edge_orientation(e)[0, 0, 10, 10]
    assert math.cos(2 * (float(theta) - 0.75 * math.pi)) == pytest.approx(1.0, abs=1e-3)


@pytest.mark.parametrize("radius", [0, 1, 2, 5])
@pytest.mark.parametrize("shape", [(2, 1, 17, 23), (1, 3, 4, 9)])
def test_binary_dilation_is_max_pooling(radius, shape):
    import torch.nn.functional as F

    from kspecpose.edges import binary_dilation

    m = torch.rand(shape, generator=torch.Generator().manual_seed(radius)) > 0.93
    want = F.max_pool2d(m.float(), 2 * radius + 1, 1, radius) > 0.5
    assert torch.equal(binary_dilation(m, radius), want)
    # The in-image neighbours only: the pixels past the border count as False.
    assert not bool(binary_dilation(torch.zeros(1, 1, 3, 3, dtype=torch.bool), 2).any())


def test_binary_dilation_refuses_a_float_mask():
    from kspecpose.edges import binary_dilation

    with pytest.raises(Exception, match="bool"):
        binary_dilation(torch.zeros(1, 1, 4, 4), 1)


@pytest.mark.parametrize("n", [1, 4, 8])
def test_sparse_orientation_channels_equal_the_dense_comparison(n):
    from kspecpose.edges.maps import _orientation_channels

    g = torch.Generator().manual_seed(n)
    on = torch.rand(2, 1, 31, 29, generator=g) > 0.8
    theta = torch.rand(2, 1, 31, 29, generator=g) * math.pi
    theta[0, 0, 0, :8] = torch.arange(8) * math.pi / 8  # exactly on channel centres and borders
    step = math.pi / n
    centres = torch.arange(n, dtype=theta.dtype) * step
    diff = torch.remainder(theta - centres.view(1, n, 1, 1) + 0.5 * math.pi, math.pi) - 0.5 * math.pi
    dense = on & (diff.abs() <= step * (1.0 + 1e-4)) if n > 1 else on
    assert torch.equal(_orientation_channels(on, theta, n), dense)


@pytest.mark.parametrize("rho", [1.5, 1.0, 0.0])
@pytest.mark.parametrize("shape", [(3, 1, 37, 53), (1, 1, 12, 9)])
def test_orientation_at_chosen_pixels_is_the_dense_one_there(rho, shape):
    # Lines of random direction (and a few isolated pixels), up to the map's borders, where the replicate padding counts.
    g = torch.Generator().manual_seed(int(10 * rho) + shape[-1])
    e = (torch.rand(shape, generator=g) > 0.97).float()
    for b in range(shape[0]):
        a = torch.rand(4, generator=g) * torch.tensor([shape[-2], shape[-1], shape[-2], shape[-1]])
        s = torch.linspace(0, 1, 200)
        v = (a[0] + (a[2] - a[0]) * s).long().clamp(0, shape[-2] - 1)
        u = (a[1] + (a[3] - a[1]) * s).long().clamp(0, shape[-1] - 1)
        e[b, 0, v, u] = 1.0
    where = e > 0.5
    dense = edge_orientation(e, rho=rho)
    at = edge_orientation(e, rho=rho, where=where)
    # Angles modulo pi: compare the doubled angles, away from isotropic points (crossings), where any angle is right.
    from kspecpose.edges.maps import _gaussian_blur, _sobel

    gu, gv = _sobel(_gaussian_blur(e, 1.0))
    J = torch.cat([gu * gu, gu * gv, gv * gv], 1)
    J = _gaussian_blur(J, rho) if rho > 0 else J
    trace = J[:, 0:1] + J[:, 2:3]  # (and no gradient at all: on a line's ridge when rho is 0)
    coherent = (((J[:, 0:1] - J[:, 2:3]) ** 2 + 4 * J[:, 1:2] ** 2).sqrt() > 1e-3 * trace) & (trace > 1e-4)
    sel = where & coherent
    torch.testing.assert_close(torch.cos(2 * at[sel]), torch.cos(2 * dense[sel]), atol=1e-4, rtol=0)
    torch.testing.assert_close(torch.sin(2 * at[sel]), torch.sin(2 * dense[sel]), atol=1e-4, rtol=0)
    assert not bool(at[~where].any())


def test_the_shifted_sobel_is_kornias():
    from kornia.filters import spatial_gradient

    from kspecpose.edges.maps import _sobel

    x = torch.rand(2, 1, 13, 17, generator=torch.Generator().manual_seed(3))
    gu, gv = _sobel(x)
    k = spatial_gradient(x, mode="sobel", order=1)
    torch.testing.assert_close(gu, k[:, :, 0], atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(gv, k[:, :, 1], atol=1e-6, rtol=1e-5)


def test_orientation_where_must_be_a_bool_map_of_the_same_shape():
    e = torch.zeros(1, 1, 8, 8)
    with pytest.raises(Exception, match="where"):
        edge_orientation(e, where=torch.zeros(1, 1, 8, 8))
    with pytest.raises(Exception, match="where"):
        edge_orientation(e, where=torch.zeros(1, 1, 4, 8, dtype=torch.bool))
    assert not bool(edge_orientation(e, where=torch.zeros(1, 1, 8, 8, dtype=torch.bool)).any())
