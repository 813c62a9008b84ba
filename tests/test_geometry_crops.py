import pytest
import torch

from kspecpose.geometry import (
    bop_bbox_to_box,
    box_to_bop_bbox,
    crop_and_resize,
    crop_box_from_pose,
    crop_intrinsics,
    project_points,
    square_box,
    translation_from_box,
)

K = torch.tensor([[[615.0, 0.0, 320.0], [0.0, 615.0, 240.0], [0.0, 0.0, 1.0]]])


def test_crop_intrinsics_consistent_with_pixels():
    # A point projected with K and with K_crop lands on the same image content.
    img = torch.zeros(1, 1, 480, 640)
    pt = torch.tensor([[[12.0, -7.0, 400.0]]])
    uv = project_points(pt, K)[0, 0]
    u, v = int(round(uv[0].item())), int(round(uv[1].item()))
    img[0, 0, v, u] = 1.0
    box = torch.tensor([[u - 40.3, v - 40.3, u + 39.7, v + 39.7]])
    crop = crop_and_resize(img, box, 80, mode="nearest")
    uvc = project_points(pt, crop_intrinsics(K, box, 80))[0, 0]
    peak = torch.nonzero(crop[0, 0] > 0.5)
    assert len(peak) == 1
    assert abs(peak[0, 1].item() - uvc[0].item()) <= 0.5 + 1e-4 and abs(peak[0, 0].item() - uvc[1].item()) <= 0.5 + 1e-4


def test_identity_crop_and_downscale():
    img = torch.arange(16.0).reshape(1, 1, 4, 4)
    full = torch.tensor([[-0.5, -0.5, 3.5, 3.5]])
    assert torch.allclose(crop_and_resize(img, full, 4), img, atol=1e-4)
    half = crop_and_resize(img, full, 2)
    assert torch.allclose(half, torch.tensor([[[[2.5, 4.5], [10.5, 12.5]]]]), atol=1e-4)
    Kc = crop_intrinsics(torch.eye(3)[None], full, 2)
    # Source pixel centre (0.5, 0.5) is the centre of output pixel (0, 0).
    assert torch.allclose(Kc @ torch.tensor([0.5, 0.5, 1.0]), torch.tensor([[0.0, 0.0, 1.0]]))


def test_box_from_pose_and_translation_from_box_are_inverse():
    t = torch.tensor([[30.0, -20.0, 450.0], [0.0, 0.0, 300.0]])
    Kb = K.expand(2, 3, 3)
    box = crop_box_from_pose(t, Kb, torch.tensor([32.0, 54.0]), pad=1.0)
    t2 = translation_from_box(box, torch.zeros(2, 2), Kb, torch.tensor([32.0, 54.0]))
    assert torch.allclose(t2, t, rtol=1e-5)
    # A non-zero offset moves the centre by offset * side pixels.
    off = torch.tensor([[0.1, -0.05], [0.0, 0.2]])
    t3 = translation_from_box(box, off, Kb, torch.tensor([32.0, 54.0]))
    uv = project_points(t3[:, None], Kb)[:, 0]
    side = box[:, 2] - box[:, 0]
    centre = 0.5 * (box[:, :2] + box[:, 2:])
    assert torch.allclose(uv, centre + off * side[:, None], atol=1e-3)


def test_box_conversions():
    b = torch.tensor([[10.0, 20.0, 30.0, 40.0]])
    assert torch.allclose(bop_bbox_to_box(b), torch.tensor([[9.5, 19.5, 40.5, 60.5]]))
    assert torch.allclose(box_to_bop_bbox(bop_bbox_to_box(b)), b)
    sq = square_box(torch.tensor([[0.0, 0.0, 10.0, 20.0]]), pad=1.0)
    assert torch.allclose(sq[:, 2] - sq[:, 0], sq[:, 3] - sq[:, 1])


def test_crop_errors():
    with pytest.raises(Exception, match="x2 > x1"):
        crop_and_resize(torch.zeros(1, 3, 8, 8), torch.tensor([[5.0, 0.0, 2.0, 4.0]]), 4)
    with pytest.raises(Exception, match="2 boxes|images but"):
        crop_and_resize(torch.zeros(1, 3, 8, 8), torch.tensor([[0.0, 0.0, 2.0, 4.0]] * 2), 4)
    with pytest.raises(Exception, match="in front of the camera"):
        crop_box_from_pose(torch.tensor([[0.0, 0.0, -5.0]]), K, 10.0)


def test_crop_gradcheck():
    img = torch.rand(1, 2, 6, 6, dtype=torch.float64, requires_grad=True)
    box = torch.tensor([[0.3, 0.2, 4.1, 4.6]], dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda x: crop_and_resize(x, box, 3), (img,))


def test_projected_box_hugs_the_rendered_silhouette():
    # Convention: the box of the projected vertices is the box of the rendered mask's pixels, within a pixel.
    from kornia.geometry.conversions import axis_angle_to_rotation_matrix

    from kspecpose.geometry import projected_box
    from kspecpose.render import Renderer
    from kspecpose.render.sample_meshes import pulley_model

    m = pulley_model(400)
    R = axis_angle_to_rotation_matrix(torch.tensor([[0.6, -0.3, 0.2], [-1.2, 0.4, 0.9]]))
    t = torch.tensor([[8.0, -5.0, 260.0], [-15.0, 10.0, 320.0]])
    Kb = torch.tensor([[150.0, 0.0, 63.5], [0.0, 150.0, 47.5], [0.0, 0.0, 1.0]]).expand(2, 3, 3)
    mask = Renderer(96, 128, backend="torch").render([m], [m.obj_id, m.obj_id], R, t, Kb).mask[:, 0]
    box = projected_box(torch.as_tensor(m.vertices, dtype=torch.float32), R, t, Kb)
    for i in range(2):
        ys, xs = mask[i].nonzero(as_tuple=True)
        ref = torch.tensor([xs.min() - 0.5, ys.min() - 0.5, xs.max() + 0.5, ys.max() + 0.5], dtype=torch.float32)
        assert torch.allclose(box[i], ref, atol=1.0), (box[i], ref)


def test_projected_box_rejects_points_behind_the_camera():
    from kspecpose.geometry import projected_box

    with pytest.raises(Exception, match="in front of the camera"):
        projected_box(torch.tensor([[0.0, 0.0, 0.0]]), torch.eye(3)[None], torch.tensor([[0.0, 0.0, -5.0]]), K)
    with pytest.raises(Exception, match=r"\(N, 3\)"):
        projected_box(torch.zeros(4, 2), torch.eye(3)[None], torch.tensor([[0.0, 0.0, 5.0]]), K)


def test_refine_crop_box_takes_in_the_observed_box():
    from kspecpose.geometry import refine_crop_box

    t = torch.tensor([[0.0, 0.0, 500.0], [20.0, -10.0, 400.0]])
    Kb = K.expand(2, 3, 3)
    # No observed box, or one inside the pose's diameter box: the crop is the pose's own.
    pose = crop_box_from_pose(t, Kb, 30.0, pad=1.5)
    torch.testing.assert_close(refine_crop_box(t, Kb, 30.0, 1.5), pose)
    inner = crop_box_from_pose(t, Kb, 20.0, pad=1.0)
    torch.testing.assert_close(refine_crop_box(t, Kb, 30.0, 1.5, observed=inner), pose)
    # An observed box beside the pose: the crop is square and holds both, with the padding around their union.
    c = project_points(t[:, None], Kb)[:, 0]
    far = torch.cat([c + torch.tensor([40.0, 5.0]), c + torch.tensor([70.0, 25.0])], dim=1)
    box = refine_crop_box(t, Kb, 30.0, 1.5, observed=far)
    side = box[:, 2:] - box[:, :2]
    torch.testing.assert_close(side[:, 0], side[:, 1])
    unpadded = square_box(box, 1 / 1.5)
    assert (unpadded[:, :2] <= far[:, :2] + 1e-3).all() and (unpadded[:, 2:] >= far[:, 2:] - 1e-3).all()
    own = crop_box_from_pose(t, Kb, 30.0, pad=1.0)
    assert (unpadded[:, :2] <= own[:, :2] + 1e-3).all() and (unpadded[:, 2:] >= own[:, 2:] - 1e-3).all()
    with pytest.raises(Exception, match="observed"):
        refine_crop_box(t, Kb, 30.0, 1.5, observed=far[:1])
    with pytest.raises(Exception, match="x2 > x1"):
        refine_crop_box(t, Kb, 30.0, 1.5, observed=far[:, [2, 3, 0, 1]])


def test_box_in_crop_maps_like_the_crop_intrinsics():
    """Box corners land where K_crop sends the same source points, and a box hugging source pixels hugs the crop's."""
    from kspecpose.geometry import box_in_crop

    K = torch.tensor([[[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]]]).expand(2, 3, 3)
    crop = torch.tensor([[250.0, 180.0, 390.0, 300.0], [10.0, 20.0, 74.0, 84.0]])
    box = torch.tensor([[270.5, 190.0, 360.0, 290.5], [12.0, 30.0, 60.0, 80.0]])
    K_crop = crop_intrinsics(K, crop, (60, 70))
    got = box_in_crop(box, crop, (60, 70))
    # Through the intrinsics: a source pixel coordinate u -> K_crop K^-1 (u, v, 1).
    A = K_crop @ torch.linalg.inv(K)
    for corner in ((0, 1), (2, 3)):
        uv1 = torch.cat([box[:, corner], torch.ones(2, 1)], 1)
        want = torch.einsum("bij,bj->bi", A, uv1)[:, :2]
        torch.testing.assert_close(got[:, corner], want, atol=1e-4, rtol=0.0)
    # The crop box itself spans the whole crop, pixel edges at -0.5 and side - 0.5.
    torch.testing.assert_close(box_in_crop(crop, crop, (60, 70)), torch.tensor([[-0.5, -0.5, 69.5, 59.5]] * 2), atol=1e-5, rtol=0.0)
