"""The compiled half of `core.compiled` (numba): a lens element's first hit and its
sequential trace, the detector's hits and its splat, in float64. Imported by
`compiled._load` only when a trace first needs it, so that `import core` never pays for
numba.

Each loop does what its torch counterpart does on columns (`Lens._front_hits`,
`Lens._onward`, `Detector.intersect`, `Detector.splat`, with `kernels.conic_roots`,
`kernels.snell_columns` and `Sag.normal_columns`), with the same operations in the same
order, so that the two paths agree to the last bits or nearly."""
import numba
import numpy as np

TINY = np.finfo(np.float64).tiny


@numba.njit(nogil=True, cache=True, error_model="numpy", inline="always")
def _roots(x, y, z, L, M, N, c, k, sphere):
    """`kernels.conic_roots` for one ray: (t1, t2, real); t2 = inf where H = 0."""
    t1, t2, real, _ = _roots_q(x, y, z, L, M, N, c, k, sphere)
    return t1, t2, real


@numba.njit(nogil=True, cache=True, error_model="numpy", inline="always")
def _roots_q(x, y, z, L, M, N, c, k, sphere):
    """`_roots` and q (`kernels.conic_roots`'s fourth)."""
    if sphere:
        F = c * ((x * x + y * y) + z * z) - 2.0 * z
        G = N - c * ((x * L + y * M) + z * N)
        H = c * ((L * L + M * M) + N * N)
    else:
        ck = c * (1.0 + k)
        ckz = ck * z
        F = c * (x * x + y * y) + (ckz - 2.0) * z
        G = N - (c * (x * L + y * M) + ckz * N)
        H = c * (L * L + M * M) + (ck * N) * N
    disc = G * G - H * F
    q = G + np.copysign(np.sqrt(max(disc, TINY)), G)
    t2 = q / H if H != 0 else np.inf
    return F / q, t2, disc >= 0, q


@numba.njit(nogil=True, cache=True, error_model="numpy", inline="always")
def _cylinder_roots(x, y, L, M, radius):
    """`kernels.cylinder_roots` for one ray: (t1, t2, real), t1 <= t2."""
    a = L * L + M * M
    b = x * L + y * M
    cc = (x * x + y * y) - radius * radius
    disc = b * b - a * cc
    q = -(b + np.copysign(np.sqrt(disc) if disc > 0 else 0.0, b))
    ta = q / a if a != 0 else 0.0
    tb = cc / q if q != 0 else 0.0
    return min(ta, tb), max(ta, tb), disc >= 0 and a > 0


@numba.njit(nogil=True, cache=True, error_model="numpy", inline="always")
def _normal(x, y, z, c, k, sphere, ckz):
    """`Sag.normal_columns` of a conic at a local point (ckz = c (1 + k) z)."""
    nx, ny, nz = c * x, c * y, ckz - 1.0
    if sphere:
        return nx, ny, nz
    inv = 1.0 / np.sqrt(max(1.0 - (k * c * c) * (x * x + y * y), TINY))
    return nx * inv, ny * inv, nz * inv


@numba.njit(nogil=True, cache=True, error_model="numpy", inline="always")
def _snell(L, M, N, nx, ny, nz, mu):
    """`kernels.snell_columns` for one ray: (L', M', N', tir, cos_t); under total internal
    reflection the mirror (g = -2 dn, the direction's own scale) and cos_t = 0."""
    dn = (L * nx + M * ny) + N * nz
    kk = (1.0 - mu) * (1.0 + mu) + (mu * mu) * (dn * dn)
    root = np.sqrt(max(kk, TINY))
    tir = kk < 0
    g = -2.0 * dn if tir else (root if dn > 0 else -root) - mu * dn
    scale = 1.0 if tir else mu
    return scale * L + g * nx, scale * M + g * ny, scale * N + g * nz, tir, 0.0 if tir else root


@numba.njit(nogil=True, cache=True, error_model="numpy", inline="always")
def _sag(r2, c, k, A):
    """`Sag.sag`: z at squared radius r2 and dz/d(r^2) (`kernels.conic_sag`, the square
    root 0 beyond the rim, then `kernels.even_asphere` by Horner's rule, A = A4, A6, ...)."""
    u = 1.0 - (1.0 + k) * c * c * r2
    s = np.sqrt(u) if u > 0 else 0.0
    z = c * r2 / (1.0 + s)
    slope = c / (2.0 * s) if 2.0 * s != 0 else 0.0
    n = A.shape[0]
    value, rise = 0.0, 0.0
    for i in range(n - 1, -1, -1):
        if i < n - 1:
            value = (value + A[i]) * r2
            rise = rise * r2 + (i + 2) * A[i]
        else:
            value = A[i] * r2
            rise = (i + 2) * A[i]
    return z + value * r2, slope + rise * r2


@numba.njit(nogil=True, cache=True, error_model="numpy", inline="always")
def _sag_f(x, y, z, L, M, N, t, c, k, A):
    """`Sag._f`: f(t) = z(t) - sag(r(t)^2) along the ray and df/dt."""
    px, py, pz = x + t * L, y + t * M, z + t * N
    zs, slope = _sag(px * px + py * py, c, k, A)
    return pz - zs, N - 2.0 * slope * (px * L + py * M)


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _asphere_hit(x, y, z, L, M, N, c, k, A, R2, slab_lo, slab_hi, reach, leaving, scale, ulps):
    """`Sag.local_intersect` of an asphere (local columns, vertex at the origin) inside the
    radius sqrt(R2): the conic's roots as the start (`leaving`: the ray starts on the
    surface, its ~0 root is not a hit; `scale`: the magnitude of the world coordinates
    its start was rounded in), then `Sag._newton` for this ray: bracketed by the slab
    slab_lo..slab_hi and the cylinder of radius `reach`, at most 32 steps, a step that
    leaves the bracket a bisection, stopping when a step moves t by at most `ulps` units
    in the last place. Returns (t, hit), t = 0 for a miss."""
    eps = np.finfo(np.float64).eps
    t1, t2, real, q = _roots_q(x, y, z, L, M, N, c, k, k == 0)
    rho = max(max(abs(x), abs(y)), abs(z))
    sc = max(scale, rho)
    bound = 32.0 * eps * (2.0 * sc * (1.0 + abs(c) * rho) + abs(c) * rho * rho + 2.0 * abs(z))
    tol = bound / max(abs(q), TINY)
    ck = c * (1.0 + k)
    xa, ya = x + t1 * L, y + t1 * M
    ok1 = (real and t1 > tol and np.isfinite(t1) and ck * (z + t1 * N) <= 1.0 and xa * xa + ya * ya <= R2
           and not leaving)
    xb, yb = x + t2 * L, y + t2 * M
    ok2 = real and t2 > tol and np.isfinite(t2) and ck * (z + t2 * N) <= 1.0 and xb * xb + yb * yb <= R2
    use1 = ok1 and (not ok2 or t1 <= t2)
    started = use1 or ok2
    t_start = t1 if use1 else (t2 if ok2 else 0.0)
    # The bracket: the ray's span inside the slab and inside the cylinder r <= reach.
    inv = 1.0 / (N if abs(N) > 0 else 1e-300)
    a, b = (slab_lo - z) * inv, (slab_hi - z) * inv
    lo, hi = min(a, b), max(a, b)
    c1, c2, ring = _cylinder_roots(x, y, L, M, reach)
    if ring:
        lo, hi = max(lo, c1), min(hi, c2)
    elif not x * x + y * y <= reach * reach:
        hi = -1.0  # never inside the cylinder
    lo = max(lo, tol * 4)
    f_lo, _ = _sag_f(x, y, z, L, M, N, lo, c, k, A)
    f_hi, _ = _sag_f(x, y, z, L, M, N, hi, c, k, A)
    if not (lo < hi and f_lo * f_hi <= 0 and np.isfinite(f_lo) and np.isfinite(f_hi)):
        return 0.0, False
    t = t_start if started and t_start > lo and t_start < hi else 0.5 * (lo + hi)
    sign_lo = np.sign(f_lo)
    for _ in range(32):  # (sag.NEWTON_STEPS)
        f, df = _sag_f(x, y, z, L, M, N, t, c, k, A)
        if np.sign(f) == sign_lo:
            lo = t
        else:
            hi = t
        new = t - (f / df if df != 0 else 0.0)
        if not (new >= lo and new <= hi) or df == 0:
            new = 0.5 * (lo + hi)
        moved = abs(new - t)
        t = new
        if not moved > ulps * eps * max(abs(t), 1e-30):
            break
    xh, yh = x + t * L, y + t * M
    return t, xh * xh + yh * yh <= R2 and t > tol


@numba.njit(nogil=True, cache=True, error_model="numpy", inline="always")
def _asphere_normal(x, y, c, k, A):
    """`Sag.normal_columns` of an asphere: (g x, g y, -1) / sqrt(1 + g^2 r^2), g = 2 dz/d(r^2)."""
    r2 = x * x + y * y
    _, slope = _sag(r2, c, k, A)
    g = 2.0 * slope
    inv = 1.0 / np.sqrt(1.0 + g * g * r2)
    return g * x * inv, g * y * inv, -inv


@numba.njit(nogil=True, cache=True, error_model="numpy", inline="always")
def _asphere_residual(x, y, z, c, k, A):
    """`Sag.local_residual` of an asphere: |z - sag| / sqrt(1 + 4 slope^2 r^2)."""
    r2 = x * x + y * y
    zs, slope = _sag(r2, c, k, A)
    return abs(z - zs) / np.sqrt(1.0 + 4.0 * slope * slope * r2)


@numba.njit(nogil=True, cache=True, error_model="numpy")
def front(origin, direction, position, frame, identity, c, k, A, slab, ulps, R, z_lo, edge_z0, edge_z1, edge_index,
          t_out, mask, front_out, index, point, normal, lo, hi):
    """The first hits of rays lo..hi (world `origin`, `direction` `[m, 3]`), all starting
    before a lens (below z_lo in its frame), on its first surface (curvature c, conic
    constant k, aspheric coefficients A: none, a conic; else an asphere, whose slab,
    `(z_lo, z_hi, reach)` of `Sag._bracket_slab`, brackets its Newton iteration, which
    stops at `ulps`) inside the radius R, or on its edge (the cylinder r = R for
    edge_z0 <= z <= edge_z1), as `Lens.intersect` finds them, in a hit record
    (`make_hit`): writes `t_out` (inf for a miss), `mask`, `front_out` (a hit from the
    side the normal points to), `index` (0 the surface, `edge_index` the edge, -1 a
    miss), the world points `point` (`rays.at(t)`, the start for a miss) and the world
    normals `normal` (from the points' local columns). Returns (status, residual):
    status 1 where some ray needs the general search (it starts at or beyond z_lo, or
    meets the conic's sheet twice inside the aperture), else 0; residual the largest of
    the hits' (`Sag.local_residual`, `Cylinder.residual`). In blocks, with no branch in
    the loop over rays, as `onward`."""
    sphere = k == 0
    aspheric = A.shape[0] > 0
    ck = c * (1.0 + k)
    R2 = R * R
    eps = np.finfo(np.float64).eps
    S = np.zeros(_F_ROWS * BLOCK)
    bad = False
    worst = 0.0
    for b0 in range(lo, hi, BLOCK):
        nb = min(BLOCK, hi - b0)
        for q in range(nb):
            i = b0 + q
            S[_OX + q], S[_OY + q], S[_OZ + q] = origin[i, 0], origin[i, 1], origin[i, 2]
            S[_DX + q], S[_DY + q], S[_DZ + q] = direction[i, 0], direction[i, 1], direction[i, 2]
        if aspheric:  # the asphere's roots first (an iteration: its own loop, the others stay vectorized)
            for q in range(nb):
                ox, oy, oz = S[_OX + q], S[_OY + q], S[_OZ + q]
                x, y, z, L, M, N = _to_local(ox - position[0], oy - position[1], oz - position[2], S[_DX + q],
                                             S[_DY + q], S[_DZ + q], frame, identity)
                scale = max(max(abs(ox), abs(oy)), abs(oz))
                t, ok = _asphere_hit(x, y, z, L, M, N, c, k, A, R2, slab[0], slab[1], slab[2], False, scale, ulps)
                S[_AT + q], S[_AOK + q] = t, 1.0 if ok else 0.0
        for q in range(nb):
            ox, oy, oz, dx, dy, dz = S[_OX + q], S[_OY + q], S[_OZ + q], S[_DX + q], S[_DY + q], S[_DZ + q]
            x, y, z, L, M, N = _to_local(ox - position[0], oy - position[1], oz - position[2], dx, dy, dz, frame,
                                         identity)
            t1, t2, real = _roots(x, y, z, L, M, N, c, k, sphere)
            xa, ya, za = x + t1 * L, y + t1 * M, z + t1 * N
            ok1 = real and t1 > 0 and ck * za <= 1.0 and xa * xa + ya * ya <= R2
            x2, y2 = x + t2 * L, y + t2 * M
            twice = (real and t2 > 0 and ck * (z + t2 * N) <= 1.0 and x2 * x2 + y2 * y2 <= R2
                     and (not ok1 or t2 < t1))
            if aspheric:
                t1, ok1, twice = S[_AT + q], S[_AOK + q] != 0, False
            S[_BAD + q] = 1.0 if (not z < z_lo) or twice else 0.0
            # The edge (`Cylinder.local_intersect`).
            e1, e2, ring = _cylinder_roots(x, y, L, M, R)
            tol = 32.0 * eps * (max(max(abs(x), abs(y)), abs(z)) + R)
            z1, z2 = z + e1 * N, z + e2 * N
            ok_e1 = ring and e1 > tol and z1 >= edge_z0 and z1 <= edge_z1
            ok_e2 = ring and e2 > tol and z2 >= edge_z0 and z2 <= edge_z1
            te = e1 if ok_e1 else (e2 if ok_e2 else 0.0)
            on_edge = (ok_e1 or ok_e2) and (not ok1 or te < t1)
            hit = ok1 or on_edge
            t = te if on_edge else (t1 if ok1 else 0.0)
            px, py, pz = ox + t * dx, oy + t * dy, oz + t * dz
            # The record's columns from the world point (as `Lens.intersect` finds them).
            x, y, z, _, _, _ = _to_local(px - position[0], py - position[1], pz - position[2], 0.0, 0.0, 0.0, frame,
                                         identity)
            ckz = ck * z
            nx, ny, nz = _normal(x, y, z, c, k, sphere, ckz)
            if on_edge:  # (outward, radial)
                nx, ny, nz = x / R, y / R, 0.0
            r2 = x * x + y * y
            F = abs(c * r2 + (ckz - 2.0) * z)
            res = F * 0.5 if sphere else F * (0.5 / np.sqrt(max(1.0 - (k * c * c) * r2, 1e-300)))
            res = abs(np.sqrt(r2) - R) if on_edge else res  # (`Cylinder.residual`)
            S[_RES + q] = res if hit else 0.0
            S[_T + q], S[_OK + q] = t if hit else np.inf, (2.0 if on_edge else 1.0) if hit else 0.0
            S[_PX + q], S[_PY + q], S[_PZ + q] = px, py, pz
            S[_HX + q], S[_HY + q], S[_HZ + q] = nx, ny, nz
        if aspheric:  # the asphere's own normals and residuals at its hits
            for q in range(nb):
                if S[_OK + q] == 1.0:
                    x, y, z, _, _, _ = _to_local(S[_PX + q] - position[0], S[_PY + q] - position[1],
                                                 S[_PZ + q] - position[2], 0.0, 0.0, 0.0, frame, identity)
                    S[_HX + q], S[_HY + q], S[_HZ + q] = _asphere_normal(x, y, c, k, A)
                    S[_RES + q] = _asphere_residual(x, y, z, c, k, A)
        for q in range(nb):
            i = b0 + q
            bad = bad or S[_BAD + q] != 0
            worst = max(worst, S[_RES + q])
            ok = S[_OK + q] != 0
            t_out[i], mask[i] = S[_T + q], ok
            index[i] = (edge_index if S[_OK + q] == 2.0 else 0) if ok else -1
            point[i, 0], point[i, 1], point[i, 2] = S[_PX + q], S[_PY + q], S[_PZ + q]
            nx, ny, nz = S[_HX + q], S[_HY + q], S[_HZ + q]
            if identity:
                wx, wy, wz = nx, ny, nz
            else:  # (v @ frame.T: back to the world)
                wx = (nx * frame[0, 0] + ny * frame[0, 1]) + nz * frame[0, 2]
                wy = (nx * frame[1, 0] + ny * frame[1, 1]) + nz * frame[1, 2]
                wz = (nx * frame[2, 0] + ny * frame[2, 1]) + nz * frame[2, 2]
            normal[i, 0], normal[i, 1], normal[i, 2] = wx, wy, wz
            front_out[i] = ok and (S[_DX + q] * wx + S[_DY + q] * wy) + S[_DZ + q] * wz < 0
        if bad:
            return 1, worst
    return 0, worst


@numba.njit(nogil=True, cache=True, error_model="numpy", inline="always")
def _to_world(x, y, z, position, frame, identity):
    """A point of the vertex frame in the world (`position + to_world(p)`)."""
    if identity:
        return position[0] + x, position[1] + y, position[2] + z
    return (position[0] + ((x * frame[0, 0] + y * frame[0, 1]) + z * frame[0, 2]),
            position[1] + ((x * frame[1, 0] + y * frame[1, 1]) + z * frame[1, 2]),
            position[2] + ((x * frame[2, 0] + y * frame[2, 1]) + z * frame[2, 2]))


@numba.njit(nogil=True, cache=True, error_model="numpy", inline="always")
def _to_local(rx, ry, rz, dx, dy, dz, frame, identity):
    """A point relative to the vertex and a direction in the vertex frame (`Sag.to_local`:
    `rel @ frame`, frame's columns the local axes)."""
    if identity:
        return rx, ry, rz, dx, dy, dz
    return ((rx * frame[0, 0] + ry * frame[1, 0]) + rz * frame[2, 0],
            (rx * frame[0, 1] + ry * frame[1, 1]) + rz * frame[2, 1],
            (rx * frame[0, 2] + ry * frame[1, 2]) + rz * frame[2, 2],
            (dx * frame[0, 0] + dy * frame[1, 0]) + dz * frame[2, 0],
            (dx * frame[0, 1] + dy * frame[1, 1]) + dz * frame[2, 1],
            (dx * frame[0, 2] + dy * frame[1, 2]) + dz * frame[2, 2])


BLOCK = 256  # rays per block: the block's columns stay in the first-level cache
# Rows of a block's state (one flat array, each row BLOCK wide, so that the compiler sees
# rows that never overlap): the ray's columns, its last cos_t, mu into the next gap, the
# largest residual, whether it is still going (1.0) and where it was handed back (gap
# g, surface j), whether it went through, whether it was totally reflected, its
# distance through the gap just crossed, and the normal it first meets.
_X, _Y, _Z, _L, _M, _N, _COS, _MU, _WORST, _LIVE, _G, _J, _THROUGH, _TIR, _TRAVEL, _NX, _NY, _NZ = (
    r * BLOCK for r in range(18))
# The rows of `front`'s block: the rays, then what it finds.
_F_ROWS = 18
_OX, _OY, _OZ, _DX, _DY, _DZ, _BAD, _RES, _T, _OK, _PX, _PY, _PZ, _HX, _HY, _HZ, _AT, _AOK = (
    r * BLOCK for r in range(_F_ROWS))


@numba.njit(nogil=True, cache=True, error_model="numpy")
def onward(point, ray, normal, curv, conic, asph, A, slab, ulps, vz, again_from, index, per_ray, R2, z_hi, position,
           frame, identity, origin, direction, gap, leave, clear, tir, travel, keep, hits, lo, hi):
    """`Lens._onward` from the first surface for rays lo..hi: `point`, `ray` and `normal`
    `[m, 3]` their hits on surface 0, their directions and the normals there, in the
    world (in the lens frame as `Lens._local_columns` finds them); per surface j `curv[j]`,
    `conic[j]`, whether it is an asphere (`asph[j]`: its coefficients `A[j]`, zeros
    after its own, its Newton bracket `slab[j]` and stop `ulps[j]`, as in `front`),
    vertex `vz[j]` and `again_from[j]` (the check that a ray leaving surface
    j does not meet it again is skipped where the ray's cos_t exceeds it: inf, always
    checked); `index [N + 1, m or 1]` the media's indices (gap 0 before the lens, N after
    it; `per_ray`: a column per ray). Writes each ray's final state, in the world:
    `origin`, `direction`, the gap it is in (`gap`: 0..N) and the surface it leaves
    (`leave`); `clear` where it leaves the last surface forward and cannot meet the lens
    again (`Lens._certify_exit`), `tir` where it was totally reflected, and the distance
    it went through each gap j + 1 (`travel [N - 1, m]`, NaN where it did not) and, with
    `keep`, where it then met surface j + 1 (`hits [N - 1, m, 3]`, world). Returns the
    hits' largest residual.

    The rays go in blocks of BLOCK, surface by surface over each block, with no branch
    in the loops over rays (a ray handed back rides along, its state kept by selects), on
    one flat state array: the compiler vectorizes the loops."""
    n_surf = curv.shape[0]
    S = np.zeros(_NZ + BLOCK)
    for b0 in range(lo, hi, BLOCK):
        nb = min(BLOCK, hi - b0)
        _mu(S, index, per_ray, 0, b0, nb)
        for q in range(nb):
            i = b0 + q
            S[_X + q], S[_Y + q], S[_Z + q] = point[i, 0], point[i, 1], point[i, 2]
            S[_L + q], S[_M + q], S[_N + q] = ray[i, 0], ray[i, 1], ray[i, 2]
            S[_NX + q], S[_NY + q], S[_NZ + q] = normal[i, 0], normal[i, 1], normal[i, 2]
        for q in range(nb):
            x, y, z, L, M, N = _to_local(S[_X + q] - position[0], S[_Y + q] - position[1], S[_Z + q] - position[2],
                                         S[_L + q], S[_M + q], S[_N + q], frame, identity)
            _, _, _, nx, ny, nz = _to_local(0.0, 0.0, 0.0, S[_NX + q], S[_NY + q], S[_NZ + q], frame, identity)
            S[_X + q], S[_Y + q], S[_Z + q] = x, y, z
            Lq, Mq, Nq, refl, ct = _snell(L, M, N, nx, ny, nz, S[_MU + q])
            S[_L + q], S[_M + q], S[_N + q], S[_COS + q] = Lq, Mq, Nq, ct
            S[_TIR + q] = 1.0 if refl else 0.0
            S[_LIVE + q] = 0.0 if refl else 1.0
            S[_THROUGH + q], S[_G + q], S[_J + q] = 0.0, 0.0, 0.0
        for s in range(n_surf):
            c, k = curv[s], conic[s]
            if asph[s]:  # 1. Not again on surface s (an asphere: searched again, as `Sag.local_intersect`).
                vs = vz[s]
                for q in range(nb):
                    _, again = _asphere_hit(S[_X + q], S[_Y + q], S[_Z + q] - vs, S[_L + q], S[_M + q], S[_N + q], c, k,
                                            A[s], R2, slab[s, 0], slab[s, 1], slab[s, 2], True, 0.0, ulps[s])
                    hand = S[_LIVE + q] != 0 and again
                    S[_G + q] = s + 1.0 if hand else S[_G + q]
                    S[_J + q] = s * 1.0 if hand else S[_J + q]
                    S[_LIVE + q] = 0.0 if hand else S[_LIVE + q]
            elif c > 0:  # 1. Not again on surface s.
                af, ck, vs, sphere = again_from[s], c * (1.0 + k), vz[s], k == 0
                for q in range(nb):
                    zz = S[_Z + q] - vs
                    xq, yq, Lq, Mq, Nq = S[_X + q], S[_Y + q], S[_L + q], S[_M + q], S[_N + q]
                    _, t2, real = _roots(xq, yq, zz, Lq, Mq, Nq, c, k, sphere)
                    xa, ya, za = xq + t2 * Lq, yq + t2 * Mq, zz + t2 * Nq
                    hand = (S[_LIVE + q] != 0 and not S[_COS + q] > af and real and t2 > 0 and ck * za <= 1.0
                            and xa * xa + ya * ya <= R2)
                    S[_G + q] = s + 1.0 if hand else S[_G + q]
                    S[_J + q] = s * 1.0 if hand else S[_J + q]
                    S[_LIVE + q] = 0.0 if hand else S[_LIVE + q]
            if s == n_surf - 1:
                for q in range(nb):
                    going = S[_LIVE + q] != 0
                    S[_G + q] = n_surf * 1.0 if going else S[_G + q]
                    S[_J + q] = s * 1.0 if going else S[_J + q]
                    S[_THROUGH + q] = S[_LIVE + q]
                break
            # 2. The next surface.
            c, k = curv[s + 1], conic[s + 1]
            ck, vs, sphere = c * (1.0 + k), vz[s + 1], k == 0
            _mu(S, index, per_ray, s + 1, b0, nb)
            if asph[s + 1]:
                _asphere_step(S, nb, s, c, k, A[s + 1], slab[s + 1], ulps[s + 1], vs, R2)
            for q in range(nb if not asph[s + 1] else 0):
                zz = S[_Z + q] - vs
                xq, yq, Lq, Mq, Nq = S[_X + q], S[_Y + q], S[_L + q], S[_M + q], S[_N + q]
                t, _, real = _roots(xq, yq, zz, Lq, Mq, Nq, c, k, sphere)
                xn, yn, zn = xq + t * Lq, yq + t * Mq, zz + t * Nq
                r2 = xn * xn + yn * yn
                ckz = ck * zn
                ok = real and t > 0 and r2 <= R2 and ckz <= 1.0
                moved = _arrive(S, q, s, ok, t)
                res = abs(c * r2 + (ckz - 2.0) * zn) * 0.5
                S[_WORST + q] = max(S[_WORST + q], res) if moved else S[_WORST + q]
                S[_X + q] = xn if moved else xq
                S[_Y + q] = yn if moved else yq
                S[_Z + q] = zn + vs if moved else S[_Z + q]
                # 3. Refract into the gap after it.
                nx, ny, nz = _normal(xn, yn, zn, c, k, sphere, ckz)
                L2, M2, N2, refl, ct = _snell(Lq, Mq, Nq, nx, ny, nz, S[_MU + q])
                S[_L + q] = L2 if moved else Lq
                S[_M + q] = M2 if moved else Mq
                S[_N + q] = N2 if moved else Nq
                S[_COS + q] = ct if moved else S[_COS + q]
                back = moved and refl
                S[_TIR + q] = 1.0 if back else S[_TIR + q]
                S[_G + q] = s + 1.0 if back else S[_G + q]
                S[_J + q] = s + 1.0 if back else S[_J + q]
                S[_LIVE + q] = 1.0 if moved and not refl else 0.0
            for q in range(nb):  # (a row at a constant offset in the loop above: it vectorizes)
                travel[s, b0 + q] = S[_TRAVEL + q]
            if keep:
                for q in range(nb):
                    hits[s, b0 + q, 0], hits[s, b0 + q, 1], hits[s, b0 + q, 2] = _to_world(
                        S[_X + q], S[_Y + q], S[_Z + q], position, frame, identity)
        for q in range(nb):
            i = b0 + q
            xq, yq, zq, Lq, Mq, Nq = S[_X + q], S[_Y + q], S[_Z + q], S[_L + q], S[_M + q], S[_N + q]
            gap[i], leave[i] = int(S[_G + q]), int(S[_J + q])
            tir[i] = S[_TIR + q] != 0
            # certified: inside the edge until past the lens's last z
            u = max((z_hi - zq) * (1.0 / Nq), 0.0)
            xe, ye = xq + u * Lq, yq + u * Mq
            clear[i] = S[_THROUGH + q] != 0 and Nq > 0 and xe * xe + ye * ye <= R2
            origin[i, 0], origin[i, 1], origin[i, 2] = _to_world(xq, yq, zq, position, frame, identity)
            if identity:
                direction[i, 0], direction[i, 1], direction[i, 2] = Lq, Mq, Nq
            else:
                direction[i, 0] = (Lq * frame[0, 0] + Mq * frame[0, 1]) + Nq * frame[0, 2]
                direction[i, 1] = (Lq * frame[1, 0] + Mq * frame[1, 1]) + Nq * frame[1, 2]
                direction[i, 2] = (Lq * frame[2, 0] + Mq * frame[2, 1]) + Nq * frame[2, 2]
    out = 0.0
    for q in range(BLOCK):
        out = max(out, S[_WORST + q])
    return out


@numba.njit(nogil=True, cache=True, error_model="numpy", inline="always")
def _arrive(S, q, s, ok, t):
    """Row q of a block, if still going, meets surface s + 1 at t (`ok`), its distance
    through the gap kept, or is handed back on surface s, in gap s + 1: whether it moved."""
    going = S[_LIVE + q] != 0
    hand = going and not ok
    S[_G + q] = s + 1.0 if hand else S[_G + q]
    S[_J + q] = s * 1.0 if hand else S[_J + q]
    moved = going and ok
    S[_TRAVEL + q] = t if moved else np.nan
    return moved


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _asphere_step(S, nb, s, c, k, A, slab, ulps, vs, R2):
    """`onward`'s step 2 and 3 where the next surface (s + 1, vertex at vs) is an asphere:
    its hit (`_asphere_hit`), inside the aperture, the residual, the refraction."""
    for q in range(nb):
        zz = S[_Z + q] - vs
        xq, yq, Lq, Mq, Nq = S[_X + q], S[_Y + q], S[_L + q], S[_M + q], S[_N + q]
        t, ok = _asphere_hit(xq, yq, zz, Lq, Mq, Nq, c, k, A, R2, slab[0], slab[1], slab[2], False, 0.0, ulps)
        xn, yn, zn = xq + t * Lq, yq + t * Mq, zz + t * Nq
        ok = ok and xn * xn + yn * yn <= R2
        moved = _arrive(S, q, s, ok, t)
        if moved:
            S[_WORST + q] = max(S[_WORST + q], _asphere_residual(xn, yn, zn, c, k, A))
            S[_X + q], S[_Y + q], S[_Z + q] = xn, yn, zn + vs
            nx, ny, nz = _asphere_normal(xn, yn, c, k, A)
            L2, M2, N2, refl, ct = _snell(Lq, Mq, Nq, nx, ny, nz, S[_MU + q])
            S[_L + q], S[_M + q], S[_N + q], S[_COS + q] = L2, M2, N2, ct
            if refl:
                S[_TIR + q] = 1.0
                S[_G + q], S[_J + q] = s + 1.0, s + 1.0
            S[_LIVE + q] = 0.0 if refl else 1.0
        else:
            S[_LIVE + q] = 0.0


@numba.njit(nogil=True, cache=True, error_model="numpy", inline="always")
def _mu(S, index, per_ray, gap, b0, nb):
    """mu = n(gap) / n(gap + 1) of the block's rays, into their row of S."""
    if per_ray:
        for q in range(nb):
            S[_MU + q] = index[gap, b0 + q] / index[gap + 1, b0 + q]
    else:
        ratio = index[gap, 0] / index[gap + 1, 0]
        for q in range(nb):
            S[_MU + q] = ratio


@numba.njit(nogil=True, cache=True, error_model="numpy")
def plane_hits(origin, direction, center, frame, half_w, half_h, tolerance, t_out, point, mask, front, lo, hi):
    """`Detector.intersect` for rays lo..hi: in the frame (right, up, normal) = `frame`'s
    columns, t = -o_z / d_z, a hit where d_z != 0, t beyond the rounding of the start
    (`tolerance` x its largest coordinate from the centre) and |x|, |y| within the half
    sizes. Writes t (inf for a miss), the point (the start for a miss), mask and front
    (d_z < 0, for hits); returns the largest |distance| of the hits from the plane."""
    worst = 0.0
    for i in range(lo, hi):
        rx, ry, rz = origin[i, 0] - center[0], origin[i, 1] - center[1], origin[i, 2] - center[2]
        dx, dy, dz = direction[i, 0], direction[i, 1], direction[i, 2]
        ox = (rx * frame[0, 0] + ry * frame[1, 0]) + rz * frame[2, 0]
        oy = (rx * frame[0, 1] + ry * frame[1, 1]) + rz * frame[2, 1]
        oz = (rx * frame[0, 2] + ry * frame[1, 2]) + rz * frame[2, 2]
        Lx = (dx * frame[0, 0] + dy * frame[1, 0]) + dz * frame[2, 0]
        Ly = (dx * frame[0, 1] + dy * frame[1, 1]) + dz * frame[2, 1]
        den = (dx * frame[0, 2] + dy * frame[1, 2]) + dz * frame[2, 2]
        t = -oz / (den if den != 0 else 1.0)
        ok = den != 0 and t > tolerance * max(max(abs(rx), abs(ry)), abs(rz))
        t = t if ok else 0.0
        x, y = ox + t * Lx, oy + t * Ly
        ok = ok and abs(x) <= half_w and abs(y) <= half_h
        t = t if ok else 0.0
        px, py, pz = origin[i, 0] + t * dx, origin[i, 1] + t * dy, origin[i, 2] + t * dz
        point[i, 0], point[i, 1], point[i, 2] = px, py, pz
        t_out[i] = t if ok else np.inf
        mask[i] = ok
        front[i] = ok and den < 0
        if ok:
            off = abs((px - center[0]) * frame[0, 2] + (py - center[1]) * frame[1, 2] + (pz - center[2]) * frame[2, 2])
            worst = max(worst, off)
    return worst


@numba.njit(nogil=True, cache=True, error_model="numpy")
def splat(points, power, group, center, right, up, size_w, size_h, width, height, image):
    """`Detector.splat` into the flat `image` (`groups * H * W`, zeros): per point its
    continuous pixel coordinates (centres at integers), clamped to the outer centres, and
    its power shared between the four pixels around it by bilinear weights; `group`
    (None, or an integer per point) picks the image."""
    right_step = 1 if width > 1 else 0
    down_step = width if height > 1 else 0
    for i in range(points.shape[0]):
        rx, ry, rz = points[i, 0] - center[0], points[i, 1] - center[1], points[i, 2] - center[2]
        x = (rx * right[0] + ry * right[1]) + rz * right[2]
        y = (rx * up[0] + ry * up[1]) + rz * up[2]
        column = min(max((x / size_w + 0.5) * width - 0.5, 0.0), width - 1.0)
        row = min(max((0.5 - y / size_h) * height - 0.5, 0.0), height - 1.0)
        c0 = min(np.floor(column), max(width - 2, 0) * 1.0)
        r0 = min(np.floor(row), max(height - 2, 0) * 1.0)
        fc, fr = column - c0, row - r0
        base = int(r0) * width + int(c0)
        if group is not None:
            base += group[i] * (height * width)
        p = power[i]
        top, bottom, left = p * (1 - fr), p * fr, 1 - fc
        image[base] += top * left
        image[base + right_step] += top * fc
        image[base + down_step] += bottom * left
        image[base + down_step + right_step] += bottom * fc


@numba.njit(nogil=True, cache=True, error_model="numpy")
def plane_surface(origin, direction, point, normal, right, up, leaving, t_out, hit_point, mask, front, local, lo, hi):
    """`Plane.intersect` for rays lo..hi up to its aperture: t = n . (p - o) / (n . d), a
    hit where |n . d| > 4 eps (not parallel), t beyond the rounding of the start
    (32 eps x (|o - p|_inf + |p|_inf)) and the ray not leaving the plane (`leaving` > 0;
    empty: none does). Writes t (0 for a miss), the point `o + t d`, mask, front (n . d <
    0) and `local [2, m]`, the point's (x, y) in the plane's frame for the aperture."""
    eps = np.finfo(np.float64).eps
    scale_p = max(max(abs(point[0]), abs(point[1])), abs(point[2]))
    leaves = leaving.shape[0] > 0
    for i in range(lo, hi):
        ox, oy, oz = origin[i, 0], origin[i, 1], origin[i, 2]
        dx, dy, dz = direction[i, 0], direction[i, 1], direction[i, 2]
        den = (normal[0] * dx + normal[1] * dy) + normal[2] * dz
        num = (normal[0] * (point[0] - ox) + normal[1] * (point[1] - oy)) + normal[2] * (point[2] - oz)
        t = num / den if den != 0 else np.nan
        scale = max(max(abs(ox - point[0]), abs(oy - point[1])), abs(oz - point[2])) + scale_p
        ok = abs(den) > 4 * eps and t > 32.0 * eps * scale
        if leaves:
            ok = ok and not leaving[i]
        t = t if ok else 0.0
        px, py, pz = ox + t * dx, oy + t * dy, oz + t * dz
        t_out[i] = t
        hit_point[i, 0], hit_point[i, 1], hit_point[i, 2] = px, py, pz
        mask[i] = ok
        front[i] = ok and (dx * normal[0] + dy * normal[1]) + dz * normal[2] < 0
        rx, ry, rz = px - point[0], py - point[1], pz - point[2]
        local[0, i] = (rx * right[0] + ry * right[1]) + rz * right[2]
        local[1, i] = (rx * up[0] + ry * up[1]) + rz * up[2]
