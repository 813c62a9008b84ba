"""Object models: meshes in mm with diameter, surface samples, sharp edges and BOP symmetries.

Also the paper's five built-in parts (:func:`builtin`) and automatic symmetry detection
(:func:`detect_symmetries`).
"""

from kspecpose.objects.builtin import BUILTIN_NAMES, builtin, builtin_models
from kspecpose.objects.model import ObjectModel, ObjectModelError, check_mm_size
from kspecpose.objects.object_set import ObjectRecord, ObjectSetMismatchError, check_object_set, mesh_hash, models_from_records
from kspecpose.objects.near_symmetry import NearSymmetry, near_symmetries
from kspecpose.objects.near_symmetry_cache import load_or_find_near_symmetries
from kspecpose.objects.symmetry_detection import detect_symmetries, symmetry_error

__all__ = [
    "BUILTIN_NAMES",
    "ObjectModel",
    "ObjectModelError",
    "ObjectRecord",
    "ObjectSetMismatchError",
    "builtin",
    "builtin_models",
    "NearSymmetry",
    "check_mm_size",
    "check_object_set",
    "detect_symmetries",
    "mesh_hash",
    "near_symmetries",
    "load_or_find_near_symmetries",
    "models_from_records",
    "symmetry_error",
]
