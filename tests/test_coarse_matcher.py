"""TemplateMatcher: a built-in part's templates find its own clean renders; conventions, batches, errors."""

import math

import pytest
import torch
from conftest import random_rotations
from kornia.core.check import BaseError

from kspecpose.coarse import (
    MatchSettings,
    TemplateMatch,
    TemplateMatcher,
    TemplateSettings,
    chamfer_scores,
    ray_rotation,
    symmetric_rotation_error_deg,
    within_one_bin,
)
from kspecpose.coarse.clean_renders import shade_depth
from kspecpose.geometry import ViewpointBins
from kspecpose.objects import builtin
from kspecpose.render import Renderer

SETTINGS = TemplateSettings(16, 12, template_size=64, n_points=48)
MATCH = MatchSettings(match_size=64)
H = W = 128
F = 300.0


def camera(n: int = 1) -> torch.Tensor:
    return torch.tensor([[F, 0.0, 63.5], [0.0, F, 63.5], [0.0, 0.0, 1.0]]).expand(n, 3, 3)


@pytest.fixture(scope="module")
def matcher(tmp_path_factory):
    models = {m.obj_id: m for m in (builtin("housing"), builtin("nut"))}
    return TemplateMatcher(models, SETTINGS, MATCH, cache_dir=tmp_path_factory.mktemp("templates"))


def tight_boxes(mask: torch.Tensor) -> torch.Tensor:
    boxes = []
    for m in mask[:, 0]:
        vv, uu = torch.nonzero(m, as_tuple=True)
        boxes.append([uu.min() - 0.5, vv.min() - 0.5, uu.max() + 0.5, vv.max() + 0.5])
    return torch.tensor(boxes, dtype=torch.float32)


def clean_scene(model, R: torch.Tensor, seed: int = 0, offset_px: float = 12.0):
    """Grey Lambertian renders of ``model`` at rotations ``R``, 55-75 px large, near the image centre."""
    g = torch.Generator().manual_seed(seed)
    n = R.shape[0]
    z = F * model.diameter / torch.empty(n).uniform_(55.0, 75.0, generator=g)
    xy = torch.empty(n, 2).uniform_(-offset_px, offset_px, generator=g) * z[:, None] / F
    t = torch.cat([xy, z[:, None]], 1) - R @ torch.as_tensor(model.center).float()
    out = Renderer(H, W).render([model], [model.obj_id] * n, R, t, camera(n))
    return shade_depth(out.depth, camera(n)), tight_boxes(out.mask), t, out


@pytest.mark.parametrize("name", ["housing", "nut"])
def test_templates_find_their_own_clean_renders(matcher, name):
    model = builtin(name)
    n = 24
    R = random_rotations(n, torch.Generator().manual_seed(1)).float()
    image, box, t, _ = clean_scene(model, R)
    res = matcher.match(image, box, camera(n), model.obj_id, k=5)
    assert res.R.shape == (n, 5, 3, 3) and res.t.shape == (n, 5, 3) and res.scores.shape == (n, 5)
    bins = ViewpointBins(SETTINGS.n_viewpoints, SETTINGS.n_inplane)
    hit = within_one_bin(res.R[:, 0], R, bins, model.symmetries)
    assert float(hit.float().mean()) >= 0.8, f"{name}: top-1 within one bin in {int(hit.sum())}/{n} trials"
    err = symmetric_rotation_error_deg(res.R[:, 0], R, model.symmetries)
    assert float(err.median()) < 30.0  # bins of this grid are ~50 deg (viewpoint) x 30 deg (in-plane)
    depth_err = ((res.t[:, 0, 2] - t[:, 2]) / t[:, 2]).abs()
    assert float(depth_err.median()) < 0.05
    assert bool((res.scores[:, :-1] >= res.scores[:, 1:]).all()), "matches must come best first"
    assert bool(((res.vp >= 0) & (res.vp < 16) & (res.ipr >= 0) & (res.ipr < 12)).all())


def test_rendered_edge_maps_match_too(matcher):
    """match_edges on ideal (rendered) edge maps of the crop finds the pose as well."""
    model = builtin("housing")
    n = 12
    R = random_rotations(n, torch.Generator().manual_seed(2)).float()
    _, box, _, out = clean_scene(model, R, seed=2)
    res = matcher.match_edges(out.edges, box, camera(n), model.obj_id, k=3)
    bins = ViewpointBins(16, 12)
    assert float(within_one_bin(res.R[:, 0], R, bins, model.symmetries).float().mean()) >= 0.8


def test_ray_correction_for_off_axis_objects(matcher):
    """An object off the optical axis is seen along its ray: the template rotation is tilted by that ray."""
    model = builtin("housing")
    tpl = matcher.templates(model.obj_id)
    side_views = torch.nonzero(tpl.R[:, 2, 2].abs() < 0.5).flatten()  # unambiguous, away from the turning axis
    R_allo = tpl.R[side_views[[0, len(side_views) // 2, -1]]]
    direction = torch.tensor([[0.25, -0.2, 1.0]]).expand(3, 3)
    R = ray_rotation(direction) @ R_allo
    centre = torch.nn.functional.normalize(direction, dim=1) * (F / 2 * model.diameter / 30.0)
    t = centre - R @ torch.as_tensor(model.center).float()
    K = torch.tensor([[F / 2, 0.0, 63.5], [0.0, F / 2, 63.5], [0.0, 0.0, 1.0]]).expand(3, 3, 3)  # wide angle
    out = Renderer(H, W).render([model], [model.obj_id] * 3, R, t, K)
    image, box = shade_depth(out.depth, K), tight_boxes(out.mask)
    # Exact boxes: the ray correction alone, no placement search.
    fixed = matcher.match(image, box, K, model.obj_id, k=1, search=False)
    plain = TemplateMatcher(matcher.models, SETTINGS, MatchSettings(match_size=64, ray_correction=False), cache_dir=matcher.cache_dir)
    raw = plain.match(image, box, K, model.obj_id, k=1, search=False)
    err_fixed = symmetric_rotation_error_deg(fixed.R[:, 0], R, model.symmetries)
    err_raw = symmetric_rotation_error_deg(raw.R[:, 0], R, model.symmetries)
    ray_angle = math.degrees(math.acos(1.0 / math.sqrt(1 + 0.25**2 + 0.2**2)))
    assert float(err_fixed.max()) < 8.0, err_fixed
    assert float(err_raw.min()) > ray_angle - 8.0, err_raw
    # Translation: the model centre lands on the rendered one.
    c_est = fixed.t[:, 0] + (fixed.R[:, 0] @ torch.as_tensor(model.center).float())
    assert float(((c_est - centre).norm(dim=1) / centre.norm(dim=1)).max()) < 0.05


def test_model_with_an_offset_origin(tmp_path):
    """t is the model origin's translation: a part whose origin lies outside it still lands right."""
    from kspecpose.objects import ObjectModel

    mesh = builtin("housing").mesh.copy().apply_translation([40.0, -25.0, 10.0])
    model = ObjectModel.from_trimesh(mesh, obj_id=9, symmetries=builtin("housing").symmetries)
    matcher = TemplateMatcher([model], SETTINGS, MATCH, cache_dir=tmp_path)
    R = random_rotations(6, torch.Generator().manual_seed(6)).float()
    image, box, t, _ = clean_scene(model, R, seed=6)
    res = matcher.match(image, box, camera(6), 9, k=1)
    centre = torch.as_tensor(model.center).float()
    c_est = res.t[:, 0] + res.R[:, 0] @ centre
    c_gt = t + R @ centre
    assert float(((c_est - c_gt).norm(dim=1) / c_gt[:, 2]).median()) < 0.05


def test_batch_of_mixed_objects_equals_single_calls(matcher):
    housing, nut = builtin("housing"), builtin("nut")
    R = random_rotations(2, torch.Generator().manual_seed(3)).float()
    img_h, box_h, _, _ = clean_scene(housing, R[:1], seed=3)
    img_n, box_n, _, _ = clean_scene(nut, R[1:], seed=4)
    image, box = torch.cat([img_h, img_n]), torch.cat([box_h, box_n])
    ids = torch.tensor([housing.obj_id, nut.obj_id])
    both = matcher.match(image, box, camera(2), ids, k=4)
    assert both.obj_id.tolist() == ids.tolist()
    for i in range(2):
        one = matcher.match(image[i], box[i], camera(1)[0], int(ids[i]), k=4)
        assert one.R.shape == (4, 3, 3) and one.scores.shape == (4,) and one.vp.shape == (4,)
        assert torch.equal(one.template, both.template[i])
        assert torch.allclose(one.scores, both.scores[i], atol=1e-6)
        assert torch.allclose(one.t, both[i].t, atol=1e-3)
    assert isinstance(both[0], TemplateMatch) and len(both) == 2


def test_gathers_in_chunks_give_the_same_result(matcher, monkeypatch):
    import numpy as np

    import kspecpose.coarse.matcher as mm

    nut = builtin("nut")
    R = random_rotations(5, torch.Generator().manual_seed(5)).float()
    image, box, _, _ = clean_scene(nut, R, seed=5)
    whole = matcher.match(image, box, camera(5), np.int64(nut.obj_id), k=3)
    monkeypatch.setattr(mm, "_POINTS_PER_GATHER", 1)  # one crop per gather
    chunked = matcher.match(image, box, camera(5), nut.obj_id, k=3)
    assert torch.equal(whole.template, chunked.template) and torch.allclose(whole.t, chunked.t)


def test_k_is_capped_by_the_number_of_templates(matcher):
    nut = builtin("nut")
    image, box, _, _ = clean_scene(nut, torch.eye(3)[None])
    res = matcher.match(image, box, camera(1), nut.obj_id, k=10_000)
    assert res.scores.shape[1] == matcher.templates(nut.obj_id).num_templates


def test_chamfer_prefers_the_true_template(matcher):
    """Placing template j's own points as edges gives j a perfect score."""
    tpl = matcher.templates(builtin("housing").obj_id)
    j = 17
    S = 64
    box = torch.tensor([[8.0, 8.0, 56.0, 56.0]])
    wh = tpl.box_wh[j] * 48.0
    box = torch.cat([32.0 - wh / 2, 32.0 + wh / 2])[None]
    edges = torch.zeros(1, 1, S, S)
    theta = torch.zeros(1, 1, S, S)
    uv = (32.0 + 48.0 * tpl.points[j]).round().long()
    edges[0, 0, uv[:, 1], uv[:, 0]] = 1.0
    theta[0, 0, uv[:, 1], uv[:, 0]] = tpl.normals[j]
    from kspecpose.coarse import oriented_distance_maps

    scores, scale = chamfer_scores(oriented_distance_maps(edges, theta, 8), box, tpl)
    assert int(scores.argmax()) == j or float(scores[0, j]) >= float(scores.max()) - 1e-6
    assert float(scores[0, j]) > 0.99 and abs(float(scale[0, j]) - 48.0) < 1e-3


def test_placement_search_recovers_boxes_off_centre_and_size(matcher):
    """A detector's box (off by 8 % of its side, 10 % too large): the search over placements puts the template back."""
    from kspecpose.geometry import project_points

    housing = builtin("housing")
    n = 12
    R = random_rotations(n, torch.Generator().manual_seed(3)).float()
    image, box, t, _ = clean_scene(housing, R, seed=3)
    side = (box[:, 2:] - box[:, :2]).amax(1, keepdim=True)
    c = 0.5 * (box[:, :2] + box[:, 2:]) + 0.08 * side * torch.tensor([1.0, -1.0])
    half = 0.55 * (box[:, 2:] - box[:, :2])
    bad = torch.cat([c - half, c + half], 1)
    searching = TemplateMatcher(matcher.models, SETTINGS, MatchSettings(match_size=64, search_shift=0.08, search_scale=0.1),
                                cache_dir=matcher.cache_dir)
    centre = t + R @ torch.as_tensor(housing.center).float()

    def errors(search):
        res = searching.match(image, bad, camera(n), housing.obj_id, k=1, search=search)
        c_est = res.t[:, 0] + res.R[:, 0] @ torch.as_tensor(housing.center).float()
        px = (project_points(c_est[:, None], camera(n)) - project_points(centre[:, None], camera(n))).norm(dim=-1)[:, 0]
        return float(px.median()), float(((c_est[:, 2] - centre[:, 2]) / centre[:, 2]).abs().median())

    px0, dz0 = errors(False)
    px1, dz1 = errors(True)
    # Measured: the centre 6.1 -> 1.2 px, the depth 6.2 -> 3.9 % (the grid's scale steps are 10 %).
    assert px1 < 0.4 * px0 and dz1 < 0.75 * dz0, (px0, px1, dz0, dz1)
    assert dz1 < 0.05
    # search=False is the box as given: the same as a matcher with no placements at all.
    none = TemplateMatcher(matcher.models, SETTINGS, MatchSettings(match_size=64, search_shift=0.0, search_scale=0.0),
                           cache_dir=matcher.cache_dir).match(image, box, camera(n), housing.obj_id, k=3)
    exact = searching.match(image, box, camera(n), housing.obj_id, k=3, search=False)
    assert torch.equal(none.template, exact.template) and torch.allclose(none.t, exact.t)


def test_input_errors(matcher):
    image = torch.zeros(1, 3, 32, 32)
    box = torch.tensor([[4.0, 4.0, 20.0, 20.0]])
    K = camera(1)
    with pytest.raises(BaseError, match="obj_id 99"):
        matcher.match(image, box, K, 99)
    with pytest.raises(BaseError, match="k must be"):
        matcher.match(image, box, K, 2, k=0)
    with pytest.raises(BaseError, match="boxes"):
        matcher.match(torch.zeros(2, 3, 32, 32), box, K, 2)
    with pytest.raises(BaseError, match="x2 > x1"):
        matcher.match(image, torch.tensor([[20.0, 4.0, 4.0, 20.0]]), K, 2)
    with pytest.raises(BaseError, match="obj_id: expected"):
        matcher.match(image, box, K, [2, 3])
    with pytest.raises(BaseError, match="models"):
        TemplateMatcher("housing")
    with pytest.raises(BaseError, match="match_size"):
        MatchSettings(match_size=4)
    with pytest.raises(BaseError, match="search_shift"):
        MatchSettings(search_shift=0.7)


def test_settings_from_config_dicts(tmp_path):
    m = TemplateMatcher(builtin("nut"), {"n_viewpoints": 4, "n_inplane": 4, "template_size": 32}, {"match_size": 32}, cache_dir=tmp_path)
    assert m.settings == TemplateSettings(4, 4, template_size=32) and m.match_settings == MatchSettings(match_size=32)
    with pytest.raises(BaseError, match="MatchSettings: unknown"):
        TemplateMatcher(builtin("nut"), None, {"match_sise": 32})
