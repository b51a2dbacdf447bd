"""The seed's worked examples ("Modeling light with rays"), called exactly as the chapter
calls them, with their numbers checked against truths computed here in float64.
"""
import math

import numpy as np
import torch

from core import raytracing as rt
from core import tools
from reference import unit, to64

F32_EPS = float(np.finfo(np.float32).eps)


# ----------------------------------------------------------------------------- (1) rays
def test_example_ray_creation_and_propagation():
    end_points, _, _, _ = tools.grid_sample(no=[2, 2], size=[20.0, 20.0], center=[0.0, 0.0, 10.0])
    expected_ends = np.array([[-10, -10, 10], [-10, 10, 10], [10, -10, 10], [10, 10, 10]], np.float64)
    np.testing.assert_array_equal(to64(end_points), expected_ends)
    start_point = torch.tensor([[5.0, 5.0, 0.0]])
    rays = rt.create_ray_from_two_points(start_point, end_points)
    assert rays.shape == (4, 2, 3) and rays.dtype == torch.float32
    np.testing.assert_array_equal(to64(rays[:, 0]), np.broadcast_to([5.0, 5.0, 0.0], (4, 3)))
    expected_dirs = unit(expected_ends - [5.0, 5.0, 0.0])
    np.testing.assert_allclose(to64(rays[:, 1]), expected_dirs, rtol=0, atol=4 * F32_EPS)
    np.testing.assert_allclose(np.linalg.norm(to64(rays[:, 1]), axis=1), 1.0, atol=4 * F32_EPS)
    # Following each direction from the start for |end - start| lands on the end point.
    lengths = np.linalg.norm(expected_ends - [5.0, 5.0, 0.0], axis=1)
    np.testing.assert_allclose(to64(rays[:, 0]) + lengths[:, None] * to64(rays[:, 1]), expected_ends, atol=1e-5 * 20)

    starting_points, _, _, _ = tools.grid_sample(no=[5, 5], size=[3.0, 3.0], center=[0.0, 0.0, 0.0])
    angles = torch.tensor([[90.0, 60.0, 30.0]])
    rays_angles = rt.create_ray(starting_points, angles)
    assert rays_angles.shape == (25, 2, 3)
    expected = [math.cos(math.radians(a)) for a in (90.0, 60.0, 30.0)]
    np.testing.assert_allclose(to64(rays_angles[:, 1]), np.broadcast_to(expected, (25, 3)), atol=4 * F32_EPS)
    np.testing.assert_array_equal(to64(rays_angles[:, 0]), to64(starting_points))
    direct = rt.create_ray(starting_points, torch.tensor([[0.0, 0.6, 0.8]]), direction=True)
    np.testing.assert_array_equal(to64(direct[:, 1]), np.broadcast_to(to64(torch.tensor([0.0, 0.6, 0.8])), (25, 3)))

    propagated = rt.propagate_ray(rays, 12.5)
    np.testing.assert_allclose(to64(propagated[:, 0]), to64(rays[:, 0]) + 12.5 * to64(rays[:, 1]), atol=4 * F32_EPS * 20)
    assert torch.equal(propagated[:, 1], rays[:, 1])
    per_ray = torch.tensor([1.0, 2.0, 3.0, 4.0])
    for distance in (per_ray, per_ray[:, None]):
        moved = rt.propagate_ray(rays, distance)
        np.testing.assert_allclose(to64(moved[:, 0]), to64(rays[:, 0]) + np.arange(1, 5)[:, None] * to64(rays[:, 1]),
                                   atol=4 * F32_EPS * 10)
    single = rt.propagate_ray(rays[0], 2.0)
    assert single.shape == (2, 3)
    np.testing.assert_allclose(to64(single[0]), to64(rays[0, 0]) + 2 * to64(rays[0, 1]), atol=4 * F32_EPS * 10)


# ----------------------------------------------------------------------------- (2) sphere
def test_example_sphere_hit_by_25_rays():
    starting_points, _, _, _ = tools.grid_sample(no=[5, 5], size=[3.0, 3.0], center=[0.0, 0.0, 0.0])
    end_points, _, _, _ = tools.grid_sample(no=[5, 5], size=[0.1, 0.1], center=[0.0, 0.0, 5.0])
    rays = rt.create_ray_from_two_points(starting_points, end_points)
    sphere = rt.define_sphere(center=torch.tensor([[0.0, 0.0, 5.0]]), radius=torch.tensor([[3.0]]))
    assert sphere.shape == (1, 4)
    np.testing.assert_array_equal(to64(sphere), [[0.0, 0.0, 5.0, 3.0]])
    intersecting_ray, intersecting_normal, distance, check = rt.intersect_w_sphere(rays, sphere)
    assert bool(check.all()) and intersecting_ray.shape == (25, 2, 3)

    # Float64 closed form on the same (float32) rays: the nearer root of |o + t d - c| = r.
    o, d = to64(rays[:, 0]), to64(rays[:, 1])
    c, r = np.array([0.0, 0.0, 5.0]), 3.0
    u = d / np.linalg.norm(d, axis=1, keepdims=True)
    f = o - c
    b = np.einsum("ij,ij->i", f, u)
    t = (-b - np.sqrt(b * b - (np.einsum("ij,ij->i", f, f) - r * r))) / np.linalg.norm(d, axis=1)
    assert np.all(t > 0)
    tol = 16 * F32_EPS * 8  # a few ulps of the largest quantity, |o - c| + r ~ 8
    np.testing.assert_allclose(to64(distance), t, rtol=0, atol=tol)
    points = o + t[:, None] * d
    np.testing.assert_allclose(to64(intersecting_ray[:, 0]), points, rtol=0, atol=tol)
    np.testing.assert_allclose(np.linalg.norm(to64(intersecting_ray[:, 0]) - c, axis=1), r, rtol=0, atol=tol)
    np.testing.assert_allclose(to64(intersecting_normal[:, 1]), (points - c) / r, rtol=0, atol=tol)
    assert torch.equal(intersecting_ray[:, 1], rays[:, 1])


# ----------------------------------------------------------------------------- (3) triangle
def test_example_triangle_refract_and_reflect():
    triangle = torch.tensor([[-5.0, -5.0, 10.0], [5.0, -5.0, 10.0], [0.0, 5.0, 10.0]])
    starting_points, _, _, _ = tools.grid_sample(no=[5, 5], size=[20.0, 20.0], center=[0.0, 0.0, 0.0])
    end_points, _, _, _ = tools.grid_sample(no=[5, 5], size=[6.0, 6.0], center=[0.0, 0.0, 10.0])
    rays = rt.create_ray_from_two_points(starting_points, end_points)
    normals, distance, intersecting_rays, intersecting_normals, check = rt.intersect_w_triangle(rays, triangle)
    assert check.shape == (1, 25)

    # Independent inside test: barycentric coordinates of the plane hit, in float64.
    o, d = to64(rays[:, 0]), to64(rays[:, 1])
    v0, v1, v2 = to64(triangle)
    n = np.cross(v1 - v0, v2 - v0)
    t = ((v0 - o) @ n) / (d @ n)
    p = o + t[:, None] * d
    total = n @ n
    w1 = np.einsum("ij,j->i", np.cross(v0 - p, v2 - p), n) / total * -1
    w2 = np.einsum("ij,j->i", np.cross(v1 - p, v0 - p), n) / total * -1
    w0 = 1 - w1 - w2
    bary = np.stack((w0, w1, w2), 1)
    np.testing.assert_allclose(bary @ np.array([v0, v1, v2]), p, atol=1e-9)  # the coordinates are right
    assert np.all(np.abs(bary).min(axis=1) > 1e-3)  # no end point is on an edge
    expected = (bary.min(axis=1) > 0) & (t > 0)
    np.testing.assert_array_equal(check[0].numpy(), expected)
    assert 5 < expected.sum() < 25
    np.testing.assert_allclose(to64(distance[:, 0]), t, rtol=0, atol=16 * F32_EPS * 15)
    # The plane hits are the end points (they lie on the triangle's plane).
    np.testing.assert_allclose(to64(normals[:, 0]), to64(end_points), rtol=0, atol=16 * F32_EPS * 15)

    k = int(expected.sum())
    assert intersecting_rays.shape == (k, 2, 3) and intersecting_normals.shape == (k, 2, 3)
    refracted = rt.refract(intersecting_rays, intersecting_normals, 1.0, 1.51)
    reflected = rt.reflect(intersecting_rays, intersecting_normals)
    n_hat = n / np.linalg.norm(n)
    d_in = unit(to64(intersecting_rays[:, 1]))
    out_t = to64(refracted[:, 1])
    sin_a = np.linalg.norm(np.cross(d_in, n_hat), axis=1)
    sin_b = np.linalg.norm(np.cross(out_t, n_hat), axis=1)
    np.testing.assert_allclose(1.0 * sin_a, 1.51 * sin_b, rtol=0, atol=64 * F32_EPS)
    np.testing.assert_allclose(np.linalg.norm(out_t, axis=1), 1.0, atol=8 * F32_EPS)
    assert np.all(out_t @ n_hat * (d_in @ n_hat) > 0)  # transmitted: same side of travel
    np.testing.assert_allclose(np.einsum("ij,ij->i", np.cross(d_in, n_hat), out_t), 0.0, atol=64 * F32_EPS)
    out_r = to64(reflected[:, 1])
    np.testing.assert_allclose(out_r @ n_hat, -(d_in @ n_hat), atol=16 * F32_EPS)
    np.testing.assert_allclose(out_r - np.outer(out_r @ n_hat, n_hat), d_in - np.outer(d_in @ n_hat, n_hat), atol=16 * F32_EPS)
    for result in (refracted, reflected):
        np.testing.assert_allclose(to64(result[:, 0]), to64(end_points)[expected], atol=16 * F32_EPS * 15)


# ----------------------------------------------------------------------------- (4) mirror
def _optimize_mirror(dtype, steps):
    triangle = torch.tensor([[-5.0, -5.0, 10.0], [5.0, -5.0, 10.0], [0.0, 5.0, 10.0]], dtype=dtype)
    starting_points, _, _, _ = tools.grid_sample(no=[5, 5], size=[1.0, 1.0], center=torch.zeros(3, dtype=dtype))
    end_point = rt.center_of_triangle(triangle)
    rays = rt.create_ray_from_two_points(starting_points, end_point)
    angles = torch.zeros(1, 3, dtype=dtype, requires_grad=True)
    final_surface = torch.tensor([[[-5.0, -5.0, 0.0], [5.0, -5.0, 0.0], [0.0, 5.0, 0.0]]], dtype=dtype)
    final_target = torch.tensor([[3.0, 3.0, 0.0]], dtype=dtype).repeat(25, 1)
    optimizer = torch.optim.Adam([angles], lr=0.2)
    loss_function = torch.nn.MSELoss()
    losses = []
    for _ in range(steps):
        optimizer.zero_grad()
        rotated_triangle, _, _, _ = tools.rotate_points(triangle, angles=angles, origin=end_point)
        _, _, intersecting_rays, intersecting_normals, check = rt.intersect_w_triangle(rays, rotated_triangle)
        assert bool(check.all())
        reflected_rays = rt.reflect(intersecting_rays, intersecting_normals)
        final_normals, _ = rt.intersect_w_surface(reflected_rays, final_surface)
        loss = loss_function(final_normals[:, 0], final_target)
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
    with torch.no_grad():
        rotated_triangle, _, _, _ = tools.rotate_points(triangle, angles=angles, origin=end_point)
        _, _, intersecting_rays, intersecting_normals, _ = rt.intersect_w_triangle(rays, rotated_triangle)
        final_normals, _ = rt.intersect_w_surface(rt.reflect(intersecting_rays, intersecting_normals), final_surface)
        losses.append(float(loss_function(final_normals[:, 0], final_target)))
    return losses, angles.detach()


def _mirror_loss_gradient(angles):
    """The loss and its gradient with respect to the angles (float64), at `angles`."""
    triangle = torch.tensor([[-5.0, -5.0, 10.0], [5.0, -5.0, 10.0], [0.0, 5.0, 10.0]], dtype=torch.float64)
    starting_points, _, _, _ = tools.grid_sample(no=[5, 5], size=[1.0, 1.0], center=torch.zeros(3, dtype=torch.float64))
    end_point = rt.center_of_triangle(triangle)
    rays = rt.create_ray_from_two_points(starting_points, end_point)
    angles = angles.clone().requires_grad_(True)
    rotated_triangle, _, _, _ = tools.rotate_points(triangle, angles=angles, origin=end_point)
    _, _, intersecting_rays, intersecting_normals, _ = rt.intersect_w_triangle(rays, rotated_triangle)
    final_normals, _ = rt.intersect_w_surface(rt.reflect(intersecting_rays, intersecting_normals),
                                              torch.tensor([[[-5.0, -5.0, 0.0], [5.0, -5.0, 0.0], [0.0, 5.0, 0.0]]], dtype=torch.float64))
    loss = torch.nn.functional.mse_loss(final_normals[:, 0], torch.tensor([[3.0, 3.0, 0.0]], dtype=torch.float64).expand(25, 3))
    loss.backward()
    return float(loss.detach()), angles.grad


def test_example_triangle_mirror_optimization():
    """Adam (lr 0.2) tilts the mirror so the reflected rays land around (3, 3, 0).

    What was found: after 100 float32 steps the loss is 0.124148 while 1000 float64
    steps reach 0.1205026, the optimum (the gradient there is 1e-16 against 1.7 at the
    start; 5000 steps at lr 0.05 give the same value to 1e-15). The gap is the step
    count, not the precision: after the same 100 steps float64 is at 0.124148 too
    (1e-6 relative apart). So the float32 100-step loss is held to the float64 loss after
    the same 100 steps, and the float32 1000-step loss to the float64 1000-step loss,
    each within 1e-5 relative (about 100 float32 ulps: the trajectories differ only by
    rounding). The optimum is not zero: the 25 rays fan out from a 1 x 1
    grid, so their spots keep a spread.
    """
    losses32, _ = _optimize_mirror(torch.float32, 1000)
    losses64, angles64 = _optimize_mirror(torch.float64, 1000)
    start = losses32[0]
    # The start: the untilted mirror sends the rays back near the origin.
    assert abs(start - losses64[0]) <= 1e-5 * losses64[0]
    loss32_100 = losses32[100]  # the loss after 100 steps
    assert loss32_100 < start / 100
    assert loss32_100 <= losses64[100] * (1 + 1e-5)  # float64, same 100 steps
    assert losses32[1000] <= losses64[1000] * (1 + 1e-5)  # float64, same 1000 steps
    assert losses64[1000] < losses64[100]  # more steps do get further
    # The float64 1000-step point is a minimum: the gradient there vanishes (relative to
    # its size at the start).
    loss0, gradient0 = _mirror_loss_gradient(torch.zeros(1, 3, dtype=torch.float64))
    loss_end, gradient_end = _mirror_loss_gradient(angles64)
    assert abs(loss0 - losses64[0]) <= 1e-12 * loss0 and abs(loss_end - losses64[1000]) <= 1e-12 * loss_end
    assert float(gradient_end.norm()) < 1e-4 * float(gradient0.norm())
