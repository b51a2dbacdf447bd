"""The formulas of the core, each written once.

Every function here works on plain tensors with broadcasting over leading dimensions
(`[..., 3]` vectors), on any device and dtype, and is differentiable. Where a branch
would be undefined (a square root of a negative number, a division by zero) the input
is replaced by a safe value *before* the operation, so that masked-out rays put no
NaN into the gradients of the others (a `torch.where` after the fact does not stop a
NaN in the backward pass).
"""
import weakref

import torch

# A hit closer to the ray's start than this many units in the last place of the
# quantities involved is the start itself (a ray leaving a surface), not a new hit.
SELF_HIT_ULPS = 32.0


def eps(tensor):
    """Machine epsilon of a tensor's dtype."""
    return torch.finfo(tensor.dtype).eps


def dot(a, b):
    return (a * b).sum(-1)


# Whether the host may read the device's values (see `no_host_reads`). The tests of
# `anyof` and `allof` only choose shortcuts: with reads off they give the answer that
# takes the general path (some ray may hit, not every ray does), which is always right.
_READS = True


class no_host_reads:
    """`with no_host_reads():` the code inside never waits for the device to choose a
    path: `anyof` answers True and `allof` False without reading the mask, and
    `host_reads()` is False for the callers that pick a shortcut from other values
    (the masked trace loop on CUDA, `core.tracer`)."""

    def __enter__(self):
        global _READS
        self.before, _READS = _READS, False
        return self

    def __exit__(self, *exc):
        global _READS
        _READS = self.before


def host_reads():
    """False inside `no_host_reads`: take the general path rather than read a tensor."""
    return _READS


def anyof(mask):
    """`bool(mask.any())` for a bool tensor, read as bytes: torch reduces a bool tensor
    element by element, a uint8 one with vector instructions (about 20x faster on a chunk).
    True without reading inside `no_host_reads`."""
    return bool(mask.view(torch.uint8).any()) if _READS else True


def allof(mask):
    """`bool(mask.all())` for a bool tensor, read as bytes (see `anyof`); False without
    reading inside `no_host_reads`."""
    return bool(mask.view(torch.uint8).all()) if _READS else False


_HOST = {}


def host_value(value):
    """`value.tolist()` of a tensor (a float for one element), read from the device once
    per tensor and version (an in-place change bumps it): what a surface needs on the host
    to choose a formula (is the conic 0?) costs one read per trace, not one per bounce."""
    entry = _HOST.get(id(value))
    if entry is not None and entry[0]() is value and entry[1] == value._version:
        return entry[2]
    out = value.detach().tolist()
    if len(_HOST) > 4096:  # (dead tensors' entries)
        for key in [k for k, e in _HOST.items() if e[0]() is None]:
            del _HOST[key]
    _HOST[id(value)] = (weakref.ref(value), value._version, out)
    return out


def host_float(value):
    """`float(value)` of a number or a one-element tensor, by `host_value`."""
    if not isinstance(value, torch.Tensor):
        return float(value)
    out = host_value(value)
    if isinstance(out, list):  # (one element in a 1-d tensor; more is a ValueError, as float() gives)
        (out,) = out
    return float(out)


def pick_rows(tensor, rows):
    """`tensor.index_select(0, rows)` for sorted, distinct `rows` (as a trace's rows are):
    the tensor itself where they are all of its rows."""
    return tensor if rows.numel() == tensor.shape[0] else tensor.index_select(0, rows)


def dot3(a, b):
    """`dot` over a last dimension of 3, by columns: a few times faster for long
    `[k, 3]` tensors, whose rows are too short for a reduction to pay."""
    a0, a1, a2 = a.unbind(-1)
    b0, b1, b2 = b.unbind(-1)
    return torch.addcmul(torch.addcmul(a0 * b0, a1, b1), a2, b2)


def columns(v):
    """The three columns of `[m, 3]` as contiguous `[m]` tensors (a tuple of three is
    returned as it is): elementwise work on strided columns costs about twice as much."""
    if isinstance(v, tuple):
        return v
    return tuple(c.contiguous() for c in v.unbind(-1))


def inf_norm(a):
    """max(|a_x|, |a_y|, |a_z|) over a last dimension of 3, by columns."""
    a0, a1, a2 = a.abs().unbind(-1)
    return torch.maximum(torch.maximum(a0, a1), a2)


def largest_finite(v):
    """The largest |coordinate| among the rows of `v` that are finite (0.0 if none)."""
    finite = v[torch.isfinite(v).all(-1)]
    return float(finite.abs().max()) if finite.numel() else 0.0


def safe_norm(v):
    """Euclidean norm over the last dimension with a finite gradient at zero."""
    sq = dot(v, v)
    positive = sq > 0
    return torch.where(positive, torch.sqrt(torch.where(positive, sq, torch.ones_like(sq))), torch.zeros_like(sq))


def normalize(v):
    """Unit vectors; a zero vector stays zero (with a zero gradient)."""
    n = safe_norm(v)
    return v / torch.where(n > 0, n, torch.ones_like(n)).unsqueeze(-1)


def safe_sqrt(x):
    """sqrt(x) for x > 0 and 0 elsewhere, with no NaN or inf in the gradient."""
    positive = x > 0
    return torch.where(positive, torch.sqrt(torch.where(positive, x, torch.ones_like(x))), torch.zeros_like(x))


def safe_divide(num, den):
    """num / den where den != 0, and 0 elsewhere (gradient too)."""
    nonzero = den != 0
    return torch.where(nonzero, num / torch.where(nonzero, den, torch.ones_like(den)), torch.zeros_like(num))


def sphere_intersect(origin, direction, center, radius):
    """Nearest intersection in front of each ray with a sphere, in closed form.

    origin, direction `[..., 3]` (direction of any non-zero length), center `[..., 3]`,
    radius `[...]`. Returns `(t, hit)`: the ray parameter (`origin + t * direction` is
    the hit point; +inf where there is none) and the hit mask. A ray starting inside
    hits the exit point; one starting on the surface and leaving it hits nothing.

    Numerics: the discriminant is taken geometrically, `r^2 - h^2` with `h` the distance
    of the centre from the line (a vector re-projected once so that the error of the
    first projection along the ray is removed), instead of `b^2 - ac`, which loses all
    digits when the ray starts far from a small sphere. The two roots come from the
    cancellation-free pair `q` and `c / q` (Press et al., Numerical Recipes, 3rd ed.,
    sec. 5.6; Haines et al., Ray Tracing Gems, ch. 7, 2019).

    Inputs of lower precision than float64 are solved in float64 and `t` comes back in
    their dtype: in float32 the rounding of `origin - center` alone (half an ulp of |f|,
    0.03 at 1e6) can exceed a small sphere's radius, which no float32 formula recovers.
    The self-hit tolerance keeps the inputs' epsilon (a start point on the surface is
    only as exact as the dtype it came in).
    """
    dtype = torch.promote_types(torch.promote_types(origin.dtype, direction.dtype),
                                torch.promote_types(center.dtype, radius.dtype))
    input_eps = torch.finfo(dtype).eps
    if torch.finfo(dtype).bits < 64 and origin.device.type != "mps":
        origin, direction, center, radius = (x.to(torch.float64) for x in (origin, direction, center, radius))
    f = origin - center
    a = dot(direction, direction)
    length = a.sqrt()
    unit = direction / length.unsqueeze(-1)
    b = dot(f, unit)
    perp = torch.addcmul(f, b.unsqueeze(-1), unit, value=-1)
    perp = torch.addcmul(perp, dot(perp, unit).unsqueeze(-1), unit, value=-1)
    r2 = radius * radius
    disc = r2 - dot(perp, perp)
    # Clamping at the smallest normal number (not at 0) keeps sqrt's gradient finite
    # for the rays that miss; they are masked out below.
    tiny = torch.finfo(disc.dtype).tiny
    root = disc.clamp(min=tiny).sqrt()
    q = -(b + root.copysign(b))
    q_abs = q.abs().clamp(min=tiny)
    q = q_abs.copysign(q)
    ff = dot(f, f)
    other = (ff - r2) / q
    near, far = torch.minimum(q, other), torch.maximum(q, other)
    # Error of the roots: about eps * (|f|^2 + r^2) / |q| (the rounding of c, divided by q),
    # plus that of a start point computed on the surface (a hit point), which is off it by
    # the rounding of its coordinates, eps |origin|: c moves by 2 |f| eps |origin|.
    scale = ff + r2 + 2.0 * ff.sqrt() * origin.abs().amax(-1)
    tolerance = (SELF_HIT_ULPS * input_eps) * scale / q_abs
    real = disc >= 0
    use_near = real & (near > tolerance)
    hit = use_near | (real & (far > tolerance))
    # The inf goes in after the division: inf / length would put 0 * inf = NaN into the
    # gradient of a missing ray's direction.
    s = torch.where(use_near, near, far).masked_fill(~hit, 0.0)
    return (s / length).masked_fill(~hit, float("inf")).to(dtype), hit


def sphere_normal(point, center, radius):
    """Outward unit normal of a sphere at a point on it."""
    return (point - center) / radius.unsqueeze(-1)


def plane_intersect(origin, direction, point, normal):
    """Ray parameter of the intersection with the plane through `point` with `normal`.

    Returns `(t, denominator)`; `t` is NaN where the ray is parallel to the plane
    (denominator 0), Odak's convention.
    """
    den = dot3(normal.expand_as(direction), direction)
    num = dot3(normal.expand_as(direction), point - origin)
    t = safe_divide(num, den)
    return torch.where(den != 0, t, torch.full_like(t, float("nan"))), den


def broadcast_shape(*shapes):
    """The shape that tensors of `shapes` broadcast to, by torch's rules (a `torch.Size`).

    Worked out here in plain Python: `torch.broadcast_shapes` goes through
    `torch._refs`, whose first use imports sympy (about 0.4 s, once per process) for
    symbolic shapes that a ray batch never has."""
    size = [1] * max((len(s) for s in shapes), default=0)
    for s in shapes:
        for i, n in enumerate(s, len(size) - len(s)):
            if n != 1 and size[i] != n:
                if size[i] != 1:
                    raise RuntimeError(f"shapes {', '.join(str(list(t)) for t in shapes)} do not broadcast together")
                size[i] = n
    return torch.Size(size)


def triangle_intersect(origin, direction, v0, v1, v2):
    """Watertight ray/triangle intersection (Woop, Benthin and Wald, JCGT 2(1), 2013).

    All arguments `[..., 3]`, broadcast together. The ray is sheared so that it runs
    along +z; the three 2-D edge functions are then computed from the sheared vertices
    alone, so two triangles that share an edge evaluate it with the same operands and
    exactly opposite signs: no ray passes between them. Edges and vertices count as
    inside (a ray through a shared edge hits both; the nearest-hit choice picks one).
    Returns `(t, barycentric [..., 3], hit)`: `t` the ray parameter (+inf where there is
    no hit in front), barycentric weights of v0, v1, v2, and the hit mask. Degenerate
    (zero-area) triangles and rays in the triangle's plane are misses.
    """
    shape = broadcast_shape(origin.shape, direction.shape, v0.shape, v1.shape, v2.shape)
    direction = direction.expand(shape)
    kz = direction.abs().argmax(-1, keepdim=True)
    kx = (kz + 1) % 3
    ky = (kx + 1) % 3
    dz = direction.gather(-1, kz)
    # Keep the winding: swap x and y when the ray runs along -z.
    kx, ky = torch.where(dz < 0, ky, kx), torch.where(dz < 0, kx, ky)
    dx, dy = direction.gather(-1, kx), direction.gather(-1, ky)
    sx, sy, sz = dx / dz, dy / dz, 1.0 / dz

    def shear(v):
        p = (v - origin).expand(shape)
        pz = p.gather(-1, kz)
        return p.gather(-1, kx) - sx * pz, p.gather(-1, ky) - sy * pz, sz * pz

    ax, ay, az = shear(v0)
    bx, by, bz = shear(v1)
    cx, cy, cz = shear(v2)
    u = cx * by - cy * bx
    v = ax * cy - ay * cx
    w = bx * ay - by * ax
    inside = ((u >= 0) & (v >= 0) & (w >= 0)) | ((u <= 0) & (v <= 0) & (w <= 0))
    det = u + v + w
    tsum = u * az + v * bz + w * cz
    t = safe_divide(tsum, det)
    zmax = torch.maximum(torch.maximum(az.abs(), bz.abs()), cz.abs())
    # A start point computed on the surface (a hit point) is off it by the rounding of
    # its coordinates: |origin| ulps, |sz| per unit of t. Below that a hit is the start.
    zmax = zmax + origin.abs().amax(-1, keepdim=True) * sz.abs()
    hit = inside & (det != 0) & (t > SELF_HIT_ULPS * eps(t) * zmax)
    bary = torch.cat([safe_divide(u, det), safe_divide(v, det), safe_divide(w, det)], -1)
    hit = hit.squeeze(-1)
    t = torch.where(hit, t.squeeze(-1), torch.full_like(t.squeeze(-1), float("inf")))
    return t, bary, hit


def triangle_normal(v0, v1, v2):
    """Unit normal by the right-hand rule over v0 -> v1 -> v2 (NaN for zero area)."""
    n = torch.linalg.cross(v1 - v0, v2 - v0)
    length = safe_norm(n)
    return torch.where((length > 0).unsqueeze(-1), n / torch.where(length > 0, length, torch.ones_like(length)).unsqueeze(-1),
                       torch.full_like(n, float("nan")))


def reflect_direction(direction, normal):
    """Mirror reflection `d - 2 (d.n) n / (n.n)`: the normal may have any length or sign."""
    return direction - (2.0 * safe_divide(dot(direction, normal), dot(normal, normal))).unsqueeze(-1) * normal


def refract_direction(direction, normal, n1, n2):
    """Vector form of Snell's law, closed form.

    direction, normal `[..., 3]` of any length; the normal may face either way.
    n1 (incident medium) and n2 broadcast against `[...]`. Returns `(refracted unit
    direction, tir)`; where total internal reflection occurs (at and beyond the
    critical angle) `tir` is true and the direction is NaN.
    """
    d = normalize(direction)
    n = normalize(normal)
    cos_i = -dot(d, n)
    flip = torch.where(cos_i < 0, -torch.ones_like(cos_i), torch.ones_like(cos_i))
    n = n * flip.unsqueeze(-1)
    cos_i = cos_i * flip
    mu = torch.as_tensor(n1, dtype=d.dtype, device=d.device) / torch.as_tensor(n2, dtype=d.dtype, device=d.device)
    # 1 - mu^2 sin^2 from whichever of sin^2 (the cross product, exact near normal
    # incidence) and cos^2 (exact near grazing) is the smaller: from sin^2 alone, the
    # rounding near grazing is amplified by 1 / cos and an n1 = n2 ray deviates.
    cross = torch.linalg.cross(d, n)
    sin2, cos2 = dot(cross, cross), cos_i * cos_i
    k = torch.where(sin2 <= cos2, 1.0 - mu * mu * sin2, (1.0 - mu) * (1.0 + mu) + mu * mu * cos2)
    tir = k <= 0
    out = mu.unsqueeze(-1) * d + (mu * cos_i - safe_sqrt(k)).unsqueeze(-1) * n
    out = normalize(out)
    return torch.where(tir.unsqueeze(-1), torch.full_like(out, float("nan")), out), tir


def refract_spencer_murty(direction, normal, n1, n2, tolerance=1e-2, max_iterations=100):
    """Refraction by the Newton iteration of Spencer and Murty (JOSA 52(6), 672, 1962).

    Solves `G^2 + 2 a G + b = 0` for the refracted `mu d + G n`, with `a = mu d.n / n.n`,
    `b = (mu^2 - 1) / n.n`, from `G0 = -b / (2a)`, until the step is below `tolerance`
    or `max_iterations` is reached (total internal reflection never converges; its rays
    come back flagged). Kept as the alternative that `bench` compares with the closed
    form. Returns `(direction, iterations, converged)`.
    """
    d = normalize(direction)
    n = normal
    if torch.any(dot(d, n) > 0):
        n = torch.where((dot(d, n) > 0).unsqueeze(-1), -n, n)
    mu = torch.as_tensor(n1, dtype=d.dtype, device=d.device) / torch.as_tensor(n2, dtype=d.dtype, device=d.device)
    nn = dot(n, n)
    a = mu * dot(d, n) / nn
    b = (mu * mu - 1.0) / nn
    g = -b / (2.0 * a)
    iterations = 0
    step = torch.full_like(g, float("inf"))
    while iterations < max_iterations:
        iterations += 1
        new = g - (g * g + 2.0 * a * g + b) / (2.0 * (g + a))
        step = (new - g).abs()
        g = new
        if not torch.any(step > tolerance):
            break
    converged = (step <= tolerance) & (a * a - b > 0)
    out = mu.unsqueeze(-1) * d + g.unsqueeze(-1) * n
    out = torch.where(converged.unsqueeze(-1), out, torch.full_like(out, float("nan")))
    return out, iterations, converged


def conic_roots(origin, direction, c, k, far=True):
    """Both roots of a ray with the conic of revolution `c (x^2 + y^2 + (1 + k) z^2) = 2 z`
    (vertex at the origin, axis z; curvature c, conic constant k), from the quadratic
    `H t^2 - 2 G t + F = 0` with F the conic's value at the start, G and H from the
    direction (origin and direction `[..., 3]` in the vertex frame, or tuples of columns).

    Returns `(t1, t2, real, q)`: `t1 = F / q` and `t2 = q / H` with `q = G + sign(G) sqrt(G^2 - H F)`
    (no cancellation in either; Press et al., Numerical Recipes 3rd ed., sec. 5.6). For a
    start on the surface t1 is the start itself (~0) and t2 the other crossing. Where H = 0
    (a flat surface, or a paraboloid and a ray along its axis) there is one root, t1, and
    t2 is +inf. `real` is false where the line misses the conic. `far=False`: t1 only
    (t2 is None). NaN-free gradients.
    """
    x, y, z = columns(origin)
    L, M, N = columns(direction)
    if not (isinstance(k, torch.Tensor) and k.requires_grad) and host_float(k) == 0:  # a sphere: c |p|^2 - 2 z, fewer operations
        F = torch.add(c * torch.addcmul(torch.addcmul(x * x, y, y), z, z), z, alpha=-2.0)
        G = N - c * torch.addcmul(torch.addcmul(x * L, y, M), z, N)
        H = c * torch.addcmul(torch.addcmul(L * L, M, M), N, N)
    else:
        ck = c * (1.0 + k)
        ckz = ck * z
        F = torch.addcmul(c * torch.addcmul(x * x, y, y), ckz - 2.0, z)
        G = N - torch.addcmul(c * torch.addcmul(x * L, y, M), ckz, N)
        H = torch.addcmul(c * torch.addcmul(L * L, M, M), ck * N, N)
    disc = G * G - H * F
    real = disc >= 0
    # Clamping at the smallest normal number keeps sqrt's gradient finite for the misses,
    # and keeps q from 0: |q| >= sqrt(tiny), so F / q needs no guard.
    q = G + disc.clamp(min=torch.finfo(disc.dtype).tiny).sqrt().copysign(G)
    t1 = F / q
    if not far:
        return t1, None, real, q
    has_two = H != 0
    t2 = q / H if allof(has_two) else torch.where(has_two, q / (H + ~has_two), float("inf"))
    return t1, t2, real, q


def conic_sag(r2, c, k):
    """Sag z(r) = c r^2 / (1 + sqrt(1 - (1 + k) c^2 r^2)) of a conic at squared radius `r2`
    (the square root clamped at 0 beyond the conic's rim), and dz/d(r^2) = c / (2 sqrt(.))."""
    s = safe_sqrt(1.0 - (1.0 + k) * c * c * r2)
    return c * r2 / (1.0 + s), safe_divide(c * torch.ones_like(s), 2.0 * s)


def even_asphere(r2, coefficients):
    """sum_i A_(2i+4) r^(2i+4) and its derivative with respect to r^2, by Horner's rule
    (coefficients `[n]`: A4, A6, ...)."""
    value = torch.zeros_like(r2)
    slope = torch.zeros_like(r2)
    n = coefficients.shape[0]
    for i in range(n - 1, -1, -1):  # p(u) = sum a_i u^(i+2); p'(u) = sum (i+2) a_i u^(i+1)
        value = (value + coefficients[i]) * r2 if i < n - 1 else coefficients[i] * r2
        slope = slope * r2 + (i + 2) * coefficients[i] if i < n - 1 else (i + 2) * coefficients[i] * torch.ones_like(r2)
    return value * r2, slope * r2


def cylinder_roots(origin, direction, radius):
    """Both roots of a ray with the cylinder x^2 + y^2 = radius^2 about z: `(t1, t2, real)`
    with t1 <= t2 where the line meets it (stable pair as in `conic_roots`)."""
    x, y, _ = columns(origin)
    L, M, _ = columns(direction)
    a = torch.addcmul(L * L, M, M)
    b = torch.addcmul(x * L, y, M)
    c = torch.addcmul(x * x, y, y) - radius * radius
    disc = b * b - a * c
    real = (disc >= 0) & (a > 0)
    q = -(b + safe_sqrt(disc).copysign(b))
    ta = safe_divide(q, a)
    tb = safe_divide(c, q)
    return torch.minimum(ta, tb), torch.maximum(ta, tb), real


def fresnel(cos_i, cos_t, n1, n2):
    """Unpolarized Fresnel power coefficients at a smooth interface (Born and Wolf,
    Principles of Optics, 7th ed., sec. 1.5.3): `(R, T, Rs, Rp)` from the cosines of the
    angles of incidence and refraction (both >= 0) and the two indices. R = (Rs + Rp) / 2
    from the amplitude ratios r; T = (Ts + Tp) / 2 from the transmitted amplitudes t with
    the beam's cross-section factor n2 cos_t / (n1 cos_i): the two are computed apart, so
    that R + T = 1 is a check, not an identity. Rp = 0 at Brewster's angle."""
    a, b = n1 * cos_i, n2 * cos_t
    c, d = n2 * cos_i, n1 * cos_t
    rs = safe_divide(a - b, a + b)
    rp = safe_divide(c - d, c + d)
    ts = safe_divide(2.0 * a, a + b)
    tp = safe_divide(2.0 * a, c + d)
    factor = safe_divide(b, a)
    rs2, rp2 = rs * rs, rp * rp
    return 0.5 * (rs2 + rp2), 0.5 * factor * (ts * ts + tp * tp), rs2, rp2


def snell_columns(direction, normal, n1, n2):
    """Snell's law on columns: unit `direction` and unit `normal` as three `[k]` tensors
    each (or `[k, 3]`), the normal of either orientation, indices `n1` into `n2` (numbers
    or `[k]`). Returns `(direction columns, tir [k], cos_i [k], cos_t [k])`, the cosines
    >= 0; under total internal reflection the direction is the mirror reflection.
    `1 - mu^2 sin^2` is taken as `(1 - mu)(1 + mu) + mu^2 cos^2`, exact near grazing and
    exactly cos^2 for mu = 1 (the ray goes straight on)."""
    L, M, N = columns(direction)
    nx, ny, nz = columns(normal)
    dn = torch.addcmul(torch.addcmul(L * nx, M, ny), N, nz)
    against = dn > 0  # where the normal is turned against the ray
    cos_i = dn.abs()
    mu = torch.as_tensor(n1, dtype=dn.dtype, device=dn.device) / torch.as_tensor(n2, dtype=dn.dtype, device=dn.device)
    k = torch.addcmul((1.0 - mu) * (1.0 + mu), mu * mu, dn * dn)
    tir = k < 0
    root = k.clamp(min=torch.finfo(k.dtype).tiny).sqrt()
    # g = (mu cos_i - root) sign = +-root - mu dn (+root where the normal is turned against
    # the ray); each ray gets the same numbers on every branch, whatever the other rays.
    if not anyof(against) and not anyof(tir):  # the common case, in fewer operations: g = -(root + mu dn)
        h = torch.addcmul(root, mu, dn)
        out = (torch.addcmul(mu * L, h, nx, value=-1.0), torch.addcmul(mu * M, h, ny, value=-1.0),
               torch.addcmul(mu * N, h, nz, value=-1.0))
        return out, tir, cos_i, root
    g = torch.addcmul(torch.where(against, root, -root), mu, dn, value=-1.0)
    scale, cos_t = mu, root
    if anyof(tir):  # the mirror: g = -2 dn, the direction's own scale
        g = torch.where(tir, -2.0 * dn, g)
        scale, cos_t = torch.where(tir, 1.0, mu), torch.where(tir, 0.0, root)
    out = (torch.addcmul(scale * L, g, nx), torch.addcmul(scale * M, g, ny), torch.addcmul(scale * N, g, nz))
    return out, tir, cos_i, cos_t


def refract_unit(direction, normal, n1, n2):
    """`snell_columns` for `[k, 3]` unit vectors: `(direction [k, 3], tir, cos_i, cos_t)`."""
    out, tir, cos_i, cos_t = snell_columns(direction, normal, n1, n2)
    return torch.stack(out, -1), tir, cos_i, cos_t
