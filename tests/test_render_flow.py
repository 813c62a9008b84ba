"""Optical-flow ground truth: warping the source render with the flow lands on the target render."""

from __future__ import annotations

import pytest
import torch
from kornia.core.exceptions import BaseError
from test_render_gl import K, H, W, poses, rot

from kspecpose.render import FlowOutput, Renderer, optical_flow
from kspecpose.render.sample_meshes import pulley_model


@pytest.fixture(scope="module")
def setup():
    model = pulley_model(1300)
    R0, t0 = poses(2)
    R1 = torch.stack([rot([0, 1, 0], 0.15) @ R0[0], rot([1, 0, 1], -0.2) @ R0[1]])
    t1 = t0 + torch.tensor([[3.0, -2.0, 6.0], [-2.0, 1.0, -5.0]], dtype=torch.float64)
    r = Renderer(H, W)
    return r.render([model], [1, 1], R0, t0, K), r.render([model], [1, 1], R1, t1, K), (R0, t0, R1, t1)


def test_flow_warps_source_onto_target(setup):
    src, tgt, (R0, t0, R1, t1) = setup
    out = optical_flow(src.depth, R0, t0, R1, t1, K, depth_tgt=tgt.depth)
    assert isinstance(out, FlowOutput)
    assert out.flow.shape == (2, 2, H, W) and out.valid.shape == (2, 1, H, W) and out.valid.dtype == torch.bool
    v, u = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    for i in range(2):
        valid = out.valid[i, 0]
        assert int(valid.sum()) > 0.5 * int(src.mask[i].sum())
        u2 = (u + out.flow[i, 0]).round().long()[valid]
        v2 = (v + out.flow[i, 1]).round().long()[valid]
        # Valid source pixels land on the target object ...
        assert float(tgt.mask[i, 0, v2, u2].float().mean()) > 0.99
        # ... and forward-splatting the source mask covers the target's visible pixels.
        splat = torch.zeros(1, 1, H, W)
        splat[0, 0, v2, u2] = 1.0
        splat = torch.nn.functional.max_pool2d(splat, 3, 1, 1)[0, 0] > 0  # close magnification gaps
        tmask = tgt.mask[i, 0]
        assert float((splat & tmask).sum() / tmask.sum()) > 0.85
        assert bool((out.flow[i][:, ~valid] == 0).all())


def test_occlusion_validity_and_identity(setup):
    src, tgt, (R0, t0, R1, t1) = setup
    no_occ = optical_flow(src.depth, R0, t0, R1, t1, K)
    occ = optical_flow(src.depth, R0, t0, R1, t1, K, depth_tgt=tgt.depth)
    assert bool((occ.valid <= no_occ.valid).all()) and int(occ.valid.sum()) < int(no_occ.valid.sum())
    same = optical_flow(src.depth, R0, t0, R0, t0, K, depth_tgt=src.depth)
    assert torch.equal(same.valid, src.mask)
    assert float(same.flow.abs().max()) < 1e-3


def test_target_out_of_view_is_invalid(setup):
    src, _, (R0, t0, _, _) = setup
    far = t0 + torch.tensor([[500.0, 0.0, 0.0]], dtype=torch.float64)
    assert int(optical_flow(src.depth, R0, t0, R0, far, K).valid.sum()) == 0
    behind = t0 * torch.tensor([[1.0, 1.0, -1.0]], dtype=torch.float64)
    assert int(optical_flow(src.depth, R0, t0, R0, behind, K).valid.sum()) == 0


def test_bad_input(setup):
    src, _, (R0, t0, R1, t1) = setup
    with pytest.raises(BaseError, match="non-finite"):
        optical_flow(src.depth, R0, t0 * float("nan"), R1, t1, K)
    with pytest.raises(BaseError):
        optical_flow(src.depth[0], R0, t0, R1, t1, K)
    with pytest.raises(BaseError, match="batch"):
        optical_flow(src.depth, R0[:1], t0[:1], R1[:1], t1[:1], K)
