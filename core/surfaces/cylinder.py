"""A finite open tube: the edge of a lens."""
import math

import torch

from .. import _checks, kernels
from ..geometry import orthonormal_frame, revolve
from .base import Surface, Tessellation, make_hit


class Cylinder(Surface):
    """The tube x^2 + y^2 = radius^2 for z0 <= z <= z1 in the frame of `position` and
    `axis` (z along the axis). Normals point outward, away from the axis."""

    kind = "cylinder"

    def __init__(self, radius, z0, z1, position=(0.0, 0.0, 0.0), axis=(0.0, 0.0, 1.0), up=None):
        self.position = _checks.points(_checks.geometry(position, "position"), "position")[0]
        like = self.position
        self.radius = _checks.as_tensor(radius, "radius", like=like).reshape(())
        if not bool(self.radius > 0):
            raise ValueError(f"radius: expected a number > 0, got {float(self.radius)}")
        self.z0 = _checks.as_tensor(z0, "z0", like=like).reshape(())
        self.z1 = _checks.as_tensor(z1, "z1", like=like).reshape(())
        if not bool(self.z1 >= self.z0):
            raise ValueError(f"z1: expected a number >= z0 = {float(self.z0)}, got {float(self.z1)}")
        axis = _checks.points(axis, "axis", like=like)[0]
        self.right, self.up, self.axis = orthonormal_frame(axis, None if up is None else _checks.points(up, "up", like=like)[0])

    def _frame(self):
        return torch.stack((self.right, self.up, self.axis), 1)

    def local_intersect(self, o, d, leaving=None):
        """Nearest hit `(t, mask)` for origins and directions in the local frame."""
        oc, dc = kernels.columns(o), kernels.columns(d)
        t1, t2, real = kernels.cylinder_roots(oc, dc, self.radius)
        scale = torch.maximum(torch.maximum(oc[0].abs(), oc[1].abs()), oc[2].abs()) + self.radius
        tolerance = kernels.SELF_HIT_ULPS * kernels.eps(t1) * scale

        def valid(t):
            z = torch.addcmul(oc[2], t, dc[2])
            return real & (t > tolerance) & (z >= self.z0) & (z <= self.z1)

        ok1, ok2 = valid(t1), valid(t2)
        if leaving is not None:
            ok1, ok2 = ok1 & ~leaving, ok2 & ~leaving  # a ray leaving the tube outward never meets it again
        t = torch.where(ok1, t1, torch.where(ok2, t2, torch.zeros_like(t1)))
        return t, ok1 | ok2

    def intersect(self, rays, leaving=None):
        frame = self._frame()
        o, d = (rays.origin - self.position) @ frame, rays.direction @ frame
        t, mask = self.local_intersect(o, d, None if leaving is None else leaving >= 0)
        p = torch.addcmul(o, t.unsqueeze(-1), d)
        n = torch.stack((p[:, 0], p[:, 1], torch.zeros_like(p[:, 0])), -1) / self.radius
        return make_hit(rays, t, mask, n @ frame.T)

    def residual(self, points, index=None):
        p = (points - self.position) @ self._frame()
        return (torch.sqrt(p[:, 0] ** 2 + p[:, 1] ** 2) - self.radius).abs()

    def bounds(self):
        r = float(self.radius)
        corners = torch.tensor([[x, y, z] for x in (-r, r) for y in (-r, r) for z in (float(self.z0), float(self.z1))],
                               dtype=self.position.dtype, device=self.position.device)
        world = self.position + corners @ self._frame().T
        return world.amin(0), world.amax(0)

    def tessellate(self, detail=None):
        r, z0, z1 = float(self.radius), float(self.z0), float(self.z1)
        # A profile running along +z at r faces -r by revolve's rule; reverse it to face outward.
        vertices, faces, normals = revolve([[r, z1], [r, z0]], [[1.0, 0.0], [1.0, 0.0]], 128 if detail is None else int(detail))
        frame = self._frame().detach().double().cpu()
        return Tessellation(self.position.detach().double().cpu() + vertices @ frame.T, faces, normals @ frame.T)
