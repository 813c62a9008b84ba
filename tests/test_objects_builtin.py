import numpy as np
import pytest

from kspecpose.objects import BUILTIN_NAMES, ObjectModel, builtin, builtin_models, detect_symmetries, symmetry_error

# Catalogue envelope (x, y, z) in mm, main axis along z.
_ENVELOPE = {
    "pulley": (32.0, 32.0, 10.0),
    "housing": (54.0, 54.0, 30.0),
    "nut": (10.0 / np.cos(np.pi / 6), 10.0, 5.0),  # across corners x across flats x thickness
    "shaft": (9.0, 10.0, 75.0),  # D10 with a 1 mm flat on +x
    "pulley_with_screw": (32.0, 32.0, 10.0),
}


def _mats(sym) -> list[np.ndarray]:
    return [np.asarray(s, dtype=np.float64).reshape(4, 4) for s in sym.get("symmetries_discrete", [])]


def test_names_and_ids():
    assert BUILTIN_NAMES == ("pulley", "housing", "nut", "shaft", "pulley_with_screw")
    models = builtin_models()
    assert sorted(models) == [1, 2, 3, 4, 5]
    assert [models[i].name for i in range(1, 6)] == list(BUILTIN_NAMES)
    assert list(builtin_models("nut")) == [3]


def test_unknown_name_lists_valid_names():
    valid = "pulley, housing, nut, shaft, pulley_with_screw"
    with pytest.raises(ValueError, match=f"unknown builtin object 'gear'.*{valid}"):
        builtin("gear")


@pytest.mark.parametrize("name", BUILTIN_NAMES)
def test_builtin_is_a_watertight_part_of_catalogue_size(name):
    m = builtin(name)
    assert isinstance(m, ObjectModel)
    assert m.mesh.is_watertight and m.mesh.is_volume and m.mesh.body_count == 1
    assert 500 <= len(m.faces) <= 10000
    info = m.models_info
    size = (info["size_x"], info["size_y"], info["size_z"])
    assert size == pytest.approx(_ENVELOPE[name], abs=1.0)
    assert m.center == pytest.approx([0.0, 0.0, 0.0], abs=1e-9)  # centred on the part
    assert info["diameter"] == pytest.approx(m.diameter) and m.diameter > max(size)


@pytest.mark.parametrize("name", BUILTIN_NAMES)
def test_declared_symmetries_match_detection(name):
    m = builtin(name)
    declared = m.symmetries
    detected = detect_symmetries(m)
    assert detected["symmetries_continuous"] == declared["symmetries_continuous"] == []
    got, want = _mats(detected), _mats(declared)
    assert len(got) == len(want)
    for T in want:
        assert any(np.abs(T - G).max() < 1e-3 for G in got), f"{name}: declared symmetry not detected:\n{T}"
        assert symmetry_error(m, T) < 0.01 * m.diameter


def test_holes_make_the_pulleys_less_symmetric_than_the_nut():
    assert len(builtin("nut").symmetries["symmetries_discrete"]) == 11
    assert len(builtin("housing").symmetries["symmetries_discrete"]) == 3
    for name in ("pulley", "pulley_with_screw", "shaft"):
        (flip,) = _mats(builtin(name).symmetries)
        assert np.allclose(flip[:3, :3], np.diag([1.0, -1.0, -1.0]))


def test_screw_fills_part_of_the_hole():
    # The screw adds material in the hole (less volume than hole-free, more than the bare pulley).
    bare, screwed = builtin("pulley"), builtin("pulley_with_screw")
    hole_volume = np.pi * 1.65**2 * (13.0 - 3.0)
    added = screwed.mesh.volume - bare.mesh.volume
    assert 0.3 * hole_volume < added < hole_volume


def test_returns_independent_copies():
    a = builtin("nut")
    a.mesh.apply_translation([100.0, 0.0, 0.0])
    a.symmetries["symmetries_discrete"].clear()
    b = builtin("nut")
    assert b.center == pytest.approx([0.0, 0.0, 0.0], abs=1e-9)
    assert len(b.symmetries["symmetries_discrete"]) == 11
    assert len(b.models_info["symmetries_discrete"]) == 11
