"""Surfaces: each has `intersect(rays) -> Hit`, built on the kernels."""
import torch

from . import _checks, kernels
from .ray import Hit, Rays


def _hit(rays, t, mask, normal, index):
    t = torch.where(mask, t, torch.full_like(t, float("inf")))
    # Points of misses are set to the origin so that no inf enters later arithmetic.
    point = rays.at(torch.where(mask, t, torch.zeros_like(t)))
    front = kernels.dot(rays.direction, normal) < 0
    return Hit(t, point, normal, mask, front & mask, torch.where(mask, index, torch.full_like(index, -1)))


class Sphere:
    """A sphere; `center` `[3]`, `radius` a number or 0-d tensor (both may require grad)."""

    def __init__(self, center, radius):
        self.center = _checks.points(center, "center")[0]
        self.radius = _checks.as_tensor(radius, "radius", like=self.center).reshape(())
        if not torch.all(self.radius > 0):
            raise ValueError(f"radius: expected a positive number, got {self.radius.item()}")

    def intersect(self, rays: Rays) -> Hit:
        t, mask = kernels.sphere_intersect(rays.origin, rays.direction, self.center, self.radius)
        point = rays.at(torch.where(mask, t, torch.zeros_like(t)))
        normal = kernels.sphere_normal(point, self.center, self.radius)
        return _hit(rays, t, mask, normal, torch.zeros_like(t, dtype=torch.long))


class Plane:
    """An infinite plane through `point` with normal `normal` (any length)."""

    def __init__(self, point, normal):
        self.point = _checks.points(point, "point")[0]
        self.normal = kernels.normalize(_checks.points(normal, "normal", like=self.point)[0])
        if not torch.any(self.normal != 0):
            raise ValueError("normal: expected a non-zero vector, got zeros")

    def intersect(self, rays: Rays) -> Hit:
        t, den = kernels.plane_intersect(rays.origin, rays.direction, self.point, self.normal)
        scale = (rays.origin - self.point).abs().amax(-1) + self.point.abs().amax()
        mask = (den != 0) & (t > kernels.SELF_HIT_ULPS * kernels.eps(t) * scale)
        t = torch.where(mask, t, torch.zeros_like(t))
        return _hit(rays, t, mask, self.normal.expand_as(rays.origin), torch.zeros_like(t, dtype=torch.long))


class Triangles:
    """A few triangles `[T, 3, 3]` searched exhaustively (nearest hit per ray).

    For meshes of many triangles use the mesh surface, which searches with an
    acceleration structure; this one is the simple reference.
    """

    def __init__(self, triangles):
        triangles = _checks.as_tensor(triangles, "triangles")
        if triangles.ndim == 2:
            triangles = triangles.unsqueeze(0)
        if triangles.ndim != 3 or tuple(triangles.shape[1:]) != (3, 3):
            raise _checks.shape_error("triangles", "[3, 3] or [T, 3, 3]", triangles)
        self.triangles = triangles

    def intersect(self, rays: Rays, chunk=1 << 22) -> Hit:
        tri = self.triangles
        best_t = torch.full((len(rays),), float("inf"), dtype=rays.dtype, device=rays.device)
        best_i = torch.full((len(rays),), -1, dtype=torch.long, device=rays.device)
        step = max(1, chunk // max(1, len(rays)))
        with torch.no_grad():
            for start in range(0, tri.shape[0], step):
                part = tri[start:start + step]
                t, _, _ = kernels.triangle_intersect(rays.origin[:, None], rays.direction[:, None],
                                                     part[None, :, 0], part[None, :, 1], part[None, :, 2])
                t_min, i_min = t.min(dim=1)
                better = t_min < best_t
                best_t = torch.where(better, t_min, best_t)
                best_i = torch.where(better, i_min + start, best_i)
        return hit_on_triangles(rays, tri, best_i)


def hit_on_triangles(rays, triangles, index):
    """Differentiable hit record of each ray with its chosen triangle (`index` -1: miss).

    The second phase of every triangle search: the choice of triangle is made without
    gradients; here the hit is recomputed for that triangle alone, so gradients cost
    O(rays) and reach ray origins, directions and vertices.
    """
    chosen = triangles[index.clamp(min=0)]
    t, _, mask = kernels.triangle_intersect(rays.origin, rays.direction, chosen[:, 0], chosen[:, 1], chosen[:, 2])
    mask = mask & (index >= 0)
    normal = kernels.triangle_normal(chosen[:, 0], chosen[:, 1], chosen[:, 2])
    normal = torch.where(mask.unsqueeze(-1), normal, torch.zeros_like(normal))
    return _hit(rays, torch.where(mask, t, torch.zeros_like(t)), mask, normal, index)
