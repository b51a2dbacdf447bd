"""Parametric surfaces (core.surfaces.parametric): a sphere written as S(u, v) against the
closed-form `Sphere` (t, points, normals, gradients), a saddle and a cylinder and a cone
of revolution against the roots of their quadratics along each ray (NumPy, float64),
Zernike heights and Noll's index table against the published formulas (Noll 1976,
J. Opt. Soc. Am. 66, 207, Table 1), and the drawn tessellation against the sphere.
"""
import math
import time

import numpy as np
import pytest
import torch

from core.ray import Rays
from core.surfaces import Mesh, Sphere
from core.surfaces.parametric import Parametric, noll_index, revolution, zernike, zernike_term
from reference import to64

F64 = torch.float64
CENTER, RADIUS = np.array([0.3, -0.2, 0.1]), 1.3


def sphere_function(u, v, center, radius):
    """u the polar angle from +z (open, [0, pi]), v the azimuth (periodic)."""
    s = torch.sin(u)
    return center + radius * torch.stack((s * torch.cos(v), s * torch.sin(v), torch.cos(u)), -1)


def parametric_sphere(center, radius):
    return Parametric(sphere_function, u=(0.0, math.pi), v=(0.0, 2 * math.pi),
                      parameters=dict(center=center, radius=radius), periodic=(False, True))


def unit_rows(rng, n):
    x = rng.normal(size=(n, 3))
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def sphere_rays(m, seed):
    """Rays for the sphere: aimed from outside at impact parameters up to 1.2 R (hits and
    misses), near-tangent ones (impact R (1 +- 10^-k), k in 1.5..8), rays aimed at the
    poles and close to them, rays from inside, and rays from anywhere in a box."""
    rng = np.random.default_rng(seed)
    k = m // 6
    origins, directions = [], []

    def aimed(impact, n):
        d = unit_rows(rng, n)
        side = np.cross(d, unit_rows(rng, n))
        side /= np.linalg.norm(side, axis=1, keepdims=True)
        origins.append(CENTER + impact[:, None] * side - rng.uniform(2, 5, n)[:, None] * RADIUS * d)
        directions.append(d)

    aimed(RADIUS * 1.2 * np.sqrt(rng.uniform(0, 1, 2 * k)), 2 * k)
    aimed(RADIUS * (1 + rng.choice([-1.0, 1.0], k) * 10 ** rng.uniform(-8, -1.5, k)), k)
    # At the poles and within 10^-12..10^-3 of them, from all sides.
    pole = np.where(rng.uniform(size=k) < 0.5, 1.0, -1.0)
    offset = np.where(rng.uniform(size=k) < 0.1, 0.0, 10 ** rng.uniform(-12, -3, k))
    phi = rng.uniform(0, 2 * np.pi, k)
    target = CENTER + RADIUS * np.stack((np.sin(offset) * np.cos(phi), np.sin(offset) * np.sin(phi),
                                         pole * np.cos(offset)), 1)
    d = unit_rows(rng, k)
    d = np.where((d[:, 2] * pole)[:, None] > 0, -d, d)  # arriving from outside
    origins.append(target - 3.0 * d)
    directions.append(d)
    r = RADIUS * rng.uniform(0, 1, k) ** (1 / 3)
    origins.append(CENTER + r[:, None] * unit_rows(rng, k))
    directions.append(unit_rows(rng, k))
    n = m - 5 * k
    origins.append(rng.uniform(-4, 4, (n, 3)))
    directions.append(unit_rows(rng, n))
    return np.concatenate(origins), np.concatenate(directions)


@pytest.fixture(scope="module")
def sphere():
    """The parametric sphere with plain (float64) parameters, its search grid built once."""
    return parametric_sphere(torch.tensor(CENTER, dtype=F64), torch.tensor(RADIUS, dtype=F64))


def impact_deviation(o, d):
    """|h / R - 1| for each ray, h the distance of the sphere's centre from its line."""
    f = o - CENTER
    b = (f * d).sum(1)
    return np.abs(np.sqrt(np.maximum((f * f).sum(1) - b * b, 0.0)) / RADIUS - 1.0)


# ----------------------------------------------------------------------------- the sphere
def test_sphere_matches_the_closed_form():
    """100,000 rays (hits, misses, near-tangent and polar ones, starts inside): the parametric
    sphere gives the closed-form sphere's hit mask, t, points and normals to 1e-12 and its
    gradients with respect to ray origins, directions, the centre and the radius.

    Excluded: rays within 1e-6 of exact tangency (|h/R - 1| < 1e-6). There t is a nearly
    double root: its condition number grows like 1/cos (cos = |d . n| ~ sqrt(2 |h/R - 1|)), so
    both solvers carry errors of eps/cos in t, and whether a ray within rounding of
    tangency hits at all is decided by rounding, differently by each.

    Gradients: dt/do and dt/dd grow like 1/cos and their rounding errors like eps/cos^3 in
    either solver (the reference's too), so they are compared to 1e-12 (relative to
    1 + |g|) where cos >= 0.1 and to 1e-12 (0.1/cos)^2 (1 + |g|) below that, the poles
    (where S_u x S_v = 0) included."""
    o, d = sphere_rays(100_000, seed=3)
    keep = impact_deviation(o, d) >= 1e-6
    o, d = o[keep], d[keep]
    center = torch.tensor(CENTER, dtype=F64, requires_grad=True)
    radius = torch.tensor(RADIUS, dtype=F64, requires_grad=True)
    surface = parametric_sphere(center, radius)
    origin = torch.tensor(o, requires_grad=True)
    direction = torch.tensor(d, requires_grad=True)
    rays = Rays(origin, direction)
    start = time.perf_counter()
    hit = surface.intersect(rays)
    elapsed = time.perf_counter() - start
    ref = Sphere(center, radius).intersect(rays)
    assert torch.equal(hit.mask, ref.mask)
    m = hit.mask
    assert int(m.sum()) > 50_000 and int((~m).sum()) > 5_000
    errors = {name: float((getattr(hit, name) - getattr(ref, name)).detach()[m].abs().max()) for name in ("t", "point", "normal")}
    stats = surface.last_statistics
    print(f"\nparametric sphere, {len(o)} rays ({int(m.sum())} hits) in {elapsed:.2f} s: worst t {errors['t']:.2g}, "
          f"point {errors['point']:.2g}, normal {errors['normal']:.2g}; Newton {stats['mean_steps']:.2f} steps on average, "
          f"at most {surface.last_iterations}; grid {stats['cells']}^2")
    assert max(errors.values()) <= 1e-12
    assert torch.equal(hit.front[m], ref.front[m])
    assert surface.last_unconverged == 0

    g = torch.Generator().manual_seed(0)
    w_t, w_p, w_n = (torch.randn(len(o), *shape, generator=g, dtype=F64) for shape in ((), (3,), (3,)))
    cos = (ref.normal * direction).sum(1).abs().detach()

    # The poles, where (u, v) are singular: the differentiable step is taken in the plane
    # about them (see Parametric._refine).
    q = ((ref.point - center) / radius).detach()
    pole = m & (q[:, :2].norm(dim=1) < 1e-6)
    assert int(pole.sum()) > 1000

    def loss(h, rows):
        w = rows.to(F64)
        return ((w * w_t * torch.where(rows, h.t, torch.zeros_like(h.t))).sum() + (w[:, None] * w_p * h.point).sum()
                + (w[:, None] * w_n * h.normal).sum())

    for rows, label in ((m, "all hits"), (m & (cos >= 0.1), "cos >= 0.1"), (pole, "within 1e-6 of a pole")):
        ours = torch.autograd.grad(loss(hit, rows), (origin, direction, center, radius), retain_graph=True)
        theirs = torch.autograd.grad(loss(ref, rows), (origin, direction, center, radius), retain_graph=True)
        for a in ours:
            assert bool(torch.isfinite(a).all())
        allowed = 1e-12 * (0.1 / cos.clamp(max=0.1)) ** 2
        for a, b in zip(ours[:2], theirs[:2]):
            err = (a - b).abs().amax(1)
            assert bool((err <= allowed * (1 + b.abs().amax(1))).all())
        # The shared parameters: sums over the rays, allowed the sum of the rays' allowances
        # (a sphere's centre moves t as the ray's origin does, the opposite way).
        size = (1 + theirs[0].abs().amax(1) + theirs[1].abs().amax(1))[rows]
        budget = float((allowed[rows] * size).sum())
        for a, b in zip(ours[2:], theirs[2:]):
            assert float((a - b).abs().max()) <= budget
            assert float((a - b).abs().max()) <= 1e-12 * float(b.abs().max()) or label != "cos >= 0.1"
        print(f"gradients ({label}): worst d/do {float((ours[0] - theirs[0]).abs().max()):.2g}, "
              f"d/dd {float((ours[1] - theirs[1]).abs().max()):.2g}, d/dcenter {float((ours[2] - theirs[2]).abs().max()):.2g}, "
              f"d/dradius {float((ours[3] - theirs[3]).abs().max()):.2g}")


def test_sphere_float32_and_timing(sphere):
    """The same sphere traced in float32 (Newton in the rays' dtype): the well-conditioned hits
    (cos >= 0.1) within float32 rounding of the closed form; the time for 100,000 rays in
    each dtype printed."""
    o, d = sphere_rays(100_000, seed=4)
    keep = impact_deviation(o, d) >= 1e-3  # float32 resolves tangency to about 1e-5
    o, d = o[keep], d[keep]
    times = {}
    for dtype in (torch.float64, torch.float32):
        s = sphere.to(dtype)
        rays = Rays(torch.tensor(o, dtype=dtype), torch.tensor(d, dtype=dtype))
        s.intersect(Rays(rays.origin[:10], rays.direction[:10]))  # the search grid is built once per parameter values
        start = time.perf_counter()
        hit = s.intersect(rays)
        times[dtype] = time.perf_counter() - start
        ref = Sphere(torch.tensor(CENTER, dtype=F64), torch.tensor(RADIUS, dtype=F64)).intersect(Rays(torch.tensor(o), torch.tensor(d)))
        cos = (ref.normal * torch.tensor(d)).sum(1).abs()
        well = ref.mask & (cos >= 0.1)
        assert torch.equal(hit.mask[well], ref.mask[well])
        err = float((hit.t.double() - ref.t)[well].abs().max())
        # A few units in the last place of the coordinates (up to ~8) in float32.
        assert err <= (8 * 2.0 ** -23 * 8 if dtype == torch.float32 else 1e-12)
    print(f"\n100,000 rays: float64 {times[torch.float64]:.2f} s, float32 {times[torch.float32]:.2f} s")


def test_silhouette_ray_missed_by_the_tessellation(sphere):
    """A ray grazing the sphere just inside its outline, outside the outline of the 32 x 32
    tessellation: the plain mesh misses it, the parametric sphere hits it at the root of
    the quadratic (float64)."""
    surface = sphere
    drawn = surface.tessellate(32)
    mesh = Mesh(drawn.vertices, drawn.faces)
    rng = np.random.default_rng(5)
    n = 64
    d = unit_rows(rng, n)
    side = np.cross(d, unit_rows(rng, n))
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    h = RADIUS * (1 - 1e-4)  # the 32 x 32 grid's outline lies up to ~5e-3 R inside the sphere's
    o = CENTER + h * side - 4.0 * d
    rays = Rays(torch.tensor(o), torch.tensor(d))
    plain = mesh.intersect(rays)
    hit = surface.intersect(rays)
    missed = ~plain.mask
    assert int(missed.sum()) >= 10  # the tessellation misses most of them
    f = o - CENTER
    b = (f * d).sum(1)
    c = (f * f).sum(1) - RADIUS ** 2
    disc = b * b - c
    q = -(b + np.sign(b) * np.sqrt(disc))
    t_ref = np.minimum(q, c / q)
    assert bool(hit.mask.all())
    assert np.abs(to64(hit.t) - t_ref).max() <= 1e-11


# ----------------------------------------------------------------------------- the saddle
def saddle(a):
    return Parametric(lambda u, v, a: torch.stack((u, v, a * (u * u - v * v)), -1), u=(-1.0, 1.0), v=(-1.0, 1.0),
                      parameters=dict(a=a))


def saddle_reference(o, d, a):
    """The first root in front of each ray of z = a (x^2 - y^2) with |x|, |y| <= 1, from the
    quadratic along the ray (stable roots), and whether there is one."""
    A = a * (d[:, 0] ** 2 - d[:, 1] ** 2)
    B = 2 * a * (o[:, 0] * d[:, 0] - o[:, 1] * d[:, 1]) - d[:, 2]
    C = a * (o[:, 0] ** 2 - o[:, 1] ** 2) - o[:, 2]
    disc = B * B - 4 * A * C
    real = disc >= 0
    root = np.sqrt(np.where(real, disc, 0.0))
    q = -0.5 * (B + np.where(B >= 0, root, -root))
    with np.errstate(divide="ignore", invalid="ignore"):
        r1 = np.where(np.abs(A) > 1e-300, q / A, np.nan)
        r2 = np.where(q != 0, C / q, np.nan)
    roots = np.sort(np.stack((r1, r2), 1), 1)
    t = np.full(len(o), np.inf)
    for k in (1, 0):
        tk = roots[:, k]
        p = o + tk[:, None] * d
        ok = real & np.isfinite(tk) & (tk > 1e-9) & (np.abs(p[:, 0]) <= 1) & (np.abs(p[:, 1]) <= 1)
        t = np.where(ok, tk, t)
    return t, np.isfinite(t)


def test_saddle_against_its_quadratic():
    """z = a (u^2 - v^2) on [-1, 1]^2: 20,000 rays from above and below, many aimed beyond the
    domain; t against the quadratic's first root in the domain (float64), misses where
    both roots fall outside. Rays whose root lies within 1e-9 of the domain's edge are
    left out (inside or outside is rounding there)."""
    a = 0.7
    rng = np.random.default_rng(6)
    m = 20_000
    target = np.stack((rng.uniform(-1.4, 1.4, m), rng.uniform(-1.4, 1.4, m), np.zeros(m)), 1)
    target[:, 2] = a * (target[:, 0] ** 2 - target[:, 1] ** 2)
    d = unit_rows(rng, m)
    o = target - rng.uniform(1, 4, m)[:, None] * d
    t_ref, hit_ref = saddle_reference(o, d, a)
    p_ref = o + np.where(hit_ref, t_ref, 0)[:, None] * d
    edge = hit_ref & (np.abs(np.abs(p_ref[:, :2]) - 1).min(1) < 1e-9)
    surface = saddle(torch.tensor(a, dtype=F64))
    hit = surface.intersect(Rays(torch.tensor(o), torch.tensor(d)))
    mask = hit.mask.numpy()
    assert (mask == hit_ref)[~edge].all()
    assert int(hit_ref.sum()) > 5000 and int((~hit_ref).sum()) > 2000
    both = mask & hit_ref & ~edge
    err = np.abs(to64(hit.t)[both] - t_ref[both])
    cos = np.abs((to64(hit.normal) * d).sum(1))[both]
    print(f"\nsaddle: worst t error {err.max():.2g} over {both.sum()} hits (Newton at most {surface.last_iterations} steps)")
    assert (err <= 1e-12 * np.maximum(1.0, 0.1 / cos)).all()
    # The normal: (-2 a x, 2 a y, 1) normalised (S_u x S_v).
    p = to64(hit.point)[both]
    n = np.stack((-2 * a * p[:, 0], 2 * a * p[:, 1], np.ones(len(p))), 1)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    assert np.abs(to64(hit.normal)[both] - n).max() <= 1e-12


def test_gradcheck_and_misses_without_nan():
    """torch.autograd.gradcheck of t with respect to the saddle's a and the ray origins (float64,
    a few rays, two of which miss); NaN-free gradients of t, points and normals over a batch
    where most rays miss."""
    o = torch.tensor([[0.2, 0.3, 2.0], [-0.5, 0.1, 1.5], [0.6, -0.7, -2.0], [3.0, 3.0, 1.0], [0.1, 0.1, 1.0]], dtype=F64)
    d = torch.tensor([[0.1, -0.05, -1.0], [0.3, 0.2, -1.0], [-0.1, 0.2, 1.0], [0.0, 0.0, -1.0], [0.0, 0.0, 1.0]], dtype=F64)
    d = d / d.norm(dim=1, keepdim=True)
    mask = saddle(torch.tensor(0.7, dtype=F64)).intersect(Rays(o, d)).mask
    assert mask.tolist() == [True, True, True, False, False]

    def t_of(a, origin):
        hit = saddle(a).intersect(Rays(origin, d))
        return torch.where(hit.mask, hit.t, torch.zeros_like(hit.t)), torch.where(hit.mask.unsqueeze(-1), hit.normal, torch.zeros_like(hit.normal))

    a = torch.tensor(0.7, dtype=F64, requires_grad=True)
    origin = o.clone().requires_grad_()
    assert torch.autograd.gradcheck(t_of, (a, origin), eps=1e-6, atol=1e-7, rtol=1e-6)
    # Most rays miss: every gradient stays finite.
    rng = np.random.default_rng(7)
    m = 2000
    oo = torch.tensor(rng.uniform(-3, 3, (m, 3)), requires_grad=True)
    dd = torch.tensor(unit_rows(rng, m), requires_grad=True)
    a = torch.tensor(0.7, dtype=F64, requires_grad=True)
    hit = saddle(a).intersect(Rays(oo, dd))
    assert 0 < int(hit.mask.sum()) < m // 2
    loss = torch.where(hit.mask, hit.t, torch.zeros_like(hit.t)).sum() + hit.normal.sum()
    loss.backward()
    for g in (a.grad, oo.grad, dd.grad):
        assert bool(torch.isfinite(g).all())
    # A miss's t and normal depend on nothing: its rays get no gradient at all.
    assert float(oo.grad[~hit.mask].abs().max()) == 0.0 and float(dd.grad[~hit.mask].abs().max()) == 0.0
    assert float(oo.grad[hit.mask].abs().max()) > 0


def torus_first_root(o, d, R, r):
    """The first root in front of a ray of the torus quartic (|p|^2 + R^2 - r^2)^2 = 4 R^2 (x^2 + y^2)
    (numpy.roots of its coefficients, then Newton on the quartic written in p = o + t d,
    which the expanded coefficients' rounding does not limit); inf for none."""
    half = np.array([1.0, 2 * o @ d, o @ o + R * R - r * r])
    planar = np.array([d[0] ** 2 + d[1] ** 2, 2 * (o[0] * d[0] + o[1] * d[1]), o[0] ** 2 + o[1] ** 2])
    poly = np.polysub(np.polymul(half, half), 4 * R * R * np.concatenate(([0.0, 0.0], planar)))
    roots = np.roots(poly)
    roots = np.sort(roots[np.abs(roots.imag) < 1e-6].real)
    roots = roots[roots > 1e-9]
    if not len(roots):
        return np.inf
    t = roots[0]
    for _ in range(4):
        p = o + t * d
        k = p @ p + R * R - r * r
        f = k * k - 4 * R * R * (p[0] ** 2 + p[1] ** 2)
        df = 4 * k * (p @ d) - 8 * R * R * (p[0] * d[0] + p[1] * d[1])
        t -= f / df
    return t


def test_torus_both_parameters_periodic():
    """A torus (u and v both periodic: no edge, no pole, a closed shell of two sheets) against
    the first root of its quartic along 4,000 rays."""
    R, r = 1.0, 0.3
    surface = Parametric(lambda u, v, R, r: torch.stack(((R + r * torch.cos(v)) * torch.cos(u),
                                                          (R + r * torch.cos(v)) * torch.sin(u), r * torch.sin(v)), -1),
                         u=(0.0, 2 * math.pi), v=(0.0, 2 * math.pi), parameters=dict(R=R, r=r), periodic=(True, True))
    rng = np.random.default_rng(14)
    m = 4000
    target = rng.uniform(-1.4, 1.4, (m, 3)) * np.array([1.0, 1.0, 0.3])
    d = unit_rows(rng, m)
    o = target - 3 * d
    hit = surface.intersect(Rays(torch.tensor(o), torch.tensor(d)))
    t_ref = np.array([torus_first_root(o[i], d[i], R, r) for i in range(m)])
    hit_ref = np.isfinite(t_ref)
    cos = np.abs((to64(hit.normal) * d).sum(1))
    sure = ~hit_ref | (cos > 1e-3)  # (a ray within rounding of grazing may go either way)
    assert (hit.mask.numpy() == hit_ref)[sure].all()
    both = hit.mask.numpy() & hit_ref
    assert both.sum() > 1500
    err = np.abs(to64(hit.t)[both] - t_ref[both])
    assert (err <= 1e-12 * np.maximum(1.0, 0.1 / cos[both])).all()


# ----------------------------------------------------------------------------- revolution and Zernike
def cylinder_reference(o, d, r, z0, z1):
    A = d[:, 0] ** 2 + d[:, 1] ** 2
    B = 2 * (o[:, 0] * d[:, 0] + o[:, 1] * d[:, 1])
    C = o[:, 0] ** 2 + o[:, 1] ** 2 - r * r
    return quadratic_first(o, d, A, B, C, lambda p: (p[:, 2] >= z0) & (p[:, 2] <= z1))


def cone_reference(o, d, k, z0, z1):
    """x^2 + y^2 = k^2 z^2 with z0 <= z <= z1."""
    A = d[:, 0] ** 2 + d[:, 1] ** 2 - k * k * d[:, 2] ** 2
    B = 2 * (o[:, 0] * d[:, 0] + o[:, 1] * d[:, 1] - k * k * o[:, 2] * d[:, 2])
    C = o[:, 0] ** 2 + o[:, 1] ** 2 - k * k * o[:, 2] ** 2
    return quadratic_first(o, d, A, B, C, lambda p: (p[:, 2] >= z0) & (p[:, 2] <= z1))


def quadratic_first(o, d, A, B, C, inside):
    disc = B * B - 4 * A * C
    real = disc >= 0
    root = np.sqrt(np.where(real, disc, 0.0))
    q = -0.5 * (B + np.where(B >= 0, root, -root))
    with np.errstate(divide="ignore", invalid="ignore"):
        roots = np.sort(np.stack((q / A, C / q), 1), 1)
    t = np.full(len(o), np.inf)
    for k in (1, 0):
        tk = roots[:, k]
        ok = real & np.isfinite(tk) & (tk > 1e-9)
        ok &= inside(o + np.where(ok, tk, 0)[:, None] * d)
        t = np.where(ok, tk, t)
    return t, np.isfinite(t)


@pytest.mark.parametrize("shape", ["cylinder", "cone"])
def test_revolution_against_its_quadric(shape):
    """revolution(): a cylinder (radius 0.8, heights 0..2) and a cone (radius 0.5 u, height u,
    u in 0.2..1.5) against the first root of their quadrics within the height range."""
    rng = np.random.default_rng(8)
    m = 10_000
    if shape == "cylinder":
        surface = revolution(lambda u: torch.full_like(u, 0.8), lambda u: u, u=(0.0, 2.0))
        z0, z1 = 0.0, 2.0
        reference = lambda o, d: cylinder_reference(o, d, 0.8, z0, z1)
    else:
        surface = revolution(lambda u, k: k * u, lambda u, k: u, u=(0.2, 1.5), parameters=dict(k=0.5))
        z0, z1 = 0.2, 1.5
        reference = lambda o, d: cone_reference(o, d, 0.5, z0, z1)
    target = np.stack((rng.uniform(-1.2, 1.2, m), rng.uniform(-1.2, 1.2, m), rng.uniform(z0 - 0.3, z1 + 0.3, m)), 1)
    d = unit_rows(rng, m)
    o = target - 4.0 * d
    t_ref, hit_ref = reference(o, d)
    p_ref = o + np.where(hit_ref, t_ref, 0)[:, None] * d
    edge = hit_ref & (np.minimum(np.abs(p_ref[:, 2] - z0), np.abs(p_ref[:, 2] - z1)) < 1e-9)
    hit = surface.intersect(Rays(torch.tensor(o), torch.tensor(d)))
    mask = hit.mask.numpy()
    assert (mask == hit_ref)[~edge].all()
    both = mask & hit_ref & ~edge
    assert both.sum() > 1000
    cos = np.abs((to64(hit.normal) * d).sum(1))[both]
    err = np.abs(to64(hit.t)[both] - t_ref[both])
    print(f"\n{shape}: worst t error {err.max():.2g} over {both.sum()} hits")
    assert (err <= 1e-12 * np.maximum(1.0, 0.1 / cos)).all()
    # Normals: S_u x S_v = r (r' axis - h' e_r): inward for the cylinder (h' = 1, r' = 0).
    p = to64(hit.point)[both]
    radial = np.concatenate((p[:, :2], np.zeros((len(p), 1))), 1)
    radial /= np.linalg.norm(radial, axis=1, keepdims=True)
    if shape == "cylinder":
        expected = -radial
    else:  # r = k u, h = u: r (k axis - e_r)
        expected = np.array([0, 0, 0.5]) - radial
        expected /= np.linalg.norm(expected, axis=1, keepdims=True)
    assert np.abs(to64(hit.normal)[both] - expected).max() <= 1e-12


NOLL_TABLE = [(0, 0), (1, 1), (1, -1), (2, 0), (2, -2), (2, 2), (3, -1), (3, 1), (3, -3), (3, 3), (4, 0)]


def test_noll_indices_and_zernike_terms():
    """Noll's Table 1 (1976): j = 1..11 -> (n, m), odd j the sine terms (m < 0); the terms
    Z_1..Z_11 against the published polynomials."""
    assert [noll_index(j) for j in range(1, 12)] == NOLL_TABLE
    rng = np.random.default_rng(9)
    rho, th = rng.uniform(0, 1, 500), rng.uniform(0, 2 * np.pi, 500)
    s2, s3, s5, s6, s8 = (math.sqrt(x) for x in (2, 3, 5, 6, 8))
    published = [np.ones_like(rho), 2 * rho * np.cos(th), 2 * rho * np.sin(th), s3 * (2 * rho ** 2 - 1),
                 s6 * rho ** 2 * np.sin(2 * th), s6 * rho ** 2 * np.cos(2 * th), s8 * (3 * rho ** 3 - 2 * rho) * np.sin(th),
                 s8 * (3 * rho ** 3 - 2 * rho) * np.cos(th), s8 * rho ** 3 * np.sin(3 * th), s8 * rho ** 3 * np.cos(3 * th),
                 s5 * (6 * rho ** 4 - 6 * rho ** 2 + 1)]
    for j, expected in enumerate(published, start=1):
        got = zernike_term(j, torch.tensor(rho), torch.tensor(th)).numpy()
        assert np.abs(got - expected).max() <= 1e-13, j
    # Orthonormality of a higher term by quadrature (unit rms over the unit disk): Z_22 = sqrt(7) R_6^0.
    r = torch.linspace(0, 1, 20001, dtype=F64)
    z22 = zernike_term(22, r, torch.zeros_like(r))
    rms = torch.trapezoid(z22 ** 2 * 2 * r, r)
    assert noll_index(22) == (6, 0) and abs(float(rms) - 1) < 1e-6
    with pytest.raises(ValueError, match="j: expected a Noll index"):
        noll_index(0)


def test_zernike_defocus_heights_and_hits():
    """A disk of radius 2 with defocus c_4 = 0.1: points at height 0.1 sqrt(3) (2 rho^2 - 1), and
    rays along -z hit it at that height (float64)."""
    surface = zernike([0.0, 0.0, 0.0, 0.1], 2.0, center=(0.5, 0.0, 1.0))
    rng = np.random.default_rng(10)
    u, v = rng.uniform(0, 2, 400), rng.uniform(0, 2 * np.pi, 400)
    p = to64(surface.evaluate(torch.tensor(u), torch.tensor(v)))
    height = 0.1 * math.sqrt(3) * (2 * (u / 2) ** 2 - 1)
    assert np.abs(p[:, 2] - 1.0 - height).max() <= 1e-14
    assert np.abs(p[:, 0] - 0.5 - u * np.cos(v)).max() <= 1e-14
    r, phi = 2 * np.sqrt(rng.uniform(0, 1, 2000)), rng.uniform(0, 2 * np.pi, 2000)
    x, y = 0.5 + r * np.cos(phi), r * np.sin(phi)
    o = np.stack((x, y, np.full_like(x, 3.0)), 1)
    d = np.tile([0.0, 0.0, -1.0], (len(x), 1))
    hit = surface.intersect(Rays(torch.tensor(o), torch.tensor(d)))
    assert bool(hit.mask.all())
    expected = 3.0 - (1.0 + 0.1 * math.sqrt(3) * (2 * (r / 2) ** 2 - 1))
    assert np.abs(to64(hit.t) - expected).max() <= 1e-12
    # The normal (to +z): (-dz/dx, -dz/dy, 1) normalised, z = 0.1 sqrt(3) (r^2 / 2 - 1): dz/dr = 0.1 sqrt(3) r.
    g = 0.1 * math.sqrt(3) * r
    n = np.stack((-g * np.cos(phi), -g * np.sin(phi), np.ones_like(r)), 1) / np.sqrt(1 + g * g)[:, None]
    assert np.abs(to64(hit.normal) - n).max() <= 1e-12
    outside = surface.intersect(Rays(torch.tensor([[2.6, 0.0, 3.0]], dtype=F64), torch.tensor([[0.0, 0.0, -1.0]], dtype=F64)))
    assert not bool(outside.mask.any())


def test_zernike_normal_derivatives_at_the_centre():
    """The disk's centre is a pole of (rho, theta): the derivatives of the hit normal with
    respect to the ray's origin there and near it (1e-14..1e-4 off the centre) against the
    same polynomial written in Cartesian x, y (torch autograd, no singularity), to 1e-10."""
    R = 1.5
    c = [0.0, 0.02, 0.03, 0.1, 0.01, -0.03, 0.02]
    surface = zernike(c, R)
    s3, s6, s8 = math.sqrt(3), math.sqrt(6), math.sqrt(8)

    def normal_xy(xy):  # Z_1..Z_7 of Noll's table in x, y
        X, Y = xy[..., 0] / R, xy[..., 1] / R
        r2 = X * X + Y * Y
        z = (c[1] * 2 * X + c[2] * 2 * Y + c[3] * s3 * (2 * r2 - 1) + c[4] * s6 * 2 * X * Y
             + c[5] * s6 * (X * X - Y * Y) + c[6] * s8 * (3 * r2 - 2) * Y)
        gx, gy = torch.autograd.grad(z, xy, create_graph=True)[0]
        n = torch.stack((-gx, -gy, torch.ones_like(gx)))
        return n / n.norm()

    for r in (0.0, 1e-14, 1e-11, 1e-8, 1e-6, 1e-4):
        xy = torch.tensor([r * math.cos(0.7), r * math.sin(0.7)], dtype=F64, requires_grad=True)
        expected = torch.autograd.functional.jacobian(normal_xy, xy)
        o = torch.tensor([[r * math.cos(0.7), r * math.sin(0.7), 3.0]], dtype=F64, requires_grad=True)
        hit = surface.intersect(Rays(o, torch.tensor([[0.0, 0.0, -1.0]], dtype=F64)))
        got = torch.stack([torch.autograd.grad(hit.normal[0, k], o, retain_graph=True)[0][0, :2] for k in range(3)])
        assert float((got - expected).abs().max()) <= 1e-10, r


# ----------------------------------------------------------------------------- drawing, leaving, the rest
def test_tessellate_sphere():
    """Drawn vertices on the sphere (< 1e-9), normals the exact ones (the poles' from the
    limit), and the chord error measured independently (the distance from the sphere of 28
    points per drawn triangle) within draw_error, for the default and a given draw_error."""
    surface = parametric_sphere(torch.tensor(CENTER, dtype=F64), torch.tensor(RADIUS, dtype=F64))
    for draw_error in (None, 5e-4):
        if draw_error is not None:
            surface.draw_error = draw_error
        drawn = surface.tessellate()
        v, f, n = drawn.vertices.numpy(), drawn.faces.numpy(), drawn.normals.numpy()
        r = np.linalg.norm(v - CENTER, axis=1)
        assert np.abs(r - RADIUS).max() < 1e-9
        assert np.abs(n - (v - CENTER) / r[:, None]).max() < 1e-9
        # Faces wound by the right-hand rule towards the normals (outward).
        tri = v[f]
        fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        assert ((fn * (tri.mean(1) - CENTER)).sum(1) > 0).all()
        lo, hi = surface.bounds()
        limit = draw_error if draw_error is not None else 1e-3 * float((hi - lo).norm())
        # 28 barycentric points per triangle (a 6 x 6 lattice): the flat triangle's distance from the sphere.
        lattice = np.array([(i, j, 6 - i - j) for i in range(7) for j in range(7 - i)], float) / 6
        pts = np.einsum("kc,fcx->fkx", lattice, tri)
        chord = np.abs(np.linalg.norm(pts - CENTER, axis=-1) - RADIUS).max()
        print(f"\ndraw_error {limit:.3g}: {len(f)} triangles, chord error {chord:.3g}")
        assert chord <= limit
        # The pole is one vertex each (welded), with the normal along the axis.
        poles = np.abs(np.abs(n[:, 2]) - 1) < 1e-15
        assert poles.sum() == 2


def test_leaving_ray_does_not_hit_its_start(sphere):
    """Rays starting on the sphere (hits of a first trace) and going inward: no hit at t ~ 0,
    the far side at t = -2 (o - c) . d (closed form); going outward: no hit at all. The same
    without `leaving` (the start is within rounding of the surface)."""
    surface = sphere
    rng = np.random.default_rng(11)
    m = 4000
    o, d = sphere_rays(6 * m, seed=12)
    first = surface.intersect(Rays(torch.tensor(o), torch.tensor(d)))
    start = first.point[first.mask][:m]
    normal = first.normal[first.mask][:m]
    # New directions into the sphere (against the outward normal), some nearly tangent.
    k = start.shape[0]
    new = torch.tensor(unit_rows(rng, k))
    new = torch.where(((new * normal).sum(1) > 0).unsqueeze(-1), -new, new)
    new[: k // 10] = torch.nn.functional.normalize(new[: k // 10] - 0.999 * (new[: k // 10] * normal[: k // 10]).sum(1, keepdim=True) * normal[: k // 10], dim=1)
    new = torch.where(((new * normal).sum(1) > 0).unsqueeze(-1), -new, new)
    far = (-2 * ((start - torch.tensor(CENTER, dtype=F64)) * new).sum(1)).numpy()
    for leaving in (torch.zeros(k, dtype=torch.long), None):
        hit = surface.intersect(Rays(start, new), leaving=leaving)
        assert bool(hit.mask.all())
        # A start on the sphere is off it by its rounding (eps |start|): t moves by that over cos.
        cos = (new * normal).sum(1).abs().numpy()
        assert (np.abs(to64(hit.t) - far) <= 1e-12 + 16 * 2.0 ** -52 * 2.0 / cos).all()
        out = surface.intersect(Rays(start, -new), leaving=leaving)
        assert not bool(out.mask.any())


def test_parameters_change_rebuilds_the_search_and_residual():
    """An optimisation step (in place) changes the radius: the next trace sees the new sphere.
    residual(): hit points are on the surface (1e-12), points off it by their distance."""
    radius = torch.tensor(RADIUS, dtype=F64, requires_grad=True)
    surface = parametric_sphere(torch.tensor(CENTER, dtype=F64), radius)
    rays = Rays(torch.tensor([[0.3, -0.2, 5.0]], dtype=F64), torch.tensor([[0.0, 0.0, -1.0]], dtype=F64))
    assert abs(float(surface.intersect(rays).t.detach()) - (4.9 - RADIUS)) < 1e-12
    with torch.no_grad():
        radius += 0.2
    assert abs(float(surface.intersect(rays).t.detach()) - (4.9 - RADIUS - 0.2)) < 1e-12
    rng = np.random.default_rng(13)
    dirs = unit_rows(rng, 300)
    on = torch.tensor(CENTER + (RADIUS + 0.2) * dirs)
    assert float(surface.residual(on).max()) < 1e-12
    off = torch.tensor(CENTER + (RADIUS + 0.2 + 0.01) * dirs)
    assert np.abs(to64(surface.residual(off)) - 0.01).max() < 1e-12
    lo, hi = surface.bounds()
    assert (lo.numpy() <= CENTER - RADIUS - 0.2).all() and (hi.numpy() >= CENTER + RADIUS + 0.2).all()


def test_pickles_without_its_search_structures():
    """A surface pickles (its search shell is rebuilt, never shipped) and traces the same after."""
    import pickle

    surface = zernike([0.0, 0.02, 0.0, 0.1, 0.0, -0.03], 1.5)
    rays = Rays(torch.tensor([[0.3, -0.4, 2.0], [1.0, 0.2, 2.0]], dtype=F64), torch.tensor([[0.0, 0.0, -1.0]] * 2, dtype=F64))
    before = surface.intersect(rays)
    again = pickle.loads(pickle.dumps(surface))
    assert again._cache == {}
    after = again.intersect(rays)
    assert torch.equal(before.t, after.t) and torch.equal(before.normal, after.normal)


def test_bad_input_names_the_argument():
    with pytest.raises(TypeError, match="function: expected a callable"):
        Parametric(3.0)
    with pytest.raises(ValueError, match="function: expected a \\[2, 3\\] tensor"):
        Parametric(lambda u, v: torch.stack((u, v), -1))
    with pytest.raises(ValueError, match="u: expected finite bounds"):
        Parametric(lambda u, v: torch.stack((u, v, u), -1), u=(1.0, 0.0))
    with pytest.raises(TypeError, match="parameters\\['a'\\]: expected a number or a tensor"):
        Parametric(lambda u, v, a: torch.stack((u, v, u), -1), parameters=dict(a="x"))
    with pytest.raises(TypeError, match="rays: expected core.Rays"):
        saddle(0.5).intersect(torch.zeros(3, 2, 3))
    rays = Rays(torch.zeros(2, 3, dtype=F64), torch.tensor([[0.0, 0.0, 1.0]] * 2, dtype=F64))
    with pytest.raises(ValueError, match="leaving: expected a \\[2\\] tensor of integers, got shape \\[3\\]"):
        saddle(0.5).intersect(rays, leaving=torch.zeros(3, dtype=torch.long))
    with pytest.raises(TypeError, match="periodic: expected a pair of booleans"):
        Parametric(lambda u, v: torch.stack((u, v, u), -1), periodic=True)
    with pytest.raises(ValueError, match="coefficients: expected at least one"):
        zernike([], 1.0)
