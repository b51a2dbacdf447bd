"""Light sources: each `emit()`s a `Rays` batch, deterministic for a given ray count."""
import math

import torch

from . import _checks, kernels
from .geometry import orthonormal_frame
from .ray import Rays

GOLDEN_ANGLE = math.pi * (3.0 - math.sqrt(5.0))


def cap_directions(count, half_angle_deg, axis, dtype=None, device=None):
    """`count` unit directions spread evenly in solid angle over a cone of `half_angle_deg`
    about `axis` (a Fibonacci spiral on the spherical cap; 180 degrees: the whole sphere)."""
    axis = _checks.points(axis, "direction")[0].to(dtype or torch.get_default_dtype())
    i = torch.arange(count, dtype=torch.float64) + 0.5
    cos_max = math.cos(math.radians(half_angle_deg))
    cos_t = 1.0 - (1.0 - cos_max) * i / count
    sin_t = torch.sqrt((1.0 - cos_t * cos_t).clamp(min=0))
    phi = GOLDEN_ANGLE * torch.arange(count, dtype=torch.float64)
    local = torch.stack((sin_t * torch.cos(phi), sin_t * torch.sin(phi), cos_t), -1).to(axis.dtype)
    right, up, n = orthonormal_frame(axis)
    frame = torch.stack((right, up, n))  # rows
    return (local @ frame).to(device or axis.device)


class _Source:
    def _rays(self, origin, direction, track_wavelength):
        m = direction.shape[0]
        origin = origin.expand(m, 3)
        power = torch.full((m,), self.power / m, dtype=direction.dtype, device=direction.device)
        wavelength = torch.full((m,), self.wavelength, dtype=direction.dtype, device=direction.device) if track_wavelength else None
        return Rays(origin.contiguous(), direction.contiguous(), wavelength=wavelength, power=power)

    def _common(self, rays, wavelength, power):
        if isinstance(rays, bool) or not isinstance(rays, int) or rays < 1:
            raise ValueError(f"rays: expected a positive integer, got {rays!r}")
        if not (isinstance(wavelength, (int, float)) and 100.0 <= wavelength <= 20000.0):
            raise ValueError(f"wavelength: expected a number of nanometres in 100..20000, got {wavelength!r}")
        if not (isinstance(power, (int, float)) and power >= 0):
            raise ValueError(f"power: expected a non-negative number, got {power!r}")
        self.count, self.wavelength, self.power = rays, float(wavelength), float(power)


class PointSource(_Source):
    """An isotropic point source: `rays` directions over the whole sphere."""

    def __init__(self, position, rays=1000, wavelength=550.0, power=1.0):
        self.position = _checks.points(_checks.geometry(position, "position"), "position")[0]
        self._common(rays, wavelength, power)

    def emit(self, dtype=torch.float32, device="cpu", track_wavelength=False):
        direction = cap_directions(self.count, 180.0, [0.0, 0.0, 1.0], dtype, device)
        return self._rays(self.position.to(dtype=dtype, device=device), direction, track_wavelength)


class ConeSource(_Source):
    """A point source whose rays fill a cone of `half_angle` degrees about `direction`."""

    def __init__(self, position, direction, half_angle=10.0, rays=1000, wavelength=550.0, power=1.0):
        self.position = _checks.points(_checks.geometry(position, "position"), "position")[0]
        self.direction = kernels.normalize(_checks.points(direction, "direction", like=self.position)[0])
        if not (isinstance(half_angle, (int, float)) and 0 < half_angle <= 180):
            raise ValueError(f"half_angle: expected degrees in (0, 180], got {half_angle!r}")
        self.half_angle = float(half_angle)
        self._common(rays, wavelength, power)

    def emit(self, dtype=torch.float32, device="cpu", track_wavelength=False):
        direction = cap_directions(self.count, self.half_angle, self.direction.to(dtype), dtype, device)
        return self._rays(self.position.to(dtype=dtype, device=device), direction, track_wavelength)


class CollimatedSource(_Source):
    """Parallel rays along `direction` from a grid over a `size = (width, height)` rectangle at `center`."""

    def __init__(self, center, direction, size=(1.0, 1.0), rays=1000, wavelength=550.0, power=1.0, up=None):
        self.center = _checks.points(_checks.geometry(center, "center"), "center")[0]
        self.direction = kernels.normalize(_checks.points(direction, "direction", like=self.center)[0])
        self.size = _checks.as_tensor(size, "size", like=self.center).reshape(-1)
        if self.size.shape[0] != 2 or not torch.all(self.size >= 0):
            raise ValueError(f"size: expected two non-negative numbers (width, height), got {self.size.tolist()}")
        self.up = up
        self._common(rays, wavelength, power)

    def grid(self):
        """Columns x rows of the grid: as square as the aspect ratio allows, about `rays` points."""
        w, h = (float(v) for v in self.size)
        if w == 0 or h == 0:
            return (self.count, 1) if h == 0 else (1, self.count)
        nx = max(1, round(math.sqrt(self.count * w / h)))
        return nx, max(1, round(self.count / nx))

    def emit(self, dtype=torch.float32, device="cpu", track_wavelength=False):
        nx, ny = self.grid()
        center = self.center.to(dtype=dtype, device=device)
        right, up, n = orthonormal_frame(self.direction.to(dtype=dtype, device=device),
                                         None if self.up is None else _checks.points(self.up, "up", like=center)[0])
        u = ((torch.arange(nx, dtype=dtype, device=device) + 0.5) / nx - 0.5) * self.size[0].to(dtype)
        v = ((torch.arange(ny, dtype=dtype, device=device) + 0.5) / ny - 0.5) * self.size[1].to(dtype)
        U, V = torch.meshgrid(u, v, indexing="xy")
        origin = center + U.reshape(-1, 1) * right + V.reshape(-1, 1) * up
        direction = n.expand(origin.shape[0], 3)
        return self._rays(origin, direction, track_wavelength)
