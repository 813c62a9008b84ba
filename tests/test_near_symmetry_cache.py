"""The near-symmetry cache: the same axes as the search, read back without searching, and never a bad file trusted."""

import json
import logging

import pytest
import trimesh

import kspecpose.objects.near_symmetry_cache as nsc
from kspecpose.objects import ObjectModel, load_or_find_near_symmetries, near_symmetries

SETTINGS = {"max_deviation": 0.15, "n_points": 300, "n_reference": 3000, "orders": (2, 4)}


@pytest.fixture(scope="module")
def shaft():
    # A rod with a flat: near-continuous about its axis, and a near 2-fold turn across it.
    cyl = trimesh.creation.cylinder(radius=5, height=60, sections=48)
    flat = trimesh.creation.box((3, 20, 70), transform=trimesh.transformations.translation_matrix([5, 0, 0]))
    return ObjectModel.from_trimesh(cyl.difference(flat), obj_id=4)


def _no_search(*args, **kwargs):
    raise AssertionError("near_symmetries was called although a valid cache file exists")


def test_cached_axes_equal_the_search_and_are_read_back_without_searching(shaft, tmp_path, monkeypatch):
    found = load_or_find_near_symmetries(shaft, tmp_path, **SETTINGS)
    assert found == near_symmetries(shaft, **SETTINGS)
    assert found and not found[0].exact and found[0].order == 0
    files = list(tmp_path.glob("near-symmetries-*.json"))
    assert len(files) == 1
    monkeypatch.setattr(nsc, "near_symmetries", _no_search)
    assert load_or_find_near_symmetries(shaft, tmp_path, **SETTINGS) == found


def test_other_settings_or_mesh_get_another_file(shaft, tmp_path):
    load_or_find_near_symmetries(shaft, tmp_path, **SETTINGS)
    load_or_find_near_symmetries(shaft, tmp_path, **{**SETTINGS, "max_deviation": 0.1})
    box = ObjectModel.from_trimesh(trimesh.creation.box((10.0, 12.0, 40.0)), obj_id=1)
    load_or_find_near_symmetries(box, tmp_path, **SETTINGS)
    assert len(list(tmp_path.glob("near-symmetries-*.json"))) == 3


@pytest.mark.parametrize(
    "damage",
    [
        lambda d: "not json {",
        lambda d: json.dumps({**d, "key": "0" * 64}),
        lambda d: json.dumps({**d, "format": 999}),
        lambda d: json.dumps({**d, "near_symmetries": [{**d["near_symmetries"][0], "axis": [0.0, 0.0, 2.0]}]}),
        lambda d: json.dumps({**d, "near_symmetries": [{**d["near_symmetries"][0], "deviation_mm": float("nan")}]}),
        lambda d: json.dumps({**d, "near_symmetries": [{**d["near_symmetries"][0], "order": 1}]}),
        lambda d: json.dumps({**d, "near_symmetries": [{"axis": [0, 0, 1]}]}),
    ],
    ids=["garbage", "key", "format", "axis", "nan", "order", "fields"],
)
def test_a_damaged_file_is_searched_again_and_rewritten(shaft, tmp_path, damage, caplog):
    found = load_or_find_near_symmetries(shaft, tmp_path, **SETTINGS)
    (path,) = tmp_path.glob("near-symmetries-*.json")
    path.write_text(damage(json.loads(path.read_text())))
    key = nsc.near_symmetry_cache_key(shaft, **SETTINGS)
    with pytest.raises(nsc.NearSymmetryCacheError, match=str(path.name)):
        nsc.load_near_symmetries(path, key)
    with caplog.at_level(logging.WARNING, logger="kspecpose.objects.near_symmetry_cache"):
        again = load_or_find_near_symmetries(shaft, tmp_path, **SETTINGS)
    assert again == found and "searching the near symmetries again" in caplog.text
    assert nsc.load_near_symmetries(path, key) == found


def test_use_cache_false_writes_nothing(shaft, tmp_path):
    assert load_or_find_near_symmetries(shaft, tmp_path, use_cache=False, **SETTINGS) == near_symmetries(shaft, **SETTINGS)
    assert not list(tmp_path.iterdir())


def test_the_cascade_keeps_its_near_symmetries_beside_its_templates(shaft, tmp_path, monkeypatch):
    from kspecpose.coarse import TemplateCascade, TemplateMatcher, TemplateSettings

    matcher = TemplateMatcher({4: shaft}, TemplateSettings(8, 6, template_size=48, n_points=32), cache_dir=tmp_path, backend="torch")
    axis = TemplateCascade({4: shaft}, matcher, render_backend="torch").near_axis(4)
    assert axis is not None and abs(float(axis[0][2])) > 0.99
    assert len(list(tmp_path.glob("near-symmetries-*.json"))) == 1
    # A new process (a new cascade over the same cache folder) reads the axis instead of searching for it.
    monkeypatch.setattr(nsc, "near_symmetries", _no_search)
    again = TemplateCascade({4: shaft}, matcher, render_backend="torch").near_axis(4)
    assert bool((again[0] == axis[0]).all()) and bool((again[1] == axis[1]).all())
