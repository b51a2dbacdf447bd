"""Compiled loops (numba, `core._compiled`) for the parts of a trace that need no gradient:
a lens element's first hit and its run through its surfaces, the detector's hits and its
image, and a plane's hits (its aperture tested in torch), each in one loop per ray.

`core.elements.Lens` traces its surfaces in order on column tensors, a few dozen
element-wise torch operations per surface, and `core.detector.Detector` finds its hits and
splats them in a dozen more: each operation a pass over memory. Where nothing requires
grad and the rays are on the CPU in float64, the same steps run here, ray by ray, in the
same order (an asphere's Newton iteration per ray, stopping where that ray has
converged). For a lens, Fresnel must be off (its roulette draws from the trace's
generator). Everything else, gradients and float32 included, takes the torch path, which
stays the reference (tests/test_compiled.py compares the two on every branch).

Optional: without numba, `available()` is False and everything runs in torch, as it also
does in traces of fewer than `FROM_RAYS` rays (numba's import and the loading of the
compiled loops take about 0.4 s once per process).
"""
import contextlib
import contextvars
import itertools

import numpy as np
import torch

from . import kernels

# A trace of fewer rays (or a direct call on fewer, outside a trace) takes the torch path:
# loading numba and the compiled loops costs about 0.4 s once per process (0: always
# compiled where it can be). The same bound as Embree's packets (`core.accel.packets`).
FROM_RAYS = 1 << 17
ENABLED = True  # False: everything in torch
# Threads of the loops (None: `core.accel.embree.cpus()`, torch's count). One by default:
# inside a trace, torch's OpenMP threads spin for a while after each of the operations
# between the loops, on the cores a second loop thread would need, and the loops on one
# thread beside torch's two gave the fastest traces here (benchmarks/bench_lens.py,
# README "Lenses": a median of 0.245 s against 0.308 s on 1,000,000 rays).
THREADS = 1
PIECE = 8192  # rows a thread takes at a time (`_split`)

_k = None  # the compiled loops, once loaded (False: they cannot be)


def _load():
    global _k
    if _k is None:
        try:
            from . import _compiled
            _k = _compiled
        except Exception:  # pragma: no cover - numba missing or broken here
            _k = False
    return _k is not False


def available():
    """True when numba is at hand (the compiled loops load)."""
    return _load()


_TRACE_RAYS = contextvars.ContextVar("trace_rays", default=0)


@contextlib.contextmanager
def tracing(count):
    """Inside: a trace of `count` rays runs (`core.tracer.trace`), so that each of its
    chunks, pieces and surviving rays takes the path the whole trace's size chooses."""
    token = _TRACE_RAYS.set(count)
    try:
        yield
    finally:
        _TRACE_RAYS.reset(token)


def wanted(m, *tensors):
    """Whether `m` rays with these tensors (the rays', the surface's parameters) can take
    the compiled path: enabled, at least FROM_RAYS rays (in the trace running, or here),
    float64 on the CPU, nothing requiring grad."""
    if not ENABLED or max(m, _TRACE_RAYS.get()) < max(FROM_RAYS, 1) or m == 0:
        return False
    grad = torch.is_grad_enabled()
    for v in tensors:
        if v.dtype != torch.float64 or v.device.type != "cpu" or (grad and v.requires_grad):
            return False
    return _load()


def _np(v):
    return v.detach().contiguous().numpy()


def _frame(surface):
    """(position, frame, identity) of a sag surface for the loops: `frame`'s columns are
    its local axes (`Sag.to_local`)."""
    frame = torch.stack((surface.right, surface.up, surface.axis), 1)
    return _np(surface.position), _np(frame), bool(surface.identity)


def _asphere(surface):
    """(A, slab, ulps) of a sag surface for the loops: its aspheric coefficients (empty
    for a conic), its Newton bracket `(z_lo, z_hi, reach)` and stop (`Sag.newton_ulps`)."""
    if not surface.aspheric_terms:
        return np.zeros(0), np.zeros(3), 0.0
    slab = np.array(surface._bracket_slab(), np.float64)
    return _np(surface.aspheric.to(torch.float64)), slab, float(surface.newton_ulps)


def _split(m, work):
    """`work(lo, hi)` over rows 0..m: on the calling thread, or with `THREADS` above one
    (None: torch's count within the CPUs this process may use) in pieces of PIECE rows
    taken in turn by that many threads, the calling thread among them, so that a thread
    slowed by other work on its core takes fewer pieces."""
    from .accel.embree import _pool, cpus
    pieces = -(-m // PIECE)
    threads = max(1, min(THREADS or cpus(), pieces))
    if threads == 1:
        work(0, m)
        return
    taken = itertools.count()  # (next() on it is atomic under the GIL)

    def take():
        for k in iter(lambda: next(taken), None):
            if k >= pieces:
                return
            work(k * PIECE, min(m, (k + 1) * PIECE))
    others = [_pool().submit(take) for _ in range(threads - 1)]
    take()
    for other in others:
        other.result()


def front(lens, z_lo, origin, direction):
    """The first hits of rays all starting before `lens` (below z_lo in its frame) on its
    first surface or its edge (`Lens.intersect`, with the record's normals and the
    hits' largest residual): `(t, mask, front, index, point, normal, residual)` tensors
    (`make_hit`'s record), or None where the general search is needed (some ray starts
    at or beyond z_lo, or meets the conic twice inside the aperture)."""
    m = origin.shape[0]
    o, d = _np(origin), _np(direction)
    surface, edge = lens.lens_surfaces[0], lens.edge
    position, frame, identity = _frame(surface)
    c, k = float(surface.curvature), float(surface.conic)
    A, slab, ulps = _asphere(surface)
    R, z0, z1, edge_index = lens.diameter / 2, float(edge.z0), float(edge.z1), len(lens.lens_surfaces)
    t = np.empty(m)
    mask = np.empty(m, np.bool_)
    front = np.empty(m, np.bool_)
    index = np.empty(m, np.int64)
    point = np.empty((m, 3))
    normal = np.empty((m, 3))
    shares = []  # (status, residual) of each thread's share

    def work(lo, hi):
        shares.append(_k.front(o, d, position, frame, identity, c, k, A, slab, ulps, R, z_lo, z0, z1, edge_index, t,
                               mask, front, index, point, normal, lo, hi))
    _split(m, work)
    if any(s for s, _ in shares):
        return None
    return tuple(torch.from_numpy(v) for v in (t, mask, front, index, point, normal)) + (
        torch.tensor(max(w for _, w in shares), dtype=torch.float64),)


def onward(lens, point, ray, normal, index, per_ray, again_from, vz, keep=False):
    """`Lens._onward` from the first surface for rays on it, still to refract into the
    lens: `point`, `ray` (their directions) and `normal` `[m, 3]` in the world; `index
    [N + 1, m or 1]` the media's indices, gap 0 before the lens; `again_from` per surface
    the cos_t above which a ray cannot meet it again (`Lens._chords_leave_cap`; inf:
    always checked). Returns a dict of `[m]` tensors: origin and direction `[m, 3]`
    (world), gap, leave, clear, tir, travel `[N - 1, m]`, with `keep` the hits on each
    next surface `[N - 1, m, 3]` (world), and the largest residual."""
    surfaces = lens.lens_surfaces
    N = len(surfaces)
    m = point.shape[0]
    p, r, n_hit = _np(point), _np(ray), _np(normal)
    curv = np.array([float(s.curvature) for s in surfaces])
    conic = np.array([float(s.conic) for s in surfaces])
    spheres = [_asphere(s) for s in surfaces]
    asph = np.array([a.shape[0] > 0 for a, _, _ in spheres])
    A = np.zeros((N, max(1, max(a.shape[0] for a, _, _ in spheres))))
    for j, (a, _, _) in enumerate(spheres):
        A[j, :a.shape[0]] = a  # (zeros after: Horner's rule gives the same numbers)
    slab = np.array([b for _, b, _ in spheres])
    ulps = np.array([u for _, _, u in spheres])
    position, frame, identity = _frame(surfaces[0])
    R2 = (lens.diameter / 2) ** 2
    z_hi = float(lens._z_range()[1])
    n = _np(index)
    origin = np.empty((m, 3))
    direction = np.empty((m, 3))
    gap = np.empty(m, np.int64)
    leave = np.empty(m, np.int64)
    clear = np.empty(m, np.bool_)
    tir = np.empty(m, np.bool_)
    travel = np.empty((max(N - 1, 1), m))
    hits = np.empty((max(N - 1, 1), m, 3) if keep else (1, 1, 3))
    vz, again_from = np.asarray(vz, np.float64), np.asarray(again_from, np.float64)
    worst = []  # the largest residual of each thread's share

    def work(lo, hi):
        worst.append(_k.onward(p, r, n_hit, curv, conic, asph, A, slab, ulps, vz, again_from, n, per_ray, R2, z_hi,
                               position, frame, identity, origin, direction, gap, leave, clear, tir, travel, keep, hits,
                               lo, hi))
    _split(m, work)
    return dict(origin=torch.from_numpy(origin), direction=torch.from_numpy(direction), gap=torch.from_numpy(gap),
                leave=torch.from_numpy(leave), clear=torch.from_numpy(clear), tir=torch.from_numpy(tir),
                travel=torch.from_numpy(travel), hits=torch.from_numpy(hits) if keep else None,
                residual=torch.tensor(max(worst), dtype=torch.float64))


def plane_hits(detector, origin, direction):
    """`Detector.intersect` of rays (either side, inside the rectangle, not again at
    t ~ 0): `(t, point, mask, front, residual)` tensors, t = inf and point the start for
    a miss, residual the largest |distance| of the hit points from the plane."""
    m = origin.shape[0]
    frame = _np(torch.stack((detector.right, detector.up, detector.normal), 1))
    half = _np(detector.size) / 2
    tolerance = kernels.SELF_HIT_ULPS * kernels.eps(origin)
    t = np.empty(m)
    point = np.empty((m, 3))
    mask = np.empty(m, np.bool_)
    front = np.empty(m, np.bool_)
    worst = []

    def work(lo, hi):
        worst.append(_k.plane_hits(_np(origin), _np(direction), _np(detector.center), frame, half[0], half[1],
                                   tolerance, t, point, mask, front, lo, hi))
    _split(m, work)
    return (torch.from_numpy(t), torch.from_numpy(point), torch.from_numpy(mask), torch.from_numpy(front),
            torch.tensor(max(worst), dtype=torch.float64))


def plane_surface(plane, origin, direction, leaving=None):
    """`Plane.intersect` up to the aperture: `(t, point, mask, front, x, y)` tensors, t =
    0 and point the start for a miss, (x, y) the point in the plane's frame."""
    m = origin.shape[0]
    t = np.empty(m)
    point = np.empty((m, 3))
    mask = np.empty(m, np.bool_)
    front = np.empty(m, np.bool_)
    local = np.empty((2, m))
    gone = np.zeros(0, np.bool_) if leaving is None else _np(leaving >= 0)
    o, d = _np(origin), _np(direction)
    args = [_np(v) for v in (plane.point, plane.normal, plane.right, plane.up)]

    def work(lo, hi):
        _k.plane_surface(o, d, *args, gone, t, point, mask, front, local, lo, hi)
    _split(m, work)
    return (torch.from_numpy(t), torch.from_numpy(point), torch.from_numpy(mask), torch.from_numpy(front),
            torch.from_numpy(local[0]), torch.from_numpy(local[1]))


def splat(detector, points, power, group=None, groups=1):
    """`Detector.splat` (bilinear, the power beyond the outer pixel centres kept by the
    pixels that exist) in one pass: the image `[H, W]` or `[groups, H, W]`."""
    width, height = detector.resolution
    image = np.zeros(groups * height * width)
    size = _np(detector.size)
    _k.splat(_np(points), _np(power), None if group is None else _np(group), _np(detector.center),
             _np(detector.right), _np(detector.up), size[0], size[1], width, height, image)
    image = torch.from_numpy(image)
    return image.view(height, width) if group is None else image.view(groups, height, width)
