"""Sphere intersection: core.raytracing.intersect_w_sphere and core.Sphere.

The truth is the closed form solved here in float64 numpy from the same inputs
(cast from the tensor actually passed to core), with the impact parameter taken
from a cross product, independently of the kernel's projection formula.
"""
import math

import numpy as np
import pytest
import torch

import core
from core import raytracing as rt
from reference import EPS, unit, to64


# ----------------------------------------------------------------------------- reference


def ref_sphere(o, d, c, r):
    """Both roots of |o + t d - c| = r in float64 and the impact parameter.

    o, d `[m, 3]`, c `[3]` or `[m, 3]`, r a number or `[m]`. Returns (t1, t2, h): the
    roots t1 <= t2 in units of |d| (NaN where the line misses) and the distance h of
    the centre from the line.
    """
    o = np.asarray(o, np.float64)
    d = np.asarray(d, np.float64)
    c = np.broadcast_to(np.asarray(c, np.float64), o.shape)
    r = np.broadcast_to(np.asarray(r, np.float64), o.shape[:1])
    length = np.linalg.norm(d, axis=-1)
    u = d / length[:, None]
    f = o - c
    b = np.einsum("ij,ij->i", f, u)
    h = np.linalg.norm(np.cross(f, u), axis=-1)
    disc = (r - h) * (r + h)
    root = np.sqrt(np.where(disc >= 0, disc, np.nan))
    return (-b - root) / length, (-b + root) / length, h


def nearest_in_front(t1, t2):
    """The nearest positive root (inf where none); for rays that do not start on the surface."""
    with np.errstate(invalid="ignore"):
        return np.where(t1 > 0, t1, np.where(t2 > 0, t2, np.inf))


def make_rays(origin, direction, dtype):
    o = torch.tensor(np.array(origin, np.float64), dtype=dtype)
    d = torch.tensor(np.array(direction, np.float64), dtype=dtype)
    return torch.stack((o, d), dim=1)


def sphere_tensor(center, radius, dtype):
    return torch.tensor([[*center, radius]], dtype=dtype)


# ----------------------------------------------------------------------------- general case
CENTER = (0.3, -0.2, 0.5)
RADIUS = 1.25


def random_batch(seed, n=400):
    """Rays from 1.5 r .. 4 r away aimed within 1.6 r of the centre (hits and misses),
    every fifth one turned around (pointing away)."""
    rng = np.random.default_rng(seed)
    c = np.array(CENTER)
    o = c + unit(rng.normal(size=(n, 3))) * (rng.uniform(1.5, 4.0, n) * RADIUS)[:, None]
    target = c + unit(rng.normal(size=(n, 3))) * (rng.uniform(0.0, 1.6, n) * RADIUS)[:, None]
    d = unit(target - o)
    d[::5] *= -1
    return o, d


def test_intersect_w_sphere_matches_float64_closed_form(dtype):
    o, d = random_batch(1)
    ray = make_rays(o, d, dtype)
    sphere = sphere_tensor(CENTER, RADIUS, dtype)
    intersecting_ray, intersecting_normal, distance, check = rt.intersect_w_sphere(ray, sphere)

    o64, d64 = to64(ray[:, 0]), to64(ray[:, 1])
    c64, r64 = to64(sphere[0, :3]), float(sphere[0, 3])
    t1, t2, h = ref_sphere(o64, d64, c64, r64)
    expected = nearest_in_front(t1, t2)
    clear = np.abs(h - r64) > 1e-3 * r64  # away from tangency
    assert clear.sum() > 300
    expected_hit = np.isfinite(expected)
    assert 50 < expected_hit.sum() < 350  # both hits and misses are exercised

    got_check = check.cpu().numpy()
    assert check.shape == (len(o),) and distance.shape == (len(o),)
    np.testing.assert_array_equal(got_check[clear], expected_hit[clear])

    scale = np.linalg.norm(o64 - c64, axis=1) + r64
    tol = 16 * EPS[dtype] * scale
    got = to64(distance)
    hits = clear & expected_hit
    assert np.all(np.abs(got[hits] - expected[hits]) <= tol[hits])
    assert np.all(np.isinf(got[clear & ~expected_hit]))

    # Hitting rays moved to their hit points with directions kept; normals outward and unit.
    k = int(check.sum())
    assert intersecting_ray.shape == (k, 2, 3) and intersecting_normal.shape == (k, 2, 3)
    sel = got_check
    point_expected = o64[sel] + expected[sel][:, None] * d64[sel]
    ok = clear[sel]
    assert np.all(np.abs(to64(intersecting_ray[:, 0]) - point_expected)[ok] <= tol[sel][ok][:, None])
    assert torch.equal(intersecting_ray[:, 1], ray[check][:, 1])
    assert torch.equal(intersecting_normal[:, 0], intersecting_ray[:, 0])
    normal_expected = (point_expected - c64) / r64
    assert np.all(np.abs(to64(intersecting_normal[:, 1]) - normal_expected)[ok] <= (tol[sel][ok] / r64)[:, None] * 2)
    np.testing.assert_allclose(np.linalg.norm(to64(intersecting_normal[:, 1]), axis=1), 1.0, atol=64 * EPS[dtype])
    # On the sphere.
    np.testing.assert_allclose(np.linalg.norm(to64(intersecting_ray[:, 0]) - c64, axis=1)[ok], r64,
                               atol=float(np.max(tol)) * 2)


def test_outputs_keep_dtype_and_device(dtype, device):
    o, d = random_batch(2, n=20)
    ray = make_rays(o, d, dtype).to(device)
    sphere = sphere_tensor(CENTER, RADIUS, dtype).to(device)
    outputs = rt.intersect_w_sphere(ray, sphere)
    for value in outputs[:3]:
        assert value.dtype == dtype and value.device.type == device.type
    assert outputs[3].dtype == torch.bool
    hit = core.Sphere(sphere[0, :3], sphere[0, 3]).intersect(core.Rays(ray[:, 0], ray[:, 1]))
    for value in (hit.t, hit.point, hit.normal):
        assert value.dtype == dtype and value.device.type == device.type


def test_old_optimizer_keywords_are_accepted():
    o, d = random_batch(3, n=50)
    ray = make_rays(o, d, torch.float64)
    sphere = sphere_tensor(CENTER, RADIUS, torch.float64)
    plain = rt.intersect_w_sphere(ray, sphere)
    keyword = rt.intersect_w_sphere(ray, sphere, learning_rate=2e-1, number_of_steps=5000, error_threshold=1e-2)
    positional = rt.intersect_w_sphere(ray, sphere, 2e-1, 5000, 1e-2)
    t1, t2, _ = ref_sphere(o, d, CENTER, RADIUS)
    expected = nearest_in_front(t1, t2)
    for result in (keyword, positional):
        for a, b in zip(plain, result):
            assert torch.equal(a, b)
        np.testing.assert_allclose(to64(result[2]), expected, rtol=1e-12)


def test_one_sphere_per_ray():
    rng = np.random.default_rng(4)
    n = 60
    centers = rng.uniform(-3, 3, (n, 3))
    radii = rng.uniform(0.5, 2.0, n)
    o = centers + unit(rng.normal(size=(n, 3))) * (3 * radii)[:, None]
    d = unit(centers + rng.uniform(-1.5, 1.5, (n, 3)) * radii[:, None] - o)
    ray = make_rays(o, d, torch.float64)
    sphere = rt.define_sphere(torch.tensor(centers), torch.tensor(radii))
    assert sphere.shape == (n, 4)
    _, _, distance, check = rt.intersect_w_sphere(ray, sphere)
    t1, t2, h = ref_sphere(o, d, centers, radii)
    expected = nearest_in_front(t1, t2)
    clear = np.abs(h - radii) > 1e-6 * radii
    np.testing.assert_array_equal(check.numpy()[clear], np.isfinite(expected)[clear])
    hit = clear & np.isfinite(expected)
    assert hit.sum() > 10
    np.testing.assert_allclose(distance.numpy()[hit], expected[hit], rtol=1e-12)


# ----------------------------------------------------------------------------- far and small
def far_batch(dtype, seed=5, n=400, r=1e-3, far=1e6):
    """Rays from `far` away at spheres of radius r, impact parameters uniform in 0..2r.

    Half run along a coordinate axis (a single shared centre); half have generic
    directions, each with its own centre placed (in float64, then rounded to the
    dtype; the centre is small, so rounding moves it by ~1e-9 r) so that the exact
    line of the dtype-rounded origin and direction passes at the chosen distance.
    Returns tensors (origin, direction, centers [m,3]) in `dtype`.
    """
    npdt = np.float32 if dtype == torch.float32 else np.float64
    rng = np.random.default_rng(seed)
    half = n // 2
    # Axis-aligned: along +-x, +-y, +-z.
    axis = rng.integers(0, 3, half)
    sign = rng.choice([-1.0, 1.0], half)
    d_axis = np.zeros((half, 3))
    d_axis[np.arange(half), axis] = sign
    c_axis = np.array([0.25, -0.5, 0.125])
    offset = unit(rng.normal(size=(half, 3)))
    offset -= np.einsum("ij,ij->i", offset, d_axis)[:, None] * d_axis
    offset = unit(offset) * rng.uniform(0, 2 * r, half)[:, None]
    o_axis = c_axis + offset - far * d_axis
    # Generic directions.
    d_gen = unit(rng.normal(size=(half, 3))).astype(npdt)
    o_gen = (-far * d_gen.astype(np.float64)).astype(npdt)
    u = unit(d_gen.astype(np.float64))
    p = rng.normal(size=(half, 3))
    p = unit(p - np.einsum("ij,ij->i", p, u)[:, None] * u)
    c_gen = (o_gen.astype(np.float64) + far * u + rng.uniform(0, 2 * r, half)[:, None] * p).astype(npdt)
    origin = np.concatenate([o_axis.astype(npdt), o_gen])
    direction = np.concatenate([d_axis.astype(npdt), d_gen])
    centers = np.concatenate([np.broadcast_to(c_axis, (half, 3)).astype(npdt), c_gen])
    return (torch.from_numpy(origin.astype(npdt)), torch.from_numpy(direction.astype(npdt)),
            torch.from_numpy(centers.astype(npdt)))


def test_far_small_sphere(dtype):
    """r = 1e-3 seen from 1e6 away. Away from tangency (h < 0.9 r or h > 1.1 r) hit/miss
    must agree with the float64 truth for the very inputs given, and the distance must be
    right to a few units in the last place of the dtype (4 eps relative: the output
    rounding alone is up to half an ulp)."""
    r = 1e-3
    origin, direction, centers = far_batch(dtype, r=r)
    radius = torch.full((len(origin), 1), r, dtype=dtype)
    sphere = torch.cat((centers, radius), dim=1)
    ray = torch.stack((origin, direction), dim=1)
    _, _, distance, check = rt.intersect_w_sphere(ray, sphere)

    r64 = float(radius[0, 0])
    t1, t2, h = ref_sphere(to64(origin), to64(direction), to64(centers), r64)
    expected = nearest_in_front(t1, t2)
    clear = (h < 0.9 * r64) | (h > 1.1 * r64)
    half = len(origin) // 2
    for part in (slice(0, half), slice(half, None)):  # axis-aligned, generic
        sel = clear[part]
        assert np.isfinite(expected[part][sel]).sum() > 40 and (~np.isfinite(expected[part][sel])).sum() > 40
        np.testing.assert_array_equal(check.numpy()[part][sel], np.isfinite(expected[part])[sel])
    hits = clear & np.isfinite(expected)
    rel = np.abs(to64(distance)[hits] - expected[hits]) / expected[hits]
    assert np.all(rel <= 4 * EPS[dtype])
    assert np.all(np.isinf(to64(distance)[clear & ~np.isfinite(expected)]))


def test_far_small_sphere_structured_api(dtype):
    r = 1e-3
    origin, direction, centers = far_batch(dtype, seed=6, n=80, r=r)
    t1, t2, h = ref_sphere(to64(origin), to64(direction), to64(centers), float(torch.tensor(r, dtype=dtype)))
    expected = nearest_in_front(t1, t2)
    r64 = float(torch.tensor(r, dtype=dtype))
    clear = (h < 0.9 * r64) | (h > 1.1 * r64)
    got_t, got_mask = [], []
    for i in range(len(origin)):  # one sphere per ray (generic rays have their own centres)
        hit = core.Sphere(centers[i], torch.tensor(r, dtype=dtype)).intersect(core.Rays(origin[i:i + 1], direction[i:i + 1]))
        got_t.append(float(hit.t[0]))
        got_mask.append(bool(hit.mask[0]))
    got_t, got_mask = np.array(got_t), np.array(got_mask)
    np.testing.assert_array_equal(got_mask[clear], np.isfinite(expected)[clear])
    hits = clear & np.isfinite(expected)
    assert hits.sum() > 10
    assert np.all(np.abs(got_t[hits] - expected[hits]) <= 4 * EPS[dtype] * expected[hits])


# ----------------------------------------------------------------------------- special rays
# Exactly tangent rays, built in exact (dyadic) arithmetic: centre, radius, origin,
# direction, tangent point, distance.
TANGENT_CASES = [
    ((0.0, 0.0, 0.0), 1.0, (-5.0, 1.0, 0.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), 5.0),
    ((1.5, -2.25, 3.0), 0.75, (1.5, -1.5, -1.0), (0.0, 0.0, 1.0), (1.5, -1.5, 3.0), 4.0),
    ((0.5, 0.25, -1.0), 2.0, (2.5, 6.25, -1.0), (0.0, -1.0, 0.0), (2.5, 0.25, -1.0), 6.0),
    ((0.0, 0.0, 0.0), 0.125, (0.0, -0.125, 1000.0), (0.0, 0.0, -1.0), (0.0, -0.125, 0.0), 1000.0),
]


@pytest.mark.parametrize("case", TANGENT_CASES)
def test_exactly_tangent_ray_hits_the_tangent_point(case, dtype):
    center, radius, origin, direction, point, t = case
    ray = make_rays([origin], [direction], dtype)
    _, normal, distance, check = rt.intersect_w_sphere(ray, sphere_tensor(center, radius, dtype))
    assert bool(check[0])
    assert abs(float(distance[0]) - t) <= 4 * EPS[dtype] * t
    np.testing.assert_allclose(to64(normal[0, 0]), point, atol=4 * EPS[dtype] * t)
    np.testing.assert_allclose(to64(normal[0, 1]), (np.array(point) - center) / radius, atol=1e-6)
    hit = core.Sphere(torch.tensor(center, dtype=dtype), radius).intersect(core.Rays(ray[:, 0], ray[:, 1]))
    assert bool(hit.mask[0]) and abs(float(hit.t[0]) - t) <= 4 * EPS[dtype] * t


@pytest.mark.parametrize("factor, hits", [(1 - 1e-3, True), (1 + 1e-3, False)])
def test_just_inside_and_outside_tangency(factor, hits, dtype):
    ray = make_rays([(-5.0, factor, 0.0)], [(1.0, 0.0, 0.0)], dtype)
    _, _, distance, check = rt.intersect_w_sphere(ray, sphere_tensor((0.0, 0.0, 0.0), 1.0, dtype))
    assert bool(check[0]) == hits
    if hits:
        assert abs(float(distance[0]) - (5.0 - math.sqrt(1 - float(ray[0, 0, 1]) ** 2))) <= 32 * EPS[dtype] * 5
    else:
        assert math.isinf(float(distance[0]))


def test_rays_starting_inside_hit_the_exit_point(dtype):
    rng = np.random.default_rng(7)
    n = 200
    c = np.array(CENTER)
    o = c + unit(rng.normal(size=(n, 3))) * (rng.uniform(0.0, 0.9, n) * RADIUS)[:, None]
    o[0] = c  # from the centre itself
    d = unit(rng.normal(size=(n, 3)))
    ray = make_rays(o, d, dtype)
    sphere = sphere_tensor(CENTER, RADIUS, dtype)
    _, normal, distance, check = rt.intersect_w_sphere(ray, sphere)
    assert bool(check.all())
    o64, d64, c64, r64 = to64(ray[:, 0]), to64(ray[:, 1]), to64(sphere[0, :3]), float(sphere[0, 3])
    t1, t2, _ = ref_sphere(o64, d64, c64, r64)
    assert np.all(t1 < 0) and np.all(t2 > 0)
    np.testing.assert_allclose(to64(distance), t2, rtol=0, atol=16 * EPS[dtype] * 2 * r64)
    assert abs(float(distance[0]) - r64) <= 16 * EPS[dtype] * r64
    # Exit point: outward normal along the direction of travel.
    assert np.all(np.einsum("ij,ij->i", to64(normal[:, 1]), d64) > 0)
    hit = core.Sphere(sphere[0, :3], sphere[0, 3]).intersect(core.Rays(ray[:, 0], ray[:, 1]))
    assert bool(hit.mask.all()) and not bool(hit.front.any())
    np.testing.assert_allclose(to64(hit.t), t2, rtol=0, atol=16 * EPS[dtype] * 2 * r64)


def test_start_on_surface_pointing_inward_hits_far_side(dtype):
    """From a surface point, a ray at angle theta to the inward normal travels the chord 2 r cos(theta)."""
    rng = np.random.default_rng(8)
    center, radius = np.array([0.5, -0.25, 1.0]), 2.0
    theta = np.deg2rad(np.linspace(0.0, 85.0, 60))
    phi = rng.uniform(0, 2 * np.pi, theta.size)
    # Exact start point c + r e_x; direction at theta to -e_x.
    origin = np.broadcast_to(center + radius * np.array([1.0, 0.0, 0.0]), (theta.size, 3))
    direction = np.stack((-np.cos(theta), np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi)), -1)
    ray = make_rays(origin, direction, dtype)
    sphere = sphere_tensor(center, radius, dtype)
    _, _, distance, check = rt.intersect_w_sphere(ray, sphere)
    assert bool(check.all())
    # The truth for the dtype-rounded direction: chord 2 r cos of its actual angle.
    d64 = to64(ray[:, 1])
    cos_actual = -d64[:, 0] / np.linalg.norm(d64, axis=1)
    np.testing.assert_allclose(to64(distance), 2 * radius * cos_actual, rtol=0, atol=32 * EPS[dtype] * radius)


SURFACE_SPHERES = [(CENTER, RADIUS), ((1000.0, 0.0, 0.0), 1.0), ((0.0, -1e4, 0.0), 10.0), ((300.0, 200.0, -100.0), 0.5)]


@pytest.mark.parametrize("center, radius", SURFACE_SPHERES, ids=["near-origin", "x1000", "y-1e4", "offset"])
def test_start_on_rounded_surface_points(center, radius, dtype):
    """Start points on the surface only to the dtype's rounding (as hit points are): inward
    rays hit the far side (2 r cos theta), outward rays hit nothing (a ray leaving a
    surface). The rounding of a point is an ulp of its coordinates, so spheres far from
    the coordinate origin are the hard case."""
    rng = np.random.default_rng(9)
    n = 200
    c, r = np.array(center), radius
    normal = unit(rng.normal(size=(n, 3)))
    o = c + r * normal
    tangent = unit(np.cross(normal, rng.normal(size=(n, 3))))
    theta = np.deg2rad(rng.uniform(0.0, 85.0, n))
    inward = -np.cos(theta)[:, None] * normal + np.sin(theta)[:, None] * tangent
    sphere = sphere_tensor(center, radius, dtype)
    ray = make_rays(o, inward, dtype)
    _, _, distance, check = rt.intersect_w_sphere(ray, sphere)
    assert bool(check.all())
    # Truth for the rounded inputs: the far root (the near one is the start itself, within
    # the rounding of the start point).
    o64 = to64(ray[:, 0])
    t1, t2, _ = ref_sphere(o64, to64(ray[:, 1]), to64(sphere[0, :3]), float(sphere[0, 3]))
    rounding = EPS[dtype] * (np.abs(o64).max(axis=1) + r) / np.cos(theta)
    assert np.all(np.abs(t1) <= 4 * rounding)
    assert np.all(np.abs(to64(distance) - t2) <= 16 * EPS[dtype] * 2 * r)
    assert np.all(np.abs(t2 - 2 * r * np.cos(theta)) <= 16 * rounding)
    _, _, distance, check = rt.intersect_w_sphere(make_rays(o, -inward, dtype), sphere)
    assert not bool(check.any())
    assert bool(torch.isinf(distance).all())
    hit = core.Sphere(sphere[0, :3], sphere[0, 3]).intersect(core.Rays(ray[:, 0], -ray[:, 1]))
    assert not bool(hit.mask.any())


def test_continuing_from_hit_points_far_from_the_origin(dtype):
    """Hit points found by core itself on a sphere centred 1000 units out; from them, the
    ray continuing inward hits the far side, and the mirror-reflected ray (outward) hits
    nothing."""
    rng = np.random.default_rng(14)
    n = 300
    c, r = np.array([1000.0, 0.0, 0.0]), 1.0
    o = c + [-5.0, 0.0, 0.0] + np.concatenate([np.zeros((n, 1)), rng.uniform(-0.7, 0.7, (n, 2))], 1)
    d = unit(c + rng.uniform(-0.3, 0.3, (n, 3)) - o)
    sphere = sphere_tensor(c, r, dtype)
    intersecting_ray, intersecting_normal, _, check = rt.intersect_w_sphere(make_rays(o, d, dtype), sphere)
    assert bool(check.all())
    _, _, distance, check = rt.intersect_w_sphere(intersecting_ray, sphere)
    assert bool(check.all())
    p64, d64 = to64(intersecting_ray[:, 0]), to64(intersecting_ray[:, 1])
    cos = np.abs(np.einsum("ij,ij->i", (p64 - c) / r, d64))
    assert np.all(np.abs(to64(distance) - 2 * r * cos) <= 1e3 * EPS[dtype] * 1000 / cos)
    reflected = rt.reflect(intersecting_ray, intersecting_normal)
    _, _, distance, check = rt.intersect_w_sphere(reflected, sphere)
    assert not bool(check.any())


def test_start_on_surface_tangentially_away_is_no_hit(dtype):
    """Exact start point c + r e_x, directions exactly perpendicular to e_x: the ray only touches at its start."""
    rng = np.random.default_rng(10)
    center, radius = np.array([0.5, -0.25, 1.0]), 2.0
    phi = rng.uniform(0, 2 * np.pi, 50)
    origin = np.broadcast_to(center + radius * np.array([1.0, 0.0, 0.0]), (50, 3))
    direction = np.stack((np.zeros(50), np.cos(phi), np.sin(phi)), -1)
    ray = make_rays(origin, direction, dtype)
    sphere = sphere_tensor(center, radius, dtype)
    _, _, distance, check = rt.intersect_w_sphere(ray, sphere)
    assert not bool(check.any())
    hit = core.Sphere(sphere[0, :3], sphere[0, 3]).intersect(core.Rays(ray[:, 0], ray[:, 1]))
    assert not bool(hit.mask.any()) and bool((hit.index == -1).all())


def test_rays_pointing_away_miss(dtype):
    rng = np.random.default_rng(11)
    n = 100
    c = np.array(CENTER)
    f = unit(rng.normal(size=(n, 3)))
    o = c + f * (rng.uniform(1.01, 5.0, n) * RADIUS)[:, None]
    # Directions with a positive component along f (moving away from the centre).
    d = unit(f * rng.uniform(0.05, 1.0, n)[:, None] + unit(np.cross(f, rng.normal(size=(n, 3)))))
    _, t_far, _ = ref_sphere(o, d, c, RADIUS)
    with np.errstate(invalid="ignore"):
        assert not np.any(t_far > 0)  # truth: no root in front (NaN or negative)
    _, _, distance, check = rt.intersect_w_sphere(make_rays(o, d, dtype), sphere_tensor(CENTER, RADIUS, dtype))
    assert not bool(check.any()) and bool(torch.isinf(distance).all())


# ----------------------------------------------------------------------------- structured API
def test_sphere_intersect_hit_record(dtype):
    o, d = random_batch(12, n=300)
    rays = core.Rays(torch.as_tensor(o, dtype=dtype), torch.as_tensor(d, dtype=dtype))
    sphere = core.Sphere(torch.tensor(CENTER, dtype=dtype), RADIUS)
    hit = sphere.intersect(rays)
    assert isinstance(hit, core.Hit) and len(hit) == len(rays)
    o64, d64 = to64(rays.origin), to64(rays.direction)
    c64, r64 = to64(sphere.center), float(sphere.radius)
    t1, t2, h = ref_sphere(o64, d64, c64, r64)
    expected = nearest_in_front(t1, t2)
    clear = np.abs(h - r64) > 1e-3 * r64
    exp_hit = np.isfinite(expected)
    np.testing.assert_array_equal(hit.mask.numpy()[clear], exp_hit[clear])
    sel = clear & exp_hit
    tol = 16 * EPS[dtype] * (np.linalg.norm(o64 - c64, axis=1) + r64)
    assert np.all(np.abs(to64(hit.t)[sel] - expected[sel]) <= tol[sel])
    assert np.all(np.isinf(to64(hit.t)[clear & ~exp_hit]))
    point = o64 + np.where(exp_hit, expected, 0)[:, None] * d64
    assert np.all(np.abs(to64(hit.point)[sel] - point[sel]) <= tol[sel][:, None])
    assert np.all(np.abs(to64(hit.normal)[sel] - (point[sel] - c64) / r64) <= 2 * tol[sel][:, None] / r64)
    # All these rays start outside: every hit is on the front (outer) side.
    np.testing.assert_array_equal(hit.front.numpy()[sel], True)
    np.testing.assert_array_equal(hit.index.numpy()[sel], 0)
    np.testing.assert_array_equal(hit.index.numpy()[clear & ~exp_hit], -1)


def test_sphere_from_odak_rays_matches_intersect_w_sphere():
    o, d = random_batch(13, n=100)
    ray = make_rays(o, d, torch.float64)
    _, _, distance, check = rt.intersect_w_sphere(ray, sphere_tensor(CENTER, RADIUS, torch.float64))
    hit = core.Sphere(torch.tensor(CENTER, dtype=torch.float64), RADIUS).intersect(core.Rays.from_odak(ray))
    t1, t2, h = ref_sphere(o, d, CENTER, RADIUS)
    expected = nearest_in_front(t1, t2)
    clear = np.abs(h - RADIUS) > 1e-9
    np.testing.assert_array_equal(hit.mask.numpy()[clear], np.isfinite(expected)[clear])
    assert np.array_equal(check.numpy(), hit.mask.numpy())
    sel = clear & np.isfinite(expected)
    np.testing.assert_allclose(hit.t.numpy()[sel], expected[sel], rtol=1e-12)


# ----------------------------------------------------------------------------- bad input
def test_bad_input_names_the_argument():
    sphere = sphere_tensor(CENTER, RADIUS, torch.float64)
    with pytest.raises(ValueError, match="ray"):
        rt.intersect_w_sphere(torch.zeros(4, 3, 3, dtype=torch.float64), sphere)
    ray = make_rays([(0, 0, -5)] * 5, [(0, 0, 1)] * 5, torch.float64)
    with pytest.raises(ValueError, match="sphere"):
        rt.intersect_w_sphere(ray, torch.zeros(3, dtype=torch.float64))
    with pytest.raises(ValueError, match="sphere"):
        rt.intersect_w_sphere(ray, torch.zeros(2, 4, dtype=torch.float64))
    with pytest.raises(ValueError, match="center"):
        rt.define_sphere(center=[0.0, 0.0], radius=[1.0])
    with pytest.raises(ValueError, match="radius"):
        core.Sphere([0.0, 0.0, 0.0], -1.0)
    with pytest.raises(ValueError, match="center"):
        core.Sphere([0.0, 0.0], 1.0)
    with pytest.raises(ValueError, match="Rays.origin"):
        core.Rays(torch.zeros(3), torch.zeros(1, 3))
