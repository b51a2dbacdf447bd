"""Sag surfaces (core.surfaces.sag.Sag): spheres, conics and even aspheres against the sag
formula and the conic's implicit equation evaluated here in float64, against a NumPy
bisection of z(t) - sag(r(t)) along each ray (tests/lens_reference.py), and against
closed-form geometry (a paraboloid's focus, chords of a sphere, a plane's single crossing).
"""
import math

import numpy as np
import pytest
import torch

import lens_reference as ref
from core.elements import Element, Lens
from core.ray import Rays
from core.scene import Scene, trace
from core.surfaces import Circular, Plane
from core.surfaces.sag import Sag
from reference import EPS, to64, unit

F64, F32 = torch.float64, torch.float32


def rays(o, d, dtype):
    return Rays(torch.tensor(np.asarray(o), dtype=dtype), torch.tensor(np.asarray(d), dtype=dtype))


def on_surface(r, phi, radius, conic=0.0, aspheric=()):
    r = np.asarray(r, np.float64)
    return np.stack((r * np.cos(phi), r * np.sin(phi), ref.sag(r * r, radius, conic, aspheric)), 1)


def aimed(targets, max_angle_deg, seed, back=20.0):
    """Rays that pass through the target points at random angles up to max_angle to +z,
    starting `back` before them."""
    rng = np.random.default_rng(seed)
    m = len(targets)
    a, az = np.radians(rng.uniform(0.0, max_angle_deg, m)), rng.uniform(0.0, 2 * np.pi, m)
    d = np.stack((np.sin(a) * np.cos(az), np.sin(a) * np.sin(az), np.cos(a)), 1)
    return targets - back * d, d


def sag_residual(p, radius, conic=0.0, aspheric=()):
    return np.abs(p[:, 2] - ref.sag(p[:, 0] ** 2 + p[:, 1] ** 2, radius, conic, aspheric))


# ----------------------------------------------------------------------------- aspheres
ASPHERE = dict(radius=20.0, conic=-1.5, aspheric=[1e-4, -2e-7, 1e-10], semi=10.0)
STRONG = dict(radius=-15.0, conic=0.8, aspheric=[1e-3, -4e-6, 3e-9], semi=5.0)


@pytest.mark.parametrize("case", [ASPHERE, STRONG], ids=["asphere", "strong-asphere"])
def test_asphere_hits_lie_on_the_sag(case):
    """Rays through random points of the aperture (up to 30 degrees, and near the rim where
    the aspheric terms dominate): the hit points satisfy z = sag(r) to 1e-12 in float64 and
    agree with the NumPy bisection; float32 errors printed beside them."""
    R, k, A, semi = case["radius"], case["conic"], case["aspheric"], case["semi"]
    rng = np.random.default_rng(11)
    m = 600
    r = np.concatenate((semi * np.sqrt(rng.uniform(0, 1, m)), semi * (1 - np.geomspace(1e-12, 1e-2, 200))))
    phi = rng.uniform(0, 2 * np.pi, len(r))
    o, d = aimed(on_surface(r, phi, R, k, A), 30.0, seed=12)
    surface = ref.Surface(0.0, R, k, A, semi)
    t_ref, ok_ref = surface.intersect(o, d)
    assert ok_ref.all()
    expected = o + t_ref[:, None] * d
    sag = Sag(R, k, A, aperture=Circular(semi))
    worst = {}
    for dtype in (F64, F32):
        hit = sag.to(dtype).intersect(rays(o, d, dtype))
        # float32 rounds the rays whose hits lie within ~1e-6 of the rim either way
        sure = np.ones(len(r), bool) if dtype == F64 else r < semi * (1 - 1e-5)
        mask = hit.mask.numpy()
        assert mask[sure].all()
        p = to64(hit.point)[sure]
        worst[dtype] = (sag_residual(p, R, k, A).max(), np.abs(p - expected[sure]).max())
    print(f"\nsag residual / distance from the bisection: float64 {worst[F64][0]:.3g} / {worst[F64][1]:.3g}, "
          f"float32 {worst[F32][0]:.3g} / {worst[F32][1]:.3g}")
    assert worst[F64][0] <= 1e-12 and worst[F64][1] <= 1e-11
    assert worst[F32][0] <= 1e-4 and worst[F32][1] <= 1e-4


def test_asphere_normals_are_the_sag_gradient():
    R, k, A, semi = STRONG["radius"], STRONG["conic"], STRONG["aspheric"], STRONG["semi"]
    rng = np.random.default_rng(5)
    r, phi = semi * np.sqrt(rng.uniform(0, 1, 300)), rng.uniform(0, 2 * np.pi, 300)
    o, d = aimed(on_surface(r, phi, R, k, A), 20.0, seed=6)
    hit = Sag(R, k, A, aperture=Circular(semi)).to(F64).intersect(rays(o, d, F64))
    p = to64(hit.point)
    n_ref = ref.Surface(0.0, R, k, A, semi).normal(p)
    n = to64(hit.normal)
    assert np.abs(np.abs(np.einsum("ij,ij->i", n, n_ref)) - 1).max() <= 1e-13


@pytest.mark.parametrize("dtype", [F64, F32], ids=["float64", "float32"])
def test_ray_grazing_the_rim_hits_inside_and_misses_outside(dtype):
    """Rays crossing the asphere at r = semi (1 -+ 1e-9) (float32: 1e-5): inside the
    aperture they hit, at the sag; just outside they miss."""
    R, k, A, semi = ASPHERE["radius"], ASPHERE["conic"], ASPHERE["aspheric"], ASPHERE["semi"]
    delta = 1e-9 if dtype == F64 else 1e-5
    phi = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    inside, outside = on_surface(np.full(16, semi * (1 - delta)), phi, R, k, A), on_surface(np.full(16, semi * (1 + delta)), phi, R, k, A)
    sag = Sag(R, k, A, aperture=Circular(semi)).to(dtype)
    for d_kind in ("parallel", "oblique"):
        if d_kind == "parallel":
            d = np.tile([0.0, 0.0, 1.0], (16, 1))
        else:  # tangent to the rim circle and 20 degrees to the axis
            tangent = np.stack((-np.sin(phi), np.cos(phi), np.zeros(16)), 1)
            d = np.cos(np.radians(20)) * np.array([0, 0, 1.0]) + np.sin(np.radians(20)) * tangent
        hit_in = sag.intersect(rays(inside - 5 * d, d, dtype))
        hit_out = sag.intersect(rays(outside - 5 * d, d, dtype))
        assert bool(hit_in.mask.all()), d_kind
        assert not bool(hit_out.mask.any()), d_kind
        assert sag_residual(to64(hit_in.point), R, k, A).max() <= (1e-12 if dtype == F64 else 2e-5)


def test_rays_outside_the_aperture_miss():
    sag = Sag(ASPHERE["radius"], ASPHERE["conic"], ASPHERE["aspheric"], aperture=Circular(ASPHERE["semi"]))
    phi = np.linspace(0, 2 * np.pi, 50, endpoint=False)
    r = np.linspace(10.001, 13.0, 50)
    o = np.stack((r * np.cos(phi), r * np.sin(phi), np.full(50, -5.0)), 1)
    hit = sag.intersect(rays(o, np.tile([0.0, 0.0, 1.0], (50, 1)), F64))
    assert not bool(hit.mask.any())
    assert bool(torch.isinf(hit.t).all())


# ----------------------------------------------------------------------------- conics
@pytest.mark.parametrize("radius, conic, semi", [
    (-100.0, -1.0, 20.0),   # paraboloid
    (25.0, -2.5, 15.0),     # hyperboloid
    (-25.0, -4.0, 15.0),    # hyperboloid, the other way
    (25.0, -0.5, 15.0),     # prolate ellipsoid
    (30.0, 0.6, 20.0),      # oblate ellipsoid: rim at 30 / sqrt(1.6) = 23.7
    (-30.0, 1.5, 18.0),     # oblate ellipsoid: rim at 30 / sqrt(2.5) = 18.97
])
def test_conic_hits_lie_on_the_conic(radius, conic, semi):
    """Hit points satisfy c (x^2 + y^2 + (1 + k) z^2) = 2 z, lie on the sheet through the
    vertex (z = sag(r)), and agree with the NumPy bisection."""
    c = 1.0 / radius
    rng = np.random.default_rng(21)
    r = np.concatenate((semi * np.sqrt(rng.uniform(0, 1, 400)), [0.0, semi * (1 - 1e-12)]))
    phi = rng.uniform(0, 2 * np.pi, len(r))
    o, d = aimed(on_surface(r, phi, radius, conic), 25.0, seed=22, back=30.0)
    t_ref, ok = ref.Surface(0.0, radius, conic, (), semi).intersect(o, d)
    assert ok.all()
    hit = Sag(radius, conic, aperture=Circular(semi)).to(F64).intersect(rays(o, d, F64))
    assert bool(hit.mask.all())
    p = to64(hit.point)
    implicit = c * (p[:, 0] ** 2 + p[:, 1] ** 2 + (1 + conic) * p[:, 2] ** 2) - 2 * p[:, 2]
    assert np.abs(implicit).max() <= 1e-12
    assert sag_residual(p, radius, conic).max() <= 1e-12
    assert np.abs(p - (o + t_ref[:, None] * d)).max() <= 1e-11
    hit32 = Sag(radius, conic, aperture=Circular(semi)).to(F32).intersect(rays(o, d, F32))
    sure = r < semi * (1 - 1e-5)  # float32 rounds the hits next to the rim either way
    p32 = to64(hit32.point)[sure]
    err32 = np.abs(c * (p32[:, 0] ** 2 + p32[:, 1] ** 2 + (1 + conic) * p32[:, 2] ** 2) - 2 * p32[:, 2]).max()
    print(f"\nk = {conic}: implicit residual float64 {np.abs(implicit).max():.3g}, float32 {err32:.3g}")
    # float32: the start points 30 away carry 30 eps32 = 3.6e-6 of rounding, times |grad| <= 2
    assert bool(hit32.mask.numpy()[sure].all()) and err32 <= 64 * EPS[F32] * 30.0


def test_ellipsoid_far_sheet_is_not_the_surface():
    """A ray along the axis from inside a prolate ellipsoid's far side towards -z meets the
    vertex sheet (z = 0), never the far sheet at z = 2 / (c (1 + k))."""
    radius, conic = 25.0, -0.5
    far = 2 * radius / (1 + conic)  # 100
    o = np.array([[0.0, 0.0, 60.0], [1.0, 2.0, 60.0]])
    d = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0]])
    hit = Sag(radius, conic, aperture=Circular(15.0)).intersect(rays(o, d, F64))
    assert bool(hit.mask.all())
    np.testing.assert_allclose(to64(hit.point)[:, 2], ref.sag(o[:, 0] ** 2 + o[:, 1] ** 2, radius, conic), atol=1e-13)
    assert far == 100.0
    o2 = np.array([[0.0, 0.0, 150.0]])
    hit2 = Sag(radius, conic, aperture=Circular(15.0)).intersect(rays(o2, d[:1], F64))
    assert bool(hit2.mask.all()) and abs(float(hit2.point[0, 2])) <= 1e-13


@pytest.mark.parametrize("dtype", [F64, F32], ids=["float64", "float32"])
def test_paraboloid_mirror_focuses_a_parallel_beam_at_half_the_radius(dtype):
    """A concave paraboloid (R = -100, k = -1) mirror facing a beam along +z: every reflected
    ray passes through the focus (0, 0, R / 2) = (0, 0, -50): within 1e-9 in float64."""
    R = -100.0
    mirror = Element("mirror", Sag(R, -1.0, aperture=Circular(20.0)), "reflect")
    g = np.linspace(-19.5, 19.5, 27)
    X, Y = np.meshgrid(g, g)
    keep = X ** 2 + Y ** 2 <= 19.9 ** 2
    o = np.stack((X[keep], Y[keep], np.full(keep.sum(), -200.0)), 1)
    m = len(o)
    d = np.tile([0.0, 0.0, 1.0], (m, 1))
    result = trace(Scene([], [mirror]), rays=Rays(torch.tensor(o, dtype=dtype), torch.tensor(d, dtype=dtype)),
                   dtype=dtype, keep_paths=m)
    assert result.stats["escaped_rays"] == m
    start, end, ids = to64(result.paths.start), to64(result.paths.end), result.paths.ray.numpy()
    focus = np.array([0.0, 0.0, R / 2])
    miss = []
    for i in range(m):
        s, e = start[ids == i], end[ids == i]
        assert len(s) == 2  # in to the mirror, back out
        p, u = s[1], unit(e[1] - s[1])
        assert sag_residual(p[None], R, -1.0)[0] <= (1e-12 if dtype == F64 else 1e-5)
        assert u[2] < 0
        w = focus - p
        miss.append(np.linalg.norm(w - np.dot(w, u) * u))
    print(f"\n{dtype}: worst distance of a reflected ray from the focus {max(miss):.3g}")
    assert max(miss) <= (1e-9 if dtype == F64 else 1e-4)


# ----------------------------------------------------------------------------- stiff cases
def test_near_flat_surface_matches_the_exact_sphere_and_approaches_the_plane():
    """R = 1e6 over an aperture of radius 12.5: the sag at the rim is 7.8e-5; the hits are
    on the exact sphere (cancellation-free reference) to 1e-13, and a lens with it refracts
    as the sequential trace says (to 1e-10) and within 1e-6 rad of a flat face."""
    R = 1e6
    rng = np.random.default_rng(31)
    r, phi = 12.5 * np.sqrt(rng.uniform(0, 1, 300)), rng.uniform(0, 2 * np.pi, 300)
    o, d = aimed(on_surface(r, phi, R), 40.0, seed=32)
    hit = Sag(R, aperture=Circular(12.5)).intersect(rays(o, d, F64))
    p = to64(hit.point)
    assert bool(hit.mask.all())
    assert sag_residual(p, R).max() <= 1e-13
    t_ref, _ = ref.Surface(0.0, R, semi_diameter=12.5).intersect(o, d)
    assert np.abs(p - (o + t_ref[:, None] * d)).max() <= 1e-12
    plane = Plane([0.0, 0.0, 0.0], [0.0, 0.0, -1.0]).intersect(rays(o, d, F64))
    # The plane's hit and the sphere's differ by the sag along the ray (to first order).
    gap = to64(hit.point - plane.point)
    np.testing.assert_allclose(gap[:, 2], p[:, 2], rtol=1e-6, atol=1e-15)

    n_glass = 1.5
    lens = Lens("flat-ish", [{"radius": R}, {"radius": math.inf}], 4.0, n_glass, 25.0)
    o2, d2 = aimed(on_surface(r[:50], phi[:50], R), 30.0, seed=33)
    pts, dirs, ok = ref.sequential([ref.Surface(0.0, R, semi_diameter=12.5), ref.Surface(4.0, math.inf, semi_diameter=12.5)],
                                   [1.0, n_glass, 1.0], o2, d2)
    assert ok.all()
    result = trace(Scene([], [lens]), rays=Rays(torch.tensor(o2), torch.tensor(d2)), dtype=F64, keep_paths=50)
    start, end, ids = to64(result.paths.start), to64(result.paths.end), result.paths.ray.numpy()
    for i in range(50):
        s, e = start[ids == i], end[ids == i]
        assert np.abs(e[0] - pts[0][i]).max() <= 1e-10 and np.abs(e[1] - pts[1][i]).max() <= 1e-10
        out = unit(e[2] - s[2])
        assert np.abs(out - dirs[1][i]).max() <= 1e-12
        # a plate would not deviate at all; the face's tilt is at most 12.5 / R
        assert np.abs(out - d2[i]).max() <= 2 * (n_glass - 1) * 12.5 / R


@pytest.mark.parametrize("dtype", [F64, F32], ids=["float64", "float32"])
def test_sphere_with_a_nearly_vertical_rim(dtype):
    """R = 10 with an aperture radius of 9.99 (the sag's slope reaches 22 at the rim):
    rays parallel to the axis out to the rim, oblique rays, and rays coming in sideways
    (along -x, below the rim) hit the cap where the closed-form sphere says."""
    R, semi = 10.0, 9.99
    rng = np.random.default_rng(41)
    r = np.concatenate((semi * np.sqrt(rng.uniform(0, 1, 200)), semi * (1 - np.geomspace(1e-12, 1e-3, 40))))
    phi = rng.uniform(0, 2 * np.pi, len(r))
    targets = on_surface(r, phi, R)
    par = np.tile([0.0, 0.0, 1.0], (len(r), 1))
    o1, d1 = targets - 5 * par, par
    o2, d2 = aimed(targets, 60.0, seed=42, back=15.0)
    z = np.linspace(0.5, 9.5, 30)  # sideways, below the rim at z = 9.553
    o3 = np.stack((np.full(30, 20.0), np.linspace(-3, 3, 30), z), 1)
    d3 = np.tile([-1.0, 0.0, 0.0], (30, 1))
    o, d = np.concatenate((o1, o2, o3)), np.concatenate((d1, d2, d3))
    t_ref, ok = ref.Surface(0.0, R, semi_diameter=semi).intersect(o, d)
    assert ok.all()
    hit = Sag(R, aperture=Circular(semi)).to(dtype).intersect(rays(o, d, dtype))
    if dtype == F32:  # float32 rounds the hits next to the rim either way
        sure = np.concatenate((r < semi * (1 - 1e-5), r < semi * (1 - 1e-5), np.ones(30, bool)))
        o, d, t_ref = o[sure], d[sure], t_ref[sure]
        hit = hit.select(torch.tensor(sure))
    assert bool(hit.mask.all())
    p = to64(hit.point)
    expected = o + t_ref[:, None] * d
    err = np.abs(p - expected).max(1)
    # The root's conditioning: the rounding of the coordinates (|o| <= 25) moves the hit
    # along the ray by that over the cosine between the ray and the normal (0.045 for a
    # ray along the axis at the rim).
    cos = np.abs(np.einsum("ij,ij->i", d, (expected - [0, 0, R]) / R))
    bound = 64 * EPS[dtype] * 25.0 / cos
    residual = np.abs(np.linalg.norm(p - [0, 0, R], axis=1) - R).max()
    print(f"\n{dtype}: near-vertical rim: distance from the closed form {err.max():.3g} (worst of error / bound "
          f"{(err / bound).max():.3g}), |p - C| - R {residual:.3g}")
    assert np.all(err <= bound)
    assert residual <= 64 * EPS[dtype] * 25.0


@pytest.mark.parametrize("dtype", [F64, F32], ids=["float64", "float32"])
@pytest.mark.parametrize("case", ["sphere", "asphere"])
def test_ray_starting_on_a_surface_meets_it_only_at_the_other_end_of_its_chord(dtype, case):
    """A ray from a point on the surface to another point on it (a chord across the
    concave side), given `leaving`: it hits the far end, never its start; a ray leaving
    towards the convex side hits nothing."""
    R, k, A = (10.0, 0.0, ()) if case == "sphere" else (30.0, -0.5, (2e-5, 1e-8))
    semi = 9.0
    rng = np.random.default_rng(51)
    m = 300
    p1 = on_surface(semi * np.sqrt(rng.uniform(0.01, 1, m)), rng.uniform(0, 2 * np.pi, m), R, k, A)
    p2 = on_surface(semi * np.sqrt(rng.uniform(0.01, 1, m)), rng.uniform(0, 2 * np.pi, m), R, k, A)
    d = unit(p2 - p1)
    sag = Sag(R, k, A, aperture=Circular(semi)).to(dtype)
    start = torch.tensor(p1, dtype=dtype)  # rounded onto the dtype's grid, as a hit point would be
    leaving = torch.zeros(m, dtype=torch.long)
    hit = sag.intersect(Rays(start, torch.tensor(d, dtype=dtype)), leaving)
    assert bool(hit.mask.all())
    err = np.abs(to64(hit.point) - p2).max()
    chord = np.linalg.norm(p2 - p1, axis=1)
    assert to64(hit.t).min() > 0.5 * chord.min()
    print(f"\n{case} {dtype}: chord end error {err:.3g}")
    assert err <= (1e-11 if dtype == F64 else 1e-4)
    # Leaving towards the convex side (beyond the tangent plane, which a convex cap lies
    # wholly behind): nothing to hit.
    normal = ref.Surface(0.0, R, k, A, semi).normal(p1)  # towards -z, the convex side
    tangent = unit(np.cross(normal, rng.normal(size=(m, 3))))
    away = unit(normal + rng.uniform(0.05, 3.0, m)[:, None] * tangent)
    hit = sag.intersect(Rays(start, torch.tensor(away, dtype=dtype)), leaving)
    assert not bool(hit.mask.any())


def test_lens_ray_starting_on_its_first_surface_meets_the_next():
    """Lens.intersect with leaving = 0 from points on the first surface of the achromat,
    directions refracted into the glass: the next hit is surface 1, where the sequential
    trace says."""
    surfaces = ref.lens_surfaces([33.3, -22.28, -291.07], [9.0, 2.5], 25.4)
    n = [1.0, ref.sellmeier_index("N-BAF10", ref.D_LINE), ref.sellmeier_index("N-SF6HT", ref.D_LINE), 1.0]
    h = np.linspace(0.0, 12.0, 25)
    o = np.stack((0.3 * h, h, np.full_like(h, -10.0)), 1)
    d = np.tile(unit([0.02, -0.05, 1.0]), (len(h), 1))
    pts, dirs, ok = ref.sequential(surfaces, n, o, d)
    assert ok.all()
    lens = Lens("ach", [{"radius": 33.3}, {"radius": -22.28}, {"radius": -291.07}], [9.0, 2.5], ["N-BAF10", "N-SF6HT"], 25.4)
    hit = lens.intersect(Rays(torch.tensor(pts[0]), torch.tensor(dirs[0])), torch.zeros(len(h), dtype=torch.long))
    assert bool(hit.mask.all())
    assert hit.index.tolist() == [1] * len(h)
    assert np.abs(to64(hit.point) - pts[1]).max() <= 1e-11


@pytest.mark.parametrize("dtype", [F64, F32], ids=["float64", "float32"])
def test_a_ray_leaving_a_plane_never_hits_it_again(dtype):
    """100000 rays crossing the plane through the origin close to its reference point (hit
    points from 1e-9 to 1 away from it), re-intersected from their hit points with
    leaving = 0: no hit."""
    rng = np.random.default_rng(61)
    m = 100_000
    normal = unit([0.3, -0.4, 0.87])
    plane = Plane([0.0, 0.0, 0.0], normal.tolist()).to(dtype)
    u = unit(np.cross(normal, [1.0, 0.0, 0.0]))
    v = np.cross(normal, u)
    scale = np.geomspace(1e-9, 1.0, m)
    a, b = rng.normal(size=m) * scale, rng.normal(size=m) * scale
    target = a[:, None] * u + b[:, None] * v
    d = unit(rng.normal(size=(m, 3)))
    d = np.where((d @ normal)[:, None] > 0, d, -d)  # crossing from the back to the front
    d[np.abs(d @ normal) < 1e-3] = normal
    back = rng.uniform(0.1, 10.0, m)
    o = target - back[:, None] * d
    first = plane.intersect(rays(o, d, dtype))
    assert bool(first.mask.all())
    # The hit's error: the rounding of the start (|o| <= 11) over the cosine of incidence.
    bound = 16 * EPS[dtype] * (11.0 + back) / np.abs(d @ normal)
    assert np.all(np.abs(to64(first.point) - target).max(1) <= bound)
    again = Rays(first.point, torch.tensor(d, dtype=dtype))
    assert not bool(plane.intersect(again, torch.zeros(m, dtype=torch.long)).mask.any())


# ----------------------------------------------------------------------------- gradients
def sag_derivatives(r2, radius, conic, aspheric):
    """Analytic dz/dR, dz/dk, dz/dA_i of the sag at squared radius r2 (float64)."""
    c = 1.0 / radius
    s = np.sqrt(1.0 - (1.0 + conic) * c * c * r2)
    dz_dc = r2 / (1 + s) + (1 + conic) * c * c * r2 * r2 / (s * (1 + s) ** 2)
    dz_dk = c ** 3 * r2 * r2 / (2 * s * (1 + s) ** 2)
    dz_da = [r2 ** (i + 2) for i in range(len(aspheric))]
    return -dz_dc / radius ** 2, dz_dk, dz_da


def test_sag_hit_gradients_match_the_implicit_function_theorem():
    """Hit points of an asphere whose radius, conic and aspheric coefficients are float64
    tensors requiring grad: for rays parallel to the axis dz/dp is the sag's own derivative
    (analytic here); for oblique rays dt/dp = (dsag/dp) / (d_z - dsag/dr . dr/dt). Rays
    that miss the aperture are in the batch; the gradients are finite."""
    R0, k0, A0, semi = 20.0, -1.5, [1e-4, -2e-7, 1e-10], 10.0
    radius = torch.tensor(R0, dtype=F64, requires_grad=True)
    conic = torch.tensor(k0, dtype=F64, requires_grad=True)
    aspheric = torch.tensor(A0, dtype=F64, requires_grad=True)
    sag = Sag(radius, conic, aspheric, aperture=Circular(semi))
    rng = np.random.default_rng(71)
    m = 40
    r = semi * np.sqrt(rng.uniform(0.01, 0.999, m))
    phi = rng.uniform(0, 2 * np.pi, m)
    targets = on_surface(r, phi, R0, k0, A0)
    parallel = np.tile([0.0, 0.0, 1.0], (m, 1))
    o1, d1 = targets - 5 * parallel, parallel
    o2, d2 = aimed(targets, 35.0, seed=72)
    o3 = np.array([[11.0, 0.0, -5.0], [0.0, -12.0, -5.0]])  # outside the aperture: misses
    d3 = np.tile([0.0, 0.0, 1.0], (2, 1))
    o, d = np.concatenate((o1, o2, o3)), np.concatenate((d1, d2, d3))
    hit = sag.intersect(rays(o, d, F64))
    mask = hit.mask.numpy()
    assert mask[:2 * m].all() and not mask[2 * m:].any()
    t = torch.where(hit.mask, hit.t, torch.zeros_like(hit.t))
    p = to64(hit.point)
    dR, dk, dA = sag_derivatives(r * r, R0, k0, A0)
    # Own check of the analytic derivatives: central differences of the NumPy sag.
    h = 1e-6
    np.testing.assert_allclose((ref.sag(r * r, R0 + h, k0, A0) - ref.sag(r * r, R0 - h, k0, A0)) / (2 * h), dR, rtol=1e-6)
    np.testing.assert_allclose((ref.sag(r * r, R0, k0 + h, A0) - ref.sag(r * r, R0, k0 - h, A0)) / (2 * h), dk, rtol=1e-6)
    for rows, label in ((slice(0, m), "parallel"), (slice(m, 2 * m), "oblique")):
        dd, pp = d[rows], p[rows]
        r2 = pp[:, 0] ** 2 + pp[:, 1] ** 2
        dR, dk, dA = sag_derivatives(r2, R0, k0, A0)
        slope_r = ref.sag_slope(np.sqrt(r2), R0, k0, A0)
        radial = (pp[:, 0] * dd[:, 0] + pp[:, 1] * dd[:, 1]) / np.sqrt(r2)  # dr/dt
        df_dt = dd[:, 2] - slope_r * radial
        for name, param, truth in (("radius", radius, dR), ("conic", conic, dk)):
            g = np.stack([to64(torch.autograd.grad(t[i], param, retain_graph=True)[0]) for i in range(rows.start, rows.stop)])
            np.testing.assert_allclose(g, truth / df_dt, rtol=1e-9, err_msg=f"{label} dt/d{name}")
        g = np.stack([to64(torch.autograd.grad(t[i], aspheric, retain_graph=True)[0]) for i in range(rows.start, rows.stop)])
        np.testing.assert_allclose(g, np.stack(dA, 1) / df_dt[:, None], rtol=1e-9, err_msg=f"{label} dt/dA")
    total = torch.autograd.grad(t.sum() + hit.point.sum(), [radius, conic, aspheric])
    assert all(bool(torch.isfinite(x).all()) for x in total)


def test_sag_refuses_an_aperture_beyond_the_conics_rim():
    """1 - (1 + k) c^2 r^2 < 0 inside the aperture: R = 10, k = 5 ends at r = 10 / sqrt(6)."""
    with pytest.raises(ValueError, match="aperture"):
        Sag(10.0, 5.0, aperture=Circular(5.0))
    Sag(10.0, 5.0, aperture=Circular(10.0 / math.sqrt(6.0) * (1 - 1e-9)))  # just inside: fine
