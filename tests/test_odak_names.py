"""The rest of Odak's `learn.raytracing` names (and `learn.tools.load_image`), each
against a reference computed here: analytic geometry, or float64 numpy formulas written
in this file (ray/plane, Moller-Trumbore, barycentric coordinates, rotation matrices).
"""
import inspect
import re
import struct
import zlib

import numpy as np
import pytest
import torch
from PIL import Image

from core import raytracing as rt
from core import tools


def rot(angles):
    """Rz @ Ry @ Rx for angles in degrees (X applied first), numpy float64."""
    a, b, c = np.deg2rad(np.asarray(angles, float))
    x = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    y = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    z = np.array([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])
    return z @ y @ x


def np64(t):
    return t.detach().to(torch.float64).numpy()


# Odak 0.2.7's public names with their parameters and defaults (read from its source).
ODAK_SIGNATURES = {
    "create_ray": "xyz, abg, direction=False",
    "create_ray_from_two_points": "x0y0z0, x1y1z1",
    "create_ray_from_all_pairs": "x0y0z0, x1y1z1",
    "create_ray_from_grid_w_luminous_angle": "center, size, no, tilt, num_ray_per_light, angle_limit",
    "create_ray_from_point_w_luminous_angle": "origin, num_ray, tilt, angle_limit",
    "propagate_ray": "ray, distance",
    "get_points_along_a_ray_segment": "ray, distances",
    "refract": "vector, normvector, n1, n2, error=0.01",
    "reflect": "input_ray, normal",
    "intersect_w_sphere": "ray, sphere, learning_rate, number_of_steps, error_threshold",
    "intersect_w_triangle": "ray, triangle",
    "intersect_w_triangle_batch": "ray, triangle",
    "intersect_w_surface": "ray, points",
    "intersect_w_surface_batch": "ray, triangle",
    "get_triangle_normal": "triangle, triangle_center=None",
    "get_sphere_normal_torch": "point, sphere",
    "intersect_w_circle": "ray, circle",
    "define_plane": "point, angles",
    "define_plane_mesh": "number_of_meshes=[10, 10], size=[1.0, 1.0], angles, offset",
    "center_of_triangle": "triangle",
    "is_it_on_triangle": "point_to_check, triangle",
    "is_it_on_triangle_batch": "point_to_check, triangle",
    "define_sphere": "center, radius",
    "define_circle": "center, radius, angles",
    "planar_mesh": "size=[1.0, 1.0], number_of_meshes=[10, 10], angles, offset, device, heights=None",
    "detector": "colors=3, center, tilt, size, resolution, device",
    "grid_sample": "no=[10, 10], size=[100.0, 100.0], center=[0.0, 0.0, 0.0], angles=[0.0, 0.0, 0.0]",
    "rotate_points": "point, angles, mode='XYZ', origin, offset",
}


@pytest.mark.parametrize("name", sorted(ODAK_SIGNATURES))
def test_every_odak_name_is_here_with_its_parameters_and_plain_defaults(name):
    value = getattr(rt, name)
    params = inspect.signature(value.__init__ if inspect.isclass(value) else value).parameters
    params = [p for p in params.values() if p.name != "self"]
    for spec, param in zip(re.split(r", (?![^\[]*\])", ODAK_SIGNATURES[name]), params, strict=True):
        pname, _, default = spec.partition("=")
        assert param.name == pname
        if default:  # defaults that are plain values in Odak (tensor defaults are given as lists here)
            assert repr(param.default) == default


# create_ray_from_all_pairs

def test_all_pairs_order_directions_and_shapes():
    start = torch.tensor([[0.0, 0.0, 0.0], [1.0, 2.0, 0.0]], dtype=torch.float64)
    end = torch.tensor([[0.0, 0.0, 5.0], [3.0, 0.0, 1.0], [1.0, 2.0, 0.0]], dtype=torch.float64)
    rays = rt.create_ray_from_all_pairs(start, end)
    assert rays.shape == (6, 2, 3)
    for i in range(2):
        for j in range(3):
            delta = np64(end[j] - start[i])
            k = i * 3 + j
            np.testing.assert_allclose(np64(rays[k, 0]), np64(start[i]))
            if np.linalg.norm(delta) == 0:
                assert torch.isnan(rays[k, 1]).all()  # coincident points, as create_ray_from_two_points
            else:
                np.testing.assert_allclose(np64(rays[k, 1]), delta / np.linalg.norm(delta), atol=1e-15)
    assert rt.create_ray_from_all_pairs(torch.zeros(3), end).shape == (3, 2, 3)  # [3] vs [m, 3]
    assert rt.create_ray_from_all_pairs(start, torch.tensor([[0.0, 0.0, 1.0]])).shape == (2, 2, 3)


def test_all_pairs_gradients():
    start = torch.tensor([[0.1, 0.2, 0.0], [1.0, 2.0, -1.0]], dtype=torch.float64, requires_grad=True)
    end = torch.tensor([[0.0, 0.3, 5.0], [3.0, 0.0, 1.0]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(rt.create_ray_from_all_pairs, (start, end))


# The luminous-angle generators (cone sources)

@pytest.mark.parametrize("tilt, limit", [([0, 0, 0], 15.0), ([15, 0, 0], 15), ([30, -40, 70], 5.0), ([0, 90, 0], 60.0)])
def test_point_with_luminous_angle_fills_the_cone_about_the_tilted_axis(tilt, limit):
    rays = rt.create_ray_from_point_w_luminous_angle(origin=torch.tensor([1, 2, 3]), num_ray=500,
                                                    tilt=torch.tensor(tilt), angle_limit=limit)
    assert rays.shape == (500, 2, 3) and rays.dtype == torch.get_default_dtype()
    np.testing.assert_allclose(np64(rays[:, 0]), np.tile([1.0, 2.0, 3.0], (500, 1)))
    d = np64(rays[:, 1])
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-6)
    axis = rot(tilt) @ np.array([0.0, 0.0, 1.0])
    angle = np.degrees(np.arccos(np.clip(d @ axis, -1, 1)))
    assert angle.max() <= limit + 1e-3  # within angle_limit (Odak's reach 2 cos - 1 beyond it)
    assert angle.max() >= 0.95 * limit  # and fill it
    # Even in solid angle: half the rays within the half-solid-angle cone.
    half = np.degrees(np.arccos(1 - (1 - np.cos(np.radians(limit))) / 2))
    assert abs((angle <= half).mean() - 0.5) < 0.01
    np.testing.assert_allclose(d.mean(0) / np.linalg.norm(d.mean(0)), axis, atol=2e-3)
    again = rt.create_ray_from_point_w_luminous_angle(torch.tensor([1, 2, 3]), 500, torch.tensor(tilt), limit)
    assert torch.equal(again, rays)


def test_point_with_luminous_angle_edge_cases():
    axis = rot([10, 20, 0]) @ np.array([0.0, 0.0, 1.0])
    rays = rt.create_ray_from_point_w_luminous_angle(torch.zeros(1, 3), 4, torch.tensor([10.0, 20.0, 0.0]), 0.0)
    np.testing.assert_allclose(np64(rays[:, 1]), np.tile(axis, (4, 1)), atol=1e-6)
    origin = torch.tensor([0.5, 0.0, 0.0], dtype=torch.float64, requires_grad=True)
    rays = rt.create_ray_from_point_w_luminous_angle(origin, 8, [0.0, 0.0, 0.0], torch.tensor(10.0))
    assert rays.dtype == torch.float64
    rays[:, 0].sum().backward()
    np.testing.assert_allclose(origin.grad.numpy(), [8.0, 8.0, 8.0])
    with pytest.raises(ValueError, match="angle_limit"):
        rt.create_ray_from_point_w_luminous_angle(torch.zeros(3), 4, torch.zeros(3), 200.0)
    with pytest.raises(ValueError, match="num_ray"):
        rt.create_ray_from_point_w_luminous_angle(torch.zeros(3), 2.5, torch.zeros(3), 10.0)


def test_grid_with_luminous_angle_origins_order_and_cones():
    center, size, no, tilt = [1.0, -1.0, 2.0], [2.0, 4.0], [2, 3], [15.0, 0.0, 30.0]
    rays = rt.create_ray_from_grid_w_luminous_angle(center=torch.tensor(center), size=size, no=no,
                                                    tilt=torch.tensor(tilt), num_ray_per_light=10, angle_limit=15)
    lights = 6
    assert rays.shape == (10 * lights, 2, 3)
    x, y = np.meshgrid(np.linspace(-1, 1, 2), np.linspace(-2, 2, 3), indexing="ij")
    grid = np.stack((x.ravel(), y.ravel(), np.zeros(6)), 1) @ rot(tilt).T + center
    axis = rot(tilt) @ np.array([0.0, 0.0, 1.0])
    d = np64(rays[:, 1])
    for r in range(10):
        np.testing.assert_allclose(np64(rays[r * lights:(r + 1) * lights, 0]), grid, atol=1e-6)  # ray r * L + l: light l
        np.testing.assert_allclose(d[r * lights:(r + 1) * lights], np.tile(d[r * lights], (lights, 1)), atol=1e-7)
    assert np.degrees(np.arccos(np.clip(d @ axis, -1, 1))).max() <= 15 + 1e-3
    c = torch.tensor(center, requires_grad=True)
    rt.create_ray_from_grid_w_luminous_angle(c, size, no, torch.tensor(tilt), 3, 5.0)[:, 0, 2].sum().backward()
    np.testing.assert_allclose(c.grad.numpy(), [0.0, 0.0, 18.0])


# get_points_along_a_ray_segment

def test_points_along_a_ray_segment_shapes_values_gradients():
    ray = rt.create_ray_from_two_points(torch.tensor([[0.0, 0.0, 0.0]]), torch.tensor([[5.0, 5.0, 5.0]]))
    distances = torch.linspace(0.0, 10.0, 10)
    points = rt.get_points_along_a_ray_segment(ray=ray, distances=distances)
    assert points.shape == (10, 3)
    np.testing.assert_allclose(np64(points), np.outer(np.linspace(0, 10, 10), np.ones(3) / np.sqrt(3)), atol=1e-5)
    assert torch.equal(rt.get_points_along_a_ray_segment(ray[0], distances), points)  # [2, 3] vs [1, 2, 3]
    assert torch.equal(rt.get_points_along_a_ray_segment(ray, distances.unsqueeze(0)), points)  # [1, d]
    o = torch.tensor([[0.0, 1.0, 2.0], [3.0, 0.0, 0.0]], dtype=torch.float64, requires_grad=True)
    rays = torch.stack((o, torch.tensor([[0.0, 0.0, 1.0], [0.6, 0.8, 0.0]], dtype=torch.float64)), 1)
    batch = rt.get_points_along_a_ray_segment(rays, torch.tensor([1.0, 2.0], dtype=torch.float64))
    assert batch.shape == (2, 2, 3)
    np.testing.assert_allclose(np64(batch[1, 1]), [3 + 1.2, 1.6, 0.0])
    per_ray = rt.get_points_along_a_ray_segment(rays, torch.tensor([[1.0], [5.0]], dtype=torch.float64))
    np.testing.assert_allclose(np64(per_ray[:, 0]), [[0, 1, 3], [6, 4, 0]])
    per_ray.sum().backward()
    np.testing.assert_allclose(o.grad.numpy(), np.ones((2, 3)))


# Spheres and circles

def test_sphere_normal_points_outward_for_every_input_shape():
    sphere = torch.tensor([1.0, 2.0, 3.0, 2.0], dtype=torch.float64)
    points = torch.tensor([[3.0, 2.0, 3.0], [1.0, 2.0, 1.0], [1 + 2 ** 0.5, 2 + 2 ** 0.5, 3.0]], dtype=torch.float64)
    for s in (sphere, sphere.unsqueeze(0), sphere.expand(3, 4)):
        normal = rt.get_sphere_normal_torch(points, s)
        assert normal.shape == (3, 2, 3)
        np.testing.assert_allclose(np64(normal[:, 0]), np64(points))
        expected = (np64(points) - [1, 2, 3]) / 2.0
        np.testing.assert_allclose(np64(normal[:, 1]), expected, atol=1e-15)
    assert rt.get_sphere_normal_torch(points[0], sphere).shape == (1, 2, 3)


def test_circle_hits_misses_behind_parallel_and_gradients():
    circle = rt.define_circle(center=torch.tensor([0.0, 0.0, 10.0]), radius=3.0, angles=torch.tensor([0.0, 0.0, 0.0]))
    assert len(circle) == 3 and circle[0].shape == (3, 3) and circle[2].shape == (1,)
    o = torch.tensor([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 2.9, 5.0], [5.0, 0.0, 0.0], [0.0, 0.0, 20.0],
                      [0.0, 0.0, 0.0]], dtype=torch.float64, requires_grad=True)
    d = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.6, 0.8], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0],
                      [1.0, 0.0, 0.0]], dtype=torch.float64)
    normal, distance = rt.intersect_w_circle(torch.stack((o, d), 1), circle)
    assert normal.shape == (6, 2, 3) and distance.shape == (6, 1)
    # inside (t = 10), inside off-axis (t = 10 / 0.8, hit at (2, 7.5)? no: y = 7.5 > 3 -> miss),
    # inside at r = 2.9, outside (r = 5), behind the start, parallel: all misses give 0.
    expected = [10.0, 0.0, 5.0, 0.0, 0.0, 0.0]
    np.testing.assert_allclose(np64(distance[:, 0]), expected)
    distance.sum().backward()
    assert torch.isfinite(o.grad).all()
    np.testing.assert_allclose(o.grad.numpy()[[0, 2]], [[0, 0, -1], [0, 0, -1]])
    single, dist = rt.intersect_w_circle(torch.stack((o[0], d[0])).detach(), circle)
    assert single.shape == (2, 3) and float(dist) == 10.0
    tilted = rt.define_circle(torch.tensor([0.0, 0.0, 10.0]), 3.0, torch.tensor([0.0, 90.0, 0.0]))
    _, dist = rt.intersect_w_circle(torch.tensor([[[-5.0, 0.0, 11.0], [1.0, 0.0, 0.0]]]), tilted)
    assert float(dist) == pytest.approx(5.0)


# Plane meshes and the batch triangle tests

def test_define_plane_mesh_tiles_the_plane_once():
    n0, n1, size = 4, 3, [2.0, 1.5]
    tris = rt.define_plane_mesh(number_of_meshes=[n0, n1], size=size)
    assert tris.shape == (2 * n0 * n1, 3, 3)
    t = np64(tris)
    cross = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    np.testing.assert_allclose(cross / np.linalg.norm(cross, axis=1, keepdims=True), np.tile([0, 0, 1.0], (24, 1)), atol=1e-6)
    np.testing.assert_allclose(0.5 * np.linalg.norm(cross, axis=1).sum(), 3.0, rtol=1e-6)
    # The first half holds the triangles at each square's (-x, -y) corner.
    corner = t[:n0 * n1].min(1)
    np.testing.assert_allclose(t[:n0 * n1].reshape(-1, 3).min(0)[:2], [-1.0, -0.75], atol=1e-6)
    assert np.all(np.isclose(t[:n0 * n1], corner[:, None]).all(-1).any(-1))
    rng = np.random.default_rng(1)
    points = np.column_stack((rng.uniform(-1, 1, 400), rng.uniform(-0.75, 0.75, 400), np.zeros(400)))
    # Grid lines and shared vertices too: each point in exactly one triangle.
    xs, ys = np.meshgrid(np.linspace(-1, 1, n0 + 1)[1:-1], np.linspace(-0.75, 0.75, n1 + 1)[1:-1])
    points = np.vstack((points, np.column_stack((xs.ravel(), ys.ravel(), np.zeros(xs.size)))))
    inside = rt.is_it_on_triangle_batch(torch.tensor(points, dtype=torch.float32), tris)
    assert inside.shape == (24, len(points))
    assert (inside.sum(0) == 1).all()
    moved = rt.define_plane_mesh([n0, n1], size, angles=[0.0, 90.0, 0.0], offset=torch.tensor([[0.0, 0.0, 5.0]]))
    np.testing.assert_allclose(np64(moved).reshape(-1, 3), t.reshape(-1, 3) @ rot([0, 90, 0]).T + [0, 0, 5], atol=1e-6)
    per = torch.arange(24.0).unsqueeze(1) * torch.tensor([[0.0, 0.0, 1.0]])
    np.testing.assert_allclose(np64(rt.define_plane_mesh([n0, n1], size, offset=per))[:, :, 2], np.repeat(np.arange(24.0)[:, None], 3, 1))


def _random_triangles(rng, count, z_range=(2.0, 6.0)):
    centers = np.column_stack((rng.uniform(-2, 2, count), rng.uniform(-2, 2, count), rng.uniform(*z_range, count)))
    return centers[:, None, :] + rng.normal(0, 1.0, (count, 3, 3))


def test_is_it_on_triangle_batch_agrees_with_the_single_test_and_barycentric_coordinates():
    rng = np.random.default_rng(2)
    tris = _random_triangles(rng, 12)
    points = rng.normal(0, 2, (12, 50, 3))
    # Put the points onto each triangle's plane.
    n = np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    points -= ((points - tris[:, None, 0]) * n[:, None]).sum(-1, keepdims=True) * n[:, None]
    result = rt.is_it_on_triangle_batch(torch.tensor(points), torch.tensor(tris))
    assert result.shape == (12, 50)
    for k in range(12):
        assert torch.equal(result[k], rt.is_it_on_triangle(torch.tensor(points[k]), torch.tensor(tris[k])))
        a, b, c = tris[k]
        m = np.column_stack((b - a, c - a))
        uv, *_ = np.linalg.lstsq(m, (points[k] - a).T, rcond=None)
        u, v = uv
        clear = np.minimum(np.minimum(u, v), 1 - u - v)
        far = np.abs(clear) > 1e-9
        assert np.array_equal(result[k].numpy()[far], (clear > 0)[far])
    same = rt.is_it_on_triangle_batch(torch.tensor(points[0]), torch.tensor(tris))  # [n, 3]: the same points for all
    assert same.shape == (12, 50) and torch.equal(same[0], result[0])
    assert rt.is_it_on_triangle_batch(torch.tensor(points[0, 0]), torch.tensor(tris[0])).shape == (1, 1)
    flat = torch.tensor([[[0.0, 0, 0], [1, 1, 1], [2, 2, 2]]])
    assert not rt.is_it_on_triangle_batch(torch.tensor([[1.0, 1.0, 1.0]]), flat).any()


def pair_reference(o, d, tri):
    """float64 plane distance and Moller-Trumbore inside/in-front test for one pair."""
    a, b, c = tri
    e1, e2 = b - a, c - a
    n = np.cross(e1, e2)
    den = n @ d
    t_plane = np.nan if den == 0 else n @ (a - o) / den
    p = np.cross(d, e2)
    det = e1 @ p
    if abs(det) < 1e-300:
        return t_plane, False, 0.0
    s = o - a
    u = s @ p / det
    q = np.cross(s, e1)
    v = d @ q / det
    t = e2 @ q / det
    margin = min(u, v, 1 - u - v)
    return t_plane, bool(margin >= 0 and t > 0), margin


def test_intersect_w_surface_batch_against_the_plane_formula():
    rng = np.random.default_rng(3)
    tris = _random_triangles(rng, 7)
    o = rng.normal(0, 1, (30, 3))
    d = rng.normal(0, 1, (30, 3))
    tris[2] = [[0.0, 0.0, 4.0], [1.0, 0.0, 4.0], [0.0, 1.0, 4.0]]
    d[0] = [1.0, 0.5, 0.0]  # parallel to triangle 2
    rays = torch.tensor(np.stack((o, d), 1))
    normal, distance = rt.intersect_w_surface_batch(rays, torch.tensor(tris))
    assert normal.shape == (7, 30, 2, 3) and distance.shape == (7, 30)
    for k in range(7):
        n = np.cross(tris[k, 1] - tris[k, 0], tris[k, 2] - tris[k, 0])
        for j in range(30):
            t, _, _ = pair_reference(o[j], d[j], tris[k])
            if k == 2 and j == 0:
                assert np.isnan(np64(distance[k, j])) and np.isnan(np64(normal[k, j, 0])).all()
                continue
            np.testing.assert_allclose(np64(distance[k, j]), t, rtol=1e-9)
            np.testing.assert_allclose(np64(normal[k, j, 0]), o[j] + t * d[j], rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(np64(normal[k, j, 1]), n / np.linalg.norm(n), atol=1e-12)
    # With autograd on, the same numbers, and the parallel pair puts no NaN into the gradients.
    live = rays.clone().requires_grad_(True)
    grad_normal, grad_distance = rt.intersect_w_surface_batch(live, torch.tensor(tris))
    assert torch.equal(grad_normal.isnan(), normal.isnan()) and torch.equal(grad_distance.isnan(), distance.isnan())
    np.testing.assert_allclose(np64(grad_normal).ravel(), np64(normal).ravel(), rtol=1e-12, equal_nan=True)
    ok = ~grad_distance.isnan()
    (grad_distance[ok].sum() + grad_normal[:, :, 0][ok].sum()).backward()
    assert torch.isfinite(live.grad).all()
    one, dist = rt.intersect_w_surface_batch(rays[5], torch.tensor(tris[1]))  # [2, 3] and [3, 3]
    assert one.shape == (1, 1, 2, 3) and dist.shape == (1, 1)
    np.testing.assert_allclose(np64(dist[0, 0]), np64(distance[1, 5]))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_intersect_w_triangle_batch_against_moller_trumbore(dtype):
    rng = np.random.default_rng(4)
    tris = _random_triangles(rng, 40)
    o = np.column_stack((rng.uniform(-3, 3, 300), rng.uniform(-3, 3, 300), rng.uniform(-2, 8, 300)))
    d = rng.normal(0, 1, (300, 3)) + [0, 0, 1.5]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    rays = torch.tensor(np.stack((o, d), 1), dtype=dtype)
    normal, distance, hit_rays, hit_normals, check = rt.intersect_w_triangle_batch(rays, torch.tensor(tris, dtype=dtype))
    assert normal.shape == (40, 300, 2, 3) and check.shape == (40, 300)
    _, plane_distance = rt.intersect_w_surface_batch(rays, torch.tensor(tris, dtype=dtype))
    assert len(distance) == len(hit_rays) == len(hit_normals) == 40  # one entry per triangle
    clear = 1e-4 if dtype == torch.float32 else 1e-10
    decided = 0
    for k in range(40):
        for j in range(300):
            t, hits, margin = pair_reference(o[j], d[j], tris[k])
            if abs(margin) > clear and abs(t) > clear:
                assert bool(check[k, j]) == hits, (k, j)
                decided += 1
        rows = check[k].nonzero()[:, 0]
        assert torch.equal(hit_rays[k], rays[rows])
        assert torch.equal(hit_normals[k], normal[k, rows])
        assert torch.equal(distance[k], plane_distance[k, rows])
    assert decided > 0.99 * 40 * 300 and check.sum() > 100


def test_intersect_w_triangle_batch_odak_example_behind_parallel_and_shapes():
    starts, _, _, _ = tools.grid_sample(no=[5, 5], size=[10.0, 10.0], center=[0.0, 0.0, 0.0])
    ends, _, _, _ = tools.grid_sample(no=[5, 5], size=[6.0, 6.0], center=[0.0, 0.0, 10.0])
    rays = rt.create_ray_from_two_points(starts, ends)
    tris = torch.tensor([[[-5.0, -5.0, 10.0], [5.0, -5.0, 10.0], [0.0, 5.0, 10.0]],
                         [[-4.0, -4.0, 8.0], [4.0, -4.0, 8.0], [0.0, 4.0, 8.0]]])
    normals, distance, _, _, check = rt.intersect_w_triangle_batch(rays, tris)
    o, d = np64(rays[:, 0]), np64(rays[:, 1])
    for k in range(2):
        expected = [pair_reference(o[j], d[j], np64(tris[k]))[1] for j in range(25)]
        assert check[k].tolist() == expected
        np.testing.assert_allclose(np64(distance[k]), [pair_reference(o[j], d[j], np64(tris[k]))[0]
                                                        for j in range(25) if expected[j]], rtol=1e-5)
    # Behind the start: the same rays turned around hit nothing; parallel rays hit nothing.
    back = torch.stack((rays[:, 0], -rays[:, 1]), 1)
    _, dist, _, _, none = rt.intersect_w_triangle_batch(back, tris)
    assert not none.any() and all(x.numel() == 0 for x in dist)
    flat = torch.tensor([[[0.0, 0.0, 9.0], [1.0, 0.0, 0.0]], [[0.0, 0.0, 10.0], [0.0, 1.0, 0.0]]])
    normal, _, _, _, none = rt.intersect_w_triangle_batch(flat, tris)
    assert not none.any() and torch.isnan(normal[:, :, 0]).all()
    # One ray [2, 3] and one triangle [3, 3].
    normal, dist, hit_rays, _, one = rt.intersect_w_triangle_batch(rays[12], tris[0])
    assert normal.shape == (1, 1, 2, 3) and one.tolist() == [[True]] and hit_rays[0].shape == (1, 2, 3)
    assert float(dist[0][0]) == pytest.approx(10.0)


def test_intersect_w_triangle_batch_gradients_reach_rays_and_vertices():
    tris = torch.tensor([[[-1.0, -1.0, 5.0], [2.0, -1.0, 6.0], [0.0, 2.0, 5.5]]], dtype=torch.float64, requires_grad=True)
    o = torch.tensor([[0.1, 0.2, 0.0], [0.0, -0.3, 1.0]], dtype=torch.float64, requires_grad=True)
    d = torch.tensor([[0.0, 0.0, 1.0], [0.1, 0.0, 1.0]], dtype=torch.float64)

    def hit_distances(o, v):
        _, distance, _, normals, check = rt.intersect_w_triangle_batch(torch.stack((o, d), 1), v)
        assert check.all()
        return distance[0], normals[0][:, 0]

    assert torch.autograd.gradcheck(hit_distances, (o, tris))
    # Analytic: d t / d origin = -n / (n . d) for a plane hit.
    t, _ = hit_distances(o, tris)
    t[0].backward()
    v = np64(tris)
    n = np.cross(v[0, 1] - v[0, 0], v[0, 2] - v[0, 0])
    np.testing.assert_allclose(o.grad.numpy()[0], -n / (n @ np64(d[0])), rtol=1e-12)


# The detector

def make_detector(tilt=(0.0, 0.0, 0.0), center=(0.0, 0.0, 0.0), colors=1, resolution=(10, 8), size=(1.0, 0.8)):
    return rt.detector(colors=colors, center=torch.tensor(center, dtype=torch.float64), tilt=torch.tensor(tilt, dtype=torch.float64),
                       size=torch.tensor(size, dtype=torch.float64), resolution=torch.tensor(resolution))


def pixel_center(i, j, tilt=(0, 0, 0), center=(0, 0, 0), resolution=(10, 8), size=(1.0, 0.8)):
    a = ((i + 0.5) / resolution[0] - 0.5) * size[0]
    b = ((j + 0.5) / resolution[1] - 0.5) * size[1]
    return rot(tilt) @ np.array([a, b, 0.0]) + center


@pytest.mark.parametrize("tilt", [(0.0, 0.0, 0.0), (20.0, -35.0, 50.0)])
def test_detector_layout_counts_and_distance_image(tilt):
    det = make_detector(tilt, center=(0.5, -0.2, 3.0))
    normal = rot(tilt) @ [0, 0, 1.0]
    cells = [(0, 0), (9, 7), (3, 5), (3, 5), (6, 1)]
    points = np.array([pixel_center(i, j, tilt, (0.5, -0.2, 3.0)) for i, j in cells])
    starts = np.vstack((points - 2 * normal, points[:1] + 2 * normal, [pixel_center(12, 3, tilt, (0.5, -0.2, 3.0)) - normal]))
    dirs = np.vstack((np.tile(normal, (5, 1)), [normal], [normal]))  # 5 hits, 1 behind its start, 1 beside the detector
    rays = torch.tensor(np.stack((starts, dirs), 1))
    hit_points, values, distance_image = det.intersect(rays)
    assert hit_points.shape == (7, 3) and values.shape == (80,) and distance_image.shape == (7, 80)
    np.testing.assert_allclose(np64(hit_points[:5]), points, atol=1e-12)
    image = det.image[0].numpy()
    expected = np.zeros((10, 8))
    for i, j in cells:
        expected[i, j] += 1
    np.testing.assert_allclose(image, expected, atol=1e-9)
    np.testing.assert_allclose(np64(values), expected.ravel(), atol=1e-9)
    # The distance image: squared distances to every pixel centre, pixel i * resolution[1] + j.
    centres = np.array([pixel_center(i, j, tilt, (0.5, -0.2, 3.0)) for i in range(10) for j in range(8)])
    np.testing.assert_allclose(np64(det.pixel_locations), centres, atol=1e-12)
    reference = ((np64(hit_points)[:, None, :] - centres[None]) ** 2).sum(-1)
    np.testing.assert_allclose(np64(distance_image), reference, atol=1e-12)
    np.testing.assert_allclose(det.get_image()[0].numpy(), expected / 2, atol=1e-9)
    det.clear()
    assert det.image.shape == (1, 10, 8) and not det.image.any() and not det.get_image().any()


def test_detector_is_bilinear_and_differentiable_and_keeps_channels():
    det = make_detector(colors=3)
    x = torch.tensor(-0.5 + 0.1 * 3.5 + 0.1 * 0.25, dtype=torch.float64, requires_grad=True)  # a quarter past pixel 3
    y = torch.tensor(-0.4 + 0.1 * 2.5, dtype=torch.float64)  # pixel 2's centre
    start = torch.stack((x, y, torch.tensor(-1.0, dtype=torch.float64)))
    rays = torch.stack((start, torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))).unsqueeze(0)
    _, values, _ = det.intersect(rays, color=2)
    image = values.reshape(10, 8)
    np.testing.assert_allclose(image[3, 2].item(), 0.75)
    np.testing.assert_allclose(image[4, 2].item(), 0.25)
    assert not det.image[:2].any() and det.image[2].sum().item() == pytest.approx(1.0)
    weights = torch.arange(80, dtype=torch.float64).reshape(10, 8)
    (det.image[2] * weights).sum().backward()
    np.testing.assert_allclose(x.grad.item(), (weights[4, 2] - weights[3, 2]).item() / 0.1)  # per unit of x
    det.intersect(rays.detach(), color=0)
    assert det.image[0].sum().item() == pytest.approx(1.0) and det.image[2].sum().item() == pytest.approx(1.0)
    with pytest.raises(ValueError, match="color"):
        det.intersect(rays, color=3)


def test_odak_detector_script_runs_and_its_gradients_reach_the_heights():
    """The opening of Odak's mirror-heights example (test_learn_raytracing_detector.py), small."""
    det = rt.detector(colors=1, center=torch.tensor([0.0, 0.0, 0.0]), tilt=torch.tensor([0.0, 0.0, 0.0]),
                      size=torch.tensor([0.1, 0.1]), resolution=torch.tensor([20, 20]), device=torch.device("cpu"))
    mesh = rt.planar_mesh(size=torch.tensor([0.1, 0.1]), number_of_meshes=torch.tensor([10, 10]),
                          offset=torch.tensor([0.0, 0.0, 0.1]), device=torch.device("cpu"), heights=None)
    starts, _, _, _ = tools.grid_sample(no=torch.tensor([12, 12]), size=[0.095, 0.095], center=[0.0, 0.0, 0.0])
    ends, _, _, _ = tools.grid_sample(no=torch.tensor([12, 12]), size=[0.095, 0.095], center=[0.0, 0.0, 0.1])
    rays = rt.create_ray_from_two_points(starts, ends)
    reflected, _ = mesh.mirror(rays)
    points, values, distance_image = det.intersect(reflected)
    assert points.shape == (144, 3) and distance_image.shape == (144, 400)
    np.testing.assert_allclose(np64(points), np64(starts), atol=1e-6)  # straight back down
    weights = torch.linspace(0, 1, 400).reshape(20, 20)
    (det.get_image()[0] * weights).sum().backward()
    assert mesh.heights.grad is not None and mesh.heights.grad.abs().sum() > 0


# planar_mesh with Odak's heights and its PLY

def test_planar_mesh_takes_odak_heights_and_saves_a_ply(tmp_path):
    heights = torch.rand(5, 4, 1)  # Odak's layout for number_of_meshes=[5, 4]: 5 x 4 grid points
    mesh = rt.planar_mesh(size=torch.tensor([2.0, 3.0]), number_of_meshes=torch.tensor([5, 4]), heights=heights)
    assert mesh.number_of_meshes == [4, 3] and mesh.heights.requires_grad
    tris = mesh.get_triangles()
    assert tris.shape == (2 * 4 * 3, 3, 3)
    x, y = np.meshgrid(np.linspace(-1, 1, 5), np.linspace(-1.5, 1.5, 4), indexing="ij")
    grid = np.stack((x, y, heights[..., 0].detach().numpy()), -1).reshape(-1, 3)
    np.testing.assert_allclose(np64(mesh.get_vertices()), grid, atol=1e-6)
    filename = tmp_path / "mesh.ply"
    mesh.save_heights_as_PLY(filename=str(filename))
    lines = filename.read_text().splitlines()
    end = lines.index("end_header")
    assert lines[0] == "ply" and "element vertex 20" in lines and "element face 24" in lines
    vertices = np.array([[float(v) for v in line.split()] for line in lines[end + 1:end + 21]])
    faces = np.array([[int(v) for v in line.split()] for line in lines[end + 21:]])
    np.testing.assert_allclose(vertices, grid, atol=1e-6)
    assert (faces[:, 0] == 3).all()
    np.testing.assert_allclose(vertices[faces[:, 1:]], np64(tris), atol=1e-6)


# tools.load_image

def png_bytes(array, filters):
    """A PNG written here: `array` [H, W, C] uint8/uint16, each row with the filter type
    given (0 none, 1 sub, 2 up, 3 average, 4 Paeth), encoded from the PNG specification."""
    h, w, c = array.shape
    depth = 16 if array.dtype == np.uint16 else 8
    raw = array.astype(">u2").view(np.uint8).reshape(h, -1) if depth == 16 else array.reshape(h, -1)
    raw = raw.astype(np.int64)
    bpp = c * depth // 8
    rows, prior = [], np.zeros(raw.shape[1], np.int64)
    for r in range(h):
        line, kind = raw[r], filters[r % len(filters)]
        left = np.concatenate((np.zeros(bpp, np.int64), line[:-bpp]))
        corner = np.concatenate((np.zeros(bpp, np.int64), prior[:-bpp]))
        if kind == 0:
            out = line
        elif kind == 1:
            out = line - left
        elif kind == 2:
            out = line - prior
        elif kind == 3:
            out = line - (left + prior) // 2
        else:
            p = left + prior - corner
            pa, pb, pc = abs(p - left), abs(p - prior), abs(p - corner)
            out = line - np.where((pa <= pb) & (pa <= pc), left, np.where(pb <= pc, prior, corner))
        rows.append(bytes([kind]) + (out % 256).astype(np.uint8).tobytes())
        prior = line

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    colour = {1: 0, 2: 4, 3: 2, 4: 6}[c]
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, depth, colour, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(b"".join(rows))) + chunk(b"IEND", b""))


@pytest.mark.parametrize("channels", [3, 4, 2])
def test_load_image_16_bit_colour_png_every_filter(tmp_path, channels):
    rng = np.random.default_rng(5)
    array = rng.integers(0, 65536, (9, 7, channels)).astype(np.uint16)
    array[:4, :3] = 40000  # smooth parts
    path = tmp_path / "deep.png"
    path.write_bytes(png_bytes(array, [0, 1, 2, 3, 4]))
    image = tools.load_image(str(path))
    assert image.dtype == torch.float32 and image.shape == (9, 7, channels)
    np.testing.assert_array_equal(image.numpy(), array.astype(np.float32))
    first = tools.load_image(str(path), normalizeby=65535.0, torch_style=True)
    assert first.shape == (channels, 9, 7)
    np.testing.assert_allclose(first.numpy(), np.moveaxis(array, -1, 0) / 65535.0, rtol=1e-6)


def test_load_image_8_bit_grey_palette_and_jpeg(tmp_path):
    rng = np.random.default_rng(6)
    rgb = rng.integers(0, 256, (6, 5, 3)).astype(np.uint8)
    (tmp_path / "rgb.png").write_bytes(png_bytes(rgb, [4, 3, 1]))
    np.testing.assert_array_equal(tools.load_image(str(tmp_path / "rgb.png")).numpy(), rgb)
    grey = rng.integers(0, 256, (6, 5, 1)).astype(np.uint8)
    (tmp_path / "grey.png").write_bytes(png_bytes(grey, [2]))
    loaded = tools.load_image(str(tmp_path / "grey.png"), normalizeby=255.0, torch_style=True)
    assert loaded.shape == (6, 5)  # a grey image stays [H, W]
    np.testing.assert_allclose(loaded.numpy(), grey[..., 0] / 255.0, rtol=1e-6)
    deep_grey = rng.integers(0, 65536, (4, 3, 1)).astype(np.uint16)
    (tmp_path / "deep_grey.png").write_bytes(png_bytes(deep_grey, [1, 4]))
    np.testing.assert_array_equal(tools.load_image(str(tmp_path / "deep_grey.png")).numpy(), deep_grey[..., 0])
    palette = Image.fromarray(rgb).convert("P", palette=Image.Palette.ADAPTIVE, colors=8)
    palette.save(tmp_path / "palette.png")
    expected = np.asarray(palette.convert("RGB"))
    np.testing.assert_array_equal(tools.load_image(str(tmp_path / "palette.png")).numpy(), expected)
    smooth = np.repeat(np.repeat(np.array([[[200, 40, 90]]], np.uint8), 16, 0), 16, 1)
    Image.fromarray(smooth).save(tmp_path / "flat.jpg", quality=95)
    jpeg = tools.load_image(str(tmp_path / "flat.jpg"), torch_style=True)
    assert jpeg.shape == (3, 16, 16)
    np.testing.assert_allclose(jpeg.mean((1, 2)).numpy(), [200, 40, 90], atol=3)
    with pytest.raises(ValueError, match="fn"):
        tools.load_image(str(tmp_path / "missing.png"))
    (tmp_path / "text.png").write_text("not an image")
    with pytest.raises(ValueError, match="fn"):
        tools.load_image(str(tmp_path / "text.png"))


def test_the_ported_odak_example_runs_and_lowers_its_loss(tmp_path):
    """examples/odak_detector_heights.py (Odak's mirror-heights example with its imports
    changed), 3 steps: the loss falls and the outputs are written."""
    import os
    import subprocess
    import sys

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    done = subprocess.run([sys.executable, os.path.join(root, "examples", "odak_detector_heights.py"), "--steps", "3",
                           "--out", str(tmp_path)], capture_output=True, text=True, timeout=600, cwd=str(tmp_path))
    assert done.returncode == 0, done.stderr[-3000:]
    losses = [float(line.split("loss ")[1]) for line in done.stdout.splitlines() if line.startswith("step ")]
    assert len(losses) == 3 and losses[-1] < losses[0]
    for name in ("target.png", "image.png", "targets.png", "heights.pt", "heights.ply"):
        assert (tmp_path / name).is_file()
