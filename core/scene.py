"""A scene (sources, optical elements, a detector, a camera) and the tracer that follows
every ray through it, nearest surface first, bounce after bounce."""
import time
from dataclasses import dataclass, field
from typing import Optional

import torch

from . import kernels
from .materials import Constant
from .ray import Hit, Rays

INTERACTIONS = ("refract", "reflect", "absorb", "detect")


@dataclass
class Element:
    """An optical element: a surface (anything with `intersect(rays) -> Hit`) and what
    happens there. `material` (a `Constant` or a `Glass`) is the index inside the element,
    for `refract`; the medium around every element is the scene's ambient index."""

    name: str
    surface: object
    interaction: str
    material: Optional[object] = None
    color: Optional[tuple] = None  # linear RGB for the Blender render only

    def __post_init__(self):
        if self.interaction not in INTERACTIONS:
            raise ValueError(f"{self.name}: interaction: expected one of {', '.join(INTERACTIONS)}, got {self.interaction!r}")
        if self.interaction == "refract" and self.material is None:
            raise ValueError(f"{self.name}: a refracting element needs a material (an index of refraction or a glass)")
        if isinstance(self.material, (int, float)):
            self.material = Constant(self.material)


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
    sources: list
    elements: list
    detector: Optional[object] = None
    camera: Optional[object] = None
    lights: list = field(default_factory=list)
    ambient_index: float = 1.0
    max_bounces: int = 16
    name: str = "scene"
    render: dict = field(default_factory=dict)

    @property
    def dispersive(self):
        return any(getattr(e.material, "dispersive", False) for e in self.elements)

    def emit(self, dtype=torch.float32, device="cpu"):
        batches = [s.emit(dtype, device, track_wavelength=self.dispersive) for s in self.sources]
        if not batches:
            raise ValueError("sources: the scene has no light source")
        cat = lambda name: None if getattr(batches[0], name) is None else torch.cat([getattr(b, name) for b in batches])
        return Rays(cat("origin"), cat("direction"), wavelength=cat("wavelength"), power=cat("power"))


@dataclass
class Paths:
    """Ray segments kept for drawing: `start`, `end` `[S, 3]`, `power`, `ray` (which emitted ray) `[S]`,
    `wavelength` `[S]` or None."""

    start: torch.Tensor
    end: torch.Tensor
    power: torch.Tensor
    ray: torch.Tensor
    wavelength: Optional[torch.Tensor] = None

    def __len__(self):
        return self.start.shape[0]


@dataclass
class TraceResult:
    image: Optional[torch.Tensor]
    paths: Optional[Paths]
    stats: dict


def _index(material, wavelength, like):
    n = material.index(wavelength) if wavelength is not None else material.index(550.0)
    return torch.as_tensor(n, dtype=like.dtype, device=like.device)


def surface_residual(surface, hit):
    """Distance of each hit point from the surface it hit (the trace's error figure)."""
    p = hit.point
    if hasattr(surface, "radius"):
        return ((p - surface.center).norm(dim=-1) - surface.radius).abs()
    if hasattr(surface, "triangles"):
        tri = surface.triangles[hit.index.clamp(min=0)]
        n = kernels.normalize(torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]))
        return kernels.dot(p - tri[:, 0], n).abs()
    point = getattr(surface, "point", getattr(surface, "center", None))
    return kernels.dot(p - point, surface.normal).abs()


def trace(scene, rays=None, keep_paths=0, dtype=torch.float32, device="cpu", escape_length=None):
    """Follow the rays of `scene` (or the given `rays`) until they are absorbed, detected,
    leave the scene, or exceed `scene.max_bounces`.

    Refraction follows Snell's law between the ambient index and each element's index
    (total internal reflection becomes reflection); mirrors reflect; absorbers and the
    detector stop rays; the detector accumulates power into an image by bilinear
    splatting. Differentiable end to end. `keep_paths`: how many of the emitted rays
    (evenly spaced) keep their segments for drawing; 0 keeps none and costs nothing.
    Returns a `TraceResult` (image `[H, W]` or None, paths or None, stats).
    """
    clock = time.perf_counter()
    rays = scene.emit(dtype, device) if rays is None else rays
    m0 = len(rays)
    if rays.power is None:
        rays = Rays(rays.origin, rays.direction, rays.wavelength, torch.full((m0,), 1.0 / m0, dtype=rays.dtype, device=rays.device), rays.opl)
    emitted = rays.power.sum()
    elements = list(scene.elements)
    if scene.detector is not None:
        elements.append(Element("detector", scene.detector, "detect"))
    if not elements:
        raise ValueError("elements: the scene has no optical element and no detector: nothing to trace against")
    ids = torch.arange(m0, device=rays.device)
    medium = torch.full((m0,), float(scene.ambient_index), dtype=rays.dtype, device=rays.device)
    image = None
    if scene.detector is not None:
        width, height = scene.detector.resolution
        image = torch.zeros(height, width, dtype=rays.dtype, device=rays.device)
    # min(keep_paths, m0) emitted rays, evenly spaced, keep their paths.
    keeps = None
    if keep_paths:
        keeps = torch.zeros(m0, dtype=torch.bool, device=rays.device)
        keeps[torch.arange(min(keep_paths, m0), device=rays.device) * m0 // min(keep_paths, m0)] = True
    segments = []
    totals = {k: torch.zeros((), dtype=rays.dtype, device=rays.device) for k in ("detected", "absorbed", "escaped", "lost")}
    counts = {k: 0 for k in ("detected", "absorbed", "escaped", "lost", "tir")}
    residual = 0.0
    if escape_length is None:
        escape_length = 2.0 * float(max((rays.origin.abs().max()), 1.0))
    bounces = 0
    for bounce in range(scene.max_bounces + 1):
        if len(rays) == 0:
            break
        bounces = bounce
        if bounce == scene.max_bounces:
            totals["lost"] = totals["lost"] + rays.power.sum()
            counts["lost"] += len(rays)
            break
        best = None
        which = torch.full((len(rays),), -1, dtype=torch.long, device=rays.device)
        for k, element in enumerate(elements):
            hit = element.surface.intersect(rays)
            if best is None:
                best = hit
                which = torch.where(hit.mask, k, which)
            else:
                closer = hit.t < best.t
                which = torch.where(closer & hit.mask, k, which)
                best = best.nearest(hit)
        if keep_paths:
            kept = keeps[ids]
            end = torch.where(best.mask.unsqueeze(-1), best.point, rays.origin + escape_length * rays.direction)
            if kept.any():
                segments.append((rays.origin[kept], end[kept], rays.power[kept], ids[kept],
                                 None if rays.wavelength is None else rays.wavelength[kept]))
        miss = which < 0
        totals["escaped"] = totals["escaped"] + rays.power[miss].sum()
        counts["escaped"] += int(miss.sum())
        new_direction = rays.direction
        new_medium = medium
        survive = ~miss
        for k, element in enumerate(elements):
            here = which == k
            if not here.any():
                continue
            residual = max(residual, float(surface_residual(element.surface, _rows(best, here)).max().detach()))
            if element.interaction in ("absorb", "detect"):
                survive = survive & ~here
                key = "detected" if element.interaction == "detect" else "absorbed"
                totals[key] = totals[key] + rays.power[here].sum()
                counts[key] += int(here.sum())
                if element.interaction == "detect" and element.surface is scene.detector:
                    image = image + scene.detector.splat(best.point[here], rays.power[here])
                continue
            d, n = rays.direction[here], best.normal[here]
            if element.interaction == "reflect":
                out = kernels.reflect_direction(d, n)
            else:
                n_from = medium[here]
                n_inside = _index(element.material, None if rays.wavelength is None else rays.wavelength[here], d)
                n_to = torch.where(best.front[here], n_inside.expand_as(n_from), torch.full_like(n_from, float(scene.ambient_index)))
                out, tir = kernels.refract_direction(d, n, n_from, n_to)
                reflected = kernels.reflect_direction(d, n)
                out = torch.where(tir.unsqueeze(-1), reflected, out)
                counts["tir"] += int(tir.sum())
                n_to = torch.where(tir, n_from, n_to)
                new_medium = _put(new_medium, here, n_to)
            new_direction = _put(new_direction, here, out)
        opl = None if rays.opl is None else rays.opl + medium * torch.where(best.mask, best.t, torch.zeros_like(best.t))
        rays = Rays(torch.where(best.mask.unsqueeze(-1), best.point, rays.origin), new_direction,
                    rays.wavelength, rays.power, opl).select(survive)
        medium = new_medium[survive]
        ids = ids[survive]
    paths = None
    if keep_paths:
        if segments:
            paths = Paths(*(torch.cat([s[i] for s in segments]) for i in range(4)),
                          wavelength=None if segments[0][4] is None else torch.cat([s[4] for s in segments]))
        else:
            empty = torch.zeros(0, 3, dtype=dtype, device=device)
            paths = Paths(empty, empty, torch.zeros(0, dtype=dtype, device=device), torch.zeros(0, dtype=torch.long, device=device))
    stats = {
        "rays": m0,
        "bounces": bounces,
        "emitted_power": float(emitted.detach()),
        **{f"{k}_power": float(v.detach()) for k, v in totals.items()},
        **{f"{k}_rays": v for k, v in counts.items()},
        "max_surface_residual": residual,
        "seconds": time.perf_counter() - clock,
    }
    stats["power_balance_error"] = abs(stats["emitted_power"] - sum(stats[f"{k}_power"] for k in totals)) / max(stats["emitted_power"], 1e-30)
    if image is not None:
        stats["image_power"] = float(image.sum().detach())
    return TraceResult(image, paths, stats)


def _rows(hit, mask):
    return Hit(hit.t[mask], hit.point[mask], hit.normal[mask], hit.mask[mask], hit.front[mask], hit.index[mask])


def _put(tensor, mask, values):
    """`tensor` with the rows of `mask` replaced by `values`, differentiably."""
    out = tensor.clone()
    out[mask] = values.to(out.dtype)
    return out
