"""A scene: light sources, optical elements, a detector, a camera, and Blender-only lights.

`trace` (core.tracer) follows its rays; `Element`, `Lens` and `Stop` (core.elements) are
re-exported here for convenience.
"""
import copy
from dataclasses import dataclass, field
from typing import Optional

import torch

from .elements import Element, Lens, Stop  # noqa: F401  (re-exported)
from .ray import Rays
from .tracer import Paths, TraceResult, trace  # noqa: F401  (re-exported)


@dataclass
class Light:
    """A light for the Blender render only (the core traces sources, not lights)."""

    kind: str
    position: tuple
    power: float
    color: tuple = (1.0, 1.0, 1.0)
    size: float = 0.1


@dataclass
class Scene:
    """Sources, elements, an optional detector and camera. `fresnel`: Fresnel reflection at
    refracting surfaces (Russian roulette, `seed`); `absorption`: internal transmittance of
    the glasses (scene lengths in `unit`, 'mm' by default)."""

    sources: list
    elements: list
    detector: Optional[object] = None
    camera: Optional[object] = None
    lights: list = field(default_factory=list)
    ambient_index: float = 1.0
    max_bounces: int = 16
    name: str = "scene"
    render: dict = field(default_factory=dict)
    fresnel: bool = False
    absorption: bool = False
    seed: int = 0
    unit: str = "mm"

    @property
    def dispersive(self):
        return any(m.dispersive for e in self.elements for m in e.materials())

    def to(self, dtype=None, device=None):
        """The scene with every element and the detector in `dtype` on `device`."""
        out = copy.copy(self)
        out.elements = [e.to(dtype, device) for e in self.elements]
        out.detector = None if self.detector is None else self.detector.to(dtype, device)
        return out

    def emit(self, dtype=torch.float32, device="cpu"):
        track = self.dispersive or self.absorption
        batches = [s.emit(dtype, device, track_wavelength=track) for s in self.sources]
        if not batches:
            raise ValueError("sources: the scene has no light source")
        cat = lambda name: None if getattr(batches[0], name) is None else torch.cat([getattr(b, name) for b in batches])
        return Rays(cat("origin"), cat("direction"), wavelength=cat("wavelength"), power=cat("power"))
