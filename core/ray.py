"""A batch of rays as a value, and the hit record that surfaces return."""
from dataclasses import dataclass, fields
from typing import Optional

import torch

from . import _checks, kernels


@dataclass
class Rays:
    """m rays. `origin` and `direction` are `[m, 3]` (directions unit length).

    The optional per-ray `[m]` fields are carried only when a scene needs them:
    `wavelength` (nm) when a material disperses or a source is spectral, `power` when a
    detector reads it, `opl` (optical path length, the phase of coherent rays) when
    something coherent reads it. `None` means "not tracked", never zero.

    Coherent rays also carry their ray tube (what a ray's amplitude is spread over):
    `area`, the tube's cross-section at the origin, and `spread`, its solid angle; at a
    geometric length L from the origin the cross-section is (sqrt(area) + sqrt(spread) L)^2
    (a collimated grid: the cell's area and no spread; a point source: no area and the
    solid angle per ray).
    """

    origin: torch.Tensor
    direction: torch.Tensor
    wavelength: Optional[torch.Tensor] = None
    power: Optional[torch.Tensor] = None
    opl: Optional[torch.Tensor] = None
    area: Optional[torch.Tensor] = None
    spread: Optional[torch.Tensor] = None

    def __post_init__(self):
        for name in ("origin", "direction"):
            value = getattr(self, name)
            if not isinstance(value, torch.Tensor) or value.ndim != 2 or value.shape[1] != 3:
                raise _checks.shape_error(f"Rays.{name}", "[m, 3]", value)
        if self.origin.shape[0] != self.direction.shape[0]:
            raise ValueError(f"Rays: origin has {self.origin.shape[0]} rows, direction {self.direction.shape[0]}")
        for name in ("wavelength", "power", "opl", "area", "spread"):
            value = getattr(self, name)
            if value is not None and (value.ndim != 1 or value.shape[0] != len(self)):
                raise _checks.shape_error(f"Rays.{name}", f"[{len(self)}]", value)

    @classmethod
    def from_odak(cls, ray, normalize=True, **extra):
        """From Odak's `[m, 2, 3]` (or `[2, 3]`) layout; directions are normalized unless told not to."""
        ray = _checks.rays(ray)
        # Contiguous copies: the strided rows of [m, 2, 3] slow every later operation.
        direction = kernels.normalize(ray[:, 1]) if normalize else ray[:, 1].contiguous()
        return cls(ray[:, 0].contiguous(), direction, **extra)

    def to_odak(self):
        """Odak's `[m, 2, 3]` layout: row 0 the start points, row 1 the directions."""
        return torch.stack((self.origin, self.direction), dim=1)

    def __len__(self):
        return self.origin.shape[0]

    @property
    def dtype(self):
        return self.origin.dtype

    @property
    def device(self):
        return self.origin.device

    def at(self, t):
        """Points `origin + t * direction` for per-ray `t` `[m]`."""
        return self.origin + t.unsqueeze(-1) * self.direction

    def select(self, index):
        """The rays picked by a boolean mask or an index tensor, with all their fields."""
        if index.dtype == torch.bool:
            index = index.nonzero().squeeze(1)
        return Rays(**{f.name: (None if getattr(self, f.name) is None else getattr(self, f.name).index_select(0, index))
                       for f in fields(self)})


@dataclass
class Hit:
    """What a surface returns for m rays.

    `t` `[m]` distance along the (unit) direction, +inf where `mask` is false; `point`
    and `normal` `[m, 3]` (normal unit, outward / by the right-hand rule, whichever side
    the ray came from; only meaningful where `mask`); `front` `[m]` true where the ray
    met the side the normal points to; `index` `[m]` the primitive hit (-1 for a miss).

    `local`: what the element that made the record keeps for its own interaction, or
    None (a lens: the columns of its local frame at the hits). Not a field: `select`,
    `nearest` and the tracer's gathering make new records, without it, so an element
    finds it only on its own record of the same rays.

    `residual`: the largest residual of the record's hits (a 0-d tensor), where the
    element computed it with them, else None (the tracer computes it from the points).
    Not a field either, for the same reason.
    """

    t: torch.Tensor
    point: torch.Tensor
    normal: torch.Tensor
    mask: torch.Tensor
    front: torch.Tensor
    index: torch.Tensor
    local = None
    residual = None

    def __len__(self):
        return self.t.shape[0]

    def select(self, index):
        """The hits picked by a boolean mask or an index tensor."""
        if index.dtype == torch.bool:
            index = index.nonzero().squeeze(1)
        return Hit(*(getattr(self, f.name).index_select(0, index) for f in fields(self)))

    def nearest(self, other):
        """Per ray, the nearer of two hit records (ties keep `self`)."""
        take = other.t < self.t
        pick = lambda a, b: torch.where(take.view(-1, *([1] * (a.ndim - 1))), b, a)
        return Hit(*(pick(getattr(self, f.name), getattr(other, f.name)) for f in fields(self)))
