"""Which objects a network was trained on: a mesh fingerprint and the records a checkpoint carries.

A detector's labels are obj_ids and the pose stages look up diameters, extents and symmetries by
obj_id, so a checkpoint is only meaningful with the objects it was trained on. Each record names
an object (id, name) and pins its geometry (:func:`mesh_hash`) and symmetries; loading compares the
given objects with them (:func:`check_object_set`) or rebuilds built-in parts by name
(:func:`models_from_records`).
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from kspecpose.objects.model import ObjectModel

# The checkpoint key (Lightning keeps extra top-level keys that on_save_checkpoint adds).
OBJECT_SET_KEY = "kspecpose_objects"
OBJECT_SET_VERSION = 1


class ObjectSetMismatchError(ValueError):
    """The objects given do not match those a checkpoint (or dataset) was made with; the message says which differ."""


def hash_mesh_bytes(h: Any, model: Any) -> None:
    """Feed a mesh's exact vertex (float64) and face (int64) bytes, each after its shape, into the hash ``h``.

    The key of caches whose content depends on the mesh as indexed (a sampling seeded over its faces), where
    :func:`mesh_hash`'s order-independent float32 hash would be too forgiving.

    Example:
        >>> import hashlib, trimesh
        >>> a, b = hashlib.sha256(), hashlib.sha256()
        >>> box = ObjectModel.from_trimesh(trimesh.creation.box((20., 20., 20.)))
        >>> hash_mesh_bytes(a, box); hash_mesh_bytes(b, box)
        >>> a.hexdigest() == b.hexdigest()
        True
    """
    for arr in (np.asarray(model.vertices, dtype=np.float64), np.asarray(model.faces, dtype=np.int64)):
        arr = np.ascontiguousarray(arr)
        h.update(str(arr.shape).encode())
        h.update(arr.tobytes())


def mesh_hash(model: Any) -> str:
    """SHA-256 of a mesh's triangles, at float32 precision and independent of vertex and face order.

    Float32, because BOP PLY files store float32 vertices: a model and its PLY copy (what
    ``kspecpose generate`` writes) hash alike. Sorting the corners of each triangle, then the
    triangles, makes the hash a property of the surface, not of how a file indexes it.

    Args:
        model: an :class:`~kspecpose.objects.ObjectModel` (or anything with ``vertices`` (V, 3) and ``faces`` (F, 3)).

    Returns:
        64 hex digits.

    Example:
        >>> import trimesh
        >>> box = trimesh.creation.box((20., 20., 20.))
        >>> a = ObjectModel.from_trimesh(box)
        >>> shuffled = ObjectModel.from_trimesh(trimesh.Trimesh(box.vertices, box.faces[::-1], process=False))
        >>> b = ObjectModel.from_trimesh(trimesh.creation.box((20., 20., 21.)))
        >>> mesh_hash(a) == mesh_hash(shuffled), mesh_hash(a) == mesh_hash(b)
        (True, False)
    """
    # ``+ 0.0`` turns -0.0 into 0.0: equal values, equal bits.
    v = np.asarray(model.vertices, dtype=np.float64).astype(np.float32) + np.float32(0.0)
    f = np.asarray(model.faces, dtype=np.int64)
    # Bit patterns of float32 order like the values for non-negative numbers only; any total order works here.
    corners = v[f].view(np.int32).reshape(-1, 3, 3)  # (F, 3 corners, xyz)
    flat = corners.reshape(-1, 3)
    rank = np.empty(len(flat), dtype=np.int64)
    rank[np.lexsort(flat.T[::-1])] = np.arange(len(flat))
    order = np.argsort(rank.reshape(-1, 3), axis=1)
    tris = np.take_along_axis(corners, order[:, :, None], axis=1).reshape(-1, 9)
    tris = tris[np.lexsort(tris.T[::-1])]
    h = hashlib.sha256(b"kspecpose-mesh-v1")
    h.update(str(tris.shape).encode())
    h.update(np.ascontiguousarray(tris).tobytes())
    return h.hexdigest()


def plain_symmetries(symmetries: Mapping[str, Any] | None) -> dict[str, Any]:
    """BOP symmetries as plain lists of floats (storable in a checkpoint loaded with ``weights_only=True``)."""
    sym = symmetries or {}
    out: dict[str, Any] = {
        "symmetries_discrete": [[float(x) for x in np.asarray(s, dtype=np.float64).reshape(-1)] for s in sym.get("symmetries_discrete", []) or []],
        "symmetries_continuous": [
            {
                "axis": [float(x) for x in np.asarray(s["axis"], dtype=np.float64).reshape(3)],
                "offset": [float(x) for x in np.asarray(s.get("offset", [0.0, 0.0, 0.0]), dtype=np.float64).reshape(3)],
            }
            for s in sym.get("symmetries_continuous", []) or []
        ],
    }
    return out


def same_symmetries(a: Mapping[str, Any] | None, b: Mapping[str, Any] | None, atol_mm: float = 1e-3) -> bool:
    """Whether two BOP symmetry sets are the same (as sets; rotations to 1e-6, translations to ``atol_mm``).

    Example:
        >>> z = {"symmetries_continuous": [{"axis": [0, 0, 2], "offset": [0, 0, 0]}]}
        >>> same_symmetries(z, {"symmetries_continuous": [{"axis": [0, 0, 1]}]}), same_symmetries(z, None)
        (True, False)
    """
    pa, pb = plain_symmetries(a), plain_symmetries(b)

    def close(x: np.ndarray, y: np.ndarray) -> bool:
        return bool(np.allclose(x[:3, :3], y[:3, :3], atol=1e-6) and np.allclose(x[:3, 3], y[:3, 3], atol=atol_mm))

    da = [np.asarray(s).reshape(4, 4) for s in pa["symmetries_discrete"]]
    db = [np.asarray(s).reshape(4, 4) for s in pb["symmetries_discrete"]]
    if len(da) != len(db) or not all(any(close(x, y) for y in db) for x in da):
        return False

    def axes(p: dict[str, Any]) -> list[tuple[np.ndarray, np.ndarray]]:
        out = []
        for s in p["symmetries_continuous"]:
            ax = np.asarray(s["axis"])
            out.append((ax / np.linalg.norm(ax), np.asarray(s["offset"])))
        return out

    ca, cb = axes(pa), axes(pb)
    # An axis and its opposite describe the same continuous symmetry.
    match = lambda x, y: (np.allclose(x[0], y[0], atol=1e-6) or np.allclose(x[0], -y[0], atol=1e-6)) and np.allclose(x[1], y[1], atol=atol_mm)  # noqa: E731
    return len(ca) == len(cb) and all(any(match(x, y) for y in cb) for x in ca)


@dataclass
class ObjectRecord:
    """One object as a checkpoint remembers it.

    Attributes:
        obj_id: BOP object id (the detector's label); name: the part's name.
        mesh_sha256: :func:`mesh_hash` of its mesh (mm).
        symmetries: its BOP symmetries, plain lists (:func:`plain_symmetries`).
        source: the mesh file it came from, if any (for messages only).
    """

    obj_id: int
    name: str
    mesh_sha256: str
    symmetries: dict[str, Any] = field(default_factory=dict)
    source: str | None = None

    @classmethod
    def of(cls, model: ObjectModel) -> "ObjectRecord":
        return cls(int(model.obj_id), str(model.name), mesh_hash(model), plain_symmetries(model.symmetries), model.source)

    def to_dict(self) -> dict[str, Any]:
        return {"obj_id": self.obj_id, "name": self.name, "mesh_sha256": self.mesh_sha256, "symmetries": self.symmetries, "source": self.source}

    def describe(self) -> str:
        return f"{self.obj_id} {self.name!r} (mesh {self.mesh_sha256[:12]})"


def object_set_entry(models: Mapping[int, ObjectModel]) -> dict[str, Any]:
    """The checkpoint entry for ``{obj_id: ObjectModel}``: plain values only (``torch.load(weights_only=True)``)."""
    return {"version": OBJECT_SET_VERSION, "objects": [r.to_dict() for r in object_records(models)]}


def records_from_entry(entry: Any, where: str) -> list[ObjectRecord]:
    """Parse a checkpoint's :data:`OBJECT_SET_KEY` entry.

    Raises:
        ObjectSetMismatchError: a malformed entry, naming ``where``.
    """
    if not isinstance(entry, Mapping) or not isinstance(entry.get("objects"), Sequence):
        raise ObjectSetMismatchError(f"{where}: malformed '{OBJECT_SET_KEY}' entry (expected {{'version', 'objects': [...]}})")
    out = []
    for i, r in enumerate(entry["objects"]):
        try:
            out.append(ObjectRecord(int(r["obj_id"]), str(r["name"]), str(r["mesh_sha256"]), dict(r.get("symmetries") or {}), r.get("source")))
        except (KeyError, TypeError, ValueError) as exc:
            raise ObjectSetMismatchError(f"{where}: '{OBJECT_SET_KEY}' object {i} is malformed ({exc!r})") from None
    return out


def object_records(models: Mapping[int, ObjectModel]) -> list[ObjectRecord]:
    """One :class:`ObjectRecord` per model, by obj_id (the mapping's key)."""
    out = []
    for k in sorted(models, key=int):
        r = ObjectRecord.of(models[k])
        r.obj_id = int(k)
        out.append(r)
    return out


def check_object_set(records: Sequence[ObjectRecord], models: Mapping[int, ObjectModel] | Sequence[ObjectRecord], where: str) -> None:
    """Refuse objects a checkpoint was not trained on.

    Every given object must be one of the records (a subset is fine) with the same mesh and
    symmetries; names may differ (a BOP copy of a dataset may lack the names file).

    Args:
        records: what the checkpoint was trained on.
        models: the objects given, as ``{obj_id: ObjectModel}`` or as records.

    Raises:
        ObjectSetMismatchError: naming ``where`` and each differing id, name and mesh hash.
    """
    given = object_records(models) if isinstance(models, Mapping) else list(models)
    saved = {r.obj_id: r for r in records}
    problems = []
    for got in given:
        r = saved.get(got.obj_id)
        if r is None:
            problems.append(f"object {got.describe()} is not among the trained objects")
        elif r.mesh_sha256 != got.mesh_sha256:
            problems.append(f"object {got.obj_id}: given {got.describe()}{_from(got)}, trained on {r.describe()}{_from(r)}: the meshes differ")
        elif not same_symmetries(r.symmetries, got.symmetries):
            hint = (" (none were given: ObjectModel.from_file sets no symmetries; give detect_symmetries(model)'s, or load "
                    "the dataset's models folder, whose models_info.json holds those it trained with)"
                    if not (got.symmetries or {}).get("symmetries_discrete") and not (got.symmetries or {}).get("symmetries_continuous") else "")
            problems.append(f"object {got.obj_id} {got.name!r}: its symmetries differ from those it was trained with "
                            f"({_count_syms(r.symmetries)} trained, {_count_syms(got.symmetries)} given){hint}")
    if problems:
        trained = ", ".join(r.describe() for r in records)
        raise ObjectSetMismatchError(
            f"{where}: trained on objects [{trained}]; " + "; ".join(problems) + ". Pass the objects it was trained on (objects=...)"
        )


def _count_syms(symmetries: Mapping[str, Any] | None) -> str:
    s = dict(symmetries or {})
    return f"{len(s.get('symmetries_discrete') or [])} discrete, {len(s.get('symmetries_continuous') or [])} continuous"


def _from(r: ObjectRecord) -> str:
    return f" from {r.source}" if r.source else ""


def models_from_records(records: Sequence[ObjectRecord], where: str) -> dict[int, ObjectModel]:
    """Rebuild the objects a checkpoint names: built-in parts by name, checked against the stored mesh hash.

    Raises:
        ObjectSetMismatchError: an object that is not a built-in part (or whose built-in mesh changed):
            the message asks for ``objects=``.
    """
    from kspecpose.objects.builtin import BUILTIN_NAMES, builtin

    out: dict[int, ObjectModel] = {}
    missing = []
    for r in records:
        if r.name not in BUILTIN_NAMES:
            missing.append(f"{r.describe()}{_from(r)} is not a built-in part")
            continue
        m = builtin(r.name)
        if mesh_hash(m) != r.mesh_sha256:
            missing.append(f"{r.describe()} differs from the built-in {r.name!r} mesh (mesh {mesh_hash(m)[:12]})")
            continue
        if int(m.obj_id) != r.obj_id:
            m.obj_id = r.obj_id
        out[r.obj_id] = m
    if missing:
        raise ObjectSetMismatchError(
            f"{where}: cannot rebuild the objects it was trained on: " + "; ".join(missing)
            + ". Pass them with objects= (mesh files or the dataset's BOP models folder)"
        )
    return out


__all__ = [
    "OBJECT_SET_KEY",
    "ObjectRecord",
    "ObjectSetMismatchError",
    "check_object_set",
    "mesh_hash",
    "models_from_records",
    "object_records",
    "object_set_entry",
    "plain_symmetries",
    "records_from_entry",
    "same_symmetries",
]
