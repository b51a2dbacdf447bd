"""The bounce loop: every ray to its nearest element, that element's interaction, and the
bookkeeping (media, power, paths, statistics) as tensors.

Two loops give the same trace: `Tracer.run` compacts (finished rays dropped, each element
tested only against the rays that may reach it: the CPU's), `Tracer.run_masked` masks
(every ray kept in the chunk's arrays between its checks, so that the host never waits
for the device inside a bounce: CUDA's). Both know elements only through their interface
(`core.elements`): they never ask what shape an element is. Statistics stay tensors until
the end of the trace.
"""
import time
from dataclasses import dataclass
from typing import Optional

import torch

import dataclasses
import math
import warnings

from . import compiled, kernels, materials
from .interactions import Interaction
from .ray import Hit, Rays

ACCOUNTS = ("detected", "absorbed", "escaped", "lost", "reflected")  # reflected: Fresnel's R under fresnel_mode "weight"
SPECTRAL_MAX = 64  # up to this many distinct wavelengths get a detector image each
# Rays traced together: big enough that Python's per-operation cost is small beside the
# arithmetic, small enough that a chunk's columns stay in the cores' L2 caches. Measured
# on the achromat (benchmarks/bench_lens.py --chunk N): see README's lens section.
CHUNK = 131072
# On one thread (`threads=1`, or "auto" on a busy machine, or a torchrun process) and
# without gradients, the compacting loop traces each chunk in pieces whose columns are
# PIECE_BYTES each (32,768 rays in float64, 65,536 in float32): they stay in the core's
# 2 MB L2 cache through a bounce's few dozen live columns. The achromat, 1,000,000 rays,
# float64, one thread, in one process, pieces and whole chunks in turn, best of 5, four
# runs (benchmarks/bench_lens.py's lens): 0.375 / 0.494 / 0.511 / 0.527 s in pieces
# against 0.442 / 0.568 / 0.504 / 0.607 s without. On two threads there is no gain (0.30
# against 0.30 s), and float32 on one thread gains 5 % at most.
PIECE_BYTES = 262144
# The masked loop (`Tracer.run_masked`, CUDA's) reads which rays are still in flight
# once every this many bounces: one host read per SYNC_EVERY bounces, none inside them.
SYNC_EVERY = 4
COMPACT_BELOW = 0.75  # ... and drops the finished rays where at most this fraction is left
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
    (their sum is `image`), else None. A coherent trace also gives `fields`: the complex
    field of each wavelength on the detector's pixels `{wavelength nm: complex [H, W]}`,
    scaled so that `|field|^2` is the power per pixel (`image` is the sum over wavelengths
    of `|field|^2`: wavelengths are incoherent with each other); `field` is the one field
    of a one-wavelength trace."""

    image: Optional[torch.Tensor]
    paths: Optional[Paths]
    stats: dict
    spectral: Optional[dict] = None
    fields: Optional[dict] = None

    def to(self, device):
        """The result with its tensors (image, spectral images, fields, paths) on `device`."""
        move = lambda v: None if v is None else v.to(device)
        paths = None if self.paths is None else Paths(*(move(getattr(self.paths, n)) for n in
                                                        ("start", "end", "power", "ray", "wavelength")))
        return TraceResult(move(self.image), paths, self.stats,
                           None if self.spectral is None else {k: move(v) for k, v in self.spectral.items()},
                           None if self.fields is None else {k: move(v) for k, v in self.fields.items()})

    @property
    def field(self):
        if self.fields is None or len(self.fields) != 1:
            return None
        return next(iter(self.fields.values()))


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
        # (where every ray hits, the hit points as they are: writes copy them first, see `_put`)
        self.origin = hit.point if kernels.allof(hit.mask) else torch.where(hit.mask.unsqueeze(-1), hit.point, rays.origin)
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
        medium = kernels.pick_rows(self.medium, rows) if medium is None else medium
        return self.tracer.index_of(medium, rows)

    def power_of(self, rows):
        return kernels.pick_rows(self.tracer.power, rows)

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
        tracer = self.tracer
        if tracer.active is not None:  # the masked loop: `rows` are all the rays, the active ones stop
            self.alive = self.alive & ~tracer.active
            tracer.totals[account] = tracer.totals[account] + torch.where(tracer.active, tracer.power, 0.0).sum()
            tracer.count(account, tracer.active)
            return
        self.alive = self.alive.index_fill(0, rows, False)
        tracer.totals[account] = tracer.totals[account] + kernels.pick_rows(tracer.power, rows).sum()
        tracer.counts[account] += rows.numel()

    def add_phase(self, rows, phase):
        """A phase step `phase` (radians, a number or `[k]`) for the rays of `rows`, as an
        optical path phase lambda / 2 pi (a no-op where the trace tracks no optical path)."""
        if self.tracer.opl is not None and rows.numel():
            self.add_path(rows, phase / (2.0 * math.pi) * self.tracer.wavelength_of_rows(rows))

    def add_path(self, rows, delta):
        """Optical path `delta` `[k]` (scene units; a phase step times lambda / 2 pi) added to
        the rays of `rows`, where the trace tracks optical paths (coherent scenes); a no-op
        otherwise. What an ideal lens or a reflection's phase change uses."""
        tracer = self.tracer
        if tracer.opl is not None and rows.numel():
            if tracer.active is not None:
                delta = torch.where(tracer.active, delta, 0.0)
            tracer.opl = tracer.opl.index_put((rows,), tracer.opl.index_select(0, rows) + delta.to(tracer.opl.dtype))

    def skip(self, rows, where=None):
        """The rays of `rows` (those of them in the mask `where`) are certified not to meet
        the current element on their next segment: the next bounce does not test them
        against it (an economy of the compacting loop; the masked loop tests every ray)."""
        if self.tracer.active is not None:
            return
        if where is not None:
            rows = rows if kernels.allof(where) else rows[where]
        if rows.numel() == self.skipped.shape[1]:
            self.skipped[self.element] = True
        elif rows.numel():
            self.skipped[self.element, rows] = True


class Tracer:
    """State of one trace (see `trace`)."""

    def __init__(self, scene, count, wavelengths, keep, escape_length, dtype, device):
        """`count` rays in all, traced in chunks (`begin` each); `wavelengths`: the distinct
        wavelengths of the rays (sorted, `[W]`), "per ray" where they vary continuously, or
        None where the rays carry none; `keep`: sorted ids of the rays whose paths are kept."""
        self.scene = scene
        self.elements = list(scene.elements)
        self.coherent = bool(scene.coherent)
        # A coherent scene's field on the detector: "binning" (the rays that land on each
        # pixel add their amplitudes) or "huygens" (secondary sources on a plane before the
        # detector, summed to every pixel); chosen by the scene where the detector leaves it.
        self.method = None
        if self.coherent and scene.detector is not None:
            self.method = scene.detector.field or ("huygens" if scene.elements else "binning")
        self.samples, self.huygens_plane, self.sample_masks = [], None, []
        if scene.detector is not None:
            from .elements import Element

            if self.method == "huygens":
                self.huygens_plane = huygens_plane(scene)
                self.elements.append(Element("huygens plane", self.huygens_plane, Capture()))
            else:
                self.elements.append(Element("detector", scene.detector, "detect"))
        if not self.elements:
            raise ValueError("elements: the scene has no optical element and no detector: nothing to trace against")
        self.media = Media(materials.Constant(scene.ambient_index))
        for element in self.elements:
            element.register(self.media)
            element.prepare(device)
        self.dtype, self.device = dtype, device
        self.fresnel, self.absorption = scene.fresnel, scene.absorption
        self.fresnel_mode = getattr(scene, "fresnel_mode", "roulette")
        if self.coherent and self.fresnel:  # amplitudes carry Fresnel's T; a roulette would make the field noise
            self.fresnel_mode = "weight"
        if self.fresnel_mode not in ("roulette", "weight"):
            raise ValueError(f"fresnel_mode: expected 'roulette' or 'weight', got {self.fresnel_mode!r}")
        self.generator = torch.Generator(device=device).manual_seed(int(scene.seed)) if scene.fresnel else None
        if self.media.dispersive and wavelengths is None:
            names = [m.name for m in self.media.items if m.dispersive]
            raise ValueError(f"rays: the scene has a dispersive glass ({', '.join(names)}) but the rays carry no wavelength; "
                             "give Rays(..., wavelength=[m] nm) or use constant indices")
        if scene.absorption and wavelengths is None:
            raise ValueError("rays: absorption in glass needs the rays' wavelengths; give Rays(..., wavelength=...)")
        # Indices per medium and distinct wavelength, computed once (sources emit blocks of
        # one wavelength); per medium and ray, chunk by chunk, where wavelengths vary continuously.
        self.per_ray = isinstance(wavelengths, str)
        self.wavelengths = None if self.per_ray else wavelengths
        self.n_table = None
        if not self.media.dispersive:
            self.n_table = torch.tensor([float(mat.index()) for mat in self.media.items], dtype=dtype, device=device)
        elif not self.per_ray:
            self.n_table = torch.stack([_index(mat, wavelengths) for mat in self.media.items])  # [media, wavelengths]
        self.per_unit = 1.0 / UNITS_PER_MM[scene.unit]  # mm per scene unit
        self.unit = scene.unit
        if self.coherent and (wavelengths is None or self.per_ray or wavelengths.numel() > SPECTRAL_MAX):
            raise ValueError(f"rays: a coherent trace needs rays of at most {SPECTRAL_MAX} distinct wavelengths "
                             f"(each a coherent field of its own), got "
                             f"{'none' if wavelengths is None else 'one per ray' if self.per_ray else wavelengths.numel()}")
        self.totals = {k: torch.zeros((), dtype=dtype, device=device) for k in ACCOUNTS}
        self.counts = {k: 0 for k in ("detected", "absorbed", "escaped", "lost", "tir", "fresnel_reflected")}
        self.residual = torch.zeros((), dtype=dtype, device=device)
        self.image = None
        # One image per wavelength where there are a few (SPECTRAL_MAX), else one in all.
        groups = 1 if self.wavelengths is None or not 1 < self.wavelengths.numel() <= SPECTRAL_MAX else self.wavelengths.numel()
        self.field = None
        if scene.detector is not None:
            width, height = scene.detector.resolution
            self.image = torch.zeros(groups, height, width, dtype=dtype, device=device)
            if self.method == "binning":  # the real and imaginary parts of each wavelength's field
                self.field = torch.zeros(2, groups, height, width, dtype=dtype, device=device)
        self.keep = keep
        self.segments = []
        # The masked loop (`run_masked`): the rays on the element whose interaction runs now
        # (a bool mask over all the chunk's rays; None in the compacting loop, `run`).
        self.active = None
        self.kept_rows = None
        self.masked = False
        self.escape_length = escape_length
        # Per chunk (see `begin`): ids (rows of the chunk), the first ray's id, media, and
        # per ray the column of its wavelength in the index table, its wavelength, absorption.
        self.ids = self.medium = self.keeps = self.wavelength_of = self.wavelength = self.alpha_table = None
        self.area = self.spread = self.length = None
        self.first, self.keeps_paths = 0, False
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
        return self.n_table[medium, self.wavelength_rows(rows)]

    def per_ray_index(self):
        """True when indices differ from ray to ray (several wavelengths in a dispersive scene)."""
        return self.n_table.ndim == 2 and self.n_table.shape[1] > 1

    def n_scalar(self, medium):
        """The index of `medium` when it is the same for every ray (a 0-d tensor)."""
        return self.n_table[medium] if self.n_table.ndim == 1 else self.n_table[medium, 0]

    def wavelength_rows(self, rows):
        """Per row, the index of its distinct wavelength (a column of the index table)."""
        return self.wavelength_of.index_select(0, kernels.pick_rows(self.ids, rows))

    def wavelength_of_rows(self, rows):
        """The wavelengths of `rows` in scene units `[k]`."""
        return self.wavelength.index_select(0, self.ids.index_select(0, rows)) * (1e-6 / self.per_unit)

    def tube_area(self, rows):
        """The cross-section `[k]` of the ray tubes of `rows` where they are now (coherent
        rays; see `core.ray.Rays`): the tube grows from its origin as in free space."""
        ids = self.ids.index_select(0, rows)
        grow = self.spread.index_select(0, ids).sqrt() * self.length.index_select(0, rows)
        return (self.area.index_select(0, ids).sqrt() + grow) ** 2

    def amplitude(self, rows, power, direction, normal, binned=False):
        """The field of `rows` times the area their tubes cover on a plane of unit `normal`:
        sqrt(power x tube area) / |cos theta| (a tube of cross-section A carrying power p has
        the amplitude sqrt(p / A) and covers A / |cos theta| of the plane: a Huygens
        sample). `binned`: sqrt(p A / |cos theta|) instead, what a detector pixel adds up
        (N rays of a beam on a pixel of area N A / cos sum to the power N p it receives,
        as incoherent binning gives)."""
        cos = kernels.dot3(direction, normal.to(direction.dtype)).abs().clamp(min=1e-12)
        carried = (power * self.tube_area(rows)).clamp(min=0)
        return (carried / cos).sqrt() if binned else carried.sqrt() / cos

    def capture(self, rows, points, bounce):
        """Keep the rays of `rows` crossing the Huygens plane at `points` as secondary sources."""
        direction = bounce.direction.index_select(0, rows)
        normal = self.huygens_plane.normal
        amplitude = self.amplitude(rows, self.power.index_select(0, rows), direction, normal)
        group = None if self.field_groups() == 1 else self.wavelength_rows(rows)
        self.samples.append((points, amplitude, self.opl.index_select(0, rows), direction,
                             self.tube_area(rows), group))
        if self.active is not None:  # the masked loop: the active ones, picked after the trace
            self.sample_masks.append(self.active)
        if self.keeps is not None:  # drawn: on along the geometric ray to the detector's plane
            detector = self.scene.detector
            den = kernels.dot3(direction, detector.normal)
            t = kernels.dot3(detector.center - points, detector.normal) / torch.where(den == 0, 1.0, den)
            t = torch.where((den == 0) | (t < 0), 0.0, t)
            self.draw(rows, points, points + t.unsqueeze(-1) * direction)

    def field_groups(self):
        return self.image.shape[0]

    def fields(self):
        """The complex field of each wavelength on the detector's pixels, scaled so that
        |field|^2 is the power per pixel: `{wavelength nm: complex [H, W]}`."""
        detector = self.scene.detector
        width, height = detector.resolution
        root = (detector.size[0] * detector.size[1] / (width * height)).sqrt()
        keys = [float(w) for w in self.wavelengths.tolist()]
        if self.method == "binning":
            return {w: torch.complex(re, im) / root for w, re, im in zip(keys, self.field[0], self.field[1])}
        from . import wave

        pixels = detector.pixel_centers().reshape(-1, 3)
        normal = self.huygens_plane.normal
        zero = torch.zeros(height, width, dtype=torch.complex128 if self.dtype == torch.float64 else torch.complex64,
                           device=self.device)
        out = {w: zero for w in keys}
        if self.sample_masks:  # the masked loop's samples: all rays at each capture, picked once here
            self.samples = [tuple(None if v is None else v[mask] for v in sample)
                            for sample, mask in zip(self.samples, self.sample_masks)]
            self.sample_masks = []
        if not self.samples:
            return out
        points, amplitude, opl, direction, area, group = (
            None if self.samples[0][i] is None else torch.cat([x[i] for x in self.samples]) for i in range(6))
        for g, w in enumerate(keys):
            rows = None if group is None else (group == g).nonzero().squeeze(1)
            if rows is not None and rows.numel() == 0:
                continue
            pick = (lambda v: v) if rows is None else (lambda v: v.index_select(0, rows))
            p, d, a = pick(points), pick(direction), pick(area)
            huygens_sampling(p, d, a, normal, pixels, w, self.unit)
            amp = pick(amplitude)
            # (distances from the plane's point, not the samples' mean: the same for every
            # share of the samples, so a sharded trace's sum is this one, core.distributed)
            field = wave.huygens(p, torch.complex(amp, torch.zeros_like(amp)), pixels, w, normal, opl=pick(opl),
                                 unit=self.unit, origin=self.huygens_plane.point)
            out[w] = field.view(height, width) * root
        return out

    def uniform(self, k, like):
        return torch.rand(k, generator=self.generator, dtype=like.dtype, device=like.device)

    def detect(self, detector, rows, points, power, bounce=None):
        """Splat the power of `rows`, landing at `points`, into the image (of its wavelength);
        in a coherent binning trace, their complex amplitudes into the field."""
        groups = self.image.shape[0]
        group = None if groups == 1 else self.wavelength_rows(rows)
        if self.active is not None:  # the masked loop: the others land nowhere, with nothing
            points = torch.where(self.active.unsqueeze(-1), points, detector.center.to(points.dtype))
            power = torch.where(self.active, power, 0.0)
        if self.method != "binning":
            self.image = self.image + detector.splat(points, power, group, groups)
            return
        direction = bounce.direction.index_select(0, rows)
        amplitude = self.amplitude(rows, power, direction, detector.normal, binned=True)
        k = 2.0 * math.pi / self.wavelength_of_rows(rows)
        self.field = self.field + detector.splat_field(points, direction, amplitude, self.opl.index_select(0, rows), k,
                                                       group, groups)

    def count(self, name, mask):
        """Count the rays of the bool `mask` (of the interaction's rays; in the masked loop
        the active ones among them) under `name`: a tensor, read once after the trace."""
        if self.active is not None:
            mask = mask & self.active
        self.counts[name] = self.counts[name] + mask.sum()

    def note_residual(self, value):
        if value is not None and value.numel():
            self.residual = torch.maximum(self.residual, value.detach().max())

    def travel(self, bounce, rows, t, n=None, medium=None):
        """Rays of `rows` moved `t` through their current medium (or `medium`, an id; index
        `n`, default looked up): optical path and absorption."""
        if not self.tracks_travel():
            return
        if self.opl is not None:
            n = bounce.index(rows) if n is None else n
            self.opl = self.opl.index_put((rows,), self.opl.index_select(0, rows) + n * t, accumulate=False)
        if self.length is not None:
            self.length = self.length.index_put((rows,), self.length.index_select(0, rows) + t)
        if self.alpha_table is not None:
            media = bounce.medium.index_select(0, rows) if medium is None else torch.full_like(rows, medium)
            alpha = self.alpha_table[media, self.ids.index_select(0, rows)]
            power = self.power.index_select(0, rows)
            kept = power * torch.exp(-alpha * t)
            self.totals["absorbed"] = self.totals["absorbed"] + (power - kept).sum()
            self.power = self.power.index_put((rows,), kept)

    def tracks_travel(self):
        """Whether moving rays changes any state the trace keeps (optical paths, tube
        lengths, absorption in glass); where not, `travel` has nothing to do."""
        return self.opl is not None or self.length is not None or self.alpha_table is not None

    def draw(self, rows, start, end, mask=None):
        """Keep the segments `start -> end` of the `rows` whose emitted ray is drawn. In the
        masked loop (`rows` all the rays) those of the drawn rays in `mask` (default: the
        active ones), kept with their mask and picked after the trace."""
        if self.keeps is None:
            return
        if self.masked:  # (`rows` are all the rays; kept_rows is set where `keeps` is)
            mask = self.active if mask is None else mask
            k = self.kept_rows  # (their rows now; `kept_valid`: still in the arrays, see `run_masked`)
            ids = self.ids.index_select(0, k)
            wavelength = None if self.wavelength is None else self.wavelength.index_select(0, ids)
            self.segments.append((start.index_select(0, k), end.index_select(0, k), self.power.index_select(0, k),
                                  ids + self.first, wavelength, mask.index_select(0, k) & self.kept_valid))
            return
        ids = self.ids.index_select(0, rows)
        kept = self.keeps.index_select(0, ids)
        if bool(kept.any()):
            wavelength = None if self.wavelength is None else self.wavelength.index_select(0, ids)[kept]
            self.segments.append((start[kept], end[kept], self.power.index_select(0, rows)[kept], ids[kept] + self.first,
                                  wavelength))

    # ---------------------------------------------------------------- the loop
    def nearest(self, rays, leaving_element, leaving, skipped):
        """Per ray the nearest hit over the elements: `(which [m], hits, counts)` with
        `hits[k] = (rows or None, Hit over those rows)` and `counts[k]` the number of rays
        whose nearest hit is on element k (`which == k`)."""
        m = len(rays)
        best = torch.full((m,), float("inf"), dtype=rays.dtype, device=rays.device)
        which = torch.full((m,), -1, dtype=torch.long, device=rays.device)
        hits = []
        found = False  # some ray has a hit so far (a finite `best`)
        span = None  # the box of the rays' origins (lo [3], hi [3])
        for k, element in enumerate(self.elements):
            rows = None
            need = None if skipped is None or not kernels.anyof(skipped[k]) else ~skipped[k]
            box = self.boxes[k]
            if k and box is not None and found:
                # Rays whose nearest hit so far is nearer than the element's bounding box
                # cannot hit it first: they are not tested against it. First for all at
                # once: the box of their origins farther from it than the farthest hit so
                # far (with a margin for the rounding of the rays' own distances).
                lo, hi = box
                if span is None:
                    origin = rays.origin.detach()
                    span = torch.aminmax(origin, dim=0)  # (one pass: 5x faster than amin and amax over [m, 3])
                apart = torch.maximum(lo - span[1], span[0] - hi).clamp(min=0)
                reach = float(best.max())
                if float(kernels.dot(apart, apart)) > reach * reach * (1.0 + 1e-9):
                    hits.append((None, None))
                    continue
                gap = torch.maximum(lo - rays.origin, rays.origin - hi).clamp_(min=0)
                near = kernels.dot3(gap, gap) <= best * best
                need = near if need is None else need & near
            if need is not None:
                if not kernels.anyof(need):
                    hits.append((None, None))
                    continue
                if not kernels.allof(need):
                    rows = need.nonzero().squeeze(1)
            sub = rays if rows is None else rays.select(rows)
            # The surface each ray leaves, where it leaves this element (None: no ray does).
            here = leaving_element == k
            left = None
            if kernels.anyof(here):
                left = torch.where(here, leaving, -1)
                left = left if rows is None else left.index_select(0, rows)
            hit = element.intersect(sub, left)
            t = hit.t.detach()
            if rows is not None:
                t = torch.full((m,), float("inf"), dtype=t.dtype, device=t.device).index_put((rows,), t)
            closer = t < best
            if kernels.anyof(closer):
                found = True
                best, which = torch.where(closer, t, best), torch.where(closer, k, which)
            hits.append((rows, hit))
        counts = [0 if hit is None else int(torch.count_nonzero(which == k)) for k, (_, hit) in enumerate(hits)]
        return which, hits, counts

    def begin(self, rays, first):
        """The per-ray state of a chunk: `rays`, the rays `first ... first + len(rays) - 1`."""
        m, device = len(rays), self.device
        self.first = first
        self.ids = torch.arange(m, device=device)
        self.medium = torch.zeros(m, dtype=torch.long, device=device)
        self.wavelength = rays.wavelength
        if rays.wavelength is not None:
            if self.per_ray:
                self.wavelength_of = self.ids
                if self.media.dispersive:
                    self.n_table = torch.stack([_index(mat, rays.wavelength) for mat in self.media.items])  # [media, m]
            else:
                self.wavelength_of = torch.searchsorted(self.wavelengths, rays.wavelength.detach()).clamp_(
                    max=self.wavelengths.numel() - 1)
        if self.absorption:
            self.alpha_table = torch.stack([torch.as_tensor(mat.absorption(rays.wavelength), dtype=self.dtype, device=device)
                                            .expand(m) * self.per_unit for mat in self.media.items])
        if self.coherent:
            if rays.opl is None or rays.area is None or rays.spread is None or rays.wavelength is None:
                missing = [n for n in ("wavelength", "opl", "area", "spread") if getattr(rays, n) is None]
                raise ValueError(f"rays: a coherent trace needs each ray's {', '.join(missing)} (Rays(..., wavelength=, "
                                 "opl=, area=, spread=); a scene's sources give them)")
            self.area, self.spread = rays.area, rays.spread
        self.keeps = self.kept_rows = None
        if self.keep is not None:
            lo, hi = (int(v) for v in torch.searchsorted(self.keep, torch.tensor([first, first + m], device=device)))
            if hi > lo:
                self.keeps = torch.zeros(m, dtype=torch.bool, device=device)
                self.keeps[self.keep[lo:hi] - first] = True
                if self.masked:
                    self.kept_rows = self.keep[lo:hi] - first
                    self.kept_valid = torch.ones(hi - lo, dtype=torch.bool, device=device)
        self.keeps_paths = self.keeps is not None

    def run(self, rays, max_bounces):
        """Trace the chunk `rays` (after `begin`) to the end; returns the bounces it took."""
        self.power, self.opl = rays.power, rays.opl
        m0 = len(rays)
        self.length = torch.zeros(m0, dtype=rays.dtype, device=rays.device) if self.coherent else None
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
            m = len(rays)
            which, hits, counts = self.nearest(rays, leaving_element, leaving, skipped)
            hit = _gather(rays, which, hits, counts)
            if self.keeps is not None:
                end = torch.where(hit.mask.unsqueeze(-1), hit.point, rays.origin + self.escape_length * rays.direction)
                self.draw(torch.arange(m, device=self.device), rays.origin, end)
            miss = ~hit.mask
            if kernels.anyof(miss):
                self.totals["escaped"] = self.totals["escaped"] + self.power[miss].sum()
                self.counts["escaped"] += int(torch.count_nonzero(miss))
            step = Bounce(self, rays, hit)
            if self.tracks_travel():
                moved = hit.mask.nonzero().squeeze(1)
                self.travel(step, moved, hit.t.index_select(0, moved))
            rays = Rays(rays.origin, rays.direction, rays.wavelength, self.power, self.opl)
            step.rays = rays
            for k, element in enumerate(self.elements):
                if counts[k] == 0:
                    continue
                every = counts[k] == m
                rows = torch.arange(m, device=self.device) if every else (which == k).nonzero().squeeze(1)
                step.element = k
                step.element_surface = element.surface
                element_hit = hit if every else hit.select(rows)
                self.note_residual(element.residual(element_hit.point, element_hit.index) if element_hit.residual is None
                                   else element_hit.residual)
                element.interact(step, rows, element_hit)
            alive = step.alive
            if kernels.allof(alive):  # nothing stopped: the arrays as they are
                rays = Rays(step.origin, step.direction, rays.wavelength, self.power, self.opl)
                leaving_element, leaving, skipped = which, step.leaving, step.skipped
                self.medium = step.medium
                continue
            if not kernels.anyof(alive):  # every ray stopped: the chunk is done
                break
            live = alive.nonzero().squeeze(1)
            rays = Rays(step.origin.index_select(0, live), step.direction.index_select(0, live),
                        None if rays.wavelength is None else rays.wavelength.index_select(0, live),
                        self.power.index_select(0, live), None if self.opl is None else self.opl.index_select(0, live))
            self.power, self.opl = rays.power, rays.opl
            if self.length is not None:
                self.length = self.length.index_select(0, live)
            leaving_element = which.index_select(0, live)
            leaving = step.leaving.index_select(0, live)
            skipped = step.skipped[:, live]
            self.medium = step.medium.index_select(0, live)
            self.ids = self.ids.index_select(0, live)
        return bounces


    def nearest_masked(self, rays, alive, leaving_element, leaving):
        """`nearest` for the masked loop: every element tested against every ray, and one
        hit record over all of them by selection (no rows, nothing read from the device):
        `(which [m], Hit)`. A ray that is not `alive`, or meets nothing, has which = -1, its
        start as point and -direction as normal (finite values for the masked arithmetic)."""
        m = len(rays)
        best = torch.full((m,), float("inf"), dtype=rays.dtype, device=rays.device)
        which = torch.full((m,), -1, dtype=torch.long, device=rays.device)
        hits = []
        for k, element in enumerate(self.elements):
            hit = element.intersect(rays, torch.where(leaving_element == k, leaving, -1))
            t = torch.where(hit.mask & alive, hit.t.detach(), float("inf"))
            closer = t < best
            best, which = torch.where(closer, t, best), torch.where(closer, k, which)
            hits.append(hit)
        t = torch.full((m,), float("inf"), dtype=rays.dtype, device=rays.device)
        point, normal = rays.origin, -rays.direction
        front = torch.zeros(m, dtype=torch.bool, device=rays.device)
        index = torch.full((m,), -1, dtype=torch.long, device=rays.device)
        for k, hit in enumerate(hits):
            win = which == k
            column = win.unsqueeze(-1)
            t = torch.where(win, hit.t, t)
            point = torch.where(column, hit.point, point)
            normal = torch.where(column, hit.normal.to(normal.dtype), normal)
            front = torch.where(win, hit.front, front)
            index = torch.where(win, hit.index, index)
        return which, Hit(t, point, normal, which >= 0, front, index)

    def run_masked(self, rays, max_bounces):
        """`run` without compaction, for devices that should never wait for the host (CUDA):
        every ray stays in the chunk's arrays, finished ones masked out; each element is
        intersected with all of them and its interaction applied to those whose nearest hit
        it is (`self.active`); statistics are tensors. The host reads the device once every
        `SYNC_EVERY` bounces, never inside a bounce: which rays are still in flight (none:
        the chunk is done; at most `COMPACT_BELOW` of the arrays: the finished ones are
        dropped, so that they cost nothing more). Returns the last bounce that had rays in
        flight (a 0-d tensor)."""
        self.power, self.opl = rays.power, rays.opl
        m = len(rays)
        device = self.device
        self.length = torch.zeros(m, dtype=rays.dtype, device=device) if self.coherent else None
        alive = torch.ones(m, dtype=torch.bool, device=device)
        leaving_element = torch.full((m,), -1, dtype=torch.long, device=device)
        leaving = torch.full((m,), -1, dtype=torch.long, device=device)
        everyone = torch.arange(m, device=device)
        last = torch.zeros((), dtype=torch.long, device=device)
        origin, direction, wavelength = rays.origin, rays.direction, rays.wavelength
        finished = False
        for bounce in range(max_bounces):
            if bounce and bounce % SYNC_EVERY == 0:
                live = alive.nonzero().squeeze(1)  # the one read of these SYNC_EVERY bounces
                if live.numel() == 0:
                    finished = True
                    break
                if live.numel() <= COMPACT_BELOW * alive.numel():
                    pick = lambda v: None if v is None else v.index_select(0, live)
                    origin, direction, wavelength = pick(origin), pick(direction), pick(wavelength)
                    self.power, self.opl, self.length = pick(self.power), pick(self.opl), pick(self.length)
                    self.medium, self.ids = pick(self.medium), pick(self.ids)
                    leaving_element, leaving = pick(leaving_element), pick(leaving)
                    if self.kept_rows is not None:  # the drawn rays' new rows (-1: finished, dropped)
                        moved = torch.full_like(alive, -1, dtype=torch.long).index_put_((live,), torch.arange(
                            live.numel(), device=device)).index_select(0, self.kept_rows)
                        self.kept_valid = self.kept_valid & (moved >= 0)
                        self.kept_rows = moved.clamp(min=0)
                    alive = torch.ones(live.numel(), dtype=torch.bool, device=device)
                    everyone = torch.arange(live.numel(), device=device)
            last = torch.where(alive.any(), bounce, last)
            rays = Rays(origin, direction, wavelength, self.power, self.opl)
            which, hit = self.nearest_masked(rays, alive, leaving_element, leaving)
            if self.keeps is not None:
                end = torch.where(hit.mask.unsqueeze(-1), hit.point, origin + self.escape_length * direction)
                self.draw(everyone, origin, end, alive)
            miss = alive & ~hit.mask
            self.totals["escaped"] = self.totals["escaped"] + torch.where(miss, self.power, 0.0).sum()
            self.count("escaped", miss)
            step = Bounce(self, rays, hit)
            if self.tracks_travel():
                self.travel(step, everyone, torch.where(hit.mask, hit.t, 0.0))
            rays = Rays(origin, direction, wavelength, self.power, self.opl)
            step.rays = rays
            # (a surface index only where it is this element's: another's may be out of its range)
            for k, element in enumerate(self.elements):
                self.active = hit.mask & (which == k)
                step.element, step.element_surface = k, element.surface
                index = torch.where(self.active, hit.index, 0)
                self.note_residual(torch.where(self.active, element.residual(hit.point, index), 0.0))
                element.interact(step, everyone, hit)
            self.active = None
            alive = step.alive
            origin, direction = step.origin, step.direction
            leaving_element, leaving, self.medium = which, step.leaving, step.medium
        if not finished:  # rays still in flight after max_bounces are lost
            last = torch.where(alive.any(), max_bounces, last)
            self.totals["lost"] = self.totals["lost"] + torch.where(alive, self.power, 0.0).sum()
            self.count("lost", alive)
        return last


class Capture(Interaction):
    """The Huygens plane of a coherent trace: the rays stop there, each kept as a secondary
    source (`Tracer.capture`); their power counts as detected."""

    kind = "capture"

    def apply(self, bounce, rows, hit):
        bounce.stop(rows, "detected")
        bounce.tracer.capture(rows, hit.point, bounce)


def huygens_plane(scene):
    """The plane on which a coherent Huygens trace samples the field: parallel to the
    detector, on the side the light comes from, `detector.huygens_distance` before it or,
    where that is not given, just past the element nearest the detector (past the vertices
    of its drawing; an infinite plane, a stop, must then be parallel to the detector). Its
    normal points to the detector. Returns a `core.surfaces.plane.Plane` with its
    `distance` from the detector (scene units)."""
    from .surfaces.plane import Plane

    detector = scene.detector
    n, c = detector.normal, detector.center
    side = 1.0
    if scene.sources:
        origins = scene.extreme_origins(c.dtype, c.device)
        side = 1.0 if float(((origins - c) @ n).mean()) >= 0 else -1.0
    toward = n * side  # from the detector toward the light
    distance = detector.huygens_distance
    if distance is None:
        if not scene.elements:
            raise ValueError("detector.huygens_distance: a Huygens field needs a plane to sample; with no element "
                             "before the detector give its distance")
        corners = detector.corners()
        nearest = []
        for element in scene.elements:
            lo, hi = (b.detach().to(c.dtype) for b in element.bounds())
            if bool(torch.isfinite(lo).all()) and bool(torch.isfinite(hi).all()):
                # the element's nearest point to the detector: its drawing's vertices (the
                # bounding box is looser: a disc's box is a cube), less the drawing's error
                reach = math.inf
                for _, _, drawn in element.drawables():
                    v = drawn.vertices.to(dtype=c.dtype, device=c.device)
                    reach = min(reach, float(((v - c) @ toward).min()) - (drawn.error or 0.0))
            else:
                at = element.residual(torch.cat((c.unsqueeze(0), corners)), None).detach()
                if float(at.max() - at.min()) > 1e-9 * (1.0 + float(at.max())):
                    raise ValueError(f"detector.huygens_distance: element {element.name!r} is an infinite surface not "
                                     "parallel to the detector; give the distance of the Huygens plane")
                reach = float(at[0])
            if not reach > 0:
                raise ValueError(f"detector.huygens_distance: element {element.name!r} reaches the detector's plane; "
                                 "give the distance of the Huygens plane")
            nearest.append(reach)
        distance = min(nearest) * (1.0 - 1e-9)
    plane = Plane(c + toward * distance, -toward, up=detector.up)
    plane.distance = float(distance)
    return plane


def huygens_sampling(points, direction, area, normal, pixels, wavelength, unit, limit=math.pi):
    """Warn (`core.wave.AliasingWarning`) where the Huygens plane is sampled too coarsely for
    the pixels: between neighbouring samples (about sqrt(tube area / cos) apart) the phase
    toward a pixel, relative to the rays' own, turns by k s |t_pixel - t_ray| (t: the unit
    vectors' components along the plane); above pi the sum aliases."""
    from . import wave

    if points.shape[0] == 0:
        return
    with torch.no_grad():
        k = 2.0 * math.pi / (wavelength * 1e-6 * UNITS_PER_MM[unit])
        cos = kernels.dot3(direction, normal).abs().clamp(min=1e-12)
        spacing = (area / cos).sqrt()
        pick = torch.linspace(0, points.shape[0] - 1, min(points.shape[0], 20000), device=points.device).long()
        p, d, s = points[pick], direction[pick], spacing[pick]
        worst = 0.0
        for q in pixels[[0, -1, pixels.shape[0] // 2]]:
            u = kernels.normalize(q - p) - d
            t = u - kernels.dot3(u, normal).unsqueeze(-1) * normal
            worst = max(worst, float((k * s * t.norm(dim=-1)).max()))
        if worst > limit:
            warnings.warn(f"huygens: the rays on the Huygens plane are about {float(s.median()):.3g} apart, and the phase "
                          f"toward the detector's pixels turns by up to {worst:.3g} rad between neighbours (more than "
                          f"{limit:.3g}): the field aliases; trace more rays or a smaller detector", wave.AliasingWarning,
                          stacklevel=3)


def _put(tensor, rows, values, name, bounce):
    """`tensor` with `rows` replaced by `values`: in place on the bounce's own copy when no
    gradient is involved (one copy per bounce, not one per write). In the masked loop
    `rows` are all the rays and only the tracer's active ones change."""
    values = values.to(tensor.dtype)
    active = bounce.tracer.active
    if active is not None:
        return torch.where(active.view(-1, *(1,) * (tensor.ndim - 1)), values, tensor)
    if rows.numel() == tensor.shape[0]:  # rows are sorted and distinct: all of them, in order
        return values
    if torch.is_grad_enabled() and (tensor.requires_grad or values.requires_grad):
        return tensor.index_put((rows,), values)
    if name not in bounce.owned:
        tensor = tensor.clone()
        bounce.owned.add(name)
    return tensor.index_put_((rows,), values)


def _gather(rays, which, hits, counts):
    """One hit record over all rays from the elements' own (`hits[k] = (rows, hit)`;
    `counts[k]`: the rays whose nearest hit is element k's)."""
    winners = [k for k in range(len(hits)) if hits[k][1] is not None and counts[k]]
    if len(winners) == 1 and hits[winners[0]][0] is None:
        return hits[winners[0]][1]  # one element has every hit: its record is the answer (misses are misses there)
    m = len(rays)
    t = torch.full((m,), float("inf"), dtype=rays.dtype, device=rays.device)
    point, normal = rays.origin, torch.zeros_like(rays.origin)
    mask = torch.zeros(m, dtype=torch.bool, device=rays.device)
    front = torch.zeros_like(mask)
    index = torch.full((m,), -1, dtype=torch.long, device=rays.device)
    for k, (rows, hit) in enumerate(hits):
        if hit is None or not counts[k]:
            continue
        win = (which == k).nonzero().squeeze(1)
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


def trace(scene, rays=None, keep_paths=0, dtype=None, device="cpu", escape_length=None, chunk=CHUNK, memory=None,
          progress=None, threads="auto", span=None, masked=None):
    """Follow the rays of `scene` (or the given `rays`) until they are absorbed, detected,
    leave the scene, or exceed `scene.max_bounces`.

    The scene is cast to the trace's dtype and device first (a float64 trace is float64
    through every surface, glass index and detector). Refraction follows Snell's law
    between the media on either side (total internal reflection becomes reflection;
    with `scene.fresnel`, Fresnel reflection by Russian roulette); mirrors reflect;
    absorbers, stops, lens edges and the detector stop rays; the detector accumulates
    power into an image by bilinear splatting. Differentiable end to end.
    `keep_paths`: how many of the emitted rays (evenly spaced) keep their segments for
    drawing, or the sorted ids of those rays; 0 keeps none and costs nothing.

    The rays are traced `chunk` at a time (a scene's rays are emitted chunk by chunk too):
    images and statistics of the chunks are summed, and the result does not depend on the
    chunk size (but for the rounding of sums, and the Fresnel roulette's draws). `memory`:
    a budget in bytes for a trace without gradients (the chunk is made small enough to
    stay within it; with gradients the graph of every chunk is kept until backward).
    `progress(done, total)`: called after each chunk. `threads`: "auto" (the default)
    times a few operations with torch's threads and with one before the first chunk and
    every 16 chunks (`_Threads`), checks that guess on the trace itself (a chunk on torch's
    threads, a piece of the next on one, timed per ray), and goes on with the faster: on a machine whose cores are
    busy with other work torch's threads wait on each other, one thread does not; an int:
    that many threads for this trace; None: torch's setting.
    The thread setting is restored afterwards. `dtype`: the trace's (default float32;
    float64 for a coherent scene, whose phases k x optical path need it).

    A coherent scene (`scene.coherent`) traces the optical path of every ray and gives the
    complex field on the detector (`TraceResult.fields`) and its intensity as the image,
    by the detector's `field` method: "binning" (each ray's amplitude, its tube's
    sqrt(power x area), with the phase exp(i k OPL) carried to the pixel's centre along
    its direction, splatted bilinearly) or "huygens" (the rays stop on a plane parallel
    to the detector, `huygens_plane`, and each is a secondary source of the
    Rayleigh-Sommerfeld sum over the pixels, `core.wave.huygens`). Mirrors add a phase of
    pi; Fresnel weights transmitted amplitudes by T (never a roulette).
    `span`: `(start, stop)`, trace only the rays `start ... stop - 1` of the m in all (one
    shard of the trace: ray ids, kept paths and powers as in the whole, `stats["rays"]` the
    shard's count); `core.distributed.trace` gives each process one and sums the results.
    `masked`: trace with the masked loop (`Tracer.run_masked`: no ray is dropped from the
    arrays, so the host never waits for the device inside a bounce) rather than the
    compacting one (`Tracer.run`: finished rays dropped, each element tested only against
    the rays that may reach it, fastest on a CPU); None (the default) picks the masked loop
    on any device but the CPU. Both give the same images and statistics (but for the
    Fresnel roulette's draws).
    Returns a `TraceResult` (image `[H, W]` or None, paths or None, stats).
    """
    clock = time.perf_counter()
    device = check_device(device if rays is None else rays.device)
    if dtype is None:
        dtype = torch.float64 if scene.coherent else torch.float32
    chunk = chunk_size(chunk, memory, dtype if rays is None else rays.dtype)
    if rays is None:
        if not scene.sources:
            raise ValueError("sources: the scene has no light source")
        m0 = scene.ray_count()
        wavelengths = None
        if scene.dispersive or scene.absorption or scene.coherent:  # (the rays carry their wavelength only then)
            wavelengths = torch.tensor(sorted({float(s.wavelength) for s in scene.sources}), dtype=dtype, device=device)
        if escape_length is None:
            escape_length = 2.0 * max(float(scene.extreme_origins(dtype, device).abs().max()), 1.0)

        def part(first, stop):
            return scene.emit(dtype, device, first, stop)
    else:
        dtype, device = rays.dtype, rays.device
        m0 = len(rays)
        wavelengths = _distinct(rays.wavelength)
        if escape_length is None:
            escape_length = 2.0 * float(max(rays.origin.abs().max(), 1.0)) if m0 else 1.0

        def part(first, stop):
            names = ("origin", "direction", "wavelength", "power", "opl", "area", "spread")
            out = rays if (first, stop) == (0, m0) else Rays(**{n: None if getattr(rays, n) is None else
                                                                 getattr(rays, n)[first:stop] for n in names})
            if out.power is None:
                out = dataclasses.replace(out, power=torch.full((len(out),), 1.0 / m0, dtype=dtype, device=device))
            return out
    if masked is None:
        masked = device.type != "cpu"
    scene = scene.to(dtype, device)
    keep = _kept_rays(keep_paths, m0, device)
    lo, hi = _span(span, m0)
    tracer = Tracer(scene, m0, wavelengths, keep, escape_length, dtype, device)
    tracer.masked = bool(masked)
    emitted = torch.zeros((), dtype=dtype, device=device)
    bounces = 0
    chunks = -(-(hi - lo) // chunk)
    pool = _Threads(threads if device.type == "cpu" else None, min(chunk, hi - lo), dtype,  # (CPU threads: CPU traces)
                    trials=True)
    try:
        with compiled.tracing(m0):  # (every chunk and shard of a large trace takes the same path: `compiled.wanted`)
            for k in range(chunks):
                first = lo + k * chunk
                stop = min(first + chunk, hi)
                pool.before(k)
                rays_k = part(first, stop)
                emitted = emitted + rays_k.power.sum()
                if tracer.masked:
                    tracer.begin(rays_k, first)
                    with kernels.no_host_reads():
                        bounces = torch.maximum(torch.as_tensor(bounces, device=device), tracer.run_masked(rays_k, scene.max_bounces))
                else:
                    # On one thread without gradients, the chunk in pieces whose columns stay in the
                    # core's cache (`PIECE_BYTES`); on several, each thread has its share of every
                    # column. Not under the Fresnel roulette, whose draws follow the chunk: a trace
                    # of a seed gives the same rays whatever the thread count.
                    drawn = tracer.fresnel and tracer.fresnel_mode == "roulette"
                    at = 0
                    while at < len(rays_k):  # (the thread count may change after a piece: `_Threads.done`)
                        piece = len(rays_k) - at
                        if (pool.chosen == 1 or pool.trial) and not torch.is_grad_enabled() and not drawn:
                            piece = min(piece, PIECE_BYTES // torch.finfo(dtype).bits * 8)
                        rays_p = rays_k if piece == len(rays_k) else _rows(rays_k, at, at + piece)
                        pool.start()
                        tracer.begin(rays_p, first + at)
                        bounces = max(bounces, tracer.run(rays_p, scene.max_bounces))
                        pool.done(k, piece)
                        at += piece
                if progress is not None:
                    progress(stop - lo, hi - lo)
    finally:
        pool.close()
    paths = None
    if isinstance(keep_paths, torch.Tensor) or keep_paths:
        s = [x if len(x) == 5 else tuple(None if v is None else v[x[5]] for v in x[:5]) for x in tracer.segments]
        if s:
            paths = Paths(*(torch.cat([x[i] for x in s]) for i in range(4)),
                          wavelength=None if s[0][4] is None else torch.cat([x[4] for x in s]))
        else:
            empty = torch.zeros(0, 3, dtype=dtype, device=device)
            paths = Paths(empty, empty, torch.zeros(0, dtype=dtype, device=device), torch.zeros(0, dtype=torch.long, device=device))
    totals = {k: float(v.detach()) for k, v in tracer.totals.items()}
    stats = {
        "rays": hi - lo,
        "chunk": chunk,
        "threads": pool.chosen,
        "bounces": int(bounces),
        "emitted_power": float(emitted.detach()),
        **{f"{k}_power": v for k, v in totals.items()},
        **{f"{k}_rays": int(v) for k, v in tracer.counts.items()},
        "max_surface_residual": float(tracer.residual),
        "seconds": time.perf_counter() - clock,
    }
    stats["power_balance_error"] = abs(stats["emitted_power"] - sum(totals.values())) / max(stats["emitted_power"], 1e-30)
    fields = None
    if tracer.method is not None:
        # the field (a Huygens sum: S x P terms, often the longest part of the trace) under
        # the same thread policy as the chunks, probed afresh
        sums = _Threads(threads, _Threads.PARALLEL, dtype)
        try:
            sums.before(0)
            fields = tracer.fields()
        finally:
            sums.close()
        tracer.image = torch.stack([f.real ** 2 + f.imag ** 2 for f in fields.values()])
        stats["field"] = tracer.method
        if tracer.method == "huygens":
            stats["huygens_samples"] = sum(len(x[0]) for x in tracer.samples)
            stats["huygens_distance"] = tracer.huygens_plane.distance
        stats["seconds"] = time.perf_counter() - clock
    image, spectral = tracer.image, None
    if image is not None:
        if image.shape[0] > 1:
            spectral = {float(w): im for w, im in zip(tracer.wavelengths.tolist(), image)}
        image = image.sum(0)
        stats["image_power"] = float(image.sum().detach())
    return TraceResult(image, paths, stats, spectral, fields)


# Bytes of working memory per ray of a chunk (float32, float64), without gradients or kept
# paths: the peak's growth per ray at chunks of 64K to 256K rays of the built-in achromat
# scene (`benchmarks/bench_memory.py --per-ray`: float32 590 to 770, float64 1,040 to
# 1,350), rounded up.
BYTES_PER_RAY = {4: 900, 8: 1400}
MIN_CHUNK = 1024


def _rows(rays, start, stop):
    """The rays `start ... stop - 1` of `rays`, with all their fields (views, not copies)."""
    return Rays(**{f.name: None if getattr(rays, f.name) is None else getattr(rays, f.name)[start:stop]
                   for f in dataclasses.fields(rays)})


def check_device(device):
    """`device` as a torch.device, where torch can use it here; else a ValueError saying why."""
    try:
        device = torch.device(device)
    except (RuntimeError, TypeError) as error:
        raise ValueError(f"device: expected 'cpu', 'cuda' or 'cuda:N', got {device!r}") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            build = "a CPU build of torch" if torch.version.cuda is None else f"torch built for CUDA {torch.version.cuda}"
            raise ValueError(f"device: {str(device)!r} asked for, but torch here has no CUDA device ({build}, "
                             f"torch.cuda.is_available() is False); use 'cpu'")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ValueError(f"device: {str(device)!r} asked for, but torch sees {torch.cuda.device_count()} CUDA "
                             f"device(s) (0..{torch.cuda.device_count() - 1})")
        if device.index is None:  # (as tensors name it: 'cuda:0', so that devices compare equal)
            device = torch.device("cuda", torch.cuda.current_device())
    elif device.type != "cpu":
        backend = getattr(torch, device.type, None)
        if backend is None or not getattr(backend, "is_available", lambda: False)():
            raise ValueError(f"device: {str(device)!r} is not available to torch here; use 'cpu'")
    return device


def chunk_size(chunk, memory, dtype):
    """The chunk for a trace: `chunk` rays, fewer where the `memory` budget (bytes) needs it."""
    if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
        raise ValueError(f"chunk: expected an integer >= 1 (rays traced at a time), got {chunk!r}")
    if memory is None:
        return chunk
    if isinstance(memory, bool) or not isinstance(memory, (int, float)) or not memory > 0:
        raise ValueError(f"memory: expected a number of bytes > 0, got {memory!r}")
    per_ray = BYTES_PER_RAY[torch.finfo(dtype).bits // 8]
    fits = int(memory // per_ray)
    if fits < MIN_CHUNK:
        raise ValueError(f"memory: a budget of {memory:,.0f} bytes holds fewer than {MIN_CHUNK:,} rays "
                         f"({per_ray} bytes each in {str(dtype).replace('torch.', '')}); give at least "
                         f"{MIN_CHUNK * per_ray:,} bytes")
    return min(chunk, fits)


def _span(span, count):
    """The rays `(start, stop)` of a trace's `span` (None: all `count`)."""
    if span is None:
        return 0, count
    try:
        start, stop = (int(v) for v in span)
    except (TypeError, ValueError):
        raise ValueError(f"span: expected (start, stop), two ray ids, got {span!r}") from None
    if not 0 <= start <= stop <= count:
        raise ValueError(f"span: expected 0 <= start <= stop <= {count} (the rays in all), got ({start}, {stop})")
    return start, stop


def _distinct(wavelength):
    """The distinct wavelengths of given rays (sorted), "per ray" where most rays have their
    own, or None."""
    if wavelength is None:
        return None
    w = torch.unique_consecutive(wavelength.detach())
    if w.numel() > wavelength.shape[0] // 2:
        return "per ray"
    return torch.unique(w)


def _kept_rays(keep_paths, count, device):
    """Sorted ids of the rays that keep their paths: `keep_paths` evenly spaced ones (an
    int), or the given ids; None for none."""
    if isinstance(keep_paths, torch.Tensor):
        ids = torch.unique(keep_paths.to(device=device, dtype=torch.long).reshape(-1))
        if ids.numel() and (int(ids[0]) < 0 or int(ids[-1]) >= count):
            raise ValueError(f"keep_paths: expected ray ids in 0..{count - 1}, got {int(ids[0])}..{int(ids[-1])}")
        return ids if ids.numel() else None
    keep_paths = int(keep_paths or 0)
    if keep_paths < 0:
        raise ValueError(f"keep_paths: expected a number of rays >= 0, got {keep_paths}")
    k = min(keep_paths, count)
    if k == 0:
        return None
    return torch.arange(k, device=device) * count // k


class _Threads:
    """The thread count of a trace's chunks. "auto": before the first chunk, and again every
    `AGAIN` chunks, a few elementwise operations on a chunk-sized column are timed with
    torch's threads (n) and with one, twice each, and the chunks go on with the faster (one
    only where it is clearly faster: the cores are busy with other work, and torch's threads
    wait on each other). A few milliseconds each time. Only where a chunk's operations are
    long enough to be split among threads (`PARALLEL` rays or more) and n > 1.

    With `trials` (a trace's chunks: `start` before and `done` after each piece of one),
    the trace itself is timed instead, the probe's few operations being too short to see
    another process's share of a core: that chunk is traced in pieces (`PIECE_BYTES`,
    `trial` true meanwhile), its first piece on one thread, its second on torch's, each
    timed per ray, and the rest goes on with the faster of the two until the next trial
    (a trial costs one piece, not a chunk, at the slower setting: on a busy machine a
    chunk on two threads can take several times as long as on one)."""

    AGAIN = 16
    PARALLEL = 65536  # torch splits elementwise work among threads from 32,768 elements on

    def __init__(self, threads, chunk=PARALLEL, dtype=torch.float32, probe=None, trials=False,
                 clock=time.perf_counter):
        self.n = torch.get_num_threads()
        if threads not in ("auto", None) and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 1):
            raise ValueError(f"threads: expected 'auto', None or an integer >= 1, got {threads!r}")
        self.auto = threads == "auto" and self.n > 1 and chunk >= self.PARALLEL
        self.fixed = threads if isinstance(threads, int) else None
        self.chosen = self.fixed or self.n
        self.trials, self.clock, self.per_ray, self.started = trials and self.auto, clock, {}, None
        # (the probe's column: only where the probe runs, without trials)
        self.column = torch.ones(chunk, dtype=dtype) if self.auto and not self.trials and probe is None else None
        self.probe = probe or self._time
        self.trying = None  # in a trial: the settings still to time after the current one
        if self.fixed:
            torch.set_num_threads(self.fixed)

    def _time(self, threads):
        torch.set_num_threads(threads)
        x = self.column
        start = time.perf_counter()
        for _ in range(8):
            torch.mul(x, 1.0, out=x)
        return time.perf_counter() - start

    def before(self, k):
        if not self.auto:
            return
        if k % self.AGAIN:
            return
        if self.trials:  # the trial: a piece on one thread, then one on torch's threads (in
            # that order: torch's idle threads spin for a while after a piece on them, and
            # would slow a one-thread piece right after it)
            self.chosen, self.trying = 1, [self.n]
        else:
            t_n = min(self.probe(self.n), self.probe(self.n))
            t_1 = min(self.probe(1), self.probe(1))
            self.chosen = 1 if t_1 < 0.9 * t_n else self.n
        torch.set_num_threads(self.chosen)

    @property
    def trial(self):
        """True while a trial runs (the chunk then goes in pieces)."""
        return self.trying is not None

    def start(self):
        """A piece of a chunk starts (its clock, for the trials)."""
        self.started = self.clock()

    def done(self, k, rays):
        """A piece of chunk k, of `rays` rays, is done: in a trial its time per ray is kept,
        and the next setting tried, or after the last the faster one goes on."""
        if self.trying is None:
            return
        self.per_ray[self.chosen] = (self.clock() - self.started) / max(rays, 1)
        if self.trying:
            self.chosen = self.trying.pop(0)
        else:
            self.trying = None
            self.chosen = 1 if self.per_ray[1] < self.per_ray.get(self.n, math.inf) else self.n
        torch.set_num_threads(self.chosen)

    def close(self):
        if torch.get_num_threads() != self.n:
            torch.set_num_threads(self.n)
