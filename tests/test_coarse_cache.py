"""Template cache: reused, invalidated by mesh / symmetry / settings changes, malformed files rebuilt, atomic writes."""

import numpy as np
import pytest
import torch
import trimesh

import kspecpose.coarse.template_cache as tc
from kspecpose.coarse import (
    EdgeTemplates,
    TemplateCacheError,
    TemplateMatcher,
    TemplateSettings,
    load_or_build_templates,
    load_templates,
    save_templates,
    template_cache_key,
    template_cache_path,
)
from kspecpose.objects import ObjectModel

TINY = TemplateSettings(6, 6, template_size=32, n_points=16)


def block(height: float = 30.0, obj_id: int = 1) -> ObjectModel:
    return ObjectModel.from_trimesh(trimesh.creation.box((20.0, 12.0, height)), obj_id=obj_id)


def no_build(*args, **kwargs):
    raise AssertionError("templates were rebuilt although a valid cache file exists")


def assert_same(a: EdgeTemplates, b: EdgeTemplates) -> None:
    for name in EdgeTemplates.TENSOR_FIELDS:
        assert torch.equal(getattr(a, name), getattr(b, name)), name


def test_cache_is_reused(tmp_path, monkeypatch):
    model = block()
    first = load_or_build_templates(model, TINY, tmp_path)
    assert first.origin == "built"
    path = template_cache_path(tmp_path, template_cache_key(model, TINY))
    assert path.exists() and first.key == template_cache_key(model, TINY)
    monkeypatch.setattr(tc, "build_templates", no_build)
    again = load_or_build_templates(model, TINY, tmp_path)
    assert again.origin == "cache"
    assert_same(first, again)
    # A new matcher on the same folder reads the file too.
    m = TemplateMatcher([model], TINY, cache_dir=tmp_path)
    assert m.templates(1).origin == "cache"


def test_cache_invalidated_when_the_mesh_changes(tmp_path, monkeypatch):
    a, b = block(30.0), block(34.0)
    tpl_a = load_or_build_templates(a, TINY, tmp_path)
    tpl_b = load_or_build_templates(b, TINY, tmp_path)
    assert tpl_b.origin == "built" and tpl_b.key != tpl_a.key
    assert not torch.equal(tpl_a.extent_mm, tpl_b.extent_mm)
    # Same mesh with other vertex bytes (a tiny move) is another mesh too.
    moved = ObjectModel.from_trimesh(a.mesh.copy().apply_translation([0.0, 0.0, 1e-3]), obj_id=1)
    assert template_cache_key(moved, TINY) != tpl_a.key
    # Symmetries and settings are part of the key as well.
    sym = ObjectModel.from_trimesh(a.mesh.copy(), obj_id=1, symmetries={"symmetries_discrete": [[-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]]})
    assert template_cache_key(sym, TINY) != tpl_a.key
    assert template_cache_key(a, TemplateSettings(6, 6, template_size=32, n_points=20)) != tpl_a.key
    assert len(list(tmp_path.glob("*.npz"))) == 2
    monkeypatch.setattr(tc, "build_templates", no_build)
    assert load_or_build_templates(a, TINY, tmp_path).origin == "cache"


def _corrupt_garbage(path):
    path.write_bytes(b"not a zip archive at all")


def _corrupt_truncate(path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _corrupt_empty(path):
    path.write_bytes(b"")


def _tamper(field, value_fn):
    def corrupt(path):
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        arrays[field] = value_fn(arrays[field])
        with open(path, "wb") as fh:
            np.savez(fh, **arrays)

    return corrupt


def _drop(path, field):
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files if k != field}
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)


CORRUPTIONS = {
    "garbage": _corrupt_garbage,
    "truncated": _corrupt_truncate,
    "empty": _corrupt_empty,
    "nan_points": _tamper("points", lambda a: np.full_like(a, np.nan)),
    "bin_index_out_of_range": _tamper("bin_template", lambda a: a + 10_000),
    "wrong_shape": _tamper("normals", lambda a: a[:, :3]),
    "wrong_dtype": _tamper("vp", lambda a: a.astype(np.float32)),
    "not_rotations": _tamper("R", lambda a: 2.0 * a),
    "other_key": _tamper("meta", lambda a: np.asarray(str(a[()]).replace('"key": "', '"key": "x'))),
    "missing_array": lambda p: _drop(p, "valid"),
}


@pytest.mark.parametrize("kind", sorted(CORRUPTIONS))
def test_malformed_cache_is_rebuilt(tmp_path, kind):
    model = block()
    good = load_or_build_templates(model, TINY, tmp_path)
    path = template_cache_path(tmp_path, good.key)
    CORRUPTIONS[kind](path)
    with pytest.raises(TemplateCacheError, match=str(path.name)):
        load_templates(path, good.key, TINY)
    rebuilt = load_or_build_templates(model, TINY, tmp_path)
    assert rebuilt.origin.startswith("rebuilt:")
    assert_same(good, rebuilt)
    # The rebuilt file is valid again.
    assert_same(good, load_templates(path, good.key, TINY))


def test_atomic_write_leaves_old_file_on_failure(tmp_path, monkeypatch):
    model = block()
    tpl = load_or_build_templates(model, TINY, tmp_path)
    path = template_cache_path(tmp_path, tpl.key)
    before = path.read_bytes()

    def failing_savez(fh, **arrays):
        fh.write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(tc.np, "savez", failing_savez)
    with pytest.raises(OSError, match="disk full"):
        save_templates(path, tpl)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name], "temporary file left behind"


def test_use_cache_false_writes_nothing(tmp_path):
    tpl = load_or_build_templates(block(), TINY, tmp_path, use_cache=False)
    assert tpl.origin == "built" and not any(tmp_path.iterdir())
    assert tpl.key == template_cache_key(block(), TINY)
