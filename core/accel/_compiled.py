"""The compiled half of `core.accel.packets` (numba): imported by `packets._load` only
when a mesh is first searched with Embree, so that `import core` never pays for numba.
See `core.accel.packets` for what each loop is for."""
from types import SimpleNamespace

import numba
import numpy as np
from numba import types as _nt

from .packets import _FLAGS, _GEOM, _ID, _INVALID, _MASK, _PRIM, _TFAR, _WORDS

_P = _nt.uintp
# Indices as unsigned words: numba then knows they are not negative and leaves out the
# wrap-around of a negative index at each access (in the fused pass, with the record's
# point and normal in one flat array: 1.07 times faster on the render scene of
# benchmarks/bench_mitsuba.py). Rays and records are flat rows of 3 and of 6 numbers.
_1, _2, _3, _4, _5, _6 = (np.uintp(k) for k in range(1, 7))
# `fused` queries this many rays, then computes their hit records (a multiple of every
# packet width; a constant of this file, so that numba's cache of the loops follows it)
FUSED_CHUNK = 4096
# Resolved by name in the library that packets._load loaded for LLVM.
_rtc_intersect4 = _nt.ExternalFunction("rtcIntersect4", _nt.void(_P, _P, _P, _P))
_rtc_intersect8 = _nt.ExternalFunction("rtcIntersect8", _nt.void(_P, _P, _P, _P))
_rtc_intersect16 = _nt.ExternalFunction("rtcIntersect16", _nt.void(_P, _P, _P, _P))


@numba.njit(nogil=True, cache=True)
def _buffers(width):
    """A packet of `width` rays (RTCRayHit4, 8 or 16, 64-byte aligned: 16, 32 and 64 are
    required), as floats and as words, its valid mask and Embree's query arguments. The
    words that no query changes are set here, once: tnear and time 0, mask all bits, id
    and flags 0 (`_load_packet` writes the rest)."""
    raw = np.zeros(width * _WORDS + 16, np.float32)
    off = ((64 - raw.ctypes.data % 64) % 64) // 4
    ray = raw[off:off + width * _WORDS]
    iray = ray.view(np.uint32)
    for k in range(width):
        iray[_MASK * width + k] = _INVALID
    args = np.zeros(8, np.uint32)  # RTCIntersectArguments: flags, feature mask, 3 null pointers
    args[0] = 1 << 16  # RTC_RAY_QUERY_FLAG_COHERENT
    args[1] = 0xFFFFFFFF  # RTC_FEATURE_FLAG_ALL
    return ray, iray, np.zeros(width, np.int32), args


@numba.njit(nogil=True, cache=True, inline="always")
def _intersect(width, valid, scene, ray, args):
    """rtcIntersect4, 8 or 16 (`width`) on the packet: `valid`, `ray` and `args` are the
    addresses of `_buffers`' arrays (args 0: Embree's defaults), taken once per query
    by the caller: each `.ctypes` of an array costs numba a reference count up and down
    (atomic, 7 of them per packet with three arrays: 1.2 times the whole query's time
    on the render scene of benchmarks/bench_mitsuba.py)."""
    if width == 16:
        _rtc_intersect16(valid, scene, ray, args)
    elif width == 8:
        _rtc_intersect8(valid, scene, ray, args)
    else:
        _rtc_intersect4(valid, scene, ray, args)


@numba.njit(nogil=True, cache=True, inline="always")
def _load_packet(ray, iray, valid, width, origin, direction, lo, n, jitter, scale):
    """Fill the packet of `width` rays (from `_buffers`) with rays lo..lo+n of `origin`,
    `direction` (flat, 3 numbers a ray), each moved
    sideways by `jitter` (float32, as `scale`) times the larger of its start point's
    largest |coordinate| and `scale`. All in
    float32, the sideways direction picked without a branch: 1.4 times faster than in
    float64 with a branch, and the same numbers where `jitter` is a power of two."""
    for k in range(width):
        if k >= n:
            valid[k] = 0
            continue
        r = np.uintp(lo + k) * _3
        ox, oy, oz = np.float32(origin[r]), np.float32(origin[r + _1]), np.float32(origin[r + _2])
        dx, dy, dz = np.float32(direction[r]), np.float32(direction[r + _1]), np.float32(direction[r + _2])
        # sideways by a fixed direction (the one less aligned with the ray)
        along = abs(dx * np.float32(0.48507125) + dy * np.float32(0.72760688) + dz * np.float32(0.48507125))
        shift = max(max(abs(ox), abs(oy)), max(abs(oz), scale)) * jitter
        a = along < np.float32(0.75)
        ray[k] = ox + shift * (np.float32(0.48507125) if a else np.float32(-0.6))
        ray[width + k] = oy + shift * (np.float32(0.72760688) if a else np.float32(0.0))
        ray[2 * width + k] = oz + shift * (np.float32(0.48507125) if a else np.float32(0.8))
        ray[4 * width + k], ray[5 * width + k], ray[6 * width + k] = dx, dy, dz
        ray[_TFAR * width + k] = np.inf
        iray[_GEOM * width + k] = _INVALID
        valid[k] = -1


@numba.njit(nogil=True, cache=True, inline="always")
def _coherent(ray, width, n, limits):
    """Whether to trace the packet together: its unit directions and its start points
    (in units of the mesh's size, `limits[3]` its inverse) each lie within
    `limits[0]` / `limits[2]` of the first ray's and within `limits[1]` of the line
    from the first ray's to the last's (a row of camera rays is long and thin, rays
    scattered in a cone as wide as long). NaN is never coherent."""
    last = n - 1
    for at, lim, wid, unit in ((4, limits[0], limits[1], True), (0, limits[2], limits[1], False)):
        scale = 1.0 if unit else limits[3]
        x0, y0, z0 = ray[at * width], ray[(at + 1) * width], ray[(at + 2) * width]
        x1, y1, z1 = ray[at * width + last], ray[(at + 1) * width + last], ray[(at + 2) * width + last]
        if unit:
            i0 = 1.0 / np.sqrt(x0 * x0 + y0 * y0 + z0 * z0)
            i1 = 1.0 / np.sqrt(x1 * x1 + y1 * y1 + z1 * z1)
            x0, y0, z0, x1, y1, z1 = x0 * i0, y0 * i0, z0 * i0, x1 * i1, y1 * i1, z1 * i1
        ax, ay, az = (x1 - x0) * scale, (y1 - y0) * scale, (z1 - z0) * scale
        aa = ax * ax + ay * ay + az * az
        if not aa <= lim * lim:
            return False
        ia = 1.0 / aa if aa > 0 else 0.0
        for k in range(1, last):
            x, y, z = ray[at * width + k], ray[(at + 1) * width + k], ray[(at + 2) * width + k]
            if unit:
                ik = 1.0 / np.sqrt(x * x + y * y + z * z)
                x, y, z = x * ik, y * ik, z * ik
            x, y, z = (x - x0) * scale, (y - y0) * scale, (z - z0) * scale
            xx = x * x + y * y + z * z
            s = x * ax + y * ay + z * az
            # distance from the first ray's within the limit, from the line within the width
            if not (xx <= lim * lim and xx - s * s * ia <= wid * wid):
                return False
    return True


_LOOPS = {}


def for_width(width):
    """The loops that fill Embree's packets, compiled for packets of `width` rays (4, 8
    or 16): `query`, `fused`, `fused_lean` (`_make_fused`), `coherent_share`. The
    width is a constant of each (a closure's: numba unrolls the packet loops, 1.1 times
    faster than with the width an argument, and its cache keeps one entry per width)."""
    if width not in _LOOPS:
        _LOOPS[width] = _make_loops(width)
    return _LOOPS[width]


def _make_loops(width):

    @numba.njit(nogil=True, cache=True)
    def query(scene, origin, direction, order, prim, tfar, want, jitter, scale, limits):
        ray, iray, valid, args = _buffers(width)
        jitter32, scale32 = np.float32(jitter), np.float32(scale)  # (see _load_packet)
        at = (valid.ctypes.data, ray.ctypes.data, args.ctypes.data)  # (see _intersect)
        mode = limits[4]  # which packets go together: 0 none, 1 all, 2 as `_coherent` says
        sorted_ = order.shape[0] > 0
        if sorted_:  # the rays in that order, read once (independent loads overlap)
            origin, direction = _gather(origin, order), _gather(direction, order)
        m = origin.shape[0] // 3
        for lo in range(0, m, width):
            n = min(width, m - lo)
            _load_packet(ray, iray, valid, width, origin, direction, lo, n, jitter32, scale32)
            coherent = mode == 1 or (mode == 2 and _coherent(ray, width, n, limits))
            _intersect(width, at[0], scene, at[1], at[2] if coherent else 0)
            for k in range(n):
                r = np.uintp(order[lo + k]) if sorted_ else np.uintp(lo + k)
                hit = iray[_GEOM * width + k] != _INVALID
                prim[r] = iray[_PRIM * width + k] if hit else -1
                if want:
                    tfar[r] = ray[_TFAR * width + k] if hit else np.inf

    @numba.njit(nogil=True, cache=True)
    def coherent_share(origin, direction, limits, samples):
        """The share of coherent packets of `width` rays among `samples` packets spread
        over the rays."""
        ray, iray, valid, _ = _buffers(width)
        m = origin.shape[0] // 3
        packs = (m + width - 1) // width
        step = max(1, packs // samples)
        seen = hits = 0
        for p in range(0, packs, step):
            lo = p * width
            n = min(width, m - lo)
            _load_packet(ray, iray, valid, width, origin, direction, lo, n, np.float32(0.0), np.float32(0.0))
            hits += _coherent(ray, width, n, limits)
            seen += 1
        return hits / max(seen, 1)

    return SimpleNamespace(query=query, fused=_make_fused(width, True), fused_lean=_make_fused(width, False),
                           coherent_share=coherent_share)


def _make_fused(width, points):
    """`fused` for packets of `width` rays, writing the points and normals or (`points`
    False: `fused_lean`, for `Mesh.distance`) not: both constants of the loop."""

    @numba.njit(nogil=True, cache=True)
    def fused(scene, origin, direction, order, faces, vertices, corners, ulps, margin, scale, jitter, limits,
              index, t, pn, mask, front, status, flagged_rows):
        """Per ray: Embree's face (-1: miss), then on it in the caller's precision the
        distance t to its plane, the point, the unit normal and the side (front: the ray
        meets the side the normal points to). A hit clearly inside the face (barycentric
        weights at least `margin`) and clearly in front of the start is taken; any other
        is judged by the kernel (`_woop`, on the face's `corners` of `vertices`, with the
        self-hit bound `ulps`): `status` 0 where the hit stands, else 1 where the kernel
        rejects it and the ray passes inside the face too near its start (the surface it
        leaves), 2 where it passes outside (its `mask` false; the caller settles both). A
        miss: t = inf, point = origin, normal 0, mask and front False, status 0.
        `origin`, `direction` are flat (3 numbers a ray), `pn` too: the point then the
        normal of each ray (6 numbers; Odak's [m, 2, 3] layout; empty: none written).
        The rays whose status is not 0 are written to `flagged_rows` (as long as the
        rays), their number returned: no pass over `status` is needed to find them.
        `faces [F, 16]`: see `face_rows`. `mask` must come all True and `status` all 0:
        only the rays that differ are written there (one write to memory out of cache
        fewer per array and ray, where the rays are sorted). Embree is asked `width` rays
        at a time (4, 8 or 16)."""
        ray, iray, valid, args = _buffers(width)
        jitter32, scale32 = np.float32(jitter), np.float32(scale)  # (see _load_packet)
        at = (valid.ctypes.data, ray.ctypes.data, args.ctypes.data)  # (see _intersect)
        mode = limits[4]  # which packets go together: 0 none, 1 all, 2 as `_coherent` says
        sorted_ = order.shape[0] > 0
        if sorted_:  # the rays in that order, read once (independent loads overlap)
            origin, direction = _gather(origin, order), _gather(direction, order)
        m = origin.shape[0] // 3
        reach_k = margin / (1.0 - margin)
        flagged = 0
        found = np.empty(min(m, FUSED_CHUNK), np.int64)
        # Embree's queries for a run of rays, then the second phase over the run: done
        # packet by packet, the face rows read between Embree's calls pushed its hierarchy
        # out of cache (1.15 times the time on 1,000,000 sorted rays and 327,680 faces)
        for start in range(0, m, FUSED_CHUNK):
            stop = min(m, start + FUSED_CHUNK)
            for lo in range(start, stop, width):
                n = min(width, stop - lo)
                _load_packet(ray, iray, valid, width, origin, direction, lo, n, jitter32, scale32)
                coherent = mode == 1 or (mode == 2 and _coherent(ray, width, n, limits))
                _intersect(width, at[0], scene, at[1], at[2] if coherent else 0)
                for k in range(n):
                    found[lo - start + k] = iray[_PRIM * width + k] if iray[_GEOM * width + k] != _INVALID else -1
            for j in range(start, stop):
                r = np.uintp(order[j]) if sorted_ else np.uintp(j)
                a = np.uintp(j) * _3
                ox, oy, oz = origin[a], origin[a + _1], origin[a + _2]
                dx, dy, dz = direction[a], direction[a + _1], direction[a + _2]
                f = found[np.uintp(j - start)]
                if f < 0:
                    _put_miss(r, ox, oy, oz, index, t, pn, mask, front, points)
                    continue
                row = faces[np.uintp(f)]
                tt, px, py, pz = _put_hit(r, f, ox, oy, oz, dx, dy, dz, row, index, t, pn, mask, front, points)
                wx, wy, wz = px - row[0], py - row[1], pz - row[2]
                u = wx * row[6] + wy * row[7] + wz * row[8]
                v = wx * row[9] + wy * row[10] + wz * row[11]
                # clearly in front: see triangles.second_phase (the kernel's self-hit bound)
                reach = reach_k * (2.0 * max(max(abs(ox), abs(oy)), abs(oz)) + scale)
                dinf = max(max(abs(dx), abs(dy)), abs(dz))
                if min(u, v) >= margin and u + v <= 1.0 - margin and tt * dinf > reach:
                    continue
                hit, near = _woop(ox, oy, oz, dx, dy, dz, vertices, corners[f, 0], corners[f, 1], corners[f, 2], ulps)
                if not hit:
                    mask[r] = False
                    status[r] = 1 if near else 2
                    flagged_rows[flagged] = r
                    flagged += 1
        return flagged

    return fused


@numba.njit(nogil=True, cache=True, inline="always")
def _put_hit(r, f, ox, oy, oz, dx, dy, dz, row, index, t, pn, mask, front, points):
    """Row r (unsigned) of the hit record for face f (its `face_rows` row): t to its
    plane, the point and the unit normal (`pn`, flat: 6 numbers a ray; only if
    `points`), the side, as `triangles.second_phase` computes them; the kernel's
    verdict is the caller's (its `mask`, left as it is). Returns (t, point).
    In the fused pass `points` is a constant of the loop (a test of `pn`'s size there
    instead took 1.5 times as long: the loop then compiled to slower code)."""
    index[r] = f
    den = row[3] * dx + row[4] * dy + row[5] * dz
    num = row[3] * (row[0] - ox) + row[4] * (row[1] - oy) + row[5] * (row[2] - oz)
    tt = num / den if den != 0 else den  # 0 in the rays' dtype (the kernel decides)
    px, py, pz = ox + tt * dx, oy + tt * dy, oz + tt * dz
    t[r] = tt
    if points:
        at = r * _6
        pn[at], pn[at + _1], pn[at + _2] = px, py, pz
        pn[at + _3], pn[at + _4], pn[at + _5] = row[12], row[13], row[14]
    front[r] = den < 0
    return tt, px, py, pz


@numba.njit(nogil=True, cache=True, inline="always")
def _put_miss(r, ox, oy, oz, index, t, pn, mask, front, points):
    """Row r (unsigned) of the hit record for a miss: t = inf, the point at the start,
    normal 0 (`points`: see `_put_hit`)."""
    index[r] = -1
    t[r] = np.inf
    if points:
        at = r * _6
        pn[at], pn[at + _1], pn[at + _2] = ox, oy, oz
        pn[at + _3], pn[at + _4], pn[at + _5] = 0.0, 0.0, 0.0
    mask[r] = False
    front[r] = False


@numba.njit(nogil=True, cache=True)
def _put_rows(rows, found, origin, direction, faces, index, t, pn, mask, front):
    """The hit record's `rows` rewritten for their faces `found` (-1: a miss); `pn` as
    in `fused` (flat; empty: no points or normals), `origin` and `direction` [m, 3]."""
    points = pn.shape[0] > 0
    for i in range(rows.shape[0]):
        r, f = np.uintp(rows[i]), found[i]
        ox, oy, oz = origin[r, 0], origin[r, 1], origin[r, 2]
        if f < 0:
            _put_miss(r, ox, oy, oz, index, t, pn, mask, front, points)
        else:
            _put_hit(r, f, ox, oy, oz, direction[r, 0], direction[r, 1], direction[r, 2], faces[np.uintp(f)], index, t,
                     pn, mask, front, points)
            mask[r] = True


@numba.njit(nogil=True, cache=True)
def _ring_nearest(rows, origin, direction, vertices, corners, ulps, welded, offsets, around, index):
    """`embree._ring_search` for the `rows` whose ray passes just outside its Embree face
    `index[r]` (`fused`'s status 2): the kernel's nearest face among those sharing a
    vertex with it, by position (`welded` faces; `offsets`, `around`: `Mesh.rings`), ties
    to the lowest index, as `_nearest_of`; -1 where none of them is hit."""
    found = np.full(rows.shape[0], -1, np.int64)
    for i in range(rows.shape[0]):
        r = rows[i]
        ox, oy, oz = origin[r, 0], origin[r, 1], origin[r, 2]
        dx, dy, dz = direction[r, 0], direction[r, 1], direction[r, 2]
        near_t = np.inf
        for c in range(3):
            w = welded[index[r], c]
            for s in range(offsets[w], offsets[w + 1]):
                f = around[s]
                hit, _, tt = _woop_t(ox, oy, oz, dx, dy, dz, vertices, corners[f, 0], corners[f, 1], corners[f, 2],
                                     ulps)
                if hit and (tt < near_t or (tt == near_t and f < found[i])):
                    near_t, found[i] = tt, f
    return found


@numba.njit(nogil=True, cache=True)
def _settle_side(flagged, status, origin, direction, vertices, corners, ulps, welded, offsets, around, centre, radius,
                 group, faces, index, t, pn, mask, front, pairs, few):
    """`Mesh._settle_side` in one call: among the `flagged` rows (`fused`'s, ascending),
    for those whose ray passes just outside its Embree face (`status` 2) the nearest
    face around it (`_ring_nearest`); for those it leaves, if they are few enough
    (`embree.by_spheres`: rows x faces at most `pairs`, or at most `few` faces), the
    nearest of all faces (`_nearest_all`). The records are rewritten for the faces
    found (`_put_rows`, on `fused`'s record and `faces`' rows). Returns the flagged rows
    left (ascending: those near their start, status 1, and those left for the BVH's
    exact search) and whether each is near its start."""
    rows = flagged[status[flagged] == 2]
    found = _ring_nearest(rows, origin, direction, vertices, corners, ulps, welded, offsets, around, index)
    ringed = found >= 0
    _put_rows(rows[ringed], found[ringed], origin, direction, faces, index, t, pn, mask, front)
    left = rows[~ringed]
    if left.shape[0] and (left.shape[0] * corners.shape[0] <= pairs or corners.shape[0] <= few):
        found = _nearest_all(origin, direction, left, vertices, corners, ulps, centre, radius, group)
        _put_rows(left, found, origin, direction, faces, index, t, pn, mask, front)
        left = left[:0]
    keep = np.empty(flagged.shape[0], np.bool_)
    at = 0  # (`left` is a run of the ascending `flagged`)
    for i in range(flagged.shape[0]):
        r = flagged[i]
        keep[i] = status[r] == 1
        if at < left.shape[0] and left[at] == r:
            keep[i] = True
            at += 1
    out = flagged[keep]
    return out, status[out] == 1


@numba.njit(nogil=True, cache=True, inline="always")
def _woop(ox, oy, oz, dx, dy, dz, vertices, a, b, c, ulps):
    """`core.kernels.triangle_intersect` for one ray and the triangle of vertices a, b,
    c, the same operations in the same order and dtype (so the same answer, bit for
    bit: tests/test_packets.py): `(hit, near)`, near where all three barycentric
    weights are at least 0 (the ray passes inside the triangle, whether or not the
    hit counts). `ulps` is SELF_HIT_ULPS * eps in the rays' dtype."""
    hit, near, _ = _woop_t(ox, oy, oz, dx, dy, dz, vertices, a, b, c, ulps)
    return hit, near


@numba.njit(nogil=True, cache=True, inline="always")
def _woop_t(ox, oy, oz, dx, dy, dz, vertices, a, b, c, ulps):
    """`_woop` and the kernel's t (+inf where it is no hit)."""
    one = ulps / ulps  # 1 in the dtype
    adx, ady, adz = abs(dx), abs(dy), abs(dz)
    kz = 0  # the largest |component|, the first of equals (as argmax)
    if ady > adx:
        kz = 1
    if adz > max(adx, ady):
        kz = 2
    kx = (kz + 1) % 3
    ky = (kx + 1) % 3
    o = (ox, oy, oz)
    d = (dx, dy, dz)
    dzk = d[kz]
    if dzk < 0:  # keep the winding
        kx, ky = ky, kx
    sx, sy, sz = d[kx] / dzk, d[ky] / dzk, one / dzk
    pa = (vertices[a, kx] - o[kx], vertices[a, ky] - o[ky], vertices[a, kz] - o[kz])
    pb = (vertices[b, kx] - o[kx], vertices[b, ky] - o[ky], vertices[b, kz] - o[kz])
    pc = (vertices[c, kx] - o[kx], vertices[c, ky] - o[ky], vertices[c, kz] - o[kz])
    ax, ay, az = pa[0] - sx * pa[2], pa[1] - sy * pa[2], sz * pa[2]
    bx, by, bz = pb[0] - sx * pb[2], pb[1] - sy * pb[2], sz * pb[2]
    cx, cy, cz = pc[0] - sx * pc[2], pc[1] - sy * pc[2], sz * pc[2]
    u = cx * by - cy * bx
    v = ax * cy - ay * cx
    w = bx * ay - by * ax
    inside = (u >= 0 and v >= 0 and w >= 0) or (u <= 0 and v <= 0 and w <= 0)
    det = u + v + w
    tsum = u * az + v * bz + w * cz
    t = tsum / det if det != 0 else tsum - tsum
    zmax = max(max(abs(az), abs(bz)), abs(cz)) + max(max(abs(ox), abs(oy)), abs(oz)) * abs(sz)
    hit = inside and det != 0 and t > ulps * zmax
    if det != 0:
        near = u / det >= 0 and v / det >= 0 and w / det >= 0
    else:  # safe_divide gives 0 (and NaN stays NaN)
        near = u - u >= 0 and v - v >= 0 and w - w >= 0
    return hit, near, (t if hit else np.inf)


@numba.njit(nogil=True, cache=True)
def _nearest_of(origin, direction, vertices, corners, ulps, choices):
    """The kernel's nearest face per ray among its row of `choices [k, w]` (-1: none
    there), ties to the lowest index; -1 where none is hit."""
    best = np.full(origin.shape[0], -1, np.int64)
    for i in range(origin.shape[0]):
        near_t = np.inf
        for j in range(choices.shape[1]):
            f = choices[i, j]
            if f < 0:
                continue
            hit, _, t = _woop_t(origin[i, 0], origin[i, 1], origin[i, 2], direction[i, 0], direction[i, 1],
                                direction[i, 2], vertices, corners[f, 0], corners[f, 1], corners[f, 2], ulps)
            if hit and (t < near_t or (t == near_t and f < best[i])):
                near_t, best[i] = t, f
    return best


@numba.njit(nogil=True, cache=True)
def _nearest_all(origin, direction, rows, vertices, corners, ulps, centre, radius, group):
    """The kernel's nearest face for each ray of `rows` (-1: none), ties to the lowest
    index, testing the faces whose bounding sphere (`centre`, `radius`, widened) the
    ray's line meets in front of its start or around it. The faces come in groups of
    `group.size` faces near each other (runs of `group.members`), each with a sphere
    enclosing theirs (`group`, see `packets.group_spheres`, float64, tested in
    float64): a face's sphere is tested only where its group's is met. The groups'
    spheres are tested first for all groups, in a loop with no branch (vectorized).
    On the render scene of
    benchmarks/bench_mitsuba.py (3,201 faces), the 45 rays that pass just outside
    their Embree face take 0.05 ms, against 0.16 ms testing every face's sphere."""
    best = np.full(rows.shape[0], -1, np.int64)
    count = corners.shape[0]
    size = group.size
    gx, gy, gz, gr = group.centre[:, 0].copy(), group.centre[:, 1].copy(), group.centre[:, 2].copy(), group.radius
    g2 = gr * gr
    keep = np.empty(gr.shape[0], np.bool_)
    for i in range(rows.shape[0]):
        r = rows[i]
        ox, oy, oz = origin[r, 0], origin[r, 1], origin[r, 2]
        dx, dy, dz = direction[r, 0], direction[r, 1], direction[r, 2]
        length = np.sqrt(dx * dx + dy * dy + dz * dz)
        ux, uy, uz = dx / length, dy / length, dz / length
        o0, o1, o2 = np.float64(ox), np.float64(oy), np.float64(oz)
        d0, d1, d2 = np.float64(dx), np.float64(dy), np.float64(dz)
        w = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        d0, d1, d2 = d0 / w, d1 / w, d2 / w
        for c in range(gr.shape[0]):
            rx, ry, rz = gx[c] - o0, gy[c] - o1, gz[c] - o2
            along = rx * d0 + ry * d1 + rz * d2
            keep[c] = (rx * rx + ry * ry + rz * rz - along * along <= g2[c]) & (along >= -gr[c])
        near_t = np.inf
        for c in range(gr.shape[0]):
            if not keep[c]:
                continue
            for at in range(c * size, min(count, (c + 1) * size)):
                f = group.members[at]
                rx, ry, rz = centre[f, 0] - ox, centre[f, 1] - oy, centre[f, 2] - oz
                along = rx * ux + ry * uy + rz * uz
                if not (rx * rx + ry * ry + rz * rz - along * along <= radius[f] * radius[f] and along >= -radius[f]):
                    continue
                hit, _, t = _woop_t(ox, oy, oz, dx, dy, dz, vertices, corners[f, 0], corners[f, 1], corners[f, 2],
                                    ulps)
                if hit and (t < near_t or (t == near_t and f < best[i])):
                    near_t, best[i] = t, f
    return best


@numba.njit(nogil=True, cache=True)
def _gather(a, order):
    """The rows `order` of the flat rows of 3 `a`, flat."""
    out = np.empty(3 * order.shape[0], a.dtype)
    for i in range(order.shape[0]):
        r, j = np.uintp(order[i]) * _3, np.uintp(i) * _3
        out[j], out[j + _1], out[j + _2] = a[r], a[r + _1], a[r + _2]
    return out


@numba.njit(nogil=True, cache=True, inline="always")
def _slab(o, d, lo, hi, near, far):
    """A ray's entry and exit distances (`near`, `far`) narrowed by the slab lo..hi of
    one axis (start o, direction d on it)."""
    if d != 0:
        inv = 1.0 / d
        a, b = (lo - o) * inv, (hi - o) * inv
        return max(near, min(a, b)), min(far, max(a, b))
    return (near, far) if lo <= o <= hi else (near, -1.0)


@numba.njit(nogil=True, cache=True, inline="always")
def _cell(x):
    """x (a coordinate scaled to 0..16) as a cell 0..15; NaN: 0."""
    return int(min(max(x, 0.0), 15.0)) if x == x else 0


@numba.njit(nogil=True, cache=True)
def _morton_order(origin, direction, box):
    """Rays in the order of a 24-bit Morton code of where they enter the mesh's box
    (`box` = lo x, y, z, hi x, y, z; a ray that starts inside it: its start point; one
    that misses it: its start point clamped to it) and of their unit direction, 4 bits
    per coordinate, by a radix sort: rays that enter the mesh near each other going
    the same way meet the same nodes of Embree's hierarchy one after the other. (On
    327,680 faces, 1,048,576 rays from all around: 0.63x the time as they come, the
    sort included, against 0.75x keyed on the start point, its sort left out:
    `python benchmarks/bench_packets.py --sort-only`.)"""
    m = origin.shape[0]
    lo, hi, scale = np.empty(3), np.empty(3), np.empty(3)
    for j in range(3):
        lo[j], hi[j] = box[j], box[3 + j]
        scale[j] = 15.999 / (hi[j] - lo[j]) if hi[j] > lo[j] else 0.0
    # spread[c]: the 4 bits of c at every sixth bit, so that six of them interleave
    spread = np.zeros(16, np.int64)
    for c in range(16):
        for b in range(4):
            spread[c] |= ((c >> b) & 1) << (6 * b)
    keys = np.empty(m, np.uint32)
    for r in range(m):
        ox, oy, oz = origin[r, 0], origin[r, 1], origin[r, 2]
        dx, dy, dz = direction[r, 0], direction[r, 1], direction[r, 2]
        dl = np.sqrt(dx * dx + dy * dy + dz * dz)
        inv = 7.9995 / dl if dl > 0 else 0.0
        # the slabs' entry and exit (NaN from 0 * inf is dropped by min and max)
        near, far = _slab(ox, dx, lo[0], hi[0], 0.0, np.inf)
        near, far = _slab(oy, dy, lo[1], hi[1], near, far)
        near, far = _slab(oz, dz, lo[2], hi[2], near, far)
        step = near if near <= far and near < np.inf else 0.0
        keys[r] = (spread[_cell((ox + step * dx - lo[0]) * scale[0])] << 5
                   | spread[_cell((oy + step * dy - lo[1]) * scale[1])] << 4
                   | spread[_cell((oz + step * dz - lo[2]) * scale[2])] << 3
                   | spread[_cell(dx * inv + 7.9995)] << 2
                   | spread[_cell(dy * inv + 7.9995)] << 1
                   | spread[_cell(dz * inv + 7.9995)])
    return _radix(keys, np.arange(m, dtype=np.int32))


@numba.njit(nogil=True, cache=True)
def _radix(keys, order):
    """`order` sorted by `keys` (24 bits, uint32; both arrays are used as scratch),
    stable: three passes of 8 bits (256 buckets: their write positions stay in cache;
    32-bit words: half the traffic of 64-bit ones, 2.3 times faster on 1,000,000 rays)."""
    m = keys.shape[0]
    k2, o2 = np.empty_like(keys), np.empty_like(order)
    for shift in (0, 8, 16):
        count = np.zeros(257, np.int64)
        for r in range(m):
            count[((keys[r] >> shift) & 255) + 1] += 1
        for b in range(256):
            count[b + 1] += count[b]
        for r in range(m):
            bucket = (keys[r] >> shift) & 255
            at = count[bucket]
            k2[at], o2[at] = keys[r], order[r]
            count[bucket] = at + 1
        keys, k2 = k2, keys
        order, o2 = o2, order
    return order


@numba.njit(nogil=True, cache=True)
def _backward(origin, direction, vertices, faces, index, t, gt, gp, gn, go, gd, gv):
    """Gradients of the hit record (`fused`'s t, point = origin + t direction and unit
    normal, for the faces `index`, -1: a miss) with respect to the ray origins,
    directions and vertex positions, given those of the outputs `gt [m]`, `gp [m, 3]`,
    `gn [m, 3]` (`gp`, `gn` empty: none, their terms skipped): added into `go`, `gd` (if
    not empty) and `gv [V, 3]`. For a face
    p0 p1 p2, n = (p1 - p0) x (p2 - p0), t = n.(p0 - o) / n.d, so
    dt/do = -n / n.d, dt/dd = -t n / n.d, dt/dp0 = n / n.d (directly) and
    dt/dn = (p0 - o - t d) / n.d; d(n / |n|)/dn = (I - u u^T) / |n|; and a gradient G
    on n = e1 x e2 is e2 x G on e1 and G x e1 on e2. A miss's point is its origin.

    What goes to the vertices is linear in per-ray sums with the face's n, e1, e2 fixed:
    sum g (g = dL/dt / n.d), sum g (p0 - o - t d) and sum of the normals' gradients. So
    these are summed over each run of rays on one face (a camera's neighbours hit the
    same face) and the face's vertices are written once per run, not once per ray
    (on the render scene of benchmarks/bench_mitsuba.py, 3.4 ms against 6.7 ms)."""
    m = origin.shape[0]
    rays = go.shape[0] > 0
    dirs = gd.shape[0] > 0
    points = gp.shape[0] > 0
    normals = gn.shape[0] > 0
    cur = -1  # the face of the run, its corners and vectors, and the run's sums
    a = b = c = 0
    p0x = p0y = p0z = e1x = e1y = e1z = e2x = e2y = e2z = nx = ny = nz = ln = 0.0
    sg = swx = swy = swz = snx = sny = snz = 0.0
    for r in range(m + 1):
        f = index[r] if r < m else -2
        if f != cur and cur >= 0:  # the run on face cur ends: its vertices' share
            gx, gy, gz = swx, swy, swz  # the gradient on n
            if normals and ln > 0:  # the unit normal's share: (I - u u^T) / |n| on the summed gradients
                ux, uy, uz = nx / ln, ny / ln, nz / ln
                s = snx * ux + sny * uy + snz * uz
                gx += (snx - s * ux) / ln
                gy += (sny - s * uy) / ln
                gz += (snz - s * uz) / ln
            # n = e1 x e2: e2 x G on e1, G x e1 on e2
            g1x, g1y, g1z = e2y * gz - e2z * gy, e2z * gx - e2x * gz, e2x * gy - e2y * gx
            g2x, g2y, g2z = gy * e1z - gz * e1y, gz * e1x - gx * e1z, gx * e1y - gy * e1x
            gv[a, 0] += sg * nx - (g1x + g2x)
            gv[a, 1] += sg * ny - (g1y + g2y)
            gv[a, 2] += sg * nz - (g1z + g2z)
            gv[b, 0] += g1x
            gv[b, 1] += g1y
            gv[b, 2] += g1z
            gv[c, 0] += g2x
            gv[c, 1] += g2y
            gv[c, 2] += g2z
            cur = -1
        if r == m:
            break
        if f < 0:
            if rays and points:
                for j in range(3):
                    go[r, j] += gp[r, j]
            continue
        if f != cur:  # a new run: the face's corners and vectors
            cur = f
            a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
            p0x, p0y, p0z = np.float64(vertices[a, 0]), np.float64(vertices[a, 1]), np.float64(vertices[a, 2])
            e1x, e1y, e1z = vertices[b, 0] - p0x, vertices[b, 1] - p0y, vertices[b, 2] - p0z
            e2x, e2y, e2z = vertices[c, 0] - p0x, vertices[c, 1] - p0y, vertices[c, 2] - p0z
            nx, ny, nz = e1y * e2z - e1z * e2y, e1z * e2x - e1x * e2z, e1x * e2y - e1y * e2x
            ln = np.sqrt(nx * nx + ny * ny + nz * nz) if normals else 0.0
            sg = swx = swy = swz = snx = sny = snz = 0.0
        dx, dy, dz = np.float64(direction[r, 0]), np.float64(direction[r, 1]), np.float64(direction[r, 2])
        den = nx * dx + ny * dy + nz * dz
        tt = np.float64(t[r])
        gpx, gpy, gpz = 0.0, 0.0, 0.0
        if points:
            gpx, gpy, gpz = np.float64(gp[r, 0]), np.float64(gp[r, 1]), np.float64(gp[r, 2])
        if normals:
            snx += np.float64(gn[r, 0])
            sny += np.float64(gn[r, 1])
            snz += np.float64(gn[r, 2])
        if rays:
            go[r, 0] += gpx
            go[r, 1] += gpy
            go[r, 2] += gpz
        if dirs:
            gd[r, 0] += tt * gpx
            gd[r, 1] += tt * gpy
            gd[r, 2] += tt * gpz
        if den != 0:  # t's share (t is 0, with no gradient, where den is 0)
            g = (np.float64(gt[r]) + gpx * dx + gpy * dy + gpz * dz) / den
            ox, oy, oz = np.float64(origin[r, 0]), np.float64(origin[r, 1]), np.float64(origin[r, 2])
            if rays:
                go[r, 0] -= g * nx
                go[r, 1] -= g * ny
                go[r, 2] -= g * nz
            if dirs:
                gd[r, 0] -= g * tt * nx
                gd[r, 1] -= g * tt * ny
                gd[r, 2] -= g * tt * nz
            sg += g
            swx += g * (p0x - ox - tt * dx)
            swy += g * (p0y - oy - tt * dy)
            swz += g * (p0z - oz - tt * dz)
