"""Object models: meshes in mm with diameter, surface samples, sharp edges and BOP symmetries."""

from kspecpose.objects.model import ObjectModel, ObjectModelError

__all__ = ["ObjectModel", "ObjectModelError"]
