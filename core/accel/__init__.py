"""Acceleration structures: the search half of the two-phase mesh intersection
(which triangle, without gradients). The differentiable second phase lives with the
surfaces (`core.surfaces.triangles`)."""
from .bvh import TorchBVH, brute_force_search, update_best
from .embree import EmbreeIndex, embree_available

__all__ = ["TorchBVH", "EmbreeIndex", "embree_available", "brute_force_search", "update_best"]
