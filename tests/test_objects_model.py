import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial.distance import pdist

from kspecpose.objects import ObjectModel, ObjectModelError


@pytest.fixture
def box() -> trimesh.Trimesh:
    return trimesh.creation.box(extents=(30.0, 20.0, 10.0))


@pytest.mark.parametrize("ext", ["obj", "ply", "stl"])
def test_from_file_formats(tmp_path, box, ext):
    path = tmp_path / f"box.{ext}"
    box.export(path)
    m = ObjectModel.from_file(path, obj_id=7)
    assert (len(m.vertices), len(m.faces)) == (8, 12)
    assert m.vertices.dtype == np.float64 and m.faces.dtype == np.int64
    assert m.obj_id == 7 and m.name == "box" and m.source == str(path)
    assert m.diameter == pytest.approx(np.sqrt(30**2 + 20**2 + 10**2))
    info = m.models_info
    assert (info["size_x"], info["size_y"], info["size_z"]) == pytest.approx((30.0, 20.0, 10.0))
    assert info["min_x"] == pytest.approx(-15.0)


def test_units_metres_and_auto(tmp_path, box):
    small = box.copy()
    small.apply_scale(0.001)
    path = tmp_path / "small.stl"
    small.export(path)
    d_mm = np.sqrt(30**2 + 20**2 + 10**2)
    assert ObjectModel.from_file(path, units="m").diameter == pytest.approx(d_mm)
    auto = ObjectModel.from_file(path, units="auto")
    assert auto.diameter == pytest.approx(d_mm)
    assert auto.mesh.extents == pytest.approx([30.0, 20.0, 10.0])
    box.export(tmp_path / "mm.stl")
    assert ObjectModel.from_file(tmp_path / "mm.stl", units="auto").diameter == pytest.approx(d_mm)


def test_auto_rejects_implausible_size(tmp_path, box):
    huge = box.copy()
    huge.apply_scale(1000.0)
    path = tmp_path / "huge.stl"
    huge.export(path)
    with pytest.raises(ObjectModelError, match=r"huge\.stl.*implausible size"):
        ObjectModel.from_file(path, units="auto")
    with pytest.raises(ObjectModelError, match="units must be"):
        ObjectModel.from_file(path, units="inch")


@pytest.mark.parametrize("ext", ["obj", "ply", "stl"])
@pytest.mark.parametrize("content", [b"", b"\x00\x01garbage\xff" * 10])
def test_empty_or_corrupt_file_names_it(tmp_path, ext, content):
    path = tmp_path / f"broken.{ext}"
    path.write_bytes(content)
    with pytest.raises(ObjectModelError, match=r"broken\." + ext):
        ObjectModel.from_file(path)


def test_missing_and_unsupported_files(tmp_path):
    with pytest.raises(ObjectModelError, match=r"nope\.ply: mesh file not found"):
        ObjectModel.from_file(tmp_path / "nope.ply")
    (tmp_path / "model.fbx").write_text("x")
    with pytest.raises(ObjectModelError, match=r"model\.fbx.*unsupported"):
        ObjectModel.from_file(tmp_path / "model.fbx")


def test_vertices_without_faces_rejected(tmp_path):
    path = tmp_path / "points.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    with pytest.raises(ObjectModelError, match=r"points\.obj.*empty"):
        ObjectModel.from_file(path)


def test_nan_and_wrong_type_rejected():
    with pytest.raises(ObjectModelError, match="NaN"):
        bad = trimesh.Trimesh(vertices=[[0, 0, 0], [1, 0, 0], [np.nan, 1, 0]], faces=[[0, 1, 2]], process=False)
        ObjectModel.from_trimesh(bad)
    with pytest.raises(ObjectModelError, match="expected a trimesh.Trimesh"):
        ObjectModel.from_trimesh("not a mesh")  # type: ignore[arg-type]


def test_duplicate_vertices_merged(box):
    corners = box.vertices[box.faces].reshape(-1, 3)
    soup = trimesh.Trimesh(vertices=corners, faces=np.arange(36).reshape(12, 3), process=False)
    assert len(soup.vertices) == 36
    m = ObjectModel.from_trimesh(soup)
    assert len(m.vertices) == 8 and len(m.faces) == 12
    assert m.mesh.is_watertight


def test_diameter_is_max_vertex_pair_distance():
    rng = np.random.default_rng(0)
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=20.0)
    sphere.vertices = sphere.vertices * rng.uniform(0.7, 1.3, size=(len(sphere.vertices), 1)) + [5.0, -3.0, 1.0]
    m = ObjectModel.from_trimesh(sphere)
    assert m.diameter == pytest.approx(pdist(m.vertices).max(), rel=1e-12)


def test_sample_points_seeded_and_uniform(box):
    m = ObjectModel.from_trimesh(box)
    a, b = m.sample_points(6000, seed=3), m.sample_points(6000, seed=3)
    assert a.shape == (6000, 3) and a.dtype == torch.float32
    assert torch.equal(a, b)
    assert not torch.equal(a, m.sample_points(6000, seed=4))
    assert m.sample_points(5, dtype=torch.float64).dtype == torch.float64
    p = a.double().numpy()
    assert np.abs(p).max(0) == pytest.approx([15.0, 10.0, 5.0], abs=1e-4)  # on the surface, inside the box
    # Area-weighted: faces normal to x, y, z have areas 200, 300, 600 (x2).
    on_x = np.isclose(np.abs(p[:, 0]), 15.0, atol=1e-4).mean()
    on_y = np.isclose(np.abs(p[:, 1]), 10.0, atol=1e-4).mean()
    on_z = np.isclose(np.abs(p[:, 2]), 5.0, atol=1e-4).mean()
    assert (on_x, on_y, on_z) == pytest.approx((200 / 1100, 300 / 1100, 600 / 1100), abs=0.02)
    with pytest.raises(ValueError, match="n must be"):
        m.sample_points(0)


def test_sharp_edges_box_and_cylinder(box):
    e = ObjectModel.from_trimesh(box).sharp_edges()
    assert e.shape == (12, 2) and e.dtype == np.int64
    cyl = ObjectModel.from_trimesh(trimesh.creation.cylinder(radius=5.0, height=10.0, sections=32))
    e = cyl.sharp_edges()
    assert len(e) == 64  # two rims of 32 segments; the 11.25-degree side creases are smooth
    z = cyl.vertices[e][..., 2]
    assert np.allclose(np.abs(z), 5.0) and np.allclose(z[:, 0], z[:, 1])
    assert len(cyl.sharp_edges(min_angle_deg=10.0)) == 64 + 32  # now the side creases count too
    pts = cyl.sharp_edge_points(spacing=0.5)
    assert np.allclose(np.abs(pts[:, 2].numpy()), 5.0)
    assert np.allclose(np.linalg.norm(pts[:, :2].numpy(), axis=1), 5.0, atol=0.2)


def test_centered_records_origin(box):
    shifted = box.copy()
    shifted.apply_translation([10.0, 0.0, -2.0])
    m = ObjectModel.from_trimesh(shifted).centered()
    assert m.center == pytest.approx([0.0, 0.0, 0.0], abs=1e-12)
    assert m.origin_offset == pytest.approx([-10.0, 0.0, 2.0])


def test_models_info_symmetries_copied(box):
    sym = {"symmetries_discrete": [[1, 0, 0, 0, 0, -1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1]]}
    m = ObjectModel.from_trimesh(box, symmetries=sym)
    sym["symmetries_discrete"].clear()
    assert len(m.models_info["symmetries_discrete"]) == 1
    assert "symmetries_continuous" not in m.models_info


def test_units_in_inches_and_centimetres_and_a_small_auto_read(tmp_path, caplog):
    """"auto" tells mm from m only; a file in inches or cm is read when named, and a small "auto" read warns."""
    import logging

    f = tmp_path / "bracket_in.stl"
    trimesh.creation.box((44.0 / 25.4, 30.0 / 25.4, 20.0 / 25.4)).export(f)
    inch = ObjectModel.from_file(f, units="in")
    assert inch.mesh.extents.tolist() == pytest.approx([44.0, 30.0, 20.0], rel=1e-6)
    cm = ObjectModel.from_file(f, units="cm")
    assert cm.diameter == pytest.approx(10.0 * inch.diameter / 25.4, rel=1e-6)
    with caplog.at_level(logging.WARNING):
        auto = ObjectModel.from_file(f, units="auto")
    assert auto.diameter == pytest.approx(inch.diameter / 25.4, rel=1e-6)
    assert "inches or centimetres" in caplog.text and "bracket_in.stl" in caplog.text
    with pytest.raises(ObjectModelError, match="units must be one of"):
        ObjectModel.from_file(f, units="ft")
