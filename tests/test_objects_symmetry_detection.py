import math

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial.transform import Rotation

from conftest import bracket_model

from kspecpose.geometry import canonical_pose, symmetry_transforms
from kspecpose.objects import ObjectModel, detect_symmetries, symmetry_error


def _model(mesh: trimesh.Trimesh) -> ObjectModel:
    return ObjectModel.from_trimesh(mesh)


def _mats(sym) -> list[np.ndarray]:
    return [np.asarray(s, dtype=np.float64).reshape(4, 4) for s in sym["symmetries_discrete"]]


def _same_group(a: list[np.ndarray], b: list[np.ndarray], atol: float = 1e-3) -> bool:
    return len(a) == len(b) and all(any(np.abs(x - y).max() < atol for y in b) for x in a)


def _about(axis, deg, center=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.asarray(axis, float) / np.linalg.norm(axis) * math.radians(deg)).as_matrix()
    T[:3, 3] = np.asarray(center) - T[:3, :3] @ np.asarray(center)
    return T


def _hex_nut() -> trimesh.Trimesh:
    prism = trimesh.creation.cylinder(radius=10.0 / math.sqrt(3.0), height=5.0, sections=6)
    bore = trimesh.creation.cylinder(radius=3.0, height=7.0, sections=48)
    return trimesh.boolean.difference([prism, bore], engine="manifold")


def _pulley_with_hole() -> trimesh.Trimesh:
    disk = trimesh.creation.annulus(r_min=3.0, r_max=16.0, height=10.0, sections=64)
    hole = trimesh.creation.cylinder(radius=2.0, segment=[[0.0, 0.0, 0.0], [20.0, 0.0, 0.0]], sections=24)
    return trimesh.boolean.difference([disk, hole], engine="manifold")


def test_hex_nut_is_six_fold_plus_flip():
    sym = detect_symmetries(_model(_hex_nut()))
    assert sym["symmetries_continuous"] == []
    expected = [_about([0, 0, 1], 60 * k) for k in range(1, 6)]
    expected += [_about([math.cos(math.radians(30 * k)), math.sin(math.radians(30 * k)), 0], 180) for k in range(6)]
    assert _same_group(_mats(sym), expected)


def test_hex_nut_is_not_radial_despite_isotropic_inertia():
    # trimesh's inertia test calls this mesh radially symmetric; the surface says otherwise.
    nut = _hex_nut()
    assert nut.symmetry == "radial"
    assert symmetry_error(_model(nut), _about([0, 0, 1], 30)) > 0.5


def test_cylinder_is_continuous_plus_flip():
    cyl = trimesh.creation.cylinder(radius=10.0, height=20.0, sections=64)
    cyl.apply_translation([1.0, 2.0, 3.0])
    sym = detect_symmetries(_model(cyl))
    (cont,) = sym["symmetries_continuous"]
    assert cont["axis"] == pytest.approx([0.0, 0.0, 1.0], abs=1e-6)
    assert cont["offset"] == pytest.approx([1.0, 2.0, 3.0], abs=1e-6)
    (flip,) = _mats(sym)
    assert flip[:3, :3] @ [0, 0, 1] == pytest.approx([0, 0, -1], abs=1e-6)  # a flip perpendicular to the axis
    assert flip[:3, :3] @ [1, 2, 3] + flip[:3, 3] == pytest.approx([1, 2, 3], abs=1e-6)  # about the centre


def test_box_is_two_fold_on_three_axes():
    sym = detect_symmetries(_model(trimesh.creation.box(extents=(30.0, 20.0, 10.0))))
    assert sym["symmetries_continuous"] == []
    assert _same_group(_mats(sym), [_about(a, 180) for a in np.eye(3)])


def test_cube_has_the_24_rotations():
    sym = detect_symmetries(_model(trimesh.creation.box(extents=(20.0, 20.0, 20.0))))
    mats = _mats(sym)
    assert len(mats) == 23
    assert all(np.allclose(np.abs(T[:3, :3]).sum(0), 1.0) for T in mats)  # signed permutation matrices


def test_pulley_with_radial_hole_keeps_only_the_flip_that_keeps_the_hole():
    sym = detect_symmetries(_model(_pulley_with_hole()))
    assert sym["symmetries_continuous"] == []
    assert _same_group(_mats(sym), [_about([1, 0, 0], 180)])


def test_asymmetric_part_has_no_symmetry():
    box = trimesh.creation.box(extents=(10.0, 20.0, 30.0))
    boss = trimesh.creation.cylinder(radius=3.0, height=10.0, sections=32)
    boss.apply_translation([5.0, 10.0, 0.0])
    sym = detect_symmetries(_model(trimesh.boolean.union([box, boss], engine="manifold")))
    assert sym == {"symmetries_discrete": [], "symmetries_continuous": []}


def test_detection_follows_the_part_when_moved():
    # Symmetries of a moved part are the conjugated symmetries of the original one.
    G = np.eye(4)
    G[:3, :3] = Rotation.from_euler("xyz", [20, -35, 50], degrees=True).as_matrix()
    G[:3, 3] = [12.0, -4.0, 30.0]
    nut = _hex_nut()
    moved = nut.copy()
    moved.apply_transform(G)
    ref = _mats(detect_symmetries(_model(nut)))
    got = _mats(detect_symmetries(_model(moved), seed=1))
    assert _same_group(got, [G @ T @ np.linalg.inv(G) for T in ref])


def test_tolerance_controls_what_counts():
    # A 0.3 mm off-centre bore breaks the 4-fold symmetry of a square plate by 0.3 mm.
    plate = trimesh.creation.box(extents=(40.0, 40.0, 5.0))
    bore = trimesh.creation.cylinder(radius=5.0, height=7.0, sections=32)
    bore.apply_translation([0.3, 0.0, 0.0])
    m = _model(trimesh.boolean.difference([plate, bore], engine="manifold"))
    strict = detect_symmetries(m, tol=0.1)
    loose = detect_symmetries(m, tol=1.0)
    assert len(strict["symmetries_discrete"]) < len(loose["symmetries_discrete"]) == 7


def test_output_feeds_geometry_symmetry_functions():
    sym = detect_symmetries(_model(_hex_nut()))
    S_R, S_t = symmetry_transforms(sym, dtype=torch.float64)
    assert S_R.shape == (12, 3, 3)
    # Every symmetric equivalent of one pose has the same canonical pose.
    R0 = torch.from_numpy(Rotation.from_euler("xyz", [30, 10, -70], degrees=True).as_matrix())
    t0 = torch.tensor([5.0, -3.0, 400.0], dtype=torch.float64)
    R = R0 @ S_R
    t = torch.einsum("ij,sj->si", R0, S_t) + t0
    Rc, tc = canonical_pose(R, t, sym)
    assert torch.allclose(Rc, Rc[:1].expand_as(Rc), atol=1e-6)
    assert torch.allclose(tc, tc[:1].expand_as(tc), atol=1e-4)


def test_symmetry_error_of_declared_and_wrong_transforms():
    m = _model(trimesh.creation.box(extents=(30.0, 20.0, 10.0)))
    assert symmetry_error(m, _about([0, 0, 1], 180)) < 0.01
    assert symmetry_error(m, _about([0, 0, 1], 90).reshape(-1)) > 4.0
    with pytest.raises(Exception, match="4x4"):
        symmetry_error(m, np.eye(3))


def test_bad_inputs():
    m = _model(trimesh.creation.box(extents=(3.0, 2.0, 1.0)))
    with pytest.raises(Exception, match="tol must be"):
        detect_symmetries(m, tol=-1.0)
    with pytest.raises(Exception, match="max_order"):
        detect_symmetries(m, max_order=1)
    with pytest.raises(Exception, match="ObjectModel or a trimesh"):
        detect_symmetries("box.ply")  # type: ignore[arg-type]


def test_accepts_a_plain_trimesh_and_is_deterministic():
    box = trimesh.creation.box(extents=(30.0, 20.0, 10.0))
    assert detect_symmetries(box) == detect_symmetries(_model(box))


def test_near_symmetries_reports_a_near_half_turn():
    """The L-bracket has no symmetry, but a half turn about the bisector of its L swaps plate and wall: a near
    2-fold axis, reported only when discrete orders are asked for, with its deviation and its look-alike angle."""
    from kspecpose.objects import near_symmetries

    m = bracket_model()
    assert detect_symmetries(m) == {"symmetries_discrete": [], "symmetries_continuous": []}
    assert near_symmetries(m, n_points=600, n_reference=6000) == []
    ns = near_symmetries(m, n_points=600, n_reference=6000, orders=(2, 3, 4, 6))
    assert len(ns) == 1 and ns[0].order == 2 and not ns[0].exact
    assert 0.02 * m.diameter < ns[0].deviation_mm < 0.15 * m.diameter
    assert ns[0].angles == pytest.approx((math.pi,))
    bisector = np.array([0.0, 1.0, 1.0]) / math.sqrt(2.0)
    assert math.degrees(math.acos(abs(float(np.dot(ns[0].axis, bisector))))) < 15.0
    # An exact 2-fold axis is reported as exact (the cascade leaves those to the part's declared symmetries).
    box = near_symmetries(_model(trimesh.creation.box((10.0, 20.0, 30.0))), n_points=600, n_reference=6000, orders=(2,))
    assert len(box) == 3 and all(n.exact and n.order == 2 for n in box)
