"""Height fields (core.surfaces.heightfield.Heightfield) against references built here in
float64 NumPy: the uniform cubic B-spline's basis (1/6 (1-s)^3, ...) over the control net
extended by linear extrapolation, closed forms (a plane, a quadratic), a bisection of
z(t) - h(x(t), y(t)) along each ray after dense sampling for the first sign change, and
finite differences (torch.autograd.gradcheck) for the gradients.
"""
import math

import numpy as np
import pytest
import torch

from core.elements import Element
from core.kernels import refract_unit
from core.ray import Rays
from core.scene import Scene, trace
from core.surfaces.aperture import Circular
from core.surfaces.heightfield import Heightfield

F64, F32 = torch.float64, torch.float32


# ------------------------------------------------------------------ the NumPy reference
def ref_basis(s):
    """The four uniform cubic B-spline pieces at s in [0, 1] `[..., 4]` and their derivatives."""
    s = np.asarray(s, np.float64)
    b = np.stack(((1 - s) ** 3, 3 * s ** 3 - 6 * s ** 2 + 4, -3 * s ** 3 + 3 * s ** 2 + 3 * s + 1, s ** 3), -1) / 6
    db = np.stack((-3 * (1 - s) ** 2, 9 * s ** 2 - 12 * s, -9 * s ** 2 + 6 * s + 3, 3 * s ** 2), -1) / 6
    return b, db


def ref_extend(P):
    P = np.asarray(P, np.float64)
    P = np.concatenate((2 * P[:, :1] - P[:, 1:2], P, 2 * P[:, -1:] - P[:, -2:-1]), 1)
    return np.concatenate((2 * P[:1] - P[1:2], P, 2 * P[-1:] - P[-2:-1]), 0)


def ref_height(P, size, x, y, derivatives=True):
    """(h, h_x, h_y) of the B-spline with coefficients P `[ny, nx]` at nodes spaced uniformly
    over the size = (w, h) rectangle centred at 0, at local x, y (any shape); h alone
    without `derivatives`."""
    P = np.asarray(P, np.float64)
    ny, nx = P.shape
    w, hh = size
    sx, sy = w / (nx - 1), hh / (ny - 1)
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    fx, fy = (x + w / 2) / sx, (y + hh / 2) / sy
    i = np.clip(np.floor(fx), 0, nx - 2).astype(int)
    j = np.clip(np.floor(fy), 0, ny - 2).astype(int)
    bu, dbu = ref_basis(fx - i)
    bv, dbv = ref_basis(fy - j)
    E = ref_extend(P)
    if not derivatives:
        flat, base = E.ravel(), j * (nx + 2) + i
        rows = [sum(flat[base + l * (nx + 2) + k] * bu[..., k] for k in range(4)) for l in range(4)]
        return sum(rows[l] * bv[..., l] for l in range(4))
    h = np.zeros(x.shape)
    hx = np.zeros(x.shape)
    hy = np.zeros(x.shape)
    for l in range(4):
        for k in range(4):
            c = E[j + l, i + k]
            h += c * bv[..., l] * bu[..., k]
            hx += c * bv[..., l] * dbu[..., k] / sx
            hy += c * dbv[..., l] * bu[..., k] / sy
    return h, hx, hy


def ref_normal(P, size, x, y):
    _, hx, hy = ref_height(P, size, x, y)
    n = np.stack((-hx, -hy, np.ones_like(hx)), -1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def ref_frame(normal, up=None):
    """(right, up, normal) of core.geometry.orthonormal_frame, rebuilt: right = up x n."""
    n = np.asarray(normal, np.float64) / np.linalg.norm(normal)
    u = np.array([0.0, 1.0, 0.0]) if up is None else np.asarray(up, np.float64)
    r = np.cross(u, n)
    r /= np.linalg.norm(r)
    return np.stack((r, np.cross(n, r), n))  # rows


def ref_first_root(P, size, o, d, samples=2000, iterations=100):
    """Along local rays o + t d (t >= 0, inside the rectangle): the first root of
    F = z - h(x, y) by sampling for the first sign change and bisection. The span is clipped
    to the rectangle and to the z range of the extended net (the spline lies in its convex
    hull). Returns (t, hit, ambiguous): ambiguous where, before the first sign change, |F|
    has a local minimum at a sample below L dt (dt the sampling step, L a bound on |dF/dt|
    from the net's differences): a dip between samples could touch zero there."""
    P = np.asarray(P, np.float64)
    w, hh = size
    ny, nx = P.shape
    E = ref_extend(P)
    G = np.hypot(np.abs(np.diff(E, axis=1)).max() * (nx - 1) / w, np.abs(np.diff(E, axis=0)).max() * (ny - 1) / hh)
    m = len(o)
    lo_box = np.array([-w / 2, -hh / 2, E.min()])
    hi_box = np.array([w / 2, hh / 2, E.max()])
    with np.errstate(divide="ignore", invalid="ignore"):
        a = (lo_box - o) / d
        b = (hi_box - o) / d
    inside = (o >= lo_box) & (o <= hi_box)
    lo = np.where(d == 0, np.where(inside, -np.inf, np.inf), np.minimum(a, b))
    hi = np.where(d == 0, np.where(inside, np.inf, -np.inf), np.maximum(a, b))
    t0 = np.maximum(lo.max(1), 0.0)
    t1 = hi.min(1)
    L = np.abs(d[:, 2]) + G * np.hypot(d[:, 0], d[:, 1])
    t = np.full(m, np.inf)
    hit = np.zeros(m, bool)
    ambiguous = np.zeros(m, bool)
    ok = t1 > t0
    s = np.linspace(0.0, 1.0, samples)

    def F(rows, tt):
        p = o[rows, None, :] + tt[..., None] * d[rows, None, :]
        return p[..., 2] - ref_height(P, size, p[..., 0], p[..., 1], derivatives=False)

    for start in range(0, m, 500):
        rows = np.arange(start, min(m, start + 500))
        rows = rows[ok[rows]]
        if not len(rows):
            continue
        span = t1[rows] - t0[rows]
        tt = t0[rows, None] + span[:, None] * s
        f = F(rows, tt)
        change = np.sign(f[:, 1:]) != np.sign(f[:, :1])
        first = np.where(change.any(1), change.argmax(1), samples - 1)
        g = np.abs(f)
        dip = (g[:, 1:-1] < g[:, :-2]) & (g[:, 1:-1] <= g[:, 2:]) & (g[:, 1:-1] < (L[rows] * span / (samples - 1))[:, None])
        before = np.arange(1, samples - 1)[None, :] < first[:, None]
        ambiguous[rows] = (dip & before).any(1)
        found = change.any(1)
        k = np.minimum(first, samples - 2)[:, None]
        a_t, b_t = np.take_along_axis(tt, k, 1)[:, 0], np.take_along_axis(tt, k + 1, 1)[:, 0]
        fa = np.take_along_axis(f, k, 1)[:, 0]
        for _ in range(iterations):
            mid = 0.5 * (a_t + b_t)
            fm = F(rows, mid[:, None])[:, 0]
            left = np.sign(fm) == np.sign(fa)
            a_t, fa = np.where(left, mid, a_t), np.where(left, fm, fa)
            b_t = np.where(left, b_t, mid)
        t[rows[found]] = 0.5 * (a_t + b_t)[found]
        hit[rows[found]] = True
    return t, hit, ambiguous


def rays_of(o, d, dtype=F64):
    return Rays(torch.tensor(np.asarray(o), dtype=dtype), torch.tensor(np.asarray(d), dtype=dtype))


def random_heights(ny, nx, amplitude, seed):
    return amplitude * np.random.default_rng(seed).standard_normal((ny, nx))


def random_directions(rng, m, polar_deg, axis):
    """Unit directions at `polar_deg` ([m] or a number) from `axis` (a unit 3-vector), random azimuth."""
    axis = np.asarray(axis, np.float64)
    frame = ref_frame(axis, np.array([1.0, 0.0, 0.0]) if abs(axis[1]) > 0.9 else None)
    a = np.radians(np.broadcast_to(polar_deg, (m,)))
    az = rng.uniform(0, 2 * np.pi, m)
    local = np.stack((np.sin(a) * np.cos(az), np.sin(a) * np.sin(az), np.cos(a)), 1)
    return local @ frame


# ------------------------------------------------------------------ the spline
def test_spline_against_the_basis_at_nodes_and_between():
    """h, h_x, h_y at every node, at random points (edge cells included) and on the
    rectangle's border against the NumPy basis over the extended net, to 1e-13."""
    P = random_heights(7, 9, 0.3, 1)
    size = (2.0, 1.2)
    surface = Heightfield(torch.tensor(P), size)
    rng = np.random.default_rng(2)
    nodes_x, nodes_y = np.meshgrid(np.linspace(-1.0, 1.0, 9), np.linspace(-0.6, 0.6, 7))
    x = np.concatenate((nodes_x.ravel(), rng.uniform(-1, 1, 2000), np.full(50, 1.0), np.full(50, -1.0)))
    y = np.concatenate((nodes_y.ravel(), rng.uniform(-0.6, 0.6, 2000), rng.uniform(-0.6, 0.6, 100)))
    h, hx, hy = (v.numpy() for v in surface.height(torch.tensor(x), torch.tensor(y)))
    rh, rhx, rhy = ref_height(P, size, x, y)
    assert np.abs(h - rh).max() <= 1e-13
    assert np.abs(hx - rhx).max() <= 1e-12 and np.abs(hy - rhy).max() <= 1e-12
    # The border nodes are met exactly ((P_-1 + 4 P_0 + P_1) / 6 = P_0 along the edge's normal).
    corners = surface.height(torch.tensor([-1.0, 1.0, 1.0, -1.0], dtype=F64), torch.tensor([-0.6, -0.6, 0.6, 0.6], dtype=F64))[0]
    assert np.abs(corners.numpy() - [P[0, 0], P[0, -1], P[-1, -1], P[-1, 0]]).max() <= 1e-14


def test_planar_grid_gives_exactly_its_plane():
    """Heights a + b x + c y at the nodes: the surface is that plane everywhere, edge cells
    included (cubic B-splines reproduce linear functions, the extension keeps them linear)."""
    size = (3.0, 2.0)
    xs, ys = np.linspace(-1.5, 1.5, 6), np.linspace(-1.0, 1.0, 5)
    X, Y = np.meshgrid(xs, ys)
    a, b, c = 0.3, -0.2, 0.45
    surface = Heightfield(torch.tensor(a + b * X + c * Y), size)
    rng = np.random.default_rng(3)
    x, y = rng.uniform(-1.5, 1.5, 5000), rng.uniform(-1.0, 1.0, 5000)
    h, hx, hy = (v.numpy() for v in surface.height(torch.tensor(x), torch.tensor(y)))
    assert np.abs(h - (a + b * x + c * y)).max() <= 1e-14
    assert np.abs(hx - b).max() <= 1e-13 and np.abs(hy - c).max() <= 1e-13
    d = np.tile([0.1, 0.05, -1.0], (100, 1)) / np.linalg.norm([0.1, 0.05, -1.0])
    hit = surface.intersect(rays_of(np.stack((x[:100], y[:100], a + b * x[:100] + c * y[:100]), 1) - 4.0 * d, d))
    n = np.array([-b, -c, 1.0]) / np.linalg.norm([-b, -c, 1.0])
    assert bool(hit.mask.all()) and np.abs(hit.normal.numpy() - n).max() <= 1e-14


def test_quadratic_grid_closed_form():
    """The uniform cubic B-spline of samples of x^2 is x^2 + s^2 / 3 (s the spacing: the
    basis's second moment), away from the edge cells (which use the extrapolated nodes)."""
    nx, ny = 11, 6
    size = (2.0, 1.0)
    sx, sy = size[0] / (nx - 1), size[1] / (ny - 1)
    X, Y = np.meshgrid(np.linspace(-1, 1, nx), np.linspace(-0.5, 0.5, ny))
    rng = np.random.default_rng(4)
    for P, exact in ((X ** 2, lambda x, y: x * x + sx * sx / 3), (Y ** 2, lambda x, y: y * y + sy * sy / 3),
                     (X ** 2 + 2 * X * Y, lambda x, y: x * x + sx * sx / 3 + 2 * x * y)):
        surface = Heightfield(torch.tensor(P), size)
        # interior cells: x in [x_1, x_{n-2}], y in [y_1, y_{n-2}]
        x = rng.uniform(-1 + sx, 1 - sx, 3000)
        y = rng.uniform(-0.5 + sy, 0.5 - sy, 3000)
        h = surface.height(torch.tensor(x), torch.tensor(y))[0].numpy()
        assert np.abs(h - exact(x, y)).max() <= 1e-14


def test_normals_are_continuous_across_knots_and_so_is_their_derivative():
    """The gradient of a C2 spline is C1: normals just left and right of every knot agree to
    about the offset, and so do the slopes' finite-difference derivatives (the curvature)."""
    P = random_heights(6, 8, 0.2, 5)
    size = (1.4, 1.0)
    surface = Heightfield(torch.tensor(P), size)
    knots = np.linspace(-0.7, 0.7, 8)[1:-1]
    y = np.random.default_rng(6).uniform(-0.5, 0.5, len(knots))
    delta = 1e-7

    def at(x):
        h, hx, hy = surface.height(torch.tensor(x), torch.tensor(y))
        n = np.stack((-hx.numpy(), -hy.numpy(), np.ones(len(x))), 1)
        return n / np.linalg.norm(n, axis=1, keepdims=True), hx.numpy()

    left, s0l = at(knots - delta)
    right, s0r = at(knots + delta)
    assert np.abs(left - right).max() <= 50 * delta
    assert np.abs(left - right).max() > 0  # the two sides are different cells, not one point
    # h_xx on each side by one-sided second-order differences (error ~ step^2 h_xxxx), which
    # sample only that side's cell: they agree (C2), while h_xxx jumps (the spline is C2 only).
    e = 1e-4
    _, s1l = at(knots - delta - e)
    _, s2l = at(knots - delta - 2 * e)
    _, s1r = at(knots + delta + e)
    _, s2r = at(knots + delta + 2 * e)
    curvature_left = (3 * s0l - 4 * s1l + s2l) / (2 * e)
    curvature_right = -(3 * s0r - 4 * s1r + s2r) / (2 * e)
    assert np.abs(curvature_left - curvature_right).max() <= 1e-5 * (1 + np.abs(curvature_left).max())
    third_left, third_right = (s0l - 2 * s1l + s2l) / e ** 2, (s0r - 2 * s1r + s2r) / e ** 2
    assert np.abs(third_left - third_right).max() > 1.0


# ------------------------------------------------------------------ intersection
SURFACE = dict(ny=10, nx=12, amplitude=0.08, size=(2.0, 1.6), center=(0.3, -0.2, 0.5),
               normal=(0.2, -0.1, 1.0))


def make_case(seed=7):
    P = random_heights(SURFACE["ny"], SURFACE["nx"], SURFACE["amplitude"], seed)
    surface = Heightfield(torch.tensor(P), SURFACE["size"], SURFACE["center"], SURFACE["normal"])
    frame = ref_frame(SURFACE["normal"])  # rows: local x, y, z in the world
    return P, surface, frame


@pytest.fixture(scope="module")
def bisection_case():
    """The rays of the 10,000-ray test and the NumPy reference's answers (computed once)."""
    P, surface, frame = make_case()
    w, hh = SURFACE["size"]
    rng = np.random.default_rng(8)
    m = 10000
    polar = np.concatenate((rng.uniform(0, 10, 4000), np.full(3000, 60.0), rng.uniform(80, 88, 2000), rng.uniform(0, 40, 1000)))
    below = np.arange(m) >= 9000
    target = np.stack((rng.uniform(-0.6 * w, 0.6 * w, m), rng.uniform(-0.6 * hh, 0.6 * hh, m)), 1)
    z = ref_height(P, SURFACE["size"], np.clip(target[:, 0], -w / 2, w / 2), np.clip(target[:, 1], -hh / 2, hh / 2))[0]
    d_local = random_directions(rng, m, polar, [0.0, 0.0, -1.0])
    d_local[below] *= -1.0
    o_local = np.column_stack((target, z)) - 3.0 * d_local
    return (P, frame, o_local, d_local, below) + ref_first_root(P, SURFACE["size"], o_local, d_local)


@pytest.mark.parametrize("search", ["curvature", "lipschitz"])
def test_hits_against_bisection_for_10000_rays(search, bisection_case, monkeypatch):
    """10,000 rays through points over 1.2 times the rectangle (some miss it), within 10
    degrees of the normal, at 60 degrees, grazing (80 to 88 degrees) and from below: t to
    1e-10 of the NumPy bisection, hit or miss as it says, normals to 1e-10 of the NumPy
    normal; the (few) rays the reference finds ambiguous (tangent to a sample) are left out.
    Both searches for the rays along which F is not monotone: `curved_march` (the default)
    and the shared sphere tracer `march.nearest_root`."""
    P, frame, o_local, d_local, below, t_ref, hit_ref, ambiguous = bisection_case
    _, surface, _ = make_case()
    monkeypatch.setattr(surface, "search", search)
    m = len(o_local)
    center = np.asarray(SURFACE["center"])
    # In the world: o = center + o_local @ frame.
    o = center + o_local @ frame
    d = d_local @ frame
    hit = surface.intersect(rays_of(o, d))
    t, mask = hit.t.numpy(), hit.mask.numpy()
    keep = ~ambiguous
    assert ambiguous.sum() <= 0.005 * m, ambiguous.sum()
    assert hit_ref.sum() > 0.7 * m and (~hit_ref).sum() > 0.05 * m
    assert np.array_equal(mask[keep], hit_ref[keep]), np.nonzero(mask[keep] != hit_ref[keep])
    both = keep & hit_ref
    assert np.abs(t[both] - t_ref[both]).max() <= 1e-10
    p_local = o_local[both] + t_ref[both, None] * d_local[both]
    n_ref = ref_normal(P, SURFACE["size"], p_local[:, 0], p_local[:, 1]) @ frame
    assert np.abs(hit.normal.numpy()[both] - n_ref).max() <= 1e-10
    # front: the ray meets the side the normal (+normal for the open sheet) points to (a
    # grazing ray from above may enter the rectangle under the surface and meet it from below).
    assert np.array_equal(hit.front.numpy()[both], (d_local[both] * (n_ref @ frame.T)).sum(1) < 0)
    assert hit.front.numpy()[both & ~below].mean() > 0.95 and not hit.front.numpy()[both & below].any()
    # every group is represented among the compared hits
    for group in (slice(0, 4000), slice(4000, 7000), slice(7000, 9000), slice(9000, m)):
        assert both[group].sum() > 0.3 * (group.stop - group.start)
    assert np.abs(surface.residual(hit.point[torch.tensor(both)]).numpy()).max() <= 1e-12


def test_float32_trace_agrees_with_float64():
    P, surface, frame = make_case(9)
    rng = np.random.default_rng(10)
    m = 2000
    d_local = random_directions(rng, m, rng.uniform(0, 60, m), [0.0, 0.0, -1.0])
    target = np.stack((rng.uniform(-0.9, 0.9, m), rng.uniform(-0.7, 0.7, m), np.zeros(m)), 1)
    o_local = target - 2.0 * d_local
    o, d = np.asarray(SURFACE["center"]) + o_local @ frame, d_local @ frame
    h64 = surface.intersect(rays_of(o, d, F64))
    h32 = surface.to(F32).intersect(rays_of(o, d, F32))
    assert h32.t.dtype == F32
    assert np.array_equal(h32.mask.numpy(), h64.mask.numpy())
    both = h64.mask.numpy()
    assert np.abs(h32.t.double().numpy()[both] - h64.t.numpy()[both]).max() <= 2e-5
    assert np.abs(h32.normal.double().numpy()[both] - h64.normal.numpy()[both]).max() <= 2e-5


def test_rays_outside_the_rectangle_miss():
    P, surface, frame = make_case(11)
    w, hh = SURFACE["size"]
    rng = np.random.default_rng(12)
    m = 500
    # beyond one of the four sides (by 1e-9 up to a rectangle's width), anywhere along it
    side = rng.integers(0, 4, m)
    beyond_x = np.where(side == 0, 1.0, -1.0) * rng.uniform(w / 2 + 1e-9, w, m)
    beyond_y = np.where(side == 2, 1.0, -1.0) * rng.uniform(hh / 2 + 1e-9, hh, m)
    x = np.where(side < 2, beyond_x, rng.uniform(-w, w, m))
    y = np.where(side < 2, rng.uniform(-hh, hh, m), beyond_y)
    o_local = np.stack((x, y, np.full(m, 2.0)), 1)
    d_local = np.tile([0.0, 0.0, -1.0], (m, 1))
    o, d = np.asarray(SURFACE["center"]) + o_local @ frame, d_local @ frame
    hit = surface.intersect(rays_of(o, d))
    assert not bool(hit.mask.any())
    assert bool(torch.isinf(hit.t).all()) and bool((hit.index == -1).all())


def test_clear_aperture():
    """A circular clear aperture: hits inside it agree with the open rectangle's, rays outside miss."""
    P = random_heights(8, 8, 0.05, 13)
    full = Heightfield(torch.tensor(P), (2.0, 2.0))
    clipped = Heightfield(torch.tensor(P), (2.0, 2.0), aperture=Circular(0.8))
    rng = np.random.default_rng(14)
    m = 2000
    o = np.stack((rng.uniform(-1, 1, m), rng.uniform(-1, 1, m), np.full(m, 1.0)), 1)
    d = random_directions(rng, m, rng.uniform(0, 30, m), [0.0, 0.0, -1.0])
    a, b = full.intersect(rays_of(o, d)), clipped.intersect(rays_of(o, d))
    p = a.point.numpy()
    inside = a.mask.numpy() & (p[:, 0] ** 2 + p[:, 1] ** 2 <= 0.8 ** 2)
    assert np.array_equal(b.mask.numpy(), inside)
    assert np.abs(b.t.numpy()[inside] - a.t.numpy()[inside]).max() == 0


# ------------------------------------------------------------------ gradients
def small_case(requires_grad=True):
    P = torch.tensor(random_heights(6, 6, 0.1, 15), requires_grad=requires_grad)
    return P


def test_gradcheck_t_points_and_normals():
    """gradcheck (float64) of t, hit points and normals with respect to the heights (6 x 6),
    ray origins and directions, in a tilted frame, with near-normal and 60-degree rays (one
    of which misses)."""
    P = small_case()
    rng = np.random.default_rng(16)
    m = 6
    d_local = random_directions(rng, m, np.array([0.0, 5.0, 20.0, 60.0, 60.0, 10.0]), [0.0, 0.0, -1.0])
    target = np.stack((rng.uniform(-0.4, 0.4, m), rng.uniform(-0.4, 0.4, m), np.zeros(m)), 1)
    target[-1] = [3.0, 3.0, 0.0]  # misses
    o = torch.tensor(target - 1.5 * d_local, requires_grad=True)
    d = torch.tensor(d_local, requires_grad=True)

    def run(P, o, d):
        surface = Heightfield(P, (1.0, 1.0), center=(0.1, 0.0, 0.0), normal=(0.1, 0.2, 1.0))
        frame = torch.tensor(ref_frame((0.1, 0.2, 1.0)))
        hit = surface.intersect(Rays(torch.tensor([0.1, 0.0, 0.0], dtype=F64) + o @ frame, d @ frame))
        keep = hit.mask.unsqueeze(-1)
        return torch.where(hit.mask, hit.t, 0.0), torch.where(keep, hit.point, 0.0), torch.where(keep, hit.normal, 0.0)

    with torch.no_grad():
        assert run(P, o, d)[0][:-1].gt(0).all() and run(P, o, d)[0][-1] == 0
    assert torch.autograd.gradcheck(run, (P, o, d), eps=1e-6, atol=1e-7, rtol=1e-5)


def test_gradcheck_slab_faces():
    """gradcheck of the slab's hits from inside (top, back and walls) with respect to the
    heights, origins and directions."""
    P = torch.tensor(random_heights(5, 6, 0.05, 32) + 0.1, requires_grad=True)
    o = torch.tensor([[0.1, 0.1, -0.1], [0.0, -0.2, -0.2], [0.3, 0.2, 0.0], [-0.1, 0.1, -0.3], [0.2, -0.1, 0.0]],
                     dtype=F64, requires_grad=True)
    d = torch.tensor([[0.1, 0.2, 1.0], [0.1, -0.1, -1.0], [1.0, 0.1, 0.05], [-1.0, 0.3, -0.1], [0.2, -1.0, 0.1]], dtype=F64)
    d = (d / d.norm(dim=1, keepdim=True)).detach().requires_grad_(True)

    def run(P, o, d):
        hit = Heightfield(P, (1.2, 1.0), thickness=0.5).intersect(Rays(o, d))
        return hit.t, hit.point, hit.normal

    with torch.no_grad():
        hit = Heightfield(P, (1.2, 1.0), thickness=0.5).intersect(Rays(o, d))
    assert hit.index.tolist() == [0, 1, 2, 3, 5] and bool(hit.mask.all())
    assert torch.autograd.gradcheck(run, (P, o, d), eps=1e-6, atol=1e-7, rtol=1e-5)


def test_gradients_are_nan_free_with_misses():
    """A batch where most rays miss (outside the rectangle, parallel to it, or pointing away):
    a loss over the hits backpropagates finite gradients to heights, origins, directions, and
    the missing rays get zero."""
    P = small_case()
    rng = np.random.default_rng(17)
    m = 200
    o = np.stack((rng.uniform(-1.5, 1.5, m), rng.uniform(-1.5, 1.5, m), rng.uniform(-0.5, 1.0, m)), 1)
    d = random_directions(rng, m, rng.uniform(0, 180, m), [0.0, 0.0, -1.0])
    d[:20] = [1.0, 0.0, 0.0]
    o = torch.tensor(o, requires_grad=True)
    d = torch.tensor(d, requires_grad=True)
    surface = Heightfield(P, (1.0, 1.0))
    hit = surface.intersect(Rays(o, d))
    assert 0 < int(hit.mask.sum()) < m
    loss = (torch.where(hit.mask.unsqueeze(-1), hit.point, 0.0) ** 2).sum() + torch.where(hit.mask, hit.normal[:, 0], 0.0).sum()
    loss.backward()
    for g in (P.grad, o.grad, d.grad):
        assert bool(torch.isfinite(g).all())
    assert bool((o.grad[~hit.mask] == 0).all()) and bool((d.grad[~hit.mask] == 0).all())
    assert float(P.grad.abs().max()) > 0


def test_heights_gradient_is_the_same_by_cell_sums_and_by_ray_scatter():
    """The backward pass sums the rays' gradients per cell first where there are at least
    twice as many rays as cells, and scatters each ray's onto its 16 nodes otherwise: 400
    rays on a 6 x 6 grid (25 cells) in one call against the same rays 8 at a time give the
    same gradient to 1e-12 (relative to its largest entry); both are checked against
    finite differences elsewhere (test_gradcheck_t_points_and_normals: few rays;
    tests/test_caustic.py's image gradients: many)."""
    P = small_case()
    rng = np.random.default_rng(19)
    m = 400
    o = np.stack((rng.uniform(-0.45, 0.45, m), rng.uniform(-0.45, 0.45, m), np.full(m, 1.0)), 1)
    d = random_directions(rng, m, rng.uniform(0, 30, m), [0.0, 0.0, -1.0])
    o, d = torch.tensor(o), torch.tensor(d)

    def grad(batch):
        heights = P.detach().clone().requires_grad_(True)
        surface = Heightfield(heights, (1.0, 1.0))
        for start in range(0, m, batch):
            hit = surface.intersect(Rays(o[start:start + batch], d[start:start + batch]))
            keep = hit.mask.unsqueeze(-1)
            (torch.where(hit.mask, hit.t, 0.0).sum() + torch.where(keep, hit.normal, 0.0)[:, :2].sum()).backward()
        return heights.grad

    together, apart = grad(m), grad(8)
    assert float(together.abs().max()) > 0
    assert float((together - apart).abs().max()) <= 1e-12 * float(together.abs().max())


def test_height_gradcheck():
    P = small_case()
    x = torch.tensor([-0.5, -0.21, 0.0, 0.33, 0.5], dtype=F64, requires_grad=True)
    y = torch.tensor([0.5, 0.1, -0.44, 0.2, -0.5], dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda P, x, y: Heightfield(P, (1.0, 1.0)).height(x, y), (P, x, y))


# ------------------------------------------------------------------ the slab
SLAB = dict(size=(2.0, 1.5), thickness=0.4)


def make_slab(seed=18, amplitude=0.06, thickness=SLAB["thickness"], **options):
    P = random_heights(7, 8, amplitude, seed) + 0.1
    return P, Heightfield(torch.tensor(P), SLAB["size"], thickness=thickness, **options)


def snell_ok(d_in, d_out, n, n1, n2):
    """n1 (d_in x n) = n2 (d_out x n), and the ray goes on through the surface."""
    return (np.abs(n1 * np.cross(d_in, n) - n2 * np.cross(d_out, n)).max(-1) <= 1e-12) & (
        np.sign((d_in * n).sum(-1)) == np.sign((d_out * n).sum(-1)))


def test_slab_refracts_through_top_and_back():
    """Rays from above enter through the top (index 0) and leave through the back (index 1,
    normal -z): traced by core.scene.trace with Element('slab', surface, 'refract', 1.5),
    each of the two kinks obeys Snell's law with the spline's and the back's normals, and
    the entry points lie on the surface."""
    P, slab = make_slab()
    rng = np.random.default_rng(19)
    m = 200
    target = np.stack((rng.uniform(-0.7, 0.7, m), rng.uniform(-0.5, 0.5, m), np.zeros(m)), 1)
    d = random_directions(rng, m, rng.uniform(0, 25, m), [0.0, 0.0, -1.0])
    o = target - 2.0 * d
    result = trace(Scene([], [Element("slab", slab, "refract", 1.5)]), rays=rays_of(o, d), dtype=F64, keep_paths=m)
    start, end, ids = result.paths.start.numpy(), result.paths.end.numpy(), result.paths.ray.numpy()
    for i in range(m):
        s, e = start[ids == i], end[ids == i]
        assert len(s) == 3  # in, through, out
        entry, exit_ = e[0], e[1]
        assert abs(entry[2] - ref_height(P, SLAB["size"], entry[0], entry[1])[0]) <= 1e-12
        assert abs(exit_[2] + SLAB["thickness"]) <= 1e-12
        d0, d1, d2 = (v / np.linalg.norm(v) for v in (e[0] - s[0], e[1] - s[1], e[2] - s[2]))
        n_top = ref_normal(P, SLAB["size"], entry[0], entry[1])
        assert snell_ok(d0, d1, n_top, 1.0, 1.5)
        assert snell_ok(d1, d2, np.array([0.0, 0.0, -1.0]), 1.5, 1.0)
    # the faces, read from the surface itself
    hit = slab.intersect(rays_of(o, d))
    assert bool((hit.index == 0).all()) and bool(hit.front.all())
    inner, _, _, _ = refract_unit(torch.tensor(d), hit.normal, 1.0, 1.5)
    back = slab.intersect(Rays(hit.point, inner), leaving=hit.index)
    assert bool((back.index == 1).all()) and not bool(back.front.any())
    assert np.abs(back.normal.numpy() - [0.0, 0.0, -1.0]).max() == 0
    assert float(back.t.min()) > 0.3


def test_slab_walls():
    """Rays coming in sideways below the top's edge enter through a wall (normal +-x or +-y,
    index 2..5) and, going straight on inside, leave through the opposite wall; a ray above
    the edge curve misses the wall."""
    P, slab = make_slab(20)
    w, hh = SLAB["size"]
    rng = np.random.default_rng(21)
    m = 100
    y = rng.uniform(-0.7, 0.7, m)
    z = rng.uniform(-0.39, 0.0, m)
    cases = [((3.0, 0, 1), [-1.0, 0.0, 0.0], 2, 3, [1.0, 0.0, 0.0]), ((-3.0, 0, 1), [1.0, 0.0, 0.0], 3, 2, [-1.0, 0.0, 0.0])]
    for (x0, _, _), d, first, second, n in cases:
        o = np.stack((np.full(m, x0), y, z), 1)
        hit = slab.intersect(rays_of(o, np.tile(d, (m, 1))))
        assert bool((hit.index == first).all()) and bool(hit.front.all())
        assert np.abs(hit.normal.numpy() - n).max() == 0
        assert np.abs(hit.point.numpy()[:, 0] - np.sign(x0) * w / 2).max() <= 1e-15
        out = slab.intersect(Rays(hit.point, torch.tensor(np.tile(d, (m, 1)))), leaving=hit.index)
        assert bool((out.index == second).all()) and not bool(out.front.any())
    for y0, d, face, n in ((2.0, [0.0, -1.0, 0.0], 4, [0.0, 1.0, 0.0]), (-2.0, [0.0, 1.0, 0.0], 5, [0.0, -1.0, 0.0])):
        o = np.stack((rng.uniform(-0.9, 0.9, m), np.full(m, y0), z), 1)
        hit = slab.intersect(rays_of(o, np.tile(d, (m, 1))))
        assert bool((hit.index == face).all()) and np.abs(hit.normal.numpy() - n).max() == 0
    # Just above the edge curve at x = w / 2 a sideways ray passes over the wall (and meets the top or nothing).
    yy = np.linspace(-0.7, 0.7, 9)
    edge = ref_height(P, SLAB["size"], np.full(9, w / 2), yy)[0]
    o = np.stack((np.full(9, 3.0), yy, edge + 1e-6), 1)
    hit = slab.intersect(rays_of(o, np.tile([-1.0, 0.0, 0.0], (9, 1))))
    assert not bool((hit.index == 2).any())


def test_closed_solid_consistency():
    """From random points inside the slab in random directions every ray leaves through
    exactly one face first: a hit, from the inside (front False), on the face it names, with
    no crossing of the top before it (checked on 400 samples of the segment). And from
    outside, following each ray face to face (leaving each), the crossings alternate
    in/out and end outside: an even count."""
    P, slab = make_slab(22, amplitude=0.09)
    w, hh = SLAB["size"]
    T = SLAB["thickness"]
    rng = np.random.default_rng(23)
    m = 3000
    x, y = rng.uniform(-w / 2, w / 2, m), rng.uniform(-hh / 2, hh / 2, m)
    top = ref_height(P, SLAB["size"], x, y)[0]
    z = -T + (top + T) * rng.uniform(0.01, 0.99, m)
    o = np.stack((x, y, z), 1)
    d = random_directions(rng, m, rng.uniform(0, 180, m), [0.0, 0.0, 1.0])
    hit = slab.intersect(rays_of(o, d))
    assert bool(hit.mask.all()) and not bool(hit.front.any())
    assert bool((hit.index >= 0).all()) and bool((hit.index <= 5).all())
    p, index = hit.point.numpy(), hit.index.numpy()
    on = np.stack((np.abs(p[:, 2] - ref_height(P, SLAB["size"], p[:, 0], p[:, 1])[0]), np.abs(p[:, 2] + T),
                   np.abs(p[:, 0] - w / 2), np.abs(p[:, 0] + w / 2), np.abs(p[:, 1] - hh / 2), np.abs(p[:, 1] + hh / 2)), 1)
    assert on[np.arange(m), index].max() <= 1e-12
    s = np.linspace(0.0, 1.0, 400)[1:-1]
    seg = o[:, None] + (hit.t.numpy()[:, None, None] * s[:, None]) * d[:, None]
    inside_top = seg[..., 2] - ref_height(P, SLAB["size"], np.clip(seg[..., 0], -w / 2, w / 2),
                                          np.clip(seg[..., 1], -hh / 2, hh / 2))[0]
    assert inside_top.max() <= 1e-12
    # from outside: face to face
    o2 = np.stack((rng.uniform(-2, 2, m), rng.uniform(-2, 2, m), rng.uniform(-2, 2, m)), 1)
    far = np.abs(o2).max(1, keepdims=True) > 1.2  # outside the slab's box; the others start above it
    o2 = np.where(far, o2, np.array([0.0, 0.0, 3.0]))
    target = np.stack((rng.uniform(-1.1, 1.1, m), rng.uniform(-0.9, 0.9, m), rng.uniform(-0.5, 0.3, m)), 1)
    d2 = target - o2
    d2 /= np.linalg.norm(d2, axis=1, keepdims=True)
    rays = rays_of(o2, d2)
    leaving = torch.full((m,), -1, dtype=torch.long)
    count = np.zeros(m, int)
    alive = torch.ones(m, dtype=torch.bool)
    for bounce in range(12):
        hit = slab.intersect(rays, leaving=leaving)
        hit_mask = hit.mask & alive
        # entering on even crossings, leaving on odd ones
        expected_front = torch.tensor(count % 2 == 0)
        assert bool((hit.front[hit_mask] == expected_front[hit_mask]).all())
        count += hit_mask.numpy()
        alive = hit_mask
        if not bool(alive.any()):
            break
        rays = Rays(torch.where(alive.unsqueeze(-1), hit.point, rays.origin), rays.direction)
        leaving = torch.where(alive, hit.index, torch.full_like(leaving, -1))
    assert not bool(alive.any())
    assert np.all(count % 2 == 0) and count.max() >= 2 and (count > 0).mean() > 0.5


def test_slab_checks_its_arguments():
    P = random_heights(5, 5, 0.1, 24)
    with pytest.raises(ValueError, match="thickness"):
        Heightfield(torch.tensor(P) - 1.0, (1.0, 1.0), thickness=0.5)
    with pytest.raises(ValueError, match="aperture"):
        Heightfield(torch.tensor(P), (1.0, 1.0), thickness=0.5, aperture=Circular(0.4))
    with pytest.raises(ValueError, match=r"heights: expected a \[ny, nx\]"):
        Heightfield(torch.zeros(3, 5), (1.0, 1.0))
    with pytest.raises(ValueError, match=r"heights: expected a \[ny, nx\]"):
        Heightfield(torch.zeros(5), (1.0, 1.0))
    with pytest.raises(ValueError, match="heights: expected finite"):
        Heightfield(torch.full((4, 4), float("nan")), (1.0, 1.0))
    with pytest.raises(ValueError, match=r"size\[1\]"):
        Heightfield(torch.zeros(4, 4), (1.0, -1.0))
    with pytest.raises(ValueError, match="size"):
        Heightfield(torch.zeros(4, 4), (1.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="normal"):
        Heightfield(torch.zeros(4, 4), 1.0, normal=(0.0, 0.0, 0.0))


# ------------------------------------------------------------------ leaving rays
@pytest.mark.parametrize("dtype", [F64, F32], ids=["float64", "float32"])
def test_rays_leaving_the_surface_do_not_meet_it_again(dtype):
    """Rays reflected off the open sheet (starting on it, leaving = 0) do not meet it again
    at t ~ 0; rays refracted into the slab at the top go on to the back or a wall."""
    P = random_heights(9, 9, 0.04, 25)
    sheet = Heightfield(torch.tensor(P, dtype=dtype), (2.0, 2.0), center=(0.1, 0.2, 0.3), normal=(0.0, 0.3, 1.0))
    rng = np.random.default_rng(26)
    m = 3000
    frame = ref_frame((0.0, 0.3, 1.0))
    d_local = random_directions(rng, m, rng.uniform(0, 85, m), [0.0, 0.0, -1.0])
    target = np.stack((rng.uniform(-0.9, 0.9, m), rng.uniform(-0.9, 0.9, m), np.zeros(m)), 1)
    target[:, 2] = ref_height(P, (2.0, 2.0), target[:, 0], target[:, 1])[0]
    o = np.array([0.1, 0.2, 0.3]) + (target - 2.0 * d_local) @ frame
    rays = rays_of(o, d_local @ frame, dtype)
    hit = sheet.intersect(rays)
    assert bool(hit.mask.all())
    n = hit.normal
    reflected = rays.direction - 2.0 * (rays.direction * n).sum(-1, keepdim=True) * n
    # A ray leaving the sheet may meet it again (a grazing one, at a bump further on), but
    # never at its start: any second hit is a genuine crossing, with the whole segment before
    # it on the side the ray left to (F sampled in float64).
    for direction in (reflected, rays.direction):
        again = sheet.intersect(Rays(hit.point, direction), leaving=hit.index)
        rows = again.mask.numpy()
        if not rows.any():
            continue
        assert float(again.t[again.mask].min()) > (1e-9 if dtype == F64 else 1e-4)
        if dtype == F32:  # within a degree of tangency float32's rounding decides the side
            rows &= (direction * hit.normal).sum(-1).abs().numpy() > math.sin(math.radians(1.0))
        start = (hit.point.double().numpy()[rows] - [0.1, 0.2, 0.3]) @ frame.T
        way = direction.double().numpy()[rows] @ frame.T
        fractions = np.linspace(0.02, 0.98, 49)
        seg = start[:, None] + (again.t.double().numpy()[rows, None, None] * fractions[:, None]) * way[:, None]
        f = seg[..., 2] - ref_height(P, (2.0, 2.0), seg[..., 0], seg[..., 1])[0]
        assert (np.abs(np.sign(f).sum(1)) == len(fractions)).all()
    # the slab: into the glass at the top, the next hit is another face
    Ps, slab = make_slab(27)
    slab = slab.to(dtype)
    d = random_directions(rng, m, rng.uniform(0, 70, m), [0.0, 0.0, -1.0])
    o = np.stack((rng.uniform(-0.9, 0.9, m), rng.uniform(-0.7, 0.7, m), np.full(m, 0.1)), 1) - 1.0 * d
    rays = rays_of(o, d, dtype)
    hit = slab.intersect(rays)
    inner, _, _, _ = refract_unit(rays.direction, hit.normal, 1.0, 1.5)
    next_hit = slab.intersect(Rays(torch.where(hit.mask.unsqueeze(-1), hit.point, rays.origin), inner), leaving=hit.index)
    rows = hit.mask & (hit.index == 0)
    assert bool(next_hit.mask[rows].all()) and bool((next_hit.index[rows] != 0).all())
    assert float(next_hit.t[rows].min()) > 1e-3


# ------------------------------------------------------------------ drawing
def test_tessellation_lies_on_the_surface_within_draw_error():
    """Top vertices on the spline (z = h to 1e-12, normals the spline's), the measured error
    within draw_error (and checked here at random points of random triangles), and the
    slab a closed, consistently outward mesh whose volume is the spline's integral (Gauss
    quadrature) plus the thickness times the area, to draw_error times the area."""
    T = 1.5
    P, slab = make_slab(28, amplitude=0.15, thickness=T)
    w, hh = SLAB["size"]
    sheet = Heightfield(torch.tensor(P), SLAB["size"], draw_error=5e-4)
    tess = sheet.tessellate()
    v, f, n = tess.vertices.numpy(), tess.faces.numpy(), tess.normals.numpy()
    assert tess.error is not None and 0 < tess.error <= 5e-4
    assert np.abs(v[:, 2] - ref_height(P, SLAB["size"], v[:, 0], v[:, 1])[0]).max() <= 1e-12
    assert np.abs(n - ref_normal(P, SLAB["size"], v[:, 0], v[:, 1])).max() <= 1e-12
    tri = v[f]
    assert (np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])[:, 2] > 0).all()  # facing +normal
    rng = np.random.default_rng(29)
    pick = rng.integers(0, len(f), 20000)
    bary = rng.dirichlet([1.0, 1.0, 1.0], 20000)
    q = (tri[pick] * bary[..., None]).sum(1)
    assert np.abs(q[:, 2] - ref_height(P, SLAB["size"], q[:, 0], q[:, 1])[0]).max() <= 1.5 * tess.error
    # a coarser bound, a coarser mesh
    coarse = Heightfield(torch.tensor(P), SLAB["size"], draw_error=5e-3).tessellate()
    assert coarse.vertices.shape[0] < v.shape[0] and coarse.error <= 5e-3

    closed = slab.tessellate()
    assert closed.error <= slab.draw_error
    v, f = closed.vertices.numpy(), closed.faces.numpy()
    # weld the duplicated crease vertices, then every directed edge has its reverse exactly once
    _, weld = np.unique(np.round(v, 12), axis=0, return_inverse=True)
    weld = weld.reshape(-1)
    fw = weld[f]
    edges = np.concatenate((fw[:, [0, 1]], fw[:, [1, 2]], fw[:, [2, 0]]))
    forward = {tuple(e) for e in edges}
    assert len(forward) == len(edges)
    assert all((b, a) in forward for a, b in edges)
    tri = v[f]
    volume = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0
    g, gw = np.polynomial.legendre.leggauss(4)
    ny, nx = P.shape
    xs, ys = np.linspace(-w / 2, w / 2, nx), np.linspace(-hh / 2, hh / 2, ny)
    cx = ((xs[:-1, None] + xs[1:, None]) / 2 + (xs[1] - xs[0]) / 2 * g).ravel()
    cy = ((ys[:-1, None] + ys[1:, None]) / 2 + (ys[1] - ys[0]) / 2 * g).ravel()
    wx = np.tile(gw * (xs[1] - xs[0]) / 2, nx - 1)
    wy = np.tile(gw * (ys[1] - ys[0]) / 2, ny - 1)
    X, Y = np.meshgrid(cx, cy)
    integral = (ref_height(P, SLAB["size"], X, Y)[0] * wy[:, None] * wx[None, :]).sum()
    assert abs(volume - (integral + T * w * hh)) <= slab.draw_error * w * hh
    # every face's vertex normals agree with its own (flat faces: exactly)
    nn = closed.normals.numpy()
    geometric = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    geometric /= np.linalg.norm(geometric, axis=1, keepdims=True)
    assert ((nn[f] * geometric[:, None]).sum(-1) > 0.99).all()
    flat = np.abs(v[f][..., 2] + T).min(1) <= 1e-15  # back and wall faces touch the back plane
    assert np.abs(np.abs(nn[f][flat]).max(-1) - 1).max() == 0


def test_tessellation_in_a_tilted_frame():
    P = random_heights(6, 6, 0.1, 30)
    center, normal = np.array([1.0, 2.0, -0.5]), np.array([0.3, -0.4, 1.0])
    surface = Heightfield(torch.tensor(P), (1.0, 1.5), center=tuple(center), normal=tuple(normal))
    tess = surface.tessellate(detail=40)
    frame = ref_frame(normal)
    local = (tess.vertices.numpy() - center) @ frame.T
    assert np.abs(local[:, 2] - ref_height(P, (1.0, 1.5), local[:, 0], local[:, 1])[0]).max() <= 1e-12
    lo, hi = surface.bounds()
    assert (tess.vertices.numpy() >= lo.numpy() - 1e-12).all() and (tess.vertices.numpy() <= hi.numpy() + 1e-12).all()


def test_to_and_optimiser_updates():
    """`to` casts (gradients reach the original heights); an in-place update of the heights
    (as an optimiser makes) is seen by the next trace (the cached tables are rebuilt)."""
    P = torch.tensor(random_heights(5, 5, 0.1, 31), requires_grad=True)
    surface = Heightfield(P, (1.0, 1.0))
    o = torch.tensor([[0.1, 0.1, 1.0], [-0.2, 0.3, 1.0]], dtype=F64)
    d = torch.tensor([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0]], dtype=F64)
    f32 = surface.to(F32)
    hit = f32.intersect(Rays(o.float(), d.float()))
    hit.t.sum().backward()
    assert P.grad is not None and float(P.grad.abs().sum()) > 0
    before = surface.intersect(Rays(o, d)).t.detach().clone()
    with torch.no_grad():
        surface.intersect(Rays(o, d))  # fills the caches
        P += 0.05
    after = surface.intersect(Rays(o, d)).t.detach()
    assert np.abs((before - after).numpy() - 0.05).max() <= 1e-12
