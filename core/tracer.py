"""The bounce loop: every ray to its nearest element, that element's interaction, and the
bookkeeping (media, power, paths, statistics) as tensors.

The loop knows elements only through their interface (`core.elements`): it never asks
what shape an element is. Statistics stay tensors until the end of the trace.
"""
import time
from dataclasses import dataclass
from typing import Optional

import torch

from . import kernels, materials
from .ray import Rays

ACCOUNTS = ("detected", "absorbed", "escaped", "lost")
SPECTRAL_MAX = 64  # up to this many distinct wavelengths get a detector image each
# Rays traced together: big enough that Python's per-operation cost is small beside the
# arithmetic, small enough that a chunk's columns stay in the cores' L2 caches. Measured
# on the achromat (benchmarks/bench_lens.py --chunks): see README's lens table.
CHUNK = 131072
UNITS_PER_MM = {"mm": 1.0, "um": 1e3, "cm": 0.1, "m": 1e-3, "in": 1 / 25.4}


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
    """`image` `[H, W]` (None without a detector), `paths`, `stats`, and `spectral`: for
    rays of a few distinct wavelengths, the detector image of each `{wavelength nm: [H, W]}`
    (their sum is `image`), else None."""

    image: Optional[torch.Tensor]
    paths: Optional[Paths]
    stats: dict
    spectral: Optional[dict] = None


class Media:
    """The trace's table of media: id 0 is the ambient medium; `add(material)` gives a
    material its id (the same material object, the same id)."""

    def __init__(self, ambient):
        self.items = [ambient]

    def add(self, material):
        for i, m in enumerate(self.items):
            if m is material:
                return i
        self.items.append(material)
        return len(self.items) - 1

    @property
    def dispersive(self):
        return any(m.dispersive for m in self.items)


class Bounce:
    """One bounce of the surviving rays: what interactions read (`direction`, `medium`,
    `index()`) and write (`set`, `stop`, `skip`)."""

    def __init__(self, tracer, rays, hit):
        self.tracer, self.rays, self.hit = tracer, rays, hit
        m = len(rays)
        self.origin = torch.where(hit.mask.unsqueeze(-1), hit.point, rays.origin)
        self.direction = rays.direction
        self.medium = tracer.medium
        self.alive = hit.mask.clone()
        self.leaving = hit.index
        self.skipped = torch.zeros((len(tracer.elements), m), dtype=torch.bool, device=rays.device)
        self.element = None
        self.element_surface = None
        self.owned = set()  # the arrays this bounce has copied, which it may write in place

    def index(self, rows, medium=None):
        """Index of refraction `[k]` of `medium` (ids `[k]`, default the rays' current) for `rows`."""
        medium = self.medium.index_select(0, rows) if medium is None else medium
        return self.tracer.index_of(medium, rows)

    def power_of(self, rows):
        return self.tracer.power.index_select(0, rows)

    def set(self, rows, origin=None, direction=None, medium=None, leaving=None):
        """New values for `rows`: a differentiable scatter where gradients flow, else in place."""
        if origin is not None:
            self.origin = _put(self.origin, rows, origin, "origin", self)
        if direction is not None:
            self.direction = _put(self.direction, rows, direction, "direction", self)
        if medium is not None:
            self.medium = _put(self.medium, rows, medium, "medium", self)
        if leaving is not None:
            self.leaving = _put(self.leaving, rows, leaving, "leaving", self)

    def stop(self, rows, account):
        """The rays of `rows` end here; their power goes to `account` ('absorbed', 'detected')."""
        self.alive = self.alive.index_put((rows,), torch.zeros_like(rows, dtype=torch.bool))
        self.tracer.totals[account] = self.tracer.totals[account] + self.tracer.power.index_select(0, rows).sum()
        self.tracer.counts[account] += rows.numel()

    def skip(self, rows):
        """The rays of `rows` are certified not to meet the current element on their next
        segment: the next bounce does not test them against it."""
        if rows.numel():
            self.skipped[self.element, rows] = True


class Tracer:
    """State of one trace (see `trace`)."""

    def __init__(self, scene, rays, keep_paths, escape_length, fresnel, absorption, seed, unit):
        self.scene = scene
        self.elements = list(scene.elements)
        if scene.detector is not None:
            from .elements import Element

            self.elements.append(Element("detector", scene.detector, "detect"))
        if not self.elements:
            raise ValueError("elements: the scene has no optical element and no detector: nothing to trace against")
        self.media = Media(materials.Constant(scene.ambient_index))
        for element in self.elements:
            element.register(self.media)
        dtype, device = rays.dtype, rays.device
        self.dtype, self.device = dtype, device
        self.fresnel, self.absorption = fresnel, absorption
        self.generator = torch.Generator(device=device).manual_seed(int(seed)) if fresnel else None
        m0 = len(rays)
        if self.media.dispersive and rays.wavelength is None:
            names = [m.name for m in self.media.items if m.dispersive]
            raise ValueError(f"rays: the scene has a dispersive glass ({', '.join(names)}) but the rays carry no wavelength; "
                             "give Rays(..., wavelength=[m] nm) or use constant indices")
        # Per medium and emitted ray, its index (and absorption per scene unit): computed once.
        # Sources emit blocks of one wavelength: indices (and detector images) are kept per
        # distinct wavelength of consecutive runs, not per ray.
        self.wavelength_of = self.wavelengths = None
        if rays.wavelength is not None:
            w, self.wavelength_of = torch.unique_consecutive(rays.wavelength.detach(), return_inverse=True)
            if w.numel() > m0 // 2:
                w, self.wavelength_of = rays.wavelength, torch.arange(m0, device=device)
            else:  # runs of the same wavelength apart from each other are one wavelength
                w, merged = torch.unique(w, return_inverse=True)
                self.wavelength_of = merged.index_select(0, self.wavelength_of)
            self.wavelengths = w
        if self.media.dispersive:
            self.n_table = torch.stack([_index(mat, self.wavelengths) for mat in self.media.items])  # [media, wavelengths]
        else:
            self.n_table = torch.tensor([float(mat.index()) for mat in self.media.items], dtype=dtype, device=device)
        self.alpha_table = None
        if absorption:
            per_unit = 1.0 / UNITS_PER_MM[unit]  # mm per scene unit
            if rays.wavelength is None:
                raise ValueError("rays: absorption in glass needs the rays' wavelengths; give Rays(..., wavelength=...)")
            self.alpha_table = torch.stack([torch.as_tensor(mat.absorption(rays.wavelength), dtype=dtype, device=device)
                                            .expand(m0) * per_unit for mat in self.media.items])
        self.totals = {k: torch.zeros((), dtype=dtype, device=device) for k in ACCOUNTS}
        self.counts = {k: 0 for k in ("detected", "absorbed", "escaped", "lost", "tir", "fresnel_reflected")}
        self.residual = torch.zeros((), dtype=dtype, device=device)
        self.image = None
        # One image per wavelength where there are a few (SPECTRAL_MAX), else one in all.
        groups = 1 if self.wavelengths is None or not 1 < self.wavelengths.numel() <= SPECTRAL_MAX else self.wavelengths.numel()
        if scene.detector is not None:
            width, height = scene.detector.resolution
            self.image = torch.zeros(groups, height, width, dtype=dtype, device=device)
        self.keeps = None
        self.keeps_paths = bool(keep_paths)
        if keep_paths:
            self.keeps = torch.zeros(m0, dtype=torch.bool, device=device)
            self.keeps[torch.arange(min(keep_paths, m0), device=device) * m0 // min(keep_paths, m0)] = True
        self.segments = []
        self.escape_length = escape_length
        self.ids = self.medium = None  # per chunk (see `run`)
        self.wavelength = rays.wavelength  # per emitted ray (indexed by `ids`), or None
        # Each element's bounding box (widened), or None where it has none (an infinite plane).
        self.boxes = []
        for element in self.elements:
            lo, hi = (b.detach().to(dtype) for b in element.bounds())
            if not (bool(torch.isfinite(lo).all()) and bool(torch.isfinite(hi).all())):
                self.boxes.append(None)
                continue
            pad = 1e-6 * (1.0 + float(torch.maximum(lo.abs(), hi.abs()).max()))
            self.boxes.append((lo - pad, hi + pad))

    # ---------------------------------------------------------------- services
    def index_of(self, medium, rows):
        if self.n_table.ndim == 1:
            return self.n_table.index_select(0, medium)
        return self.n_table[medium, self.wavelength_of.index_select(0, self.ids.index_select(0, rows))]

    def per_ray_index(self):
        """True when indices differ from ray to ray (several wavelengths in a dispersive scene)."""
        return self.n_table.ndim == 2 and self.n_table.shape[1] > 1

    def n_scalar(self, medium):
        """The index of `medium` when it is the same for every ray (a 0-d tensor)."""
        return self.n_table[medium] if self.n_table.ndim == 1 else self.n_table[medium, 0]

    def wavelength_rows(self, rows):
        """Per row, the index of its distinct wavelength (a column of the index table)."""
        return self.wavelength_of.index_select(0, self.ids.index_select(0, rows))

    def uniform(self, k, like):
        return torch.rand(k, generator=self.generator, dtype=like.dtype, device=like.device)

    def detect(self, detector, rows, points, power):
        """Splat the power of `rows`, landing at `points`, into the image (of its wavelength)."""
        groups = self.image.shape[0]
        group = None if groups == 1 else self.wavelength_rows(rows)
        self.image = self.image + detector.splat(points, power, group, groups)

    def note_residual(self, value):
        if value is not None and value.numel():
            self.residual = torch.maximum(self.residual, value.detach().max())

    def travel(self, bounce, rows, t, n=None, medium=None):
        """Rays of `rows` moved `t` through their current medium (or `medium`, an id; index
        `n`, default looked up): optical path and absorption."""
        if self.opl is not None:
            n = bounce.index(rows) if n is None else n
            self.opl = self.opl.index_put((rows,), self.opl.index_select(0, rows) + n * t, accumulate=False)
        if self.alpha_table is not None:
            media = bounce.medium.index_select(0, rows) if medium is None else torch.full_like(rows, medium)
            alpha = self.alpha_table[media, self.ids.index_select(0, rows)]
            power = self.power.index_select(0, rows)
            kept = power * torch.exp(-alpha * t)
            self.totals["absorbed"] = self.totals["absorbed"] + (power - kept).sum()
            self.power = self.power.index_put((rows,), kept)

    def draw(self, rows, start, end):
        """Keep the segments `start -> end` of the `rows` whose emitted ray is drawn."""
        if self.keeps is None:
            return
        ids = self.ids.index_select(0, rows)
        kept = self.keeps.index_select(0, ids)
        if bool(kept.any()):
            wavelength = None if self.wavelength is None else self.wavelength.index_select(0, ids)[kept]
            self.segments.append((start[kept], end[kept], self.power.index_select(0, rows)[kept], ids[kept], wavelength))

    # ---------------------------------------------------------------- the loop
    def nearest(self, rays, leaving_element, leaving, skipped):
        """Per ray the nearest hit over the elements: `(which [m], hits)` with `hits[k] =
        (rows or None, Hit over those rows)`."""
        m = len(rays)
        best = torch.full((m,), float("inf"), dtype=rays.dtype, device=rays.device)
        which = torch.full((m,), -1, dtype=torch.long, device=rays.device)
        hits = []
        for k, element in enumerate(self.elements):
            rows = None
            need = None if skipped is None or not bool(skipped[k].any()) else ~skipped[k]
            box = self.boxes[k]
            if k and box is not None and bool(torch.isfinite(best).any()):
                # Rays whose nearest hit so far is nearer than the element's bounding box
                # cannot hit it first: they are not tested against it.
                lo, hi = box
                gap = torch.maximum(lo - rays.origin, rays.origin - hi).clamp_(min=0)
                near = kernels.dot3(gap, gap) <= best * best
                need = near if need is None else need & near
            if need is not None:
                if not bool(need.any()):
                    hits.append((None, None))
                    continue
                if not bool(need.all()):
                    rows = need.nonzero().squeeze(1)
            sub = rays if rows is None else rays.select(rows)
            left = torch.where(leaving_element == k, leaving, torch.full_like(leaving, -1))
            hit = element.intersect(sub, left if rows is None else left.index_select(0, rows))
            t = hit.t.detach()
            if rows is not None:
                t = torch.full((m,), float("inf"), dtype=t.dtype, device=t.device).index_put((rows,), t)
            closer = t < best
            best, which = torch.where(closer, t, best), torch.where(closer, k, which)
            hits.append((rows, hit))
        return which, hits

    def run(self, rays, max_bounces, first=0):
        """Trace `rays`, the emitted rays `first ...` (their ids), to the end."""
        m0 = len(rays)
        self.power, self.opl = rays.power, rays.opl
        self.ids = torch.arange(first, first + m0, device=self.device)
        self.medium = torch.zeros(m0, dtype=torch.long, device=self.device)
        leaving_element = torch.full((m0,), -1, dtype=torch.long, device=self.device)
        leaving = torch.full((m0,), -1, dtype=torch.long, device=self.device)
        skipped = None
        bounces = 0
        for bounce in range(max_bounces + 1):
            if len(rays) == 0:
                break
            bounces = bounce
            if bounce == max_bounces:
                self.totals["lost"] = self.totals["lost"] + self.power.sum()
                self.counts["lost"] += len(rays)
                break
            rays = Rays(rays.origin, rays.direction, rays.wavelength, self.power, self.opl)
            which, hits = self.nearest(rays, leaving_element, leaving, skipped)
            hit = _gather(rays, which, hits)
            if self.keeps is not None:
                end = torch.where(hit.mask.unsqueeze(-1), hit.point, rays.origin + self.escape_length * rays.direction)
                self.draw(torch.arange(len(rays), device=self.device), rays.origin, end)
            miss = ~hit.mask
            self.totals["escaped"] = self.totals["escaped"] + self.power[miss].sum()
            self.counts["escaped"] += int(miss.sum())
            step = Bounce(self, rays, hit)
            self.travel(step, hit.mask.nonzero().squeeze(1), torch.where(hit.mask, hit.t, torch.zeros_like(hit.t))[hit.mask])
            rays = Rays(rays.origin, rays.direction, rays.wavelength, self.power, self.opl)
            step.rays = rays
            for k, element in enumerate(self.elements):
                rows = (which == k).nonzero().squeeze(1)
                if rows.numel() == 0:
                    continue
                step.element = k
                step.element_surface = element.surface
                element_hit = hit if rows.numel() == len(rays) else hit.select(rows)
                self.note_residual(element.residual(element_hit.point, element_hit.index))
                element.interact(step, rows, element_hit)
            alive = step.alive
            live = alive.nonzero().squeeze(1)
            if live.numel() == len(rays):  # nothing stopped: the arrays as they are
                rays = Rays(step.origin, step.direction, rays.wavelength, self.power, self.opl)
                leaving_element, leaving, skipped = which, step.leaving, step.skipped
                self.medium = step.medium
                continue
            rays = Rays(step.origin.index_select(0, live), step.direction.index_select(0, live),
                        None if rays.wavelength is None else rays.wavelength.index_select(0, live),
                        self.power.index_select(0, live), None if self.opl is None else self.opl.index_select(0, live))
            self.power, self.opl = rays.power, rays.opl
            leaving_element = which.index_select(0, live)
            leaving = step.leaving.index_select(0, live)
            skipped = step.skipped[:, live]
            self.medium = step.medium.index_select(0, live)
            self.ids = self.ids.index_select(0, live)
        return bounces


def _put(tensor, rows, values, name, bounce):
    """`tensor` with `rows` replaced by `values`: in place on the bounce's own copy when no
    gradient is involved (one copy per bounce, not one per write)."""
    values = values.to(tensor.dtype)
    if rows.numel() == tensor.shape[0]:  # rows are sorted and distinct: all of them, in order
        return values
    if torch.is_grad_enabled() and (tensor.requires_grad or values.requires_grad):
        return tensor.index_put((rows,), values)
    if name not in bounce.owned:
        tensor = tensor.clone()
        bounce.owned.add(name)
    return tensor.index_put_((rows,), values)


def _gather(rays, which, hits):
    """One hit record over all rays from the elements' own (`hits[k] = (rows, hit)`)."""
    from .ray import Hit

    m = len(rays)
    t = torch.full((m,), float("inf"), dtype=rays.dtype, device=rays.device)
    point, normal = rays.origin, torch.zeros_like(rays.origin)
    mask = torch.zeros(m, dtype=torch.bool, device=rays.device)
    front = torch.zeros_like(mask)
    index = torch.full((m,), -1, dtype=torch.long, device=rays.device)
    winners = [k for k in range(len(hits)) if hits[k][1] is not None and bool((which == k).any())]
    if len(winners) == 1 and hits[winners[0]][0] is None:
        return hits[winners[0]][1]  # one element has every hit: its record is the answer (misses are misses there)
    for k, (rows, hit) in enumerate(hits):
        if hit is None:
            continue
        win = (which == k).nonzero().squeeze(1)
        if win.numel() == 0:
            continue
        if rows is None:
            pick = win
        else:
            position = torch.full((m,), -1, dtype=torch.long, device=rays.device)
            position[rows] = torch.arange(rows.numel(), device=rays.device)
            pick = position.index_select(0, win)
        if win.numel() == m:
            if rows is None:
                return hit
            return Hit(hit.t[pick], hit.point[pick], hit.normal[pick], hit.mask[pick], hit.front[pick], hit.index[pick])
        t = t.index_put((win,), hit.t.index_select(0, pick))
        point = point.index_put((win,), hit.point.index_select(0, pick))
        normal = normal.index_put((win,), hit.normal.index_select(0, pick).to(normal.dtype))
        mask = mask.index_put((win,), hit.mask.index_select(0, pick))
        front = front.index_put((win,), hit.front.index_select(0, pick))
        index = index.index_put((win,), hit.index.index_select(0, pick))
    return Hit(t, point, normal, mask, front, index)


def _index(material, wavelength):
    n = material.index(wavelength) if getattr(material, "dispersive", False) else material.index()
    return torch.as_tensor(n, dtype=wavelength.dtype, device=wavelength.device).expand_as(wavelength)


def trace(scene, rays=None, keep_paths=0, dtype=torch.float32, device="cpu", escape_length=None, chunk=CHUNK):
    """Follow the rays of `scene` (or the given `rays`) until they are absorbed, detected,
    leave the scene, or exceed `scene.max_bounces`.

    The scene is cast to the trace's dtype and device first (a float64 trace is float64
    through every surface, glass index and detector). Refraction follows Snell's law
    between the media on either side (total internal reflection becomes reflection;
    with `scene.fresnel`, Fresnel reflection by Russian roulette); mirrors reflect;
    absorbers, stops, lens edges and the detector stop rays; the detector accumulates
    power into an image by bilinear splatting. Differentiable end to end.
    `keep_paths`: how many of the emitted rays (evenly spaced) keep their segments for
    drawing; 0 keeps none and costs nothing. `chunk`: how many rays are traced at a time
    (the images and statistics of the chunks are summed; the result does not depend on it,
    except for the Fresnel roulette's draws). Returns a `TraceResult` (image `[H, W]` or
    None, paths or None, stats).
    """
    clock = time.perf_counter()
    if rays is None:
        rays = scene.emit(dtype, device)
    dtype, device = rays.dtype, rays.device
    scene = scene.to(dtype, device)
    m0 = len(rays)
    if rays.power is None:
        rays = Rays(rays.origin, rays.direction, rays.wavelength, torch.full((m0,), 1.0 / m0, dtype=dtype, device=device), rays.opl)
    emitted = rays.power.sum()
    if escape_length is None:
        escape_length = 2.0 * float(max(rays.origin.abs().max(), 1.0)) if m0 else 1.0
    tracer = Tracer(scene, rays, keep_paths, escape_length, scene.fresnel, scene.absorption, scene.seed, scene.unit)
    chunk = int(chunk)
    if chunk < 1:
        raise ValueError(f"chunk: expected a number of rays >= 1, got {chunk}")
    bounces = 0
    for first in range(0, m0, chunk):
        part = rays if m0 <= chunk else Rays(*(None if v is None else v[first:first + chunk] for v in
                                                (rays.origin, rays.direction, rays.wavelength, rays.power, rays.opl)))
        bounces = max(bounces, tracer.run(part, scene.max_bounces, first))
    paths = None
    if keep_paths:
        s = tracer.segments
        if s:
            paths = Paths(*(torch.cat([x[i] for x in s]) for i in range(4)),
                          wavelength=None if s[0][4] is None else torch.cat([x[4] for x in s]))
        else:
            empty = torch.zeros(0, 3, dtype=dtype, device=device)
            paths = Paths(empty, empty, torch.zeros(0, dtype=dtype, device=device), torch.zeros(0, dtype=torch.long, device=device))
    totals = {k: float(v.detach()) for k, v in tracer.totals.items()}
    stats = {
        "rays": m0,
        "bounces": bounces,
        "emitted_power": float(emitted.detach()),
        **{f"{k}_power": v for k, v in totals.items()},
        **{f"{k}_rays": int(v) for k, v in tracer.counts.items()},
        "max_surface_residual": float(tracer.residual),
        "seconds": time.perf_counter() - clock,
    }
    stats["power_balance_error"] = abs(stats["emitted_power"] - sum(totals.values())) / max(stats["emitted_power"], 1e-30)
    image, spectral = tracer.image, None
    if image is not None:
        if image.shape[0] > 1:
            spectral = {float(w): im for w, im in zip(tracer.wavelengths.tolist(), image)}
        image = image.sum(0)
        stats["image_power"] = float(image.sum().detach())
    return TraceResult(image, paths, stats, spectral)
