"""Object registry: procedural meshes, the envpool object meshes, and mesh files."""

from fbi_data.objects.decompose import convex_decomposition
from fbi_data.objects.registry import (
    PROCEDURAL_OBJECTS,
    ObjectAsset,
    ObjectError,
    get_object,
    list_objects,
    procedural_object,
)

__all__ = [
    "ObjectAsset",
    "ObjectError",
    "PROCEDURAL_OBJECTS",
    "get_object",
    "list_objects",
    "procedural_object",
    "convex_decomposition",
]
