"""Embree's packet queries from a compiled loop, with the second phase fused in.

The `embreex` package ships Intel Embree 4 but binds only its one-ray query, called ray
by ray from Cython, after which the candidates are checked in torch. Here the same
library is called directly: its scene is built through `ctypes` and queried with
`rtcIntersect16`, `8` or `4` (the widest packet this CPU's Embree runs natively: 16
with AVX-512, 8 with AVX2; see `width`) from loops compiled by numba
(`core.accel._compiled`, imported on first use). The same loop moves each ray sideways (`embree.JITTER`) before
the query and, after it, computes the hit on the chosen face in the caller's precision,
takes it where it is clearly inside and in front, and judges the others with the
watertight kernel compiled (the same answer as `kernels.triangle_intersect`, bit for bit).

Embree traces a packet either ray by ray ("incoherent", right for rays going everywhere)
or together down its hierarchy ("coherent", 3 to 4 times faster for camera rays or a
beam, up to twice as slow for scattered rays). Which packets go together, and when rays
are sorted first, is decided per query (`PacketScene.plan`; the thresholds below were
measured with benchmarks/bench_packets.py).

Everything here is optional: without numba (or where Embree's library file cannot be
found next to embreex) `available()` is False, and `core.accel.embree` queries through
embreex with the torch second phase, as it also does for queries under `FROM_RAYS` rays.
"""
import ctypes
import glob
import os
from collections import namedtuple

import numpy as np
import torch

from .. import kernels

_k = None  # the compiled loops (core.accel._compiled), once loaded

# A packet is traced together ("coherent") when its unit directions lie within
# COHERENT_ANGLE of its first ray's and its start points within COHERENT_SPREAD (a
# fraction of the mesh's largest extent) of the first ray's, and both within
# COHERENT_WIDTH of a line (a row of camera rays; rays scattered in a cone gain from
# being traced together only below about 0.02: benchmarks/bench_packets.py).
COHERENT_ANGLE = 0.1
COHERENT_SPREAD = 0.1
COHERENT_WIDTH = 0.02
# None: each query decides as above, from a sample of PLAN_SAMPLES packets spread over
# its rays (read from memory that the query has not touched yet: 256 of them took 0.1
# to 0.15 ms on the render scene of benchmarks/bench_mitsuba.py, 1.2 % of its time);
# True or False: every packet together, or none.
TOGETHER = None
PLAN_SAMPLES = 64

# Rays per packet: None, the widest Embree runs natively here (`width`); or 4, 8 or 16.
# A width the CPU lacks still works, emulated by Embree ray by ray: rtcIntersect16 on an
# AVX2 machine took 2.5 times as long as rtcIntersect8 on camera rays (bench_mitsuba.py).
WIDTH = None
# A mesh query of fewer rays goes to embreex's one-ray query and the torch second phase
# (`EmbreeIndex.packets_for`): numba's import and the loading of the compiled loops take
# about 0.4 s once per process, more than packets save on small queries (README, "First
# call vs warm call"). 0: always packets.
FROM_RAYS = 1 << 17
# Rays are sorted (`PacketScene.plan`) only when there are at least SORT_BELOW of them and
# the mesh has at least SORT_FACES faces: below that Embree's hierarchy stays in cache
# anyway and the sort costs more than it saves (benchmarks/bench_packets.py).
SORT_BELOW = 1 << 16
SORT_FACES = 1 << 17
# The words of an RTCRayHit4/8/16 (Embree 4, rtcore_ray.h), each as wide as the packet: the ray
# org_x org_y org_z tnear dir_x dir_y dir_z time tfar mask id flags, then the hit
# Ng_x Ng_y Ng_z u v primID geomID instID[1] instPrimID[1].
_TFAR, _MASK, _ID, _FLAGS, _PRIM, _GEOM = 8, 9, 10, 11, 17, 18
_WORDS = 21
_INVALID = 0xFFFFFFFF

_lib = None


def _library_path(embreex):
    """Embree's shared library as shipped by embreex (next to it, as auditwheel or
    delocate put it), or None."""
    base = os.path.dirname(os.path.abspath(embreex.__file__))
    for pattern in ("../embreex.libs/libembree4*", ".dylibs/libembree4*", "../embreex.libs/embree4*.dll",
                    "libembree4*", "embree4*.dll"):
        found = sorted(glob.glob(os.path.join(base, pattern)))
        if found:
            return found[0]
    return None


def _load():
    """Load Embree for ctypes and for numba's linker, then the compiled loops; False if
    any of it cannot be (numba or embreex missing, or not importable here)."""
    global _lib, _k
    if _lib is not None:
        return _lib is not False
    _lib = False
    try:
        import embreex
        import llvmlite.binding as llvm
    except Exception:  # pragma: no cover - depends on the environment
        return False
    path = _library_path(embreex)
    if path is None:  # pragma: no cover - a wheel laid out differently
        return False
    try:
        lib = ctypes.CDLL(path)
        llvm.load_library_permanently(path)
        from . import _compiled
    except Exception:  # pragma: no cover - a library or a numba that does not load here
        return False
    p, i, u, z = ctypes.c_void_p, ctypes.c_int, ctypes.c_uint, ctypes.c_size_t
    for name, res, args in (("rtcNewDevice", p, [ctypes.c_char_p]), ("rtcNewScene", p, [p]),
                            ("rtcSetSceneFlags", None, [p, i]),
                            ("rtcNewGeometry", p, [p, i]), ("rtcSetNewGeometryBuffer", p, [p, i, u, i, z, z]),
                            ("rtcCommitGeometry", None, [p]), ("rtcAttachGeometry", u, [p, p]),
                            ("rtcReleaseGeometry", None, [p]), ("rtcCommitScene", None, [p]),
                            ("rtcReleaseScene", None, [p]), ("rtcGetDeviceError", i, [p]),
                            ("rtcGetDeviceProperty", ctypes.c_ssize_t, [p, i])):
        fn = getattr(lib, name)
        fn.restype, fn.argtypes = res, args
    lib.device = lib.rtcNewDevice(None)
    _lib, _k = lib, _compiled
    return True


def width():
    """Rays per packet: `WIDTH` if set, else the widest packet that Embree runs natively
    on this CPU (RTC_DEVICE_PROPERTY_NATIVE_RAY16/8/4_SUPPORTED, 34/33/32), else 4."""
    if WIDTH is not None:
        if WIDTH not in (4, 8, 16):
            raise ValueError(f"packets.WIDTH: expected None, 4, 8 or 16, got {WIDTH!r}")
        return WIDTH
    if not _load():
        return 4
    for size, prop in ((16, 34), (8, 33), (4, 32)):
        if _lib.rtcGetDeviceProperty(_lib.device, prop) == 1:
            return size
    return 4  # pragma: no cover - Embree always has SSE's 4


def compiled():
    """The compiled loops (`core.accel._compiled`), loading them if need be (None if they
    cannot be)."""
    return _k if _load() else None


def available():
    """True when numba and Embree's library are both at hand."""
    return _load()


class PacketScene:
    """An Embree scene (float32, robust mode: watertight along shared edges) of a mesh's
    triangles, queried `width()` rays at a time (`self.width`, fixed when built). `vertices [V, 3]` and `faces [F, 3]` numpy."""

    def __init__(self, vertices, faces):
        if not _load():
            raise RuntimeError("Embree packets need numba and embreex (pip install numba embreex)")
        lib = _lib
        vertices = np.ascontiguousarray(vertices, np.float32)
        faces = np.ascontiguousarray(faces, np.uint32)
        self.scene = lib.rtcNewScene(lib.device)
        lib.rtcSetSceneFlags(self.scene, 1 << 2)  # RTC_SCENE_FLAG_ROBUST
        geometry = lib.rtcNewGeometry(lib.device, 0)  # RTC_GEOMETRY_TYPE_TRIANGLE
        # RTC_BUFFER_TYPE_VERTEX with RTC_FORMAT_FLOAT3, RTC_BUFFER_TYPE_INDEX with RTC_FORMAT_UINT3;
        # Embree owns the buffers (and pads the vertex buffer as it needs).
        vb = lib.rtcSetNewGeometryBuffer(geometry, 1, 0, 0x9003, 12, max(1, len(vertices)))
        ctypes.memmove(vb, vertices.ctypes.data, vertices.nbytes)
        ib = lib.rtcSetNewGeometryBuffer(geometry, 0, 0, 0x5003, 12, max(1, len(faces)))
        ctypes.memmove(ib, faces.ctypes.data, faces.nbytes)
        lib.rtcCommitGeometry(geometry)
        lib.rtcAttachGeometry(self.scene, geometry)
        lib.rtcReleaseGeometry(geometry)
        lib.rtcCommitScene(self.scene)
        error = lib.rtcGetDeviceError(lib.device)
        if error:  # pragma: no cover - out of memory and the like
            raise RuntimeError(f"Embree could not build the scene (RTCError {error})")
        self.faces = len(faces)
        self.width = width()
        self.loops = _k.for_width(self.width)  # (compiled on first call)
        finite = vertices[np.isfinite(vertices).all(1)]
        self.extent = float((finite.max(0) - finite.min(0)).max()) if len(finite) else 0.0
        # the box `_morton_order` keys the rays on (lo, then hi)
        self.box = np.concatenate((finite.min(0), finite.max(0))).astype(np.float64) if len(finite) else np.zeros(6)

    def __del__(self):
        if _lib and getattr(self, "scene", None):
            _lib.rtcReleaseScene(self.scene)
            self.scene = None

    def plan(self, origin, direction):
        """How to trace the rays: `(order, limits)`. `limits` says which packets go
        together (see `limits`): all, none, or each as its own rays say, from a sample of
        `PLAN_SAMPLES` packets (at least 90 %, at most 10 % or between coherent). `order`
        is None (as they come), or, for at least `SORT_BELOW` rays on a mesh of at least
        `SORT_FACES` faces, of which at most half of the sample's packets are coherent,
        `_morton_order` (rays that enter the mesh's box near each other, going the same
        way, together), which keeps the hierarchy's nodes in cache."""
        share = self.loops.coherent_share(origin.reshape(-1), direction.reshape(-1), self.limits(2), PLAN_SAMPLES) \
            if origin.shape[0] else 0.0
        mode = 1 if share >= 0.9 else 0 if share <= 0.1 else 2
        if TOGETHER is not None:
            mode = int(TOGETHER)
        order = None
        if SORT_BELOW <= origin.shape[0] < 1 << 31 and self.faces >= SORT_FACES and share <= 0.5:  # (int32 order)
            order = _k._morton_order(origin, direction, self.box)
            mode = 2 if TOGETHER is None else mode  # neighbours now, which may be coherent
        return order, self.limits(mode)

    def query(self, origin, direction, order, limits, prim, tfar=None, jitter=0.0, scale=0.0):
        """Nearest face per ray into `prim` (int64, -1 for a miss) and, if given, its
        float32 distance into `tfar` (inf for a miss). `origin`, `direction` `[m, 3]` numpy;
        `order` and `limits` from `plan` (an empty order: as they come); with `jitter` > 0
        each ray starts `jitter * max(|origin|_inf, scale)` sideways."""
        want = tfar is not None
        self.loops.query(self.scene, origin.reshape(-1), direction.reshape(-1), order, prim,
                         tfar if want else np.empty(0, np.float32), want, float(jitter), float(scale), limits)

    def intersect(self, origin, direction, order, limits, faces, vertices, corners, ulps, margin, scale, jitter, out):
        """The query and the second phase, the kernel where it is needed, in one pass:
        see `_compiled.for_width`'s `fused`. `out`: its record (index, t, the points and
        normals as `[m, 6]`, C-contiguous, or empty for none, mask, front), status and
        flagged rows.
        Returns the number of flagged rows."""
        index, t, pn, *rest = out
        flat = pn.view()
        flat.shape = (-1,)  # (a view, or numpy's error: never a copy that would be lost)
        fused = self.loops.fused if flat.shape[0] else self.loops.fused_lean  # (no points or normals wanted)
        return fused(self.scene, origin.reshape(-1), direction.reshape(-1), order, faces, vertices, corners, ulps,
                     float(margin), float(scale), float(jitter), limits, index, t, flat, *rest)

    def limits(self, mode=None):
        """`_coherent`'s limits: COHERENT_ANGLE, COHERENT_WIDTH, COHERENT_SPREAD,
        1 / the mesh's size; then the mode: 0 every packet ray by ray, 1 every packet
        together, 2 each packet as `_coherent` finds it (the default: 2, or as
        `TOGETHER` says)."""
        if mode is None:
            mode = 2 if TOGETHER is None else int(TOGETHER)
        return np.array((COHERENT_ANGLE, COHERENT_WIDTH, COHERENT_SPREAD,
                         1.0 / self.extent if self.extent > 0 else 0.0, float(mode)))


def nearest_of(origin, direction, vertices, corners, choices):
    """`_nearest_of` on tensors: the kernel's nearest face per ray among its row of
    `choices` (-1: none), compiled."""
    ulps = _ulps(vertices)
    return torch.from_numpy(_k._nearest_of(origin.contiguous().numpy(), direction.contiguous().numpy(),
                                        vertices.contiguous().numpy(), corners.contiguous().numpy(), ulps,
                                        choices.contiguous().numpy()))


def nearest_all(origin, direction, vertices, corners, centre, radius, group=None):
    """`_nearest_all` on tensors: the kernel's nearest face per ray, compiled; `group`
    from `group_spheres` (made here if not given)."""
    centre, radius = centre.contiguous().numpy(), radius.contiguous().numpy()
    group = group_spheres(centre, radius) if group is None else group
    return torch.from_numpy(_k._nearest_all(origin.contiguous().numpy(), direction.contiguous().numpy(),
                                         np.arange(origin.shape[0]), vertices.contiguous().numpy(),
                                         corners.contiguous().numpy(), _ulps(vertices), centre, radius, group))


# `group_spheres`: faces per group
GROUP = 32
GroupSpheres = namedtuple("GroupSpheres", "centre radius size members")


def group_spheres(centre, radius, size=GROUP):
    """The faces in groups of `size` near each other (`members`: the faces in the order
    of a 30-bit Morton code of their centres, each run of `size` a group) and for each
    group a sphere (float64) enclosing its faces' bounding spheres `centre [F, 3]`,
    `radius [F]` (numpy; NaN for a face never hit, which is left out; a group of such
    faces only is NaN, never met): centred on their centres' mean, reaching the
    farthest sphere, widened by 1e-6 of its radius and coordinates (beyond float64's
    rounding of the test, `_compiled._nearest_all`, and the faces' spheres' own
    rounding to their dtype)."""
    count = radius.shape[0]
    finite = np.isfinite(radius) & np.isfinite(centre).all(-1)
    members = np.argsort(_morton(centre, finite), kind="stable")
    groups = -(-count // size)
    c = np.full((groups * size, 3), np.nan)
    r = np.full(groups * size, np.nan)
    c[:count], r[:count] = centre[members], radius[members]
    c, r = c.reshape(groups, size, 3), r.reshape(groups, size)
    ok = np.isfinite(r) & np.isfinite(c).all(-1)
    n = ok.sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(ok[..., None], c, 0.0).sum(1) / n[:, None]
        reach = np.where(ok, np.linalg.norm(c - mean[:, None], axis=-1) + r, -np.inf).max(1, initial=-np.inf)
    reach = reach * (1 + 1e-6) + 1e-6 * np.abs(mean).max(-1, initial=0.0)
    mean[n == 0], reach[n == 0] = np.nan, np.nan
    return GroupSpheres(np.ascontiguousarray(mean), np.ascontiguousarray(reach), size, members.astype(np.int64))


def _morton(points, finite):
    """A 30-bit Morton code of each of `points [F, 3]` in their box (10 bits an axis);
    the points that are not `finite` last."""
    code = np.full(points.shape[0], 1 << 30, np.int64)
    if finite.any():
        p = points[finite].astype(np.float64)
        lo, hi = p.min(0), p.max(0)
        cells = ((p - lo) / np.where(hi > lo, hi - lo, 1.0) * 1023.999).astype(np.int64)
        key = np.zeros(p.shape[0], np.int64)
        for bit in range(10):
            for axis in range(3):
                key |= ((cells[:, axis] >> bit) & 1) << (3 * bit + axis)
        code[finite] = key
    return code


_ULPS = {}


def _ulps(vertices):
    """The kernel's self-hit bound factor, SELF_HIT_ULPS * eps, in the vertices' dtype."""
    dtype = vertices.dtype
    if dtype not in _ULPS:
        _ULPS[dtype] = np.dtype(str(dtype).replace("torch.", "")).type(kernels.SELF_HIT_ULPS * torch.finfo(dtype).eps)
    return _ULPS[dtype]


def backward(*arrays):
    """`_backward` (see there): the gradients of a fused hit record, numpy arrays."""
    _k._backward(*arrays)


def face_rows(v0, n, a1, a2, unit):
    """The second phase's per-face vectors (`triangles.face_table`, torch `[F, 3]` each) as
    one row of 16 numbers per face, `[F, 16]` starting on a 64-byte boundary: a ray's face
    is then one or two cache lines, not five scattered reads."""
    count, dtype = v0.shape[0], v0.dtype
    lanes = 64 // v0.element_size()
    raw = torch.empty(count * 16 + lanes, dtype=dtype)
    skip = (-raw.data_ptr() % 64) // v0.element_size()
    rows = raw[skip:skip + count * 16].view(count, 16)
    torch.cat((v0, n, a1, a2, unit, v0.new_zeros(count, 1)), 1, out=rows)
    return rows
