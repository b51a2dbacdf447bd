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
from .tracer import UNITS_PER_MM, Paths, TraceResult, trace  # noqa: F401  (re-exported)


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
    refracting surfaces (Russian roulette, `seed`; `fresnel_mode = "weight"`: transmitted
    rays keep T = 1 - R of their power instead, the reflected light not followed); `absorption`: internal transmittance of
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
    fresnel_mode: str = "roulette"
    coherent: bool = False

    @property
    def dispersive(self):
        return any(m.dispersive for e in self.elements for m in e.materials())

    def to(self, dtype=None, device=None):
        """The scene with every element and the detector in `dtype` on `device`."""
        out = copy.copy(self)
        out.elements = [e.to(dtype, device) for e in self.elements]
        out.detector = None if self.detector is None else self.detector.to(dtype, device)
        return out

    def ray_count(self):
        """How many rays the sources emit in all."""
        return sum(s.emitted() for s in self.sources)

    def emit(self, dtype=torch.float32, device="cpu", start=0, stop=None):
        """The sources' rays, one source after another; with `start` and `stop` the rays
        `start ... stop - 1` of them only (what a trace streams, chunk by chunk)."""
        if not self.sources:
            raise ValueError("sources: the scene has no light source")
        track = self.dispersive or self.absorption
        coherent = dict(coherent=True, per_unit=UNITS_PER_MM[self.unit]) if self.coherent else {}
        stop = self.ray_count() if stop is None else stop
        batches, offset = [], 0
        for s in self.sources:
            n = s.emitted()
            lo, hi = max(start - offset, 0), min(stop - offset, n)
            if lo < hi:
                batches.append(s.emit(dtype, device, track_wavelength=track, start=lo, stop=hi, **coherent))
            offset += n
        if not batches:
            raise ValueError(f"start, stop: expected a range within 0..{self.ray_count()}, got {start}, {stop}")
        if len(batches) == 1:
            return batches[0]
        cat = lambda name: None if getattr(batches[0], name) is None else torch.cat([getattr(b, name) for b in batches])
        return Rays(cat("origin"), cat("direction"), wavelength=cat("wavelength"), power=cat("power"), opl=cat("opl"),
                    area=cat("area"), spread=cat("spread"))

    def drawn_rays(self, k):
        """Ids `[min(k, ray_count())]` (sorted) of `k` emitted rays to draw, for
        `trace(keep_paths=...)`: `k` is shared among the sources in proportion to the rays
        they emit (largest remainders), and each source picks its share spread evenly over
        its own sampling (`drawn_rays` of the source, source j of J as part j of J: sources
        that emit the same rays at different wavelengths draw rays side by side); ids count
        the sources' rays one source after another, as `emit` gives them."""
        if isinstance(k, bool) or not hasattr(k, "__index__") or int(k) < 0:
            raise ValueError(f"k: expected a number of drawn rays >= 0, got {k!r}")
        k = int(k)
        counts = [s.emitted() for s in self.sources]
        total = sum(counts)
        k = min(k, total)
        shares = [k * c // total for c in counts] if total else []
        order = sorted(range(len(counts)), key=lambda i: (-(k * counts[i] % total), i)) if total else []
        for i in order[:k - sum(shares)]:
            shares[i] += 1
        picks, offset = [], 0
        for j, (source, count, share) in enumerate(zip(self.sources, counts, shares)):
            picks.append(source.drawn_rays(share, j, len(counts)) + offset)
            offset += count
        return torch.cat(picks) if picks else torch.zeros(0, dtype=torch.long)

    def extreme_origins(self, dtype=torch.float32, device="cpu"):
        """`[k, 3]` origins among which is the farthest of all the sources' rays from the world origin."""
        return torch.cat([s.emit(dtype, device, start=i, stop=i + 1).origin for s in self.sources for i in s.extreme_indices()])
