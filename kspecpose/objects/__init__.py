"""Object models: meshes in mm with diameter, surface samples, sharp edges and BOP symmetries.

Also the paper's five built-in parts (:func:`builtin`) and automatic symmetry detection
(:func:`detect_symmetries`).
"""

from kspecpose.objects.builtin import BUILTIN_NAMES, builtin, builtin_models
from kspecpose.objects.model import ObjectModel, ObjectModelError
from kspecpose.objects.symmetry_detection import NearSymmetry, detect_symmetries, near_symmetries, symmetry_error

__all__ = [
    "BUILTIN_NAMES",
    "ObjectModel",
    "ObjectModelError",
    "builtin",
    "builtin_models",
    "NearSymmetry",
    "detect_symmetries",
    "near_symmetries",
    "symmetry_error",
]
