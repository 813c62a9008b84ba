"""EdgeAlign's descent chains its gradient by hand: every link against autograd, in float64."""

from __future__ import annotations

import math

import pytest
import torch

from kspecpose.edges import sample_binned, sample_binned_grad
from kspecpose.geometry.pose_update import _project_centre
from kspecpose.objects import builtin
from kspecpose.refine import EdgeAlignRefiner
from kspecpose.refine.edge_align import _adam_update, _delta_pose, _left_jacobian_t, _rotation_from_axis_angle

D = torch.float64


def problem(B=3, M=60, C=4, S=64, seed=0):
    """Random distance maps, model points, weights and bins; poses in front of a 64-px crop; box terms."""
    g = torch.Generator().manual_seed(seed)
    dist = torch.rand(B, C, S, S, generator=g, dtype=D) * 10
    pts = torch.randn(B, 3, M, generator=g, dtype=D) * 10
    w = torch.rand(B, M, generator=g, dtype=D)
    w[:, -4:] = 0  # the box extremes carry no chamfer weight
    w = w / w.sum(1, keepdim=True)
    bins = torch.randint(0, C, (B, M), generator=g)
    R = _rotation_from_axis_angle(torch.randn(B, 3, generator=g, dtype=D))
    t = torch.tensor([[2.0, -3.0, 300.0]], dtype=D).expand(B, 3).clone()
    K = torch.tensor([[300.0, 0.5, 32.0], [0.0, 310.0, 31.0], [0.0, 0.0, 1.0]], dtype=D).expand(B, 3, 3).contiguous()
    sign = torch.tensor([1.0, 1.0, -1.0, -1.0], dtype=D).expand(B, 4) * 0.3
    offset = torch.tensor([[-20.0, -20.0, 40.0, 40.0]], dtype=D).expand(B, 4) * 0.3
    return dist, pts, w, bins, R, t, K, (sign, offset)


def test_binned_lookup_derivatives_are_autograds():
    g = torch.Generator().manual_seed(2)
    d = torch.rand(2, 3, 9, 11, generator=g, dtype=D)
    uv = torch.rand(2, 40, 2, generator=g, dtype=D) * torch.tensor([13.0, 11.0], dtype=D) - 1.0  # some off the maps
    bins = torch.randint(0, 3, (2, 40), generator=g)
    x = uv.clone().requires_grad_(True)
    val = sample_binned(d, x, bins, -1.0)
    (g_uv,) = torch.autograd.grad(val.sum(), x)
    v2, du, dv = sample_binned_grad(d, uv, bins, -1.0)
    torch.testing.assert_close(v2, val.detach())
    torch.testing.assert_close(torch.stack([du, dv], -1), g_uv)
    assert bool((du[(uv[..., 0] < -0.5) | (uv[..., 0] > 10.5)] == 0).all())


@pytest.mark.parametrize("with_box", [False, True])
def test_cost_gradient_is_autograds(with_box):
    dist, pts, w, bins, R, t, K, terms = problem()
    terms = terms if with_box else None
    Rg, tg = R.clone().requires_grad_(True), t.clone().requires_grad_(True)
    cost = EdgeAlignRefiner._cost(dist, pts, w, bins, Rg, tg, K, 8.0, terms).sum()
    g_R, g_t = torch.autograd.grad(cost, [Rg, tg])
    h_R, h_t = EdgeAlignRefiner._cost_grad(dist, pts, w, bins, R, t, K, 8.0, terms)
    torch.testing.assert_close(h_R, g_R, atol=1e-10, rtol=1e-8)
    torch.testing.assert_close(h_t, g_t, atol=1e-10, rtol=1e-8)


@pytest.mark.parametrize("size", [0.0, 1e-3, 0.04, 0.3, 2.5])
def test_left_jacobian_chains_the_rotation_vector(size):
    """Of L(r) = sum(G * Exp(r)): dL/dr = J_l(r)^T vee(skew(G Exp(r)^T)), the chain the descent uses."""
    g = torch.Generator().manual_seed(3)
    r = torch.randn(4, 3, generator=g, dtype=D)
    r = r / r.norm(dim=1, keepdim=True) * size
    G = torch.randn(4, 3, 3, generator=g, dtype=D)
    x = r.clone().requires_grad_(True)
    (want,) = torch.autograd.grad((G * _rotation_from_axis_angle(x)).sum(), x)
    N = G @ _rotation_from_axis_angle(r).transpose(1, 2)
    q = torch.stack([N[:, 2, 1] - N[:, 1, 2], N[:, 0, 2] - N[:, 2, 0], N[:, 1, 0] - N[:, 0, 1]], 1)
    torch.testing.assert_close(_left_jacobian_t(r, q), want, atol=1e-9, rtol=1e-7)


def autograd_descent(ea, dist, pts, w, bins, R0, t0, K, axes, cap, S, box_terms):
    # The descent as autograd would run it: the same pose update, Adam and schedule, autograd's gradient of _cost.
    B = R0.shape[0]
    rot = torch.zeros(B, 3, dtype=D, requires_grad=True)
    xy = torch.zeros(B, 2, dtype=D, requires_grad=True)
    logz = torch.zeros(B, dtype=D, requires_grad=True)
    groups = [(rot, ea.lr_rot), (xy, ea.lr_xy), (logz, ea.lr_z)]
    moments = [(torch.zeros_like(p), torch.zeros_like(p)) for p, _ in groups]
    fixed = (R0, t0[:, 2], _project_centre(t0, K), torch.linalg.inv(K), torch.einsum("bij,bj->bi", R0, axes), S)
    for i in range(ea.n_steps):
        scale = 0.5 * (1.0 + math.cos(math.pi * i / max(1, ea.n_steps)))
        _, R, _, _, t = _delta_pose(rot, xy, logz, *fixed)
        grads = torch.autograd.grad(ea._cost(dist, pts, w, bins, R, t, K, cap, box_terms).sum(), [p for p, _ in groups])
        with torch.no_grad():
            for (p, lr), (m, v), gr in zip(groups, moments, grads):
                _adam_update(p, gr, m, v, lr * scale, i + 1)
    with torch.no_grad():
        _, R, _, _, t = _delta_pose(rot, xy, logz, *fixed)
    return R, t


@pytest.mark.parametrize("with_axis", [False, True])
def test_descent_equals_the_autograd_descent(with_axis):
    """20 steps on a random problem: the hand-chained descent lands where autograd's does (float64), with the
    rotation about a symmetry axis frozen alike."""
    dist, pts, w, bins, R, t, K, terms = problem(seed=5)
    ea = EdgeAlignRefiner({1: builtin("pulley")}, n_steps=20)
    axes = torch.zeros(len(R), 3, dtype=D)
    if with_axis:
        axes[:, 2] = 1.0
    R1, t1 = ea._descend(dist, pts, w, bins, R, t, K, axes, 8.0, 64.0, terms)
    R2, t2 = autograd_descent(ea, dist, pts, w, bins, R, t, K, axes, 8.0, 64.0, terms)
    assert float((t1 - t).abs().max()) > 0.1  # it moved
    torch.testing.assert_close(R1, R2, atol=1e-7, rtol=0)
    torch.testing.assert_close(t1, t2, atol=1e-5, rtol=0)
