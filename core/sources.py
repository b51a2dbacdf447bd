"""Light sources: each `emit()`s a `Rays` batch, deterministic for a given ray count."""
import math

import torch

from . import _checks, kernels
from .geometry import orthonormal_frame
from .ray import Rays

GOLDEN_ANGLE = math.pi * (3.0 - math.sqrt(5.0))
# Rays per source: a trace streams them in chunks of bounded memory, so the limit is one
# of time (about 10 minutes for 1e9 rays through a lens on two cores), not of memory.
MAX_RAYS = 1_000_000_000


def _ray_count(rays):
    if isinstance(rays, bool) or not isinstance(rays, int) or not 1 <= rays <= MAX_RAYS:
        raise ValueError(f"rays: expected an integer from 1 to {MAX_RAYS:,}, got {rays!r}")
    return rays


def cap_directions(count, half_angle_deg, axis, dtype=None, device=None, start=0, stop=None):
    """`count` unit directions spread evenly in solid angle over a cone of `half_angle_deg`
    about `axis` (a Fibonacci spiral on the spherical cap; 180 degrees: the whole sphere);
    the directions `start ... stop - 1` of them only, with `start` and `stop`."""
    axis = _checks.points(axis, "direction")[0].to(dtype or torch.get_default_dtype())
    index = torch.arange(start, count if stop is None else stop, dtype=torch.float64)
    i = index + 0.5
    cos_max = math.cos(math.radians(half_angle_deg))
    cos_t = 1.0 - (1.0 - cos_max) * i / count
    sin_t = torch.sqrt((1.0 - cos_t * cos_t).clamp(min=0))
    phi = GOLDEN_ANGLE * index
    local = torch.stack((sin_t * torch.cos(phi), sin_t * torch.sin(phi), cos_t), -1).to(axis.dtype)
    right, up, n = orthonormal_frame(axis)
    frame = torch.stack((right, up, n))  # rows
    return (local @ frame).to(device or axis.device)


def _take_all(count, k):
    """`k` checked (an integer >= 0); all `count` indices when `k` asks for as many or more."""
    if isinstance(k, bool) or not hasattr(k, "__index__") or int(k) < 0:
        raise ValueError(f"k: expected a number of drawn rays >= 0, got {k!r}")
    return torch.arange(count) if int(k) >= count else None


def _distinct(picks, count, k):
    """`picks` made `k` distinct sorted indices below `count`: a point picked twice is replaced
    by unpicked ones spread evenly over the rest."""
    picks = torch.unique(picks)
    short = k - picks.numel()
    if short:
        free = torch.ones(count, dtype=torch.bool)
        free[picks] = False
        free = free.nonzero().squeeze(1)
        extra = free[torch.div(torch.arange(short) * free.numel(), short, rounding_mode="floor")]
        picks = torch.sort(torch.cat((picks, extra))).values
    return picks


def _cap_local(fraction, phi, one_minus_cos):
    """Directions `[..., 3]` (float64, the cap's own frame, z its axis) at `fraction` of the
    cap's solid angle from its axis and azimuth `phi`."""
    cos_t = 1.0 - one_minus_cos * fraction
    sin_t = torch.sqrt((1.0 - cos_t * cos_t).clamp(min=0))
    return torch.stack((sin_t * torch.cos(phi), sin_t * torch.sin(phi), cos_t), -1)


def spiral_picks(count, half_angle_deg, k, part=0, parts=1):
    """Indices of `k` of the `count` directions of a Fibonacci spiral over a cap of
    `half_angle_deg` (`cap_directions`) that form a `k`-point spiral over the same cap: for
    each point of the `k`-point spiral (`cap_directions(k, ...)`), the nearest of the
    `count` directions. The picks are thus stratified in solid angle as the `k`-point spiral
    is (one per band of equal solid angle, the azimuths turning by the golden angle), each
    within the `count` spiral's spacing of its target. `part` of `parts`: the spiral turned
    by `part / parts` of a turn and moved by as much of a band, so that sources that emit
    the same rays (one per wavelength) draw rays side by side, not on top of each other.
    Sorted and distinct (`k` of them)."""
    every = _take_all(count, k)
    if every is not None or k == 0:
        return every if every is not None else torch.zeros(0, dtype=torch.long)
    k = int(k)
    h = 1.0 - math.cos(math.radians(half_angle_deg))
    a = torch.arange(k, dtype=torch.float64)
    fraction = (a + (part + 0.5) / parts) / k
    target = _cap_local(fraction, GOLDEN_ANGLE * a + 2.0 * math.pi * part / parts, h)
    centre = (fraction * count - 0.5).round().long().clamp(0, count - 1)
    # Any direction has one of the spiral's points within `reach` (its spacing, with a
    # margin), found among the indices whose cos(theta) differs by less than
    # (sin(theta) + reach) reach + reach^2 / 2 from the target's: a window of `half` either side.
    reach = 1.25 * math.sqrt(2.0 * math.pi * h / count)
    sin_t = torch.sqrt((1.0 - target[:, 2] ** 2).clamp(min=0))
    half = torch.ceil(count * ((sin_t + reach) * reach + reach * reach / 2) / h).long().clamp(max=count) + 1
    picks, lo = [], 0
    while lo < k:
        width = int(half[lo])
        hi = min(k, lo + max(1, (1 << 20) // (2 * width + 1)))  # some 1M candidates at a time
        width = int(half[lo:hi].max())
        index = centre[lo:hi, None] + torch.arange(-width, width + 1)[None, :]
        inside = (index >= 0) & (index < count)
        index = index.clamp(0, count - 1)
        index64 = index.to(torch.float64)
        gap = _cap_local((index64 + 0.5) / count, GOLDEN_ANGLE * index64, h) - target[lo:hi, None, :]
        far = (gap * gap).sum(-1).masked_fill(~inside, math.inf)
        picks.append(index.gather(1, far.argmin(1, keepdim=True)).squeeze(1))
        lo = hi
    return _distinct(torch.cat(picks), count, k)


def lattice_picks(nx, ny, k, part=0, parts=1):
    """Indices (`row * nx + column`) of `k` of the points of an `nx` x `ny` grid spread over
    the whole grid: the grid points nearest a Fibonacci lattice of `k` points over the
    rectangle (point `a` at x = (a + 1/2) / k of the width, y = frac(a (sqrt 5 - 1) / 2 + 1/2)
    of the height). Columns are stratified (every column holds k / nx picks or one more,
    where k >= nx; else no two picks share one); rows follow the golden-ratio sequence,
    which leaves no gap over 1.9 / k of the height (for k >= 1.9 ny every row is reached).
    `part` of `parts`: the lattice moved by `part / parts` of a column stratum across and of
    the height up (wrapping), so that sources with the same grid draw rays side by side.
    Sorted and distinct (`k` of them)."""
    count = nx * ny
    every = _take_all(count, k)
    if every is not None or k == 0:
        return every if every is not None else torch.zeros(0, dtype=torch.long)
    k = int(k)
    a = torch.arange(k, dtype=torch.float64)
    x = (a + (part + 0.5) / parts) / k
    y = torch.remainder(a * ((math.sqrt(5.0) - 1.0) / 2.0) + 0.5 + part / parts, 1.0)
    column = (x * nx).long().clamp(max=nx - 1)
    row = (y * ny).long().clamp(max=ny - 1)
    return _distinct(row * nx + column, count, k)


class _Source:
    """Each source emits `emitted()` rays, the power shared equally; `emit(..., start, stop)`
    gives the rays `start ... stop - 1` of them alone (the same rays as in the whole batch),
    so that a trace can stream them in chunks."""

    def emitted(self):
        return self.count

    def extreme_indices(self):
        """Indices of rays among whose origins is the farthest from the world origin."""
        return [0]

    def drawn_rays(self, k, part=0, parts=1):
        """Indices `[min(k, emitted())]` (sorted, distinct) of `k` of the source's rays that
        cover its sampling evenly, for drawing: a point or cone source's spiral of directions
        is thinned to a `k`-point spiral over the same cap (`spiral_picks`; `part` of
        `parts`: a turned spiral, for sources that emit the same rays)."""
        return spiral_picks(self.emitted(), getattr(self, "half_angle", 180.0), k, part, parts)

    def _range(self, start, stop):
        n = self.emitted()
        stop = n if stop is None else stop
        if not 0 <= start <= stop <= n:
            raise ValueError(f"start, stop: expected 0 <= start <= stop <= {n}, got {start}, {stop}")
        return start, stop

    def tube(self):
        """`(area, spread)` of each ray's tube at its origin (see `core.ray.Rays`): a point
        or cone source's solid angle per ray, no area."""
        half = math.radians(self.half_angle)
        return 0.0, 2.0 * math.pi * (1.0 - math.cos(half)) / self.emitted()

    def _rays(self, origin, direction, track_wavelength, coherent=False, per_unit=1.0):
        """Rays from `origin` along `direction`. `coherent`: with their wavelength, their
        tube and the source's phase as a starting optical path (phase lambda / 2 pi, in
        scene units: `per_unit` scene units per mm)."""
        m = direction.shape[0]
        like = dict(dtype=direction.dtype, device=direction.device)
        origin = origin.expand(m, 3)
        power = torch.full((m,), self.power / self.emitted(), **like)
        wavelength = torch.full((m,), self.wavelength, **like) if track_wavelength or coherent else None
        if not coherent:
            return Rays(origin.contiguous(), direction.contiguous(), wavelength=wavelength, power=power)
        area, spread = self.tube()
        start = self.phase / (2.0 * math.pi) * self.wavelength * 1e-6 * per_unit
        return Rays(origin.contiguous(), direction.contiguous(), wavelength=wavelength, power=power,
                    opl=torch.full((m,), start, **like), area=torch.full((m,), area, **like),
                    spread=torch.full((m,), spread, **like))

    def set_count(self, rays):
        """Emit `rays` rays from now on (checked as the constructor checks it)."""
        self.count = _ray_count(rays)

    def _common(self, rays, wavelength, power, phase=0.0):
        rays = _ray_count(rays)
        if isinstance(phase, bool) or not isinstance(phase, (int, float)) or not math.isfinite(phase):
            raise ValueError(f"phase: expected a finite number of radians, got {phase!r}")
        self.phase = float(phase)
        if not (isinstance(wavelength, (int, float)) and 100.0 <= wavelength <= 20000.0):
            raise ValueError(f"wavelength: expected a number of nanometres in 100..20000, got {wavelength!r}")
        if not (isinstance(power, (int, float)) and power >= 0):
            raise ValueError(f"power: expected a non-negative number, got {power!r}")
        self.count, self.wavelength, self.power = rays, float(wavelength), float(power)


class PointSource(_Source):
    """An isotropic point source: `rays` directions over the whole sphere."""

    half_angle = 180.0

    def __init__(self, position, rays=1000, wavelength=550.0, power=1.0, phase=0.0):
        self.position = _checks.points(_checks.geometry(position, "position"), "position")[0]
        self._common(rays, wavelength, power, phase)

    def emit(self, dtype=torch.float32, device="cpu", track_wavelength=False, start=0, stop=None, coherent=False,
             per_unit=1.0):
        start, stop = self._range(start, stop)
        direction = cap_directions(self.count, 180.0, [0.0, 0.0, 1.0], dtype, device, start, stop)
        return self._rays(self.position.to(dtype=dtype, device=device), direction, track_wavelength, coherent, per_unit)


class ConeSource(_Source):
    """A point source whose rays fill a cone of `half_angle` degrees about `direction`."""

    def __init__(self, position, direction, half_angle=10.0, rays=1000, wavelength=550.0, power=1.0, phase=0.0):
        self.position = _checks.points(_checks.geometry(position, "position"), "position")[0]
        self.direction = kernels.normalize(_checks.points(direction, "direction", like=self.position)[0])
        if not (isinstance(half_angle, (int, float)) and 0 < half_angle <= 180):
            raise ValueError(f"half_angle: expected degrees in (0, 180], got {half_angle!r}")
        self.half_angle = float(half_angle)
        self._common(rays, wavelength, power, phase)

    def emit(self, dtype=torch.float32, device="cpu", track_wavelength=False, start=0, stop=None, coherent=False,
             per_unit=1.0):
        start, stop = self._range(start, stop)
        direction = cap_directions(self.count, self.half_angle, self.direction.to(dtype), dtype, device, start, stop)
        return self._rays(self.position.to(dtype=dtype, device=device), direction, track_wavelength, coherent, per_unit)


def uniform_hash(index, seed, stream=0):
    """Uniform numbers in [0, 1) `[n]` (float64), one per integer of `index` `[n]`, the same for
    the same (index, seed, stream) on any device and in any chunking: a 32-bit integer hash
    (multiply, xor-shift rounds) of the index, the seed and the stream, so that a source
    streamed in chunks draws the very numbers of one batch."""
    mask = 0xFFFFFFFF
    x = (index.to(torch.int64) * 2 + int(stream)) & mask
    x = (x * 0x9E3779B1 + (int(seed) * 0x85EBCA6B & mask)) & mask
    for _ in range(3):
        x = x ^ (x >> 16)
        x = (x * 0x045D9F3B) & mask
    x = x ^ (x >> 16)
    return x.to(torch.float64) / 4294967296.0


class CollimatedSource(_Source):
    """Parallel rays along `direction` from a grid over a `size = (width, height)` rectangle at
    `center`; `jitter`: each ray at a random point of its grid cell (stratified sampling, the
    points drawn by `uniform_hash` from `seed`) instead of the cell's centre."""

    def __init__(self, center, direction, size=(1.0, 1.0), rays=1000, wavelength=550.0, power=1.0, up=None,
                 jitter=False, seed=0, phase=0.0):
        self.center = _checks.points(_checks.geometry(center, "center"), "center")[0]
        self.direction = kernels.normalize(_checks.points(direction, "direction", like=self.center)[0])
        self.size = _checks.as_tensor(size, "size", like=self.center).reshape(-1)
        if self.size.shape[0] != 2 or not torch.all(self.size >= 0):
            raise ValueError(f"size: expected two non-negative numbers (width, height), got {self.size.tolist()}")
        self.up = up
        if not isinstance(jitter, bool):
            raise ValueError(f"jitter: expected true or false, got {jitter!r}")
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ValueError(f"seed: expected an integer >= 0, got {seed!r}")
        self.jitter, self.seed = jitter, seed
        self._common(rays, wavelength, power, phase)

    def grid(self):
        """Columns x rows of the grid: as square as the aspect ratio allows, about `rays` points."""
        w, h = (float(v) for v in self.size)
        if w == 0 or h == 0:
            return (self.count, 1) if h == 0 else (1, self.count)
        nx = max(1, round(math.sqrt(self.count * w / h)))
        return nx, max(1, round(self.count / nx))

    def emitted(self):
        nx, ny = self.grid()
        return nx * ny

    def extreme_indices(self):
        nx, ny = self.grid()  # the corners of the grid (the farthest point of a box is a corner)
        return sorted({0, nx - 1, nx * (ny - 1), nx * ny - 1})

    def drawn_rays(self, k, part=0, parts=1):
        """Indices of `k` rays spread over the whole grid (`lattice_picks`): every column and
        row of the beam's cross-section is reached where `k` allows, with no empty patch."""
        nx, ny = self.grid()
        return lattice_picks(nx, ny, k, part, parts)

    def frame(self, dtype=torch.float64, device="cpu"):
        """Unit `(right, up, direction)` of the beam's rectangle: the width runs along `right`,
        the height along `up`. With `up` given, as `orthonormal_frame` makes it; automatic: the
        width runs horizontally (perpendicular to world z) and the height as close to +z as
        the beam allows, e.g. a beam along +x is `size[0]` wide along +y and `size[1]` high
        along +z; a beam within 8 degrees of the z axis takes +y as `up` (width along +-x)."""
        n = self.direction.to(dtype=dtype, device=device)
        if self.up is not None:
            hint = _checks.points(self.up, "up", like=n)[0]
        elif abs(float(n[2])) > 0.99:
            hint = torch.tensor([0.0, 1.0, 0.0], dtype=dtype, device=device)
        else:
            hint = torch.tensor([0.0, 0.0, 1.0], dtype=dtype, device=device)
        return orthonormal_frame(n, hint)

    def tube(self):
        """Each ray's tube: its grid cell's area, no spread (a plane wave's sample)."""
        nx, ny = self.grid()
        w, h = (float(v) for v in self.size)
        return w * h / (nx * ny), 0.0

    def emit(self, dtype=torch.float32, device="cpu", track_wavelength=False, start=0, stop=None, coherent=False,
             per_unit=1.0):
        nx, ny = self.grid()
        start, stop = self._range(start, stop)
        center = self.center.to(dtype=dtype, device=device)
        right, up, n = self.frame(dtype, device)
        # Ray k of the grid is column k % nx, row k // nx (rows of constant v, u fastest).
        k = torch.arange(start, stop, device=device)
        du = dv = 0.5
        if self.jitter:
            du = uniform_hash(k, self.seed, 0).to(dtype)
            dv = uniform_hash(k, self.seed, 1).to(dtype)
        U = (((k % nx).to(dtype) + du) / nx - 0.5) * self.size[0].to(dtype)
        V = (((k // nx).to(dtype) + dv) / ny - 0.5) * self.size[1].to(dtype)
        origin = center + U.reshape(-1, 1) * right + V.reshape(-1, 1) * up
        direction = n.expand(origin.shape[0], 3)
        return self._rays(origin, direction, track_wavelength, coherent, per_unit)
