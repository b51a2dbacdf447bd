"""A plane, infinite or bounded by an aperture (a window, a stop)."""
import torch

from .. import _checks, compiled, kernels
from ..ray import Hit
from ..geometry import orthonormal_frame, revolve, rectangle_corners
from .aperture import Circular, Rectangular
from .base import Surface, Tessellation, leaving_mask, make_hit


class Plane(Surface):
    """The plane through `point` with normal `normal` (any length, made unit).

    aperture: None (infinite), or a `core.surfaces.aperture` shape in the plane's frame
    (x along `right = up x normal`, y along `up`, the `up` hint as for the detector); a
    ray outside it misses. `front` is true for rays meeting the side the normal points to.
    """

    smooth = False
    kind = "plane"

    def __init__(self, point, normal, aperture=None, up=None):
        self.point = _checks.points(_checks.geometry(point, "point"), "point")[0]
        normal = _checks.points(normal, "normal", like=self.point)[0]
        if not bool(torch.any(normal != 0)):
            raise ValueError("normal: expected a non-zero vector, got zeros")
        up = None if up is None else _checks.points(up, "up", like=self.point)[0]
        self.right, self.up, self.normal = orthonormal_frame(normal, up)
        self.aperture = aperture

    def local(self, points):
        """(x, y) of points in the plane's frame."""
        rel = points - self.point
        return kernels.dot3(rel, self.right), kernels.dot3(rel, self.up)

    def intersect(self, rays, leaving=None):
        if compiled.wanted(len(rays), rays.origin, rays.direction, self.point, self.normal):
            return self._compiled_intersect(rays, leaving)
        t, den = kernels.plane_intersect(rays.origin, rays.direction, self.point, self.normal)
        # A start point computed on the plane is off it by the rounding of its coordinates.
        scale = kernels.inf_norm(rays.origin - self.point) + self.point.abs().amax()
        # |d.n| within a few ulps of 0 is a ray parallel to the plane (its t is rounding only).
        mask = (den.abs() > 4 * kernels.eps(t)) & (t > kernels.SELF_HIT_ULPS * kernels.eps(t) * scale)
        # A ray leaving the plane never meets it again (a line crosses a plane once).
        mask = mask & ~leaving_mask(leaving, len(rays), rays.device)
        t = torch.where(mask, t, torch.zeros_like(t))
        if self.aperture is not None:
            mask = mask & self.aperture.contains(*self.local(rays.at(t)))
            t = torch.where(mask, t, torch.zeros_like(t))
        return make_hit(rays, t, mask, self.normal.expand_as(rays.origin))

    def _compiled_intersect(self, rays, leaving):
        """`intersect` with the plane's part in one compiled loop (`core.compiled`), the
        aperture's test in torch (any aperture)."""
        t, point, mask, front, x, y = compiled.plane_surface(self, rays.origin, rays.direction, leaving)
        if self.aperture is not None:
            inside = self.aperture.contains(x, y)
            if not kernels.allof(inside | ~mask):  # (those outside: misses, t = 0 and the start as point)
                mask = mask & inside
                t = torch.where(mask, t, 0.0)
                point = torch.where(mask.unsqueeze(-1), point, rays.origin)
                front = front & mask
        normal = self.normal.expand_as(rays.origin)
        if kernels.allof(mask):
            return Hit(t, point, normal, mask, front, torch.zeros_like(mask, dtype=torch.long))
        return Hit(torch.where(mask, t, float("inf")), point, normal, mask, front, torch.where(mask, 0, -1))

    def residual(self, points, index=None):
        return kernels.dot3(points - self.point, self.normal).abs()

    def bounds(self):
        bounded = self.aperture is not None and not self.aperture.outside  # a stop's plane is infinite
        reach = self.aperture.radius() if bounded else float("inf")
        return self.point - reach, self.point + reach

    def tessellate(self, detail=None):
        """The aperture's shape (a stop: a ring or frame around its opening, out to
        `detail` or twice the opening; an aperture with its own `plate`, such as
        `Openings`, as it draws itself); an infinite plane: a square of side `detail` (10)."""
        point, right, up, normal = (v.detach().double().cpu() for v in (self.point, self.right, self.up, self.normal))
        ap = self.aperture
        plate = None if ap is None else ap.plate(detail)
        if plate is not None:  # an aperture that draws itself (several openings: a plate with holes)
            xy, faces = plate
            return Tessellation(point + xy[:, :1] * right + xy[:, 1:2] * up, faces, None)
        if isinstance(ap, Circular):
            outer = float(detail) if ap.outside and detail else (2 * ap.r if ap.outside else ap.r)
            rings = [(ap.r, outer)] if ap.outside else [(ap.inner, ap.r)]
            inner, r = rings[0]
            v, f, _ = revolve([[inner, 0.0], [r, 0.0]], segments=128)
            v = point + v[:, :1] * right + v[:, 1:2] * up
            return Tessellation(v, f, None)
        if isinstance(ap, Rectangular) and not ap.outside:
            corners = rectangle_corners(point, normal, (ap.width, ap.height), up)
            return Tessellation(corners, torch.tensor([[0, 1, 2], [0, 2, 3]]), None)
        if isinstance(ap, Rectangular):
            size = float(detail) if detail else 2 * max(ap.width, ap.height)
            inner = rectangle_corners(point, normal, (ap.width, ap.height), up)
            outer = rectangle_corners(point, normal, (size, size), up)
            v = torch.cat((inner, outer))
            f = [[i, (i + 1) % 4, 4 + (i + 1) % 4] for i in range(4)] + [[i, 4 + (i + 1) % 4, 4 + i] for i in range(4)]
            return Tessellation(v, torch.tensor(f), None)
        size = 10.0 if detail is None else float(detail)
        return Tessellation(rectangle_corners(point, normal, (size, size), up), torch.tensor([[0, 1, 2], [0, 2, 3]]), None)
