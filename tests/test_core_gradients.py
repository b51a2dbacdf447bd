"""Gradients: torch.autograd.gradcheck (float64 finite differences are the truth) for the
intersections, refraction, reflection and rotation; and batches where some rays miss
(or are under total internal reflection), whose loss over the hitting rays only must
have finite gradients everywhere.
"""
import numpy as np
import torch
from torch.autograd import gradcheck

import core
from core import kernels, tools
from core import raytracing as rt
from reference import unit

F64 = torch.float64


def leaf(array):
    return torch.tensor(np.asarray(array, np.float64), dtype=F64, requires_grad=True)


# ----------------------------------------------------------------------------- gradcheck
def test_gradcheck_intersect_w_sphere():
    rng = np.random.default_rng(1)
    center, radius = np.array([0.2, -0.1, 0.3]), 1.3
    m = 8
    o = center + unit(rng.normal(size=(m, 3))) * 4.0
    aim = center + rng.uniform(-0.4, 0.4, (m, 3)) * radius  # well inside the outline
    d = unit(aim - o)
    o[-2:] = center + rng.uniform(-0.3, 0.3, (2, 3))  # two rays from inside
    o, d, c, r = leaf(o), leaf(d), leaf(center), leaf([radius])

    def f(o, d, c, r):
        ray = torch.stack((o, d), 1)
        intersecting_ray, intersecting_normal, distance, check = rt.intersect_w_sphere(ray, torch.cat((c, r))[None])
        assert bool(check.all())
        return distance, intersecting_ray, intersecting_normal

    assert gradcheck(f, (o, d, c, r))

    def g(o, d, c, r):
        hit = core.Sphere(c, r[0]).intersect(core.Rays(o, d))
        return hit.t, hit.point, hit.normal

    assert gradcheck(g, (o, d, c, r))


def test_gradcheck_refract():
    rng = np.random.default_rng(2)
    m = 10
    n = unit(rng.normal(size=(m, 3)))
    t = unit(np.cross(n, rng.normal(size=(m, 3))))
    a = np.deg2rad(rng.uniform(5, 60, m))
    d = np.sin(a)[:, None] * t - np.cos(a)[:, None] * n
    n[::2] *= -1  # both orientations
    d, n = leaf(d), leaf(n)
    p = leaf(rng.normal(size=(m, 3)))
    n1 = leaf(rng.uniform(1.0, 1.3, m))
    n2 = leaf(rng.uniform(1.4, 1.8, m))

    def f(d, n, p, n1, n2):
        return rt.refract(torch.stack((torch.zeros_like(d), d), 1), torch.stack((p, n), 1), n1, n2)

    assert gradcheck(f, (d, n, p, n1, n2))
    assert gradcheck(lambda d, n, n1, n2: kernels.refract_direction(d, n, n1, n2)[0], (d, n, n1, n2))


def test_gradcheck_reflect():
    rng = np.random.default_rng(3)
    d, n, p = leaf(unit(rng.normal(size=(6, 3)))), leaf(rng.normal(size=(6, 3))), leaf(rng.normal(size=(6, 3)))
    assert gradcheck(lambda d, n, p: rt.reflect(torch.stack((torch.zeros_like(d), d), 1), torch.stack((p, n), 1)), (d, n, p))


def test_gradcheck_intersect_w_surface_and_triangle():
    rng = np.random.default_rng(4)
    tri = np.array([[-2.0, -1.5, 0.3], [2.5, -1.0, -0.4], [0.2, 2.2, 0.5]])
    m = 6
    o = rng.uniform(-1, 1, (m, 3)) + [0, 0, 5]
    aim = tri.mean(axis=0) + rng.uniform(-0.3, 0.3, (m, 3))
    o, d, v = leaf(o), leaf(unit(aim - o)), leaf(tri)

    def surface(o, d, v):
        normal, distance = rt.intersect_w_surface(torch.stack((o, d), 1), v)
        return normal, distance

    assert gradcheck(surface, (o, d, v))

    def triangle(o, d, v):
        normal, distance, intersecting_ray, intersecting_normal, check = rt.intersect_w_triangle(torch.stack((o, d), 1), v)
        assert bool(check.all())
        return normal, distance, intersecting_normal

    assert gradcheck(triangle, (o, d, v))

    def kernel(o, d, v0, v1, v2):
        t, bary, hit = kernels.triangle_intersect(o, d, v0, v1, v2)
        assert bool(hit.all())
        return t, bary

    v0, v1, v2 = leaf(tri[0]), leaf(tri[1]), leaf(tri[2])
    assert gradcheck(kernel, (o, d, v0, v1, v2))


def test_gradcheck_rotate_points():
    rng = np.random.default_rng(5)
    point = leaf(rng.normal(size=(5, 3)))
    angles = leaf(rng.uniform(-60, 60, (1, 3)))
    origin = leaf(rng.normal(size=(1, 3)))
    offset = leaf(rng.normal(size=(1, 3)))
    for mode in ("XYZ", "ZYX", "YXZ"):
        assert gradcheck(lambda p, a, o, s: tools.rotate_points(p, angles=a, mode=mode, origin=o, offset=s)[0],
                         (point, angles, origin, offset))
    per_point = leaf(rng.uniform(-60, 60, (5, 3)))
    assert gradcheck(lambda a: tools.rotate_points(point.detach(), angles=a)[0], (per_point,))


# ----------------------------------------------------------------------------- misses in a batch
def _all_finite(*tensors):
    return all(t is not None and bool(torch.isfinite(t).all()) for t in tensors)


def test_sphere_misses_leave_gradients_finite(dtype):
    rng = np.random.default_rng(6)
    center, radius = np.array([0.0, 0.0, 0.0]), 1.0
    m = 40
    o = unit(rng.normal(size=(m, 3))) * 3
    aim = rng.uniform(-2, 2, (m, 3))  # about half miss
    d = unit(aim - o)
    d[::6] *= -1  # pointing away
    o[::9] = rng.uniform(-0.3, 0.3, (len(o[::9]), 3))  # from inside
    o = torch.tensor(o, dtype=dtype, requires_grad=True)
    d = torch.tensor(d, dtype=dtype, requires_grad=True)
    sphere = torch.tensor([[*center, radius]], dtype=dtype, requires_grad=True)
    intersecting_ray, intersecting_normal, distance, check = rt.intersect_w_sphere(torch.stack((o, d), 1), sphere)
    assert 5 < int(check.sum()) < m - 5
    loss = distance[check].sum() + intersecting_ray.sum() + intersecting_normal.sum()
    loss.backward()
    assert _all_finite(o.grad, d.grad, sphere.grad)
    assert bool((d.grad[~check] == 0).all())  # the missing rays get no gradient at all

    o.grad = d.grad = None
    c = sphere[0, :3]
    hit = core.Sphere(c, sphere[0, 3]).intersect(core.Rays(o, d))
    (hit.t[hit.mask].sum() + hit.point[hit.mask].sum() + hit.normal[hit.mask].sum()).backward()
    assert _all_finite(o.grad, d.grad)


def test_triangle_misses_and_parallel_rays_leave_gradients_finite(dtype):
    rng = np.random.default_rng(7)
    tri = np.array([[-5.0, -5.0, 10.0], [5.0, -5.0, 10.0], [0.0, 5.0, 10.0]])
    m = 40
    o = rng.uniform(-2, 2, (m, 3))
    aim = rng.uniform(-8, 8, (m, 3)) + [0, 0, 10]
    d = unit(aim - o)
    d[0] = [1.0, 0.0, 0.0]  # parallel to the plane
    d[1:4] *= -1  # behind
    o = torch.tensor(o, dtype=dtype, requires_grad=True)
    d = torch.tensor(d, dtype=dtype, requires_grad=True)
    v = torch.tensor(tri, dtype=dtype, requires_grad=True)
    normal, distance, intersecting_ray, intersecting_normal, check = rt.intersect_w_triangle(torch.stack((o, d), 1), v)
    assert 5 < int(check.sum()) < m - 5 and bool(torch.isnan(distance[0]).all())
    hits = check[0]
    loss = distance[hits].sum() + normal[hits].sum() + intersecting_normal.sum() + rt.reflect(intersecting_ray, intersecting_normal).sum()
    loss.backward()
    assert _all_finite(o.grad, d.grad, v.grad)

    o.grad = d.grad = v.grad = None
    t, bary, hit = kernels.triangle_intersect(o, d, v[0], v[1], v[2])
    (t[hit].sum() + bary[hit].sum()).backward()
    assert _all_finite(o.grad, d.grad, v.grad)

    o.grad = d.grad = v.grad = None
    tris = torch.stack((v, v + torch.tensor([0.0, 0.0, 2.0], dtype=dtype)))
    h = core.Triangles(tris).intersect(core.Rays(o, d))
    (h.t[h.mask].sum() + h.point[h.mask].sum()).backward()
    assert _all_finite(o.grad, d.grad, v.grad)

    o.grad = d.grad = None
    p = core.Plane(torch.tensor([0.0, 0.0, 10.0], dtype=dtype), torch.tensor([0.0, 0.0, 1.0], dtype=dtype))
    h = p.intersect(core.Rays(o, d))
    assert not bool(h.mask[0])
    (h.t[h.mask].sum() + h.point[h.mask].sum()).backward()
    assert _all_finite(o.grad, d.grad)


def test_tir_rays_leave_gradients_finite(dtype):
    rng = np.random.default_rng(8)
    m = 30
    n = unit(rng.normal(size=(m, 3)))
    t = unit(np.cross(n, rng.normal(size=(m, 3))))
    a = np.deg2rad(np.linspace(1, 89, m))  # critical angle of 1.5 -> 1.0 is 41.8 deg
    d = torch.tensor(np.sin(a)[:, None] * t - np.cos(a)[:, None] * n, dtype=dtype, requires_grad=True)
    normal = torch.tensor(n, dtype=dtype, requires_grad=True)
    n1 = torch.full((m,), 1.5, dtype=dtype, requires_grad=True)
    n2 = torch.full((m,), 1.0, dtype=dtype, requires_grad=True)
    out = rt.refract(torch.stack((torch.zeros_like(d), d), 1), torch.stack((torch.zeros_like(normal), normal), 1), n1, n2)
    ok = ~torch.isnan(out[:, 1]).any(-1)
    assert 5 < int(ok.sum()) < m - 5
    out[ok].sum().backward()
    assert _all_finite(d.grad, normal.grad, n1.grad, n2.grad)

    d.grad = normal.grad = None
    direction, tir = kernels.refract_direction(d, normal, 1.5, 1.0)
    assert torch.equal(tir, ~ok)
    direction[~tir].sum().backward()
    assert _all_finite(d.grad, normal.grad)
