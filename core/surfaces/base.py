"""The Surface interface: the one thing the tracer, scene files, error figures and the
Blender bridge know about a shape."""
import copy
from typing import NamedTuple, Optional

import torch

from .. import kernels
from ..ray import Hit
from .aperture import Aperture


class Tessellation(NamedTuple):
    """Triangles for drawing: `vertices [V, 3]`, `faces [F, 3]` (right-hand rule gives the
    surface's normal side), `normals [V, 3]` (smooth shading) or None (flat), and `error`:
    the measured largest distance of the drawn triangles from the true surface, for
    surfaces drawn to an error bound (None where the drawing is exact or not measured)."""

    vertices: torch.Tensor
    faces: torch.Tensor
    normals: Optional[torch.Tensor] = None
    error: Optional[float] = None


class Surface:
    """A shape rays can hit. Subclasses give:

    - `intersect(rays, leaving=None) -> Hit`: the nearest hit in front of each ray.
      `leaving` `[m]` (long, or None) is the primitive each ray starts on and leaves
      (-1: none); a ray leaving a surface never hits that primitive again at t ~ 0.
    - `residual(points, index=None) -> [m]`: distance of points from the surface (the
      trace's error figure), `index` the primitive of each point.
    - `bounds() -> (lo [3], hi [3])`: an axis-aligned box holding the surface.
    - `tessellate(detail=None) -> Tessellation`: triangles for drawing.
    - `to(dtype=None, device=None)`: the same surface in another dtype or device.
    Differentiable with respect to every float parameter; a miss puts no NaN into the
    gradients of the others.
    """

    smooth = True  # drawn with smooth normals (False: flat faces)
    kind = "surface"  # the name the Blender bridge gives its objects' odak_kind
    convex = False  # True: a closed convex solid, which a ray leaving it outward never meets again

    def intersect(self, rays, leaving=None) -> Hit:
        raise NotImplementedError

    def residual(self, points, index=None):
        raise NotImplementedError

    def bounds(self):
        raise NotImplementedError

    def tessellate(self, detail=None) -> Tessellation:
        raise NotImplementedError

    @property
    def dtype(self):
        return next(v for v in vars(self).values() if isinstance(v, torch.Tensor) and v.is_floating_point()).dtype

    @property
    def device(self):
        return next(v for v in vars(self).values() if isinstance(v, torch.Tensor)).device

    def to(self, dtype=None, device=None):
        """A shallow copy whose floating tensors (and apertures) are cast; `self` when nothing changes.
        Casting is differentiable: gradients reach the original parameters."""
        if (dtype is None or dtype == self.dtype) and (device is None or torch.device(device) == self.device):
            return self
        out = copy.copy(self)
        for name, value in vars(self).items():
            if isinstance(value, torch.Tensor):
                setattr(out, name, value.to(device=device, dtype=dtype if value.is_floating_point() else None))
            elif isinstance(value, Aperture):
                setattr(out, name, value.to(dtype, device))
        return out


def make_hit(rays, t, mask, normal, index=None, point=None):
    """A `Hit` from per-ray `t`, `mask` and `normal` `[m, 3]`: misses get t = inf, their
    start point as point (no inf in later arithmetic) and index -1. `point`: the hit
    points where the caller has them, `rays.at(t)` with t = 0 for the misses."""
    front = kernels.dot3(rays.direction, normal) < 0
    if kernels.allof(mask):  # every ray hits: nothing to mask
        index = torch.zeros_like(mask, dtype=torch.long) if index is None else index
        return Hit(t, rays.at(t) if point is None else point, normal, mask, front, index)
    if point is None:
        point = rays.at(torch.where(mask, t, torch.zeros_like(t)))
    t = torch.where(mask, t, torch.full_like(t, float("inf")))
    index = torch.zeros_like(mask, dtype=torch.long) if index is None else index
    return Hit(t, point, normal, mask, front & mask, torch.where(mask, index, torch.full_like(index, -1)))


def leaving_mask(leaving, m, device):
    """`leaving` as a boolean `[m]` (true: the ray starts on this surface's primitive 0)."""
    if leaving is None:
        return torch.zeros(m, dtype=torch.bool, device=device)
    return leaving >= 0
