"""A whole sphere, solved in closed form (`kernels.sphere_intersect`)."""
import torch

from .. import _checks, kernels
from ..geometry import icosphere
from .base import Surface, Tessellation, leaving_mask, make_hit


class Sphere(Surface):
    """A sphere; `center` `[3]`, `radius` a number > 0 or 0-d tensor (both may require grad).
    Normals point outward; `front` is true for rays that enter it."""

    kind = "sphere"
    convex = True  # a ray leaving it outward never meets it again

    def __init__(self, center, radius):
        self.center = _checks.points(_checks.geometry(center, "center"), "center")[0]
        self.radius = _checks.as_tensor(radius, "radius", like=self.center).reshape(())
        if not bool(self.radius > 0):
            raise ValueError(f"radius: expected a positive number, got {float(self.radius)}")

    def intersect(self, rays, leaving=None):
        t, mask = kernels.sphere_intersect(rays.origin, rays.direction, self.center, self.radius)
        leave = leaving_mask(leaving, len(rays), rays.device)
        if kernels.anyof(leave):
            # A ray leaving the sphere meets it again only at the other root of the
            # quadratic, -2 f.d / d.d (the product of the roots is ~0 for it).
            f = rays.origin - self.center
            dd = kernels.dot3(rays.direction, rays.direction)
            other = -2.0 * kernels.dot3(f, rays.direction) / dd
            tolerance = kernels.SELF_HIT_ULPS * kernels.eps(other) * (kernels.inf_norm(f) + kernels.inf_norm(rays.origin)) / dd.sqrt()
            t = torch.where(leave, other, t)
            mask = torch.where(leave, other > tolerance, mask)
        t = torch.where(mask, t, torch.zeros_like(t))
        point = rays.at(t)
        return make_hit(rays, t, mask, kernels.sphere_normal(point, self.center, self.radius))

    def residual(self, points, index=None):
        return ((points - self.center).norm(dim=-1) - self.radius).abs()

    def bounds(self):
        return self.center - self.radius, self.center + self.radius

    def tessellate(self, detail=None):
        unit, faces = icosphere(4 if detail is None else int(detail), dtype=torch.float64)
        center, radius = self.center.detach().double().cpu(), float(self.radius)
        return Tessellation(center + radius * unit, faces, unit)
