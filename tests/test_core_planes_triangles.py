"""Planes and triangles: intersect_w_surface, intersect_w_triangle, is_it_on_triangle,
get_triangle_normal, center_of_triangle, define_plane, core.Plane, core.Triangles.

Truths: the ray/plane parameter and the barycentric coordinates solved here in float64
numpy (a 3x3 linear solve, not the kernel's sheared edge functions), the rotation
matrix built here from its formula, and exact (dyadic) constructions for rays and
points exactly on edges and vertices.
"""
import math

import numpy as np
import pytest
import torch

import core
from core import kernels
from core import raytracing as rt
from reference import EPS, unit, to64, rotation_matrix


def ref_triangle(o, d, tri):
    """Solve o + t d = v0 + u (v1 - v0) + v (v2 - v0) in float64.

    Returns (t, barycentric [m, 3] of v0, v1, v2)."""
    o = np.asarray(o, np.float64)
    d = np.asarray(d, np.float64)
    tri = np.asarray(tri, np.float64)
    v0, v1, v2 = tri
    m = o.shape[0]
    a = np.stack([np.broadcast_to(v1 - v0, (m, 3)), np.broadcast_to(v2 - v0, (m, 3)), -d], axis=-1)
    sol = np.linalg.solve(a, (o - v0)[..., None])[..., 0]
    u, v, t = sol[:, 0], sol[:, 1], sol[:, 2]
    return t, np.stack((1 - u - v, u, v), -1)


def ref_normal(tri):
    tri = np.asarray(tri, np.float64)
    return unit(np.cross(tri[..., 1, :] - tri[..., 0, :], tri[..., 2, :] - tri[..., 0, :]))


def rays_tensor(o, d, dtype):
    return torch.tensor(np.stack((np.broadcast_to(o, np.shape(d)), d), 1), dtype=dtype)


SEED_TRIANGLE = [[-5.0, -5.0, 10.0], [5.0, -5.0, 10.0], [0.0, 5.0, 10.0]]


# ----------------------------------------------------------------------------- planes
def test_intersect_w_surface_random(dtype):
    rng = np.random.default_rng(1)
    tri = rng.uniform(-2, 2, (3, 3))
    n = ref_normal(tri)
    m = 200
    o = rng.uniform(-5, 5, (m, 3))
    d = unit(rng.normal(size=(m, 3)))
    ray = rays_tensor(o, d, dtype)
    triangle = torch.tensor(tri, dtype=dtype)
    normal, distance = rt.intersect_w_surface(ray, triangle)
    assert normal.shape == (m, 2, 3) and distance.shape == (m, 1)
    assert normal.dtype == dtype and distance.dtype == dtype
    o64, d64, tri64 = to64(ray[:, 0]), to64(ray[:, 1]), to64(triangle)
    n64 = ref_normal(tri64)
    den = d64 @ n64
    t_ref = ((tri64[0] - o64) @ n64) / den
    ok = np.abs(den) > 0.05
    scale = (np.abs(o64).max(axis=1) + np.abs(tri64).max()) / np.abs(den)
    tol = 64 * EPS[dtype] * scale
    assert np.all(np.abs(to64(distance)[:, 0] - t_ref)[ok] <= tol[ok])
    point = o64 + t_ref[:, None] * d64
    assert np.all(np.abs(to64(normal[:, 0]) - point)[ok] <= (tol * (1 + np.abs(t_ref)))[ok][:, None])
    np.testing.assert_allclose(to64(normal[:, 1]), np.broadcast_to(n64, (m, 3)), atol=16 * EPS[dtype] * 10)
    assert np.all(np.abs(n - n64) < 1e-6)


def test_intersect_w_surface_parallel_gives_nan(dtype):
    triangle = torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, 1.0, 1.0]], dtype=dtype)
    o = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 3.0], [0.5, 0.5, 0.0]])
    d = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    normal, distance = rt.intersect_w_surface(rays_tensor(o, d, dtype), triangle)
    assert bool(torch.isnan(distance[:2]).all())
    assert float(distance[2, 0]) == 1.0
    np.testing.assert_array_equal(to64(normal[2]), [[0.5, 0.5, 1.0], [0.0, 0.0, 1.0]])


def test_intersect_w_surface_ray_starting_on_plane(dtype):
    rng = np.random.default_rng(2)
    triangle = torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, 1.0, 1.0]], dtype=dtype)
    o = np.concatenate([rng.uniform(-3, 3, (20, 2)), np.ones((20, 1))], 1)
    d = unit(rng.normal(size=(20, 3)) + [0, 0, 0.5])
    ray = rays_tensor(o, d, dtype)
    normal, distance = rt.intersect_w_surface(ray, triangle)
    np.testing.assert_array_equal(to64(distance), 0.0)
    assert torch.equal(normal[:, 0], ray[:, 0])
    # The structured plane treats a ray leaving the plane as no hit (not a hit at 0).
    hit = core.Plane(torch.tensor([0.0, 0.0, 1.0], dtype=dtype), [0.0, 0.0, 1.0]).intersect(core.Rays(ray[:, 0], ray[:, 1]))
    assert not bool(hit.mask.any())


# ----------------------------------------------------------------------------- triangles
def test_intersect_w_triangle_against_barycentric_reference(dtype):
    rng = np.random.default_rng(3)
    tri = np.array([[-2.0, -1.5, 0.3], [2.5, -1.0, -0.4], [0.2, 2.2, 0.5]])
    m = 400
    o = rng.uniform(-4, 4, (m, 3)) + [0, 0, 6]
    target = tri[0] + rng.uniform(-0.3, 1.0, (m, 1)) * (tri[1] - tri[0]) + rng.uniform(-0.3, 1.0, (m, 1)) * (tri[2] - tri[0])
    d = unit(target - o)
    d[::7] *= -1  # pointing away: the plane is behind these rays
    ray = rays_tensor(o, d, dtype)
    triangle = torch.tensor(tri, dtype=dtype)
    normal, distance, intersecting_ray, intersecting_normal, check = rt.intersect_w_triangle(ray, triangle)
    assert check.shape == (1, m) and check.dtype == torch.bool
    t_ref, bary = ref_triangle(to64(ray[:, 0]), to64(ray[:, 1]), to64(triangle))
    margin = 1e3 * EPS[dtype]
    clear = (np.abs(bary).min(axis=1) > margin) & (np.abs(t_ref) > margin)
    expected = (bary.min(axis=1) > 0) & (t_ref > 0)
    assert expected[clear].sum() > 50 and (~expected[clear]).sum() > 50
    behind = (bary.min(axis=1) > margin) & (t_ref < -margin)
    assert behind.sum() > 10  # inside the triangle's outline but behind the start: no hits
    np.testing.assert_array_equal(check[0].numpy()[clear], expected[clear])
    k = int(check.sum())
    assert intersecting_ray.shape == (k, 2, 3) and intersecting_normal.shape == (k, 2, 3)
    assert torch.equal(intersecting_ray[:, 1], ray[check[0]][:, 1])
    hits = check[0].numpy()
    point = to64(ray[:, 0]) + t_ref[:, None] * to64(ray[:, 1])
    np.testing.assert_allclose(to64(intersecting_normal[:, 0]), point[hits], atol=1e3 * EPS[dtype])
    np.testing.assert_allclose(to64(intersecting_normal[:, 1]), np.broadcast_to(ref_normal(tri), (k, 3)),
                               atol=1e3 * EPS[dtype])
    np.testing.assert_allclose(to64(distance[:, 0]), t_ref, atol=1e3 * EPS[dtype] * 10)


def _edge_and_vertex_targets():
    v = np.array(SEED_TRIANGLE)
    targets = [v[0], v[1], v[2]]
    for i, j in ((0, 1), (1, 2), (2, 0)):
        for s in (0.25, 0.5, 0.75):
            targets.append(v[i] + s * (v[j] - v[i]))
    return np.array(targets)


# Directions with dyadic slopes, so that the shear of the watertight test is exact.
EXACT_DIRECTIONS = [(0.0, 0.0, 1.0), (0.0, 0.0, -1.0), (2.5, -1.25, 10.0), (-3.0, 2.0, 8.0), (1.0, 0.5, -2.0)]


@pytest.mark.parametrize("direction", EXACT_DIRECTIONS)
def test_hits_exactly_on_edges_and_vertices_count(direction, dtype):
    targets = _edge_and_vertex_targets()
    d = np.broadcast_to(np.array(direction), targets.shape)
    o = targets - d  # the target at t = 1, in exact arithmetic
    ray = rays_tensor(o, d, dtype)
    assert np.array_equal(to64(ray[:, 0]) + to64(ray[:, 1]), targets)  # the construction is exact
    _, distance, _, _, check = rt.intersect_w_triangle(ray, torch.tensor(SEED_TRIANGLE, dtype=dtype))
    assert bool(check.all())
    np.testing.assert_allclose(to64(distance[:, 0]), 1.0, atol=4 * EPS[dtype])
    t, bary, hit = kernels.triangle_intersect(ray[:, 0], ray[:, 1], *torch.tensor(SEED_TRIANGLE, dtype=dtype))
    assert bool(hit.all())
    np.testing.assert_allclose(to64(t), 1.0, atol=4 * EPS[dtype])


@pytest.mark.parametrize("offset, hits", [(1e-3, False), (-1e-3, True)])
def test_just_outside_and_inside_the_edges(offset, hits, dtype):
    """Points a little off each edge midpoint, along the edge's outward normal (in-plane)."""
    v = np.array(SEED_TRIANGLE)
    centroid = v.mean(axis=0)
    targets = []
    for i, j in ((0, 1), (1, 2), (2, 0)):
        mid = (v[i] + v[j]) / 2
        edge = v[j] - v[i]
        outward = unit(np.cross(edge, [0, 0, 1.0]))
        if outward @ (mid - centroid) < 0:
            outward = -outward
        targets.append(mid + offset * outward)
    targets = np.array(targets)
    d = np.broadcast_to([0.3, -0.2, 1.0], targets.shape)
    ray = rays_tensor(targets - 4 * d, d, dtype)
    _, _, _, _, check = rt.intersect_w_triangle(ray, torch.tensor(SEED_TRIANGLE, dtype=dtype))
    assert bool((check == hits).all())


def test_hit_behind_start_and_start_on_triangle_are_not_hits(dtype):
    triangle = torch.tensor(SEED_TRIANGLE, dtype=dtype)
    o = np.array([[0.0, 0.0, 20.0], [0.0, 0.0, 20.0], [0.0, 0.0, 0.0], [0.5, -1.0, 10.0], [0.5, -1.0, 10.0]])
    d = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.6, -0.8]])
    _, distance, _, _, check = rt.intersect_w_triangle(rays_tensor(o, d, dtype), triangle)
    assert check[0].tolist() == [False, True, True, False, False]
    # The plane distances are still reported, signed along the ray (Odak's convention).
    np.testing.assert_allclose(to64(distance[:3, 0]), [-10.0, 10.0, 10.0])


DEGENERATE = [
    [[0.0, 0.0, 10.0], [1.0, 1.0, 10.0], [2.0, 2.0, 10.0]],   # collinear
    [[0.0, 0.0, 10.0], [0.0, 0.0, 10.0], [1.0, 0.0, 10.0]],   # repeated vertex
    [[0.5, 0.5, 10.0], [0.5, 0.5, 10.0], [0.5, 0.5, 10.0]],   # a point
]


@pytest.mark.parametrize("triangle", DEGENERATE)
def test_degenerate_triangles_never_hit_and_keep_gradients_finite(triangle, dtype):
    tri = np.array(triangle)
    targets = np.concatenate([tri, (tri[0] + tri[2])[None] / 2, (tri[0] + tri[1])[None] / 2, [[0.25, 0.0, 10.0]]])
    d = np.broadcast_to([0.0, 0.0, 1.0], targets.shape)
    o = torch.tensor(targets - 5 * d, dtype=dtype, requires_grad=True)
    direction = torch.tensor(d, dtype=dtype, requires_grad=True)
    vertices = torch.tensor(tri, dtype=dtype, requires_grad=True)
    t, bary, hit = kernels.triangle_intersect(o, direction, vertices[0], vertices[1], vertices[2])
    assert not bool(hit.any())
    loss = torch.where(hit, t, torch.zeros_like(t)).sum() + bary.sum()
    loss.backward()
    for g in (o.grad, direction.grad, vertices.grad):
        assert bool(torch.isfinite(g).all())
    # The Odak API: no hit, and a loss over the (no) hitting rays has finite gradients.
    o.grad = direction.grad = vertices.grad = None
    ray = torch.stack((o, direction), 1)
    _, _, intersecting_ray, intersecting_normal, check = rt.intersect_w_triangle(ray, vertices)
    assert not bool(check.any()) and intersecting_ray.shape[0] == 0
    (intersecting_ray.sum() + intersecting_normal.sum()).backward()
    for g in (o.grad, direction.grad, vertices.grad):
        assert g is not None and bool(torch.isfinite(g).all())


def _fan(center, ring, plane_basis):
    """A closed fan of triangles around `center` through the ring points (2-D coordinates
    mapped into 3-D by plane_basis = (origin, e1, e2))."""
    origin, e1, e2 = plane_basis
    to3 = lambda p: origin + p[0] * e1 + p[1] * e2
    c = to3(center)
    return np.array([[c, to3(ring[i]), to3(ring[(i + 1) % len(ring)])] for i in range(len(ring))])


def test_watertight_fan_and_shared_edges(dtype):
    """Rays through the shared vertex of a closed fan, or through a point on a shared
    edge, with generic (non-dyadic) directions, hit at least one of the triangles."""
    rng = np.random.default_rng(4)
    basis = (np.array([0.3, -0.2, 1.0]), unit([1.0, 0.1, 0.2]), unit(np.cross([0.2, 0.1, 1.0], [1.0, 0.1, 0.2])))
    angles = np.linspace(0, 2 * np.pi, 8)[:-1] + rng.uniform(-0.3, 0.3, 7)
    ring = np.stack((np.cos(angles), np.sin(angles)), 1) * rng.uniform(1.0, 2.0, (7, 1))
    fan = _fan(np.zeros(2), ring, basis)
    fan_t = torch.tensor(fan, dtype=dtype)
    normal = ref_normal(fan[0])
    m = 300
    d = unit(rng.normal(size=(m, 3)))
    d = np.where((d @ normal)[:, None] > 0, -d, d)
    d = d[np.abs(d @ normal) > 0.3][:200]
    vertex = fan_t[0, 0].double().numpy()
    targets = [np.broadcast_to(vertex, d.shape)]
    for i in range(7):  # points on each spoke (shared by triangles i-1 and i)
        s = rng.uniform(0.05, 0.95, (d.shape[0], 1))
        targets.append(vertex + s * (to64(fan_t[i, 1]) - vertex))
    for target in targets:
        ray = rays_tensor(target - 3 * d, d, dtype)
        any_hit = torch.zeros(d.shape[0], dtype=torch.bool)
        for triangle in fan_t:
            any_hit |= rt.intersect_w_triangle(ray, triangle)[4][0]
        assert bool(any_hit.all())


# ----------------------------------------------------------------------------- is_it_on_triangle
def test_is_it_on_triangle_interior_and_exterior(dtype):
    rng = np.random.default_rng(5)
    for _ in range(5):
        tri = rng.uniform(-3, 3, (3, 3))
        uv = rng.uniform(-0.5, 1.5, (300, 2))
        points = tri[0] + uv[:, :1] * (tri[1] - tri[0]) + uv[:, 1:] * (tri[2] - tri[0])
        bary = np.stack((1 - uv.sum(1), uv[:, 0], uv[:, 1]), 1)
        clear = np.abs(bary).min(axis=1) > 1e-4
        got = rt.is_it_on_triangle(torch.tensor(points, dtype=dtype), torch.tensor(tri, dtype=dtype))
        assert got.shape == (300,) and got.dtype == torch.bool
        np.testing.assert_array_equal(got.numpy()[clear], (bary.min(axis=1) > 0)[clear])


def _grid_mesh(n, lift, flip_some):
    """Triangles of an n x n grid of unit cells, diagonals alternating; 3-D by `lift`."""
    triangles = []
    for i in range(n):
        for j in range(n):
            a, b, c, d = (i, j), (i + 1, j), (i + 1, j + 1), (i, j + 1)
            pair = [(a, b, c), (a, c, d)] if (i + j) % 2 == 0 else [(a, b, d), (b, c, d)]
            for k, tri in enumerate(pair):
                if flip_some and (i + 2 * j + k) % 3 == 0:
                    tri = tri[::-1]  # mixed windings
                triangles.append([lift(*p) for p in tri])
    return np.array(triangles, np.float64)


LIFTS = {
    "z-plane": lambda x, y: (x, y, 2.0),
    "tilted": lambda x, y: (x, y, 0.25 * x + 0.5 * y - 1.0),
    "steep": lambda x, y: (0.5 * x - 0.25 * y, x, y),
}


@pytest.mark.parametrize("lift", list(LIFTS))
@pytest.mark.parametrize("flip_some", [False, True])
def test_points_on_shared_edges_and_vertices_count_once(lift, flip_some, dtype):
    n = 4
    mesh = _grid_mesh(n, LIFTS[lift], flip_some)
    # Exact points: every vertex, edge and interior point on a 1/4 grid, strictly inside.
    ticks = np.arange(1, 4 * n) / 4.0
    xy = np.array([(x, y) for x in ticks for y in ticks])
    # Generic points near the shared edges: rounded points on the segments (within an ulp).
    rng = np.random.default_rng(6)
    s = rng.uniform(0, 1, 400)
    start = rng.integers(1, n, (400, 2)).astype(np.float64)
    along_x = np.stack((start[:, 0] + s - 0.5, start[:, 1]), 1)
    diagonal = np.stack((start[:, 0] - 1 + s, start[:, 1] - 1 + s), 1)  # cells with (i+j) even
    keep = ((start[:, 0] - 1 + start[:, 1] - 1) % 2 == 0)
    xy = np.concatenate([xy, along_x, diagonal[keep]])
    points = np.array([LIFTS[lift](x, y) for x, y in xy])
    points_t = torch.tensor(points, dtype=dtype)
    counts = torch.zeros(len(points), dtype=torch.long)
    for tri in mesh:
        counts += rt.is_it_on_triangle(points_t, torch.tensor(tri, dtype=dtype)).long()
    assert bool((counts == 1).all()), f"{int((counts != 1).sum())} of {len(counts)} points not counted exactly once"


def test_points_near_a_generic_shared_edge_count_once(dtype):
    """Two triangles ABC and ACD with D across AC, all at generic float coordinates, and
    points on AC rounded to the dtype (so within an ulp of the edge, on either side):
    each lies in exactly one of the two triangles."""
    rng = np.random.default_rng(15)
    npdt = np.float32 if dtype == torch.float32 else np.float64
    bad = 0
    for _ in range(40):
        a, c, b = rng.normal(size=(3, 2))
        d = a + c - b  # across the diagonal AC
        z = rng.normal()
        lift = lambda p: np.array([p[0], p[1], z])
        t1 = torch.tensor(np.array([lift(a), lift(b), lift(c)]), dtype=dtype)
        t2 = torch.tensor(np.array([lift(a), lift(c), lift(d)]), dtype=dtype)
        a32, c32 = to64(t1[0]), to64(t1[2])
        s = rng.uniform(0.02, 0.98, (50, 1))
        points = torch.tensor((a32 + s * (c32 - a32)).astype(npdt), dtype=dtype)
        counts = rt.is_it_on_triangle(points, t1).long() + rt.is_it_on_triangle(points, t2).long()
        bad += int((counts != 1).sum())
    assert bad == 0


@pytest.mark.parametrize("seed", [7, 8, 9])
def test_vertex_of_a_closed_fan_counts_once(seed, dtype):
    rng = np.random.default_rng(seed)
    k = int(rng.integers(3, 9))
    angles = np.linspace(0, 2 * np.pi, k + 1)[:-1] + rng.uniform(-0.4, 0.4, k) * (2 * np.pi / k) / 2
    ring = np.stack((np.cos(angles), np.sin(angles)), 1) * rng.uniform(0.5, 2.0, (k, 1))
    basis = (rng.uniform(-2, 2, 3), unit([1.0, 0.2, -0.1]), unit(np.cross([0.1, 0.2, 1.0], [1.0, 0.2, -0.1])))
    fan = _fan(np.zeros(2), ring, basis)
    fan[1::2] = fan[1::2, ::-1]  # mixed windings
    fan_t = torch.tensor(fan, dtype=dtype)
    vertex = fan_t[0, 0] if seed % 2 else fan_t[1, 2]  # the shared vertex, exactly as stored
    assert all(bool((tri == vertex).all(-1).any()) for tri in fan_t)
    count = sum(int(rt.is_it_on_triangle(vertex, tri)[0]) for tri in fan_t)
    assert count == 1


def test_axis_aligned_fan_vertex_counts_once(dtype):
    ring = [(1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1)]
    fan = np.array([[(0.0, 0.0, 0.0), (*ring[i], 0.0), (*ring[(i + 1) % 8], 0.0)] for i in range(8)], np.float64)
    count = sum(int(rt.is_it_on_triangle(torch.zeros(3, dtype=dtype), torch.tensor(t, dtype=dtype))[0]) for t in fan)
    assert count == 1


# ----------------------------------------------------------------------------- normals, centres, planes
def test_get_triangle_normal_and_centroid(dtype):
    rng = np.random.default_rng(10)
    tris = rng.uniform(-3, 3, (20, 3, 3))
    out = rt.get_triangle_normal(torch.tensor(tris, dtype=dtype))
    assert out.shape == (20, 2, 3) and out.dtype == dtype
    np.testing.assert_allclose(to64(out[:, 0]), tris.mean(axis=1), atol=16 * EPS[dtype] * 3)
    np.testing.assert_allclose(to64(out[:, 1]), ref_normal(tris), atol=1e3 * EPS[dtype])
    single = rt.get_triangle_normal(torch.tensor(tris[0], dtype=dtype))
    assert single.shape == (2, 3)
    np.testing.assert_allclose(to64(single), to64(out[0]), atol=0)
    given = rt.get_triangle_normal(torch.tensor(tris[0], dtype=dtype), triangle_center=torch.tensor([1.0, 2.0, 3.0], dtype=dtype))
    np.testing.assert_array_equal(to64(given[0]), [1.0, 2.0, 3.0])
    # Right-hand rule over the vertex order.
    ccw = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], dtype=dtype)
    np.testing.assert_array_equal(to64(rt.get_triangle_normal(ccw)[1]), [0.0, 0.0, 1.0])
    np.testing.assert_array_equal(to64(rt.get_triangle_normal(ccw.flip(0))[1]), [0.0, 0.0, -1.0])
    np.testing.assert_array_equal(to64(rt.get_triangle_normal(ccw[[1, 2, 0]])[1]), [0.0, 0.0, 1.0])


def test_center_of_triangle(dtype):
    rng = np.random.default_rng(11)
    tris = rng.uniform(-3, 3, (5, 3, 3))
    c = rt.center_of_triangle(torch.tensor(tris, dtype=dtype))
    assert c.shape == (5, 3) and c.dtype == dtype
    np.testing.assert_allclose(to64(c), tris.mean(axis=1), atol=16 * EPS[dtype] * 3)
    single = rt.center_of_triangle(torch.tensor(SEED_TRIANGLE, dtype=dtype))
    assert single.shape == (3,)
    np.testing.assert_allclose(to64(single), [0.0, -5.0 / 3.0, 10.0], atol=8 * EPS[dtype] * 10)


def test_define_plane(dtype):
    rng = np.random.default_rng(12)
    point = torch.tensor([0.3, -1.2, 2.5], dtype=dtype)
    plane = rt.define_plane(point)
    assert plane.shape == (3, 3) and plane.dtype == dtype
    np.testing.assert_allclose(ref_normal(to64(plane)), [0.0, 0.0, 1.0], atol=16 * EPS[dtype])
    np.testing.assert_allclose(to64(plane)[:, 2], 2.5, atol=0)
    assert abs(float(ref_triangle(to64(point)[None] + [[0, 0, 1.0]], np.array([[0, 0, -1.0]]), to64(plane))[0][0]) - 1.0) < 1e-5
    for _ in range(5):
        angles = rng.uniform(-90, 90, 3)
        plane = rt.define_plane(point, angles=torch.tensor(angles, dtype=dtype))
        n = ref_normal(to64(plane))
        np.testing.assert_allclose(n, rotation_matrix(angles) @ [0.0, 0.0, 1.0], atol=1e3 * EPS[dtype])
        # The point lies on the plane.
        assert abs((to64(point) - to64(plane)[0]) @ n) <= 1e3 * EPS[dtype]


# ----------------------------------------------------------------------------- structured surfaces
def test_plane_surface(dtype):
    rng = np.random.default_rng(13)
    p0 = np.array([0.2, -0.1, 0.4])
    normal = np.array([0.3, -0.5, 2.0])  # any length
    m = 200
    o = rng.uniform(-3, 3, (m, 3))
    d = unit(rng.normal(size=(m, 3)))
    d[0] = unit(np.cross(normal, [1.0, 0.0, 0.0]))  # parallel to the plane
    rays = core.Rays(torch.tensor(o, dtype=dtype), torch.tensor(d, dtype=dtype))
    hit = core.Plane(torch.tensor(p0, dtype=dtype), torch.tensor(normal, dtype=dtype)).intersect(rays)
    o64, d64 = to64(rays.origin), to64(rays.direction)
    p64, n64 = to64(torch.tensor(p0, dtype=dtype)), unit(to64(torch.tensor(normal, dtype=dtype)))
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ref = ((p64 - o64) @ n64) / (d64 @ n64)
    clear = np.abs(d64 @ n64) > 0.05
    expected = t_ref > 0
    np.testing.assert_array_equal(hit.mask.numpy()[clear], expected[clear])
    assert not bool(hit.mask[0]) and math.isinf(float(hit.t[0]))
    sel = clear & expected
    scale = 64 * EPS[dtype] * 10 / np.abs(d64 @ n64)
    assert np.all(np.abs(to64(hit.t) - t_ref)[sel] <= scale[sel])
    assert np.all(np.isinf(to64(hit.t)[clear & ~expected]))
    np.testing.assert_allclose(to64(hit.point)[sel], (o64 + t_ref[:, None] * d64)[sel], atol=1e3 * EPS[dtype] * 10)
    np.testing.assert_allclose(to64(hit.normal)[sel], np.broadcast_to(n64, (sel.sum(), 3)), atol=16 * EPS[dtype])
    np.testing.assert_array_equal(hit.front.numpy()[sel], (d64 @ n64 < 0)[sel])
    np.testing.assert_array_equal(hit.index.numpy(), np.where(hit.mask.numpy(), 0, -1))


def test_triangles_surface_nearest_hit(dtype):
    rng = np.random.default_rng(14)
    T = 12
    centers = rng.uniform(-2, 2, (T, 3))
    tris = centers[:, None, :] + rng.normal(size=(T, 3, 3)) * 1.2
    tris[5] = [[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [2.0, 2.0, 2.0]]  # degenerate: never hit
    m = 300
    o = unit(rng.normal(size=(m, 3))) * 8
    d = unit(rng.uniform(-2.5, 2.5, (m, 3)) - o)
    tris_t = torch.tensor(tris, dtype=dtype)
    rays = core.Rays(torch.tensor(o, dtype=dtype), torch.tensor(d, dtype=dtype))
    hit = core.Triangles(tris_t).intersect(rays)
    o64, d64, tri64 = to64(rays.origin), to64(rays.direction), to64(tris_t)
    ts = np.full((m, T), np.inf)
    ambiguous = np.zeros(m, bool)
    for i in range(T):
        if i == 5:
            continue
        t, bary = ref_triangle(o64, d64, tri64[i])
        inside = (bary.min(axis=1) > 0) & (t > 0)
        ts[:, i] = np.where(inside, t, np.inf)
        ambiguous |= np.abs(bary).min(axis=1) < 1e-4
    best = ts.argmin(axis=1)
    best_t = ts.min(axis=1)
    sorted_t = np.sort(ts, axis=1)
    with np.errstate(invalid="ignore"):
        ambiguous |= (sorted_t[:, 1] - sorted_t[:, 0]) < 1e-4
    clear = ~ambiguous
    expected_hit = np.isfinite(best_t)
    assert expected_hit[clear].sum() > 30 and (~expected_hit[clear]).sum() > 30
    np.testing.assert_array_equal(hit.mask.numpy()[clear], expected_hit[clear])
    sel = clear & expected_hit
    np.testing.assert_array_equal(hit.index.numpy()[sel], best[sel])
    np.testing.assert_array_equal(hit.index.numpy()[clear & ~expected_hit], -1)
    assert not bool((hit.index == 5).any())
    np.testing.assert_allclose(to64(hit.t)[sel], best_t[sel], atol=1e3 * EPS[dtype] * 10)
    np.testing.assert_allclose(to64(hit.point)[sel], (o64 + best_t[:, None] * d64)[sel], atol=1e3 * EPS[dtype] * 10)
    normals = ref_normal(tri64[best[sel]])
    np.testing.assert_allclose(to64(hit.normal)[sel], normals, atol=1e3 * EPS[dtype])
    np.testing.assert_array_equal(hit.front.numpy()[sel], np.einsum("ij,ij->i", d64[sel], normals) < 0)


# ----------------------------------------------------------------------------- bad input
def test_bad_input_names_the_argument():
    ray = torch.zeros(4, 2, 3)
    ray[:, 1, 2] = 1
    with pytest.raises(ValueError, match="triangle"):
        rt.intersect_w_triangle(ray, torch.zeros(2, 3, 3))
    with pytest.raises(ValueError, match="triangle"):
        rt.intersect_w_triangle(ray, torch.zeros(3, 4))
    with pytest.raises(ValueError, match="points"):
        rt.intersect_w_surface(ray, torch.zeros(4, 3))
    with pytest.raises(ValueError, match="ray"):
        rt.intersect_w_surface(torch.zeros(4, 3), torch.zeros(3, 3))
    with pytest.raises(ValueError, match="point_to_check"):
        rt.is_it_on_triangle(torch.zeros(4, 2), torch.zeros(3, 3))
    with pytest.raises(ValueError, match="triangle"):
        rt.get_triangle_normal(torch.zeros(3, 4))
    with pytest.raises(ValueError, match="point"):
        rt.define_plane(torch.zeros(2))
    with pytest.raises(ValueError, match="normal"):
        core.Plane([0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="triangles"):
        core.Triangles(torch.zeros(2, 4, 3))
