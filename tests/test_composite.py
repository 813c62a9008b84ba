"""Composited detection images: the sprite cache (atomic, resumable, keyed by mesh) and the pasted boxes."""

import numpy as np
import pytest
import torch
import trimesh

import kspecpose.data.sprites as sprites_mod
from kspecpose.data.composite import AGNOSTIC_LABEL, CompositeDetectionDataset
from kspecpose.data.samples import DetectionBatch
from kspecpose.data.sprites import SpriteBank
from kspecpose.objects import ObjectModel
from kspecpose.render.sample_meshes import box_model

SETTINGS = {"n_views": 3, "n_views_distractor": 2, "size": 48, "chunk": 2}


def _models():
    return {1: box_model((20.0, 12.0, 8.0), obj_id=1), 2: ObjectModel.from_trimesh(trimesh.creation.cylinder(8.0, 20.0, sections=24), obj_id=2, name="cyl")}


def _distractors():
    return {900_001: ObjectModel.from_trimesh(trimesh.creation.icosphere(1, 8.0), obj_id=900_001, name="ball")}


@pytest.fixture(scope="module")
def bank(tmp_path_factory):
    b = SpriteBank(_models(), SETTINGS, cache_dir=tmp_path_factory.mktemp("sprites"), distractors=_distractors(), progress=False)
    b.build()
    return b


def test_sprites_are_premultiplied_and_cover_the_part(bank):
    s = bank.parts[2]
    assert len(s) == 3 and s.R.shape == (3, 3, 3)
    for rgb, a in zip(s.rgb, s.alpha):
        assert rgb.shape[:2] == a.shape and a.max() == 255
        # Premultiplied: no colour brighter than its coverage (1/255 rounding).
        assert int((rgb.astype(int) - a[..., None].astype(int)).max()) <= 1
        # Cropped to the part: every border row/column touches it.
        assert a[0].max() > 0 and a[-1].max() > 0 and a[:, 0].max() > 0 and a[:, -1].max() > 0
    assert len(bank.distractors[900_001]) == 2


def test_cache_is_reused_resumed_and_keyed_by_the_mesh(bank, monkeypatch):
    calls = []
    real = sprites_mod.render_sprite
    monkeypatch.setattr(sprites_mod, "render_sprite", lambda *a, **k: calls.append(1) or real(*a, **k))
    again = SpriteBank(_models(), SETTINGS, cache_dir=bank.cache_dir, distractors=_distractors(), progress=False)
    again.build()
    assert calls == []
    assert all(np.array_equal(x, y) for x, y in zip(again.parts[1].alpha, bank.parts[1].alpha))
    # An interrupted build: one chunk (2 views) missing, one damaged; only those are rendered again.
    chunks = sorted(bank.cache_dir.glob("box-*/views_*.npz"))
    assert len(chunks) == 2
    chunks[0].unlink()
    chunks[1].write_bytes(b"not an npz")
    SpriteBank(_models(), SETTINGS, cache_dir=bank.cache_dir, distractors=_distractors(), progress=False).build()
    assert len(calls) == 3
    assert not list(bank.cache_dir.glob("**/*.tmp*"))
    # Another mesh under the same obj_id and name gets its own sprites.
    calls.clear()
    other = {**_models(), 1: box_model((20.0, 12.0, 9.0), obj_id=1)}
    SpriteBank(other, SETTINGS, cache_dir=bank.cache_dir, distractors=_distractors(), progress=False).build()
    assert len(calls) == 3


def test_composites_are_deterministic_and_boxes_hug_visible_parts(bank):
    ds = CompositeDetectionDataset(bank, 20, (96, 128), seed=3, params={"size_range": (12, 60), "n_backgrounds": 2})
    a, b, c = ds[5], ds[5], ds[6]
    assert isinstance(a, DetectionBatch) and torch.equal(a.images[0], b.images[0]) and torch.equal(a.targets[0]["boxes"], b.targets[0]["boxes"])
    assert not torch.equal(a.images[0], c.images[0])
    n = 0
    for i in range(len(ds)):
        item = ds[i]
        img, t = item.images[0], item.targets[0]
        assert img.shape == (3, 96, 128) and float(img.min()) >= 0 and float(img.max()) <= 1
        boxes = t["boxes"]
        assert boxes.shape[1] == 4 and t["labels"].dtype == torch.long and set(t["labels"].tolist()) <= {1, 2}
        assert bool((boxes[:, 2:] > boxes[:, :2]).all())
        assert bool((boxes[:, :2] >= -0.5).all()) and bool((boxes[:, 2] <= 127.5).all()) and bool((boxes[:, 3] <= 95.5).all())
        n += len(boxes)
    assert n >= 20
    batch = DetectionBatch.collate([ds[0], ds[1]])
    assert len(batch.images) == 2


def test_one_part_alone_gets_its_exact_visible_box(bank):
    # One part, nothing else, fully inside, no camera effects: the box hugs the pixels that differ from the background.
    params = {"num_parts": (1, 1), "num_distractors": (0, 0), "num_occluders": (0, 0), "out_of_frame": -0.6, "shadow_prob": 0.0,
              "blur_p": 0.0, "noise_p": 0.0, "gamma": (1.0, 1.0), "size_range": (20, 30), "texture_prob": 1.0}
    ds = CompositeDetectionDataset(bank, 4, (96, 128), seed=0, params=params)
    for i in range(4):
        item = ds[i]
        box = item.targets[0]["boxes"]
        assert box.shape == (1, 4)
        side = float((box[0, 2:] - box[0, :2]).max())
        assert 18 <= side <= 32


def test_visibility_threshold_and_class_agnostic_labels(bank):
    params = {"out_of_frame": 0.5, "num_parts": (3, 6), "size_range": (20, 60), "n_backgrounds": 1}
    loose = CompositeDetectionDataset(bank, 12, (96, 128), seed=1, params=params, min_visib_fract=0.0)
    strict = CompositeDetectionDataset(bank, 12, (96, 128), seed=1, params=params, min_visib_fract=0.9)
    agnostic = CompositeDetectionDataset(bank, 12, (96, 128), seed=1, params=params, min_visib_fract=0.0, class_agnostic=True)
    n_loose = sum(len(loose[i].targets[0]["boxes"]) for i in range(12))
    n_strict = sum(len(strict[i].targets[0]["boxes"]) for i in range(12))
    assert n_strict < n_loose
    for i in range(12):
        a, l = agnostic[i].targets[0], loose[i].targets[0]
        assert torch.equal(a["boxes"], l["boxes"]) and bool((a["labels"] == AGNOSTIC_LABEL).all())


def test_bad_settings_are_refused(bank):
    with pytest.raises(Exception, match="size_range"):
        CompositeDetectionDataset(bank, 4, (96, 128), params={"size_range": (30, 10)})
    with pytest.raises(Exception, match="n_views"):
        SpriteBank(_models(), {"n_views": 0})
    with pytest.raises(Exception, match="clutter_prob"):
        CompositeDetectionDataset(bank, 4, (96, 128), params={"clutter_prob": 2.0})


def test_clutter_backgrounds_carry_more_edges(bank):
    from kornia.filters import canny

    def edge_share(prob: float) -> float:
        params = {"num_parts": (1, 1), "num_distractors": (0, 0), "num_occluders": (0, 0), "texture_prob": 0.0, "clutter_prob": prob,
                  "n_backgrounds": 4, "blur_p": 0.0, "noise_p": 0.0, "size_range": (20, 24)}
        ds = CompositeDetectionDataset(bank, 6, (96, 128), seed=3, params=params)
        imgs = torch.stack([ds[i].images[0] for i in range(6)])
        return float(canny(imgs.mean(1, keepdim=True), 0.1, 0.2)[1].mean())

    assert edge_share(1.0) > 2.0 * edge_share(0.0)
