"""Meshes at scale (issue #3): intersect_w_mesh, core.Mesh, planar_mesh.

Independent truths: a float64 numpy Moller-Trumbore brute force written here, closed
forms (spheres bounding an icosphere, planes under a flat planar_mesh, mirror
reflection), finite differences, and the exact coordinates of a mesh's own vertices
and edges. Blender's BVHTree is the truth in test_mesh_blender.py.
"""
import numpy as np
import pytest
import torch

from core import Mesh, Rays, kernels, raytracing, tools
from core.accel import TorchBVH, embree_available
from core.geometry import icosphere

BACKENDS = ["embree", "torch"] if embree_available() else ["torch"]


# ----------------------------------------------------------------- references

def reference_nearest(origin, direction, triangles):
    """Nearest hit per ray by Moller-Trumbore in float64 numpy: (index, t); -1 / inf."""
    o = np.asarray(origin, np.float64)[:, None]
    d = np.asarray(direction, np.float64)[:, None]
    tri = np.asarray(triangles, np.float64)[None]
    e1, e2 = tri[..., 1, :] - tri[..., 0, :], tri[..., 2, :] - tri[..., 0, :]
    p = np.cross(d, e2)
    det = (e1 * p).sum(-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / det
        s = o - tri[..., 0, :]
        u = (s * p).sum(-1) * inv
        q = np.cross(s, e1)
        v = (d * q).sum(-1) * inv
        t = (e2 * q).sum(-1) * inv
    ok = (det != 0) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-9)
    t = np.where(ok, t, np.inf)
    index = t.argmin(1)
    best = t[np.arange(t.shape[0]), index]
    return np.where(np.isfinite(best), index, -1), best


def random_rays(n, radius, target, dtype, seed=0):
    g = torch.Generator().manual_seed(seed)
    o = torch.randn(n, 3, generator=g, dtype=torch.float64)
    o = o / o.norm(dim=1, keepdim=True) * radius
    aim = (torch.rand(n, 3, generator=g, dtype=torch.float64) * 2 - 1) * target
    d = aim - o
    return o.to(dtype), (d / d.norm(dim=1, keepdim=True)).to(dtype)


def soup(n, dtype, seed=1):
    g = torch.Generator().manual_seed(seed)
    centre = torch.rand(n, 1, 3, generator=g, dtype=torch.float64) * 4 - 2
    return (centre + 0.4 * torch.randn(n, 3, 3, generator=g, dtype=torch.float64)).to(dtype)


def edges_of(faces):
    e = torch.cat((faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]])).sort(dim=1).values
    return e.unique(dim=0, return_counts=True)


# ----------------------------------------------------------------- geometry

def test_icosphere_is_a_closed_sphere():
    for k in range(4):
        v, f = icosphere(k, radius=2.0, dtype=torch.float64)
        assert f.shape == (20 * 4 ** k, 3) and v.shape == (10 * 4 ** k + 2, 3)
        assert torch.allclose(v.norm(dim=1), torch.full((v.shape[0],), 2.0, dtype=torch.float64))
        _, counts = edges_of(f)
        assert bool((counts == 2).all())  # closed, manifold
        tri = v[f]
        outward = (torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]) * tri.mean(1)).sum(-1)
        assert bool((outward > 0).all())


# ----------------------------------------------------------------- search

@pytest.mark.parametrize("backend", BACKENDS)
def test_soup_matches_float64_reference(backend, dtype):
    tri = soup(600, dtype)
    o, d = random_rays(3000, 5.0, 1.5, dtype)
    normal, distance, index, check = raytracing.intersect_w_mesh(torch.stack((o, d), 1), tri, backend=backend)
    ref_i, ref_t = reference_nearest(o.double().numpy(), d.double().numpy(), tri.double().numpy())
    index, distance = index.numpy(), distance.double().numpy()
    assert (index == ref_i).mean() >= 0.999
    assert check.numpy().sum() > 300
    np.testing.assert_array_equal(check.numpy(), index >= 0)
    hit = (index >= 0) & (index == ref_i)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    np.testing.assert_allclose(distance[hit], ref_t[hit], rtol=tol, atol=tol)
    # Points are on the rays, normals unit and those of the hit triangle.
    points = normal[:, 0].double().numpy()
    np.testing.assert_allclose(points[hit], (o.double().numpy() + ref_t[:, None] * d.double().numpy())[hit], rtol=0, atol=10 * tol)
    t64 = tri.double().numpy()[index[hit]]
    n = np.cross(t64[:, 1] - t64[:, 0], t64[:, 2] - t64[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    np.testing.assert_allclose(normal[:, 1].double().numpy()[hit], n, atol=10 * tol)
    assert np.all(np.isinf(distance[index < 0]))


@pytest.mark.parametrize("backend", BACKENDS)
def test_icosphere_distances_lie_between_inscribed_and_circumscribed_spheres(backend, dtype):
    k, radius = 3, 1.0
    v, f = icosphere(k, radius=radius, dtype=dtype)
    # Inscribed radius: the smallest distance of a face's plane from the centre.
    tri = v[f].double()
    n = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    inner = float(((n / n.norm(dim=1, keepdim=True)) * tri[:, 0]).sum(-1).min())
    o, d = random_rays(5000, 3.0, 0.0, dtype)  # aimed at the centre: all hit
    hit = Mesh(v, f).intersect(Rays(o, d), backend=backend)
    assert bool(hit.mask.all()) and bool(hit.front.all())
    t = hit.t.double()
    assert bool((t >= 3.0 - radius - 1e-6).all()) and bool((t <= 3.0 - inner + 1e-6).all())
    # Rays that miss the circumscribed sphere miss the mesh.
    far = Rays(o, kernels_normalize(torch.linalg.cross(o, torch.tensor([0.3, 0.2, 1.0], dtype=dtype).expand_as(o))))
    assert not bool(Mesh(v, f).intersect(far, backend=backend).mask.any())


def kernels_normalize(x):
    return x / x.norm(dim=-1, keepdim=True)


@pytest.mark.parametrize("scale", [1e-4, 1.0, 1e4])
@pytest.mark.parametrize("backend", BACKENDS)
def test_watertight_at_shared_vertices_and_edges(backend, dtype, scale):
    """Rays aimed exactly at the vertices, edge midpoints and other edge points of a closed
    icosphere, from outside: exactly one hit, on the front, at the aimed point."""
    v, f = icosphere(4, dtype=torch.float64)
    v = (v * scale).to(dtype)
    e, _ = edges_of(f)
    w = torch.rand(e.shape[0], 1, generator=torch.Generator().manual_seed(3), dtype=torch.float64).to(dtype)
    targets = torch.cat((v, (v[e[:, 0]] + v[e[:, 1]]) / 2, v[e[:, 0]] * w + v[e[:, 1]] * (1 - w)))
    for centre in (torch.zeros(3, dtype=dtype), torch.tensor([0.11, -0.23, 0.05], dtype=dtype) * scale):
        d = kernels_normalize(centre - targets)
        o = targets - 3.0 * scale * d
        hit = Mesh(v, f).intersect(Rays(o, d), backend=backend)
        assert bool(hit.mask.all()), f"{int((~hit.mask).sum())} rays passed through"
        assert bool(hit.front.all()), f"{int((~hit.front).sum())} rays went through the front"
        expected = (targets - o).norm(dim=1).double()
        tol = 2e-6 if dtype == torch.float32 else 1e-13
        assert float(((hit.t.double() - expected).abs() / expected).max()) < tol
        # The index is one triangle touching the aimed point.
        tri = v[f][hit.index].double()
        assert bool((hit.index >= 0).all())
        assert float((tri.mean(1) - targets.double()).norm(dim=1).max()) < 0.2 * scale


@pytest.mark.parametrize("backend", BACKENDS)
def test_rays_leaving_the_surface_reach_the_far_side(backend, dtype):
    """Start at each hit point and go on: the next hit is the far side (a back face),
    never the start again, and the chord matches the sphere's to the mesh's accuracy."""
    v, f = icosphere(5, dtype=dtype)
    o, d = random_rays(4000, 3.0, 0.55, dtype)
    mesh = Mesh(v, f)
    first = mesh.intersect(Rays(o, d), backend=backend)
    assert bool(first.mask.all()) and bool(first.front.all())
    second = mesh.intersect(Rays(first.point, d), backend=backend)
    assert bool(second.mask.all())
    assert not bool(second.front.any())
    h = torch.linalg.cross(o.double(), d.double()).norm(dim=1)  # distance of the line from the centre
    chord = 2 * torch.sqrt(torch.clamp(1 - h * h, min=0))
    # The chord of the mesh is within the mesh-to-sphere gap of the sphere's chord,
    # except for rays through the rim, where it is short anyway.
    deep = h < 0.9
    assert float((second.t.double() - chord)[deep].abs().max()) < 0.02
    assert float(second.t.min()) > 1e-3
    # And out again: nothing beyond.
    third = mesh.intersect(Rays(second.point, d), backend=backend)
    assert not bool(third.mask.any())


@pytest.mark.parametrize("backend", BACKENDS)
def test_back_faces_are_hits_and_say_so(backend, dtype):
    v, f = icosphere(3, dtype=dtype)
    g = torch.Generator().manual_seed(5)
    o = (torch.rand(2000, 3, generator=g, dtype=torch.float64) * 2 - 1).to(dtype) * 0.5
    d = kernels_normalize(torch.randn(2000, 3, generator=g, dtype=torch.float64).to(dtype))
    hit = Mesh(v, f).intersect(Rays(o, d), backend=backend)
    assert bool(hit.mask.all()) and not bool(hit.front.any())
    assert bool(((hit.normal * hit.point).sum(-1) > 0).all())  # normals still point outward


@pytest.mark.parametrize("backend", [b for b in BACKENDS if b != "torch"])
def test_backends_agree_except_ties(backend, dtype):
    v, f = icosphere(5, dtype=dtype)
    o, d = random_rays(20000, 2.5, 1.0, dtype, seed=9)
    mesh = Mesh(v, f)
    a = mesh.intersect(Rays(o, d), backend=backend)
    b = mesh.intersect(Rays(o, d), backend="torch")
    same = a.index == b.index
    assert float(same.double().mean()) >= 0.9999
    # Where they differ the distances tie (a ray through a shared edge).
    assert torch.allclose(a.t[~same], b.t[~same], rtol=1e-5)
    assert torch.equal(a.mask, b.mask)


def test_auto_backend_and_forcing():
    v, f = icosphere(2)
    o, d = random_rays(500, 3.0, 0.5, torch.float32)
    auto = raytracing.intersect_w_mesh(torch.stack((o, d), 1), v[f])
    forced = raytracing.intersect_w_mesh(torch.stack((o, d), 1), v[f], backend="torch")
    assert torch.equal(auto[2], forced[2])
    with pytest.raises(ValueError, match="backend"):
        raytracing.intersect_w_mesh(torch.stack((o, d), 1), v[f], backend="optix")


def test_degenerate_and_nonfinite_triangles_are_never_hit():
    good = torch.tensor([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]], dtype=torch.float64)
    bad = torch.tensor([
        [[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [2.0, 0.0, 1.0]],        # collinear
        [[0.2, 0.2, 2.0], [0.2, 0.2, 2.0], [0.2, 0.2, 2.0]],        # a point
        [[0.0, 0.0, 3.0], [1.0, 1.0, 3.0], [0.0, 0.0, 3.0]],        # repeated vertex
        [[float("nan"), 0.0, 4.0], [1.0, 0.0, 4.0], [0.0, 1.0, 4.0]],
        [[float("inf"), 0.0, 5.0], [1.0, 0.0, 5.0], [0.0, 1.0, 5.0]],
    ], dtype=torch.float64)
    tri = torch.cat((bad, good, bad)).requires_grad_(True)
    o = torch.tensor([[0.2, 0.1, 9.0], [0.2, 0.2, 9.0], [0.45, 0.45, 9.0], [0.25, 0.25, 9.0], [5.0, 5.0, 9.0]], dtype=torch.float64)
    d = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64).expand_as(o)
    for backend in BACKENDS:
        normal, distance, index, check = raytracing.intersect_w_mesh(torch.stack((o, d), 1), tri, backend=backend)
        assert index.tolist() == [5, 5, 5, 5, -1]  # the good one, or nothing
        assert torch.allclose(distance[:4], torch.full((4,), 9.0, dtype=torch.float64))
        assert torch.isfinite(normal[:4]).all()
        loss = (distance[check] + normal[check].sum()).sum()
        (grad,) = torch.autograd.grad(loss, tri)
        assert torch.isfinite(grad).all()
        assert float(grad[5].abs().sum()) > 0 and float(grad[:5].abs().sum()) == 0


@pytest.mark.parametrize("backend", BACKENDS)
def test_gradients_match_finite_differences_and_misses_put_no_nan(backend):
    torch.manual_seed(0)
    v, f = icosphere(2, dtype=torch.float64)
    v = (v + 0.02 * torch.randn_like(v)).requires_grad_(True)
    o, d = random_rays(64, 3.0, 1.2, torch.float64, seed=4)  # some miss
    o.requires_grad_(True)
    d.requires_grad_(True)
    mesh = Mesh(v, f, backend=backend)
    hit = mesh.intersect(Rays(o, d))
    assert 0 < int(hit.mask.sum()) < 64
    index = hit.index.detach()

    def f_of(vv, oo, dd):
        h = Mesh(vv, f, backend=backend).intersect(Rays(oo, dd))
        assert torch.equal(h.index, index)  # no triangle change within the step
        return torch.where(h.mask, h.t, 0.0).sum() + (h.point * h.normal).sum() + h.normal.sum()

    value = f_of(v, o, d)
    gv, go, gd = torch.autograd.grad(value, (v, o, d))
    for g in (gv, go, gd):
        assert torch.isfinite(g).all()
    eps = 1e-6
    g = torch.Generator().manual_seed(1)
    for tensor, grad in ((v, gv), (o, go), (d, gd)):
        step = torch.randn(tensor.shape, generator=g, dtype=torch.float64)
        with torch.no_grad():
            plus = f_of(v + eps * step if tensor is v else v, o + eps * step if tensor is o else o, d + eps * step if tensor is d else d)
            minus = f_of(v - eps * step if tensor is v else v, o - eps * step if tensor is o else o, d - eps * step if tensor is d else d)
        numeric = (plus - minus) / (2 * eps)
        assert abs(float(numeric) - float((grad * step).sum())) < 1e-5 * max(1.0, abs(float(numeric)))


def test_hit_record_matches_a_float64_reference():
    """Distances, points, normals and sides of the chosen face against numpy Moller-Trumbore."""
    v, f = icosphere(3, dtype=torch.float64)
    o, d = random_rays(3000, 3.0, 1.2, torch.float64)
    ref_i, ref_t = reference_nearest(o.numpy(), d.numpy(), v[f].numpy())
    tri = v[f].numpy()
    for backend in BACKENDS:
        hit = Mesh(v, f).intersect(Rays(o, d), backend=backend)
        same = hit.index.numpy() == ref_i
        assert same.mean() >= 0.999 and np.array_equal(hit.mask.numpy(), ref_i >= 0)
        m = hit.mask.numpy()
        assert np.allclose(hit.t.numpy()[m], ref_t[m], rtol=1e-12)
        assert np.allclose(hit.point.numpy()[m], o.numpy()[m] + ref_t[m, None] * d.numpy()[m], atol=1e-12)
        k = hit.index.numpy()[m & same]
        n = np.cross(tri[k, 1] - tri[k, 0], tri[k, 2] - tri[k, 0])
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        assert np.allclose(hit.normal.numpy()[m & same], n, atol=1e-12)
        assert np.array_equal(hit.front.numpy()[m & same], (n * d.numpy()[m & same]).sum(1) < 0)


def test_float32_rays_on_a_float64_mesh_promote():
    v, f = icosphere(2, dtype=torch.float64)
    o, d = random_rays(100, 3.0, 0.5, torch.float32)
    for backend in BACKENDS:
        hit = Mesh(v, f).intersect(Rays(o, d), backend=backend)
        assert hit.t.dtype == torch.float64 and bool(hit.mask.all())


def test_torch_bvh_is_exact_in_bounded_pieces():
    """Tiny chunks and pair lists (the memory bound) change nothing."""
    tri = soup(800, torch.float64, seed=7)
    o, d = random_rays(600, 5.0, 1.5, torch.float64, seed=8)
    ref_i, _ = reference_nearest(o.numpy(), d.numpy(), tri.numpy())
    for leaf, stride in ((1, 1), (4, 2), (8, 3)):
        bvh = TorchBVH(tri, leaf_size=leaf, stride=stride)
        a = bvh.search(o, d).numpy()
        b = bvh.search(o, d, chunk=250, max_pairs=512, per_round=1).numpy()
        assert (a == b).all()
        assert (a == ref_i).mean() >= 0.999


def test_mesh_with_vertices_and_faces_or_soup_and_cache():
    v, f = icosphere(2)
    o, d = random_rays(300, 3.0, 0.5, torch.float32)
    by_faces = Mesh(v, f).intersect(Rays(o, d))
    by_soup = Mesh.from_triangles(v[f]).intersect(Rays(o, d))
    assert torch.equal(by_faces.index, by_soup.index)
    mesh = Mesh(v.clone(), f)
    first = mesh.intersect(Rays(o, d))
    with torch.no_grad():
        mesh.vertices.mul_(0.5)  # in place: the acceleration structures are rebuilt
    second = mesh.intersect(Rays(o, d))
    assert float(second.t.min()) > float(first.t.min()) + 0.3
    with pytest.raises(ValueError, match="faces"):
        Mesh(v, f + 1000)
    with pytest.raises(ValueError, match="triangles|vertices"):
        raytracing.intersect_w_mesh(torch.stack((o, d), 1), torch.zeros(4, 3))


def test_intersect_w_mesh_odak_shapes():
    tri = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    ray = torch.tensor([[0.25, 0.25, 1.0], [0.0, 0.0, -1.0]])
    normal, distance, index, check = raytracing.intersect_w_mesh(ray, tri)
    assert normal.shape == (1, 2, 3) and distance.shape == (1,) and index.tolist() == [0] and check.tolist() == [True]
    assert torch.allclose(normal[0], torch.tensor([[0.25, 0.25, 0.0], [0.0, 0.0, 1.0]]))
    # The same answer as intersect_w_triangle, ray by ray.
    o, d = random_rays(400, 2.0, 1.0, torch.float32)
    rays = torch.stack((o, d), 1)
    _, _, _, _, single = raytracing.intersect_w_triangle(rays, tri)
    assert torch.equal(raytracing.intersect_w_mesh(rays, tri)[3], single[0])


def test_intersect_w_mesh_same_with_and_without_gradients():
    # Without gradients the points and normals are written straight into the [m, 2, 3]
    # result; with them they are stacked. Both must give the same numbers.
    v, f = icosphere(2)
    tri = v[f]
    o, d = random_rays(3000, 3.0, 0.8, torch.float32, seed=5)
    rays = torch.stack((o, d), 1)
    plain = raytracing.intersect_w_mesh(rays, tri)
    leaf = rays.clone().requires_grad_(True)
    graded = raytracing.intersect_w_mesh(leaf, tri)
    for a, b in zip(plain, graded):
        assert torch.equal(a, b.detach())
    assert plain[0].shape == (3000, 2, 3) and bool(plain[3].any()) and not bool(plain[3].all())
    graded[0][:, 0].sum().backward()
    assert torch.isfinite(leaf.grad).all() and leaf.grad.abs().sum() > 0


@pytest.mark.skipif(not embree_available(), reason="embreex is not installed")
def test_embree_query_in_pieces_matches_one_embree_call():
    # The query splits the rays into pieces over threads; Embree itself, asked once for
    # all rays, is the truth.
    from core.accel.embree import QUERY_CHUNK, EmbreeIndex
    v, f = icosphere(3)
    index = EmbreeIndex(v, f)
    m = 3 * QUERY_CHUNK + 7
    o, d = random_rays(m, 3.0, 1.2, torch.float32, seed=11)
    whole = index.scene.run(o.numpy(), d.numpy(), query="INTERSECT", output=1)
    for threads in (1, 2, 3):
        prim, t = index.query(o, d, jitter=False, threads=threads)
        assert prim.tolist() == whole["primID"].tolist()
        hit = prim >= 0
        assert torch.equal(t[hit], torch.from_numpy(whole["tfar"])[hit]) and bool(torch.isinf(t[~hit]).all())
        assert torch.equal(index.query(o, d, jitter=False, threads=threads, distances=False), prim)
    # Strided views of [m, 2, 3] and float64 rays give what contiguous float32 rays give.
    rays = torch.stack((o, d), 1)
    jittered = index.query(o, d, distances=False)
    assert torch.equal(index.query(rays[:, 0], rays[:, 1], distances=False), jittered)
    assert torch.equal(index.query(o.double(), d.double(), distances=False), jittered)
    # The sideways move changes the answer only for rays within a few ulps of an edge.
    assert float((jittered == prim).double().mean()) > 0.999
    assert index.query(o[:0], d[:0], distances=False).shape == (0,)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_torch_backend_on_cuda_matches_cpu():
    v, f = icosphere(4)
    o, d = random_rays(5000, 3.0, 1.0, torch.float32)
    cpu = Mesh(v, f).intersect(Rays(o, d), backend="torch")
    gpu = Mesh(v.cuda(), f.cuda()).intersect(Rays(o.cuda(), d.cuda()))
    assert float((gpu.index.cpu() == cpu.index).double().mean()) >= 0.9999
    assert torch.allclose(gpu.t.cpu()[cpu.mask], cpu.t[cpu.mask], rtol=1e-5)


# ----------------------------------------------------------------- planar_mesh

def test_planar_mesh_triangles_cover_the_size():
    mesh = raytracing.planar_mesh(size=[2.0, 3.0], number_of_meshes=[4, 6])
    tri = mesh.get_triangles()
    assert tri.shape == (2 * 4 * 6, 3, 3)
    assert mesh.heights.shape == (5, 7, 1) and mesh.heights.is_leaf and mesh.heights.requires_grad
    area = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert torch.allclose(area[:, 2], torch.full((48,), 2.0 * 3.0 / 48 * 2))  # all +z, equal, non-degenerate
    assert torch.allclose(tri[..., 0].amin(), torch.tensor(-1.0)) and torch.allclose(tri[..., 1].amax(), torch.tensor(1.5))
    # Every point of the rectangle is in exactly one triangle (sampled off the edges).
    g = torch.Generator().manual_seed(0)
    p = (torch.rand(2000, 2, generator=g) - 0.5) * torch.tensor([2.0, 3.0]) * 0.999
    o = torch.cat((p, torch.full((2000, 1), 1.0)), 1)
    rays = raytracing.create_ray(o, torch.tensor([0.0, 0.0, -1.0]), direction=True)
    count = torch.zeros(2000, dtype=torch.long)
    for k in range(tri.shape[0]):
        count += raytracing.intersect_w_triangle(rays, tri[k])[4][0].long()
    assert bool((count >= 1).all()) and float((count == 1).double().mean()) > 0.99


@pytest.mark.parametrize("backend", BACKENDS)
def test_flat_planar_mesh_hits_its_plane(backend, dtype):
    """Zero heights: hits are the analytic intersections with the rotated, moved plane."""
    angles, offset = torch.tensor([10.0, -70.0, 25.0], dtype=dtype), torch.tensor([-2.0, 0.5, 5.0], dtype=dtype)
    mesh = raytracing.planar_mesh(size=torch.tensor([10.0, 8.0], dtype=dtype), number_of_meshes=torch.tensor([40, 30]),
                                  angles=angles, offset=offset, heights=torch.zeros(41, 31, 1, dtype=dtype))
    rotation = (tools.rotmatz(angles[2]) @ tools.rotmaty(angles[1]) @ tools.rotmatx(angles[0])).double()
    n = rotation[:, 2]
    g = torch.Generator().manual_seed(2)
    o = (torch.randn(4000, 3, generator=g, dtype=torch.float64) * 3 + torch.tensor([0.0, 0.0, -12.0])).to(dtype)
    d = kernels_normalize((offset.double() + torch.randn(4000, 3, generator=g, dtype=torch.float64) * 3).to(dtype) - o)
    normal, distance, index, check = raytracing.intersect_w_mesh(torch.stack((o, d), 1), mesh.get_triangles(), backend=backend)
    t = ((offset.double() - o.double()) @ n) / (d.double() @ n)
    p = o.double() + t[:, None] * d.double()
    local = (p - offset.double()) @ rotation  # in the plane's own frame
    inside = (local[:, 0].abs() < 5.0 - 1e-3) & (local[:, 1].abs() < 4.0 - 1e-3) & (t > 0)
    outside = (local[:, 0].abs() > 5.0 + 1e-3) | (local[:, 1].abs() > 4.0 + 1e-3) | (t < 0)
    assert inside.sum() > 1000 and outside.sum() > 500
    assert bool(check[inside].all()) and not bool(check[outside].any())
    tol = 1e-4 if dtype == torch.float32 else 1e-10
    assert torch.allclose(distance[inside].double(), t[inside], rtol=tol)
    assert torch.allclose(normal[inside, 1].double(), n.expand(int(inside.sum()), 3), atol=tol)
    # The index names the square the point lies in (first triangles, then second ones).
    i = ((local[inside, 0] + 5.0) / 10.0 * 40).floor().long()
    j = ((local[inside, 1] + 4.0) / 8.0 * 30).floor().long()
    square = index[inside] % (40 * 30)
    assert float((square == i * 30 + j).double().mean()) > 0.999


@pytest.mark.parametrize("backend", BACKENDS)
def test_axis_aligned_rays(backend, dtype):
    """Directions with zero components (the slab test's inf * 0 trap), far from the origin."""
    mesh = raytracing.planar_mesh(size=[2.0, 2.0], number_of_meshes=[8, 8], offset=[1e3, -1e3, 5.0])
    tri = mesh.get_triangles().detach().to(dtype)
    x, y = torch.meshgrid(torch.linspace(-0.93, 0.93, 21, dtype=dtype), torch.linspace(-0.97, 0.97, 21, dtype=dtype), indexing="ij")
    o = torch.stack((x.reshape(-1) + 1e3, y.reshape(-1) - 1e3, torch.full((441,), 20.0, dtype=dtype)), 1)
    for d in ([0.0, 0.0, -1.0], [0.0, 0.0, 1.0]):
        rays = raytracing.create_ray(o, torch.tensor(d, dtype=dtype), direction=True)
        _, distance, index, check = raytracing.intersect_w_mesh(rays, tri, backend=backend)
        if d[2] < 0:
            assert bool(check.all()) and torch.allclose(distance, torch.full((441,), 15.0, dtype=dtype))
        else:
            assert not bool(check.any())


def test_planar_mesh_mirror_reflects_about_the_normal():
    mesh = raytracing.planar_mesh(size=[2.0, 2.0], number_of_meshes=[5, 5], angles=[0.0, 30.0, 0.0], offset=[0.0, 0.0, 1.0])
    start, _, _, _ = tools.grid_sample(no=[9, 9], size=[4.0, 4.0], center=[0.1, 0.1, 6.0])
    rays = raytracing.create_ray(start, torch.tensor([0.0, 0.0, -1.0]), direction=True)
    reflected, normals = mesh.mirror(rays)
    _, _, _, check = raytracing.intersect_w_mesh(rays, mesh.get_triangles())
    assert reflected.shape == (int(check.sum()), 2, 3) and 0 < reflected.shape[0] < 81
    n = torch.tensor([np.sin(np.radians(30.0)), 0.0, np.cos(np.radians(30.0))], dtype=torch.float32)
    d = rays[check, 1]
    expected = d - 2 * (d @ n)[:, None] * n
    assert torch.allclose(reflected[:, 1], expected, atol=1e-6)
    assert torch.allclose(reflected[:, 0], normals[:, 0]) and torch.allclose(normals[:, 1], n.expand_as(expected), atol=1e-6)
    single = mesh.mirror(rays[check][0])
    assert single[0].shape == (1, 2, 3)


def test_planar_mesh_arguments():
    a = raytracing.planar_mesh(size=torch.tensor([1.0, 1.0]), number_of_meshes=torch.tensor([3, 2]),
                               angles=torch.tensor([0.0, 10.0, 0.0]), offset=torch.tensor([0.0, 0.0, 1.0]))
    b = raytracing.planar_mesh(size=[1.0, 1.0], number_of_meshes=[3, 2], angles=[0.0, 10.0, 0.0], offset=[0.0, 0.0, 1.0])
    assert torch.equal(a.get_triangles(), b.get_triangles())
    heights = torch.rand(4, 3, 1, dtype=torch.float64)
    c = raytracing.planar_mesh(size=[1.0, 1.0], number_of_meshes=[3, 2], heights=heights)
    assert c.heights is heights and heights.requires_grad and c.get_triangles().dtype == torch.float64
    assert torch.allclose(c.get_vertices()[:, 2], heights.reshape(-1))
    with pytest.raises(ValueError, match="heights"):  # neither [4, 3, 1] nor Odak's [3, 2, 1] (grid points)
        raytracing.planar_mesh(number_of_meshes=[3, 2], heights=torch.zeros(5, 2, 1))
    with pytest.raises(ValueError, match="number_of_meshes"):
        raytracing.planar_mesh(number_of_meshes=[3.5, 2])
    with pytest.raises(ValueError, match="size"):
        raytracing.planar_mesh(size=[1.0, 1.0, 1.0])


def test_seed_mesh_optimization_example():
    """The seed's second optimization example (Odak's test), with the import change alone."""
    from core import raytracing as odak_raytracing  # was: odak.learn.raytracing
    from core import tools as odak_tools  # was: odak.learn.tools

    device = torch.device("cpu")
    final_target = torch.tensor([-2.0, -2.0, 10.0], device=device)
    final_surface = odak_raytracing.define_plane(point=final_target)
    mesh = odak_raytracing.planar_mesh(size=torch.tensor([1.1, 1.1]), number_of_meshes=torch.tensor([9, 9]), device=device)
    start_points, _, _, _ = odak_tools.grid_sample(no=[11, 11], size=[1.0, 1.0], center=[2.0, 2.0, 10.0])
    end_points, _, _, _ = odak_tools.grid_sample(no=[11, 11], size=[1.0, 1.0], center=[0.0, 0.0, 0.0])
    start_points = start_points.to(device)
    end_points = end_points.to(device)
    loss_function = torch.nn.MSELoss(reduction="sum")
    learning_rate = 2e-3
    optimizer = torch.optim.AdamW([mesh.heights], lr=learning_rate)
    rays = odak_raytracing.create_ray_from_two_points(start_points, end_points)
    number_of_steps = 100
    losses = []
    for step in range(number_of_steps):
        optimizer.zero_grad()
        triangles = mesh.get_triangles()
        reflected_rays, reflected_normals = mesh.mirror(rays)
        final_normals, _ = odak_raytracing.intersect_w_surface(reflected_rays, final_surface)
        final_points = final_normals[:, 0]
        target = final_target.repeat(final_points.shape[0], 1)
        loss = loss_function(final_points, target)
        loss.backward(retain_graph=True)
        optimizer.step()
        losses.append(loss.item())
    assert triangles.shape == (162, 3, 3) and reflected_rays.shape == (121, 2, 3)
    # Closed form at the start: a flat mirror sends ray k to target + end_points[k].
    assert abs(losses[0] - float((end_points[:, :2] ** 2).sum())) < 1e-3
    assert losses[0] / losses[-1] >= 50.0


def test_seed_render_example_and_its_vectorized_form(tmp_path):
    """The seed's render: the per-triangle loop (import change alone; run at 60x60 to keep
    the test short) and one intersect_w_mesh call at the full 500x500."""
    from core import raytracing as odak_raytracing
    from core import tools as odak_tools

    torch.manual_seed(0)

    def scene(no):
        start_points, _, _, _ = odak_tools.grid_sample(no=no, size=[10.0, 10.0], center=[0.0, 0.0, -10.0])
        end_point = torch.tensor([0.0, 0.0, 0.0])
        rays = odak_raytracing.create_ray_from_two_points(start_points, end_point)
        mesh = odak_raytracing.planar_mesh(size=torch.tensor([10.0, 10.0]), number_of_meshes=torch.tensor([40, 40]),
                                           angles=torch.tensor([0.0, -70.0, 0.0]), offset=torch.tensor([-2.0, 0.0, 5.0]))
        triangles = mesh.get_triangles()
        play_button = torch.tensor([[[1.0, 0.5, 3.0], [0.0, 0.5, 3.0], [0.5, -0.5, 3.0]]])
        return rays, torch.cat((play_button, triangles), dim=0)

    no = [60, 60]  # noqa: the seed's 500 x 500 loop takes minutes
    rays, triangles = scene(no)
    background_color = torch.rand(3)
    triangles_color = torch.rand(triangles.shape[0], 3)
    image = torch.zeros(rays.shape[0], 3)
    hits = torch.zeros(rays.shape[0], dtype=torch.long)
    for triangle_id, triangle in enumerate(triangles):
        _, _, _, _, check = odak_raytracing.intersect_w_triangle(rays, triangle)
        hits += check[0].long()
        check = check.squeeze(0).unsqueeze(-1).repeat(1, 3)
        color = triangles_color[triangle_id].unsqueeze(0).repeat(check.shape[0], 1)
        image[check == True] = color[check == True] * check[check == True]  # noqa: E712 (the seed's code)
    image[image == [0.0, 0.0, 0]] = background_color
    image = image.view(no[0], no[1], 3)
    assert odak_tools.save_image(str(tmp_path / "image.png"), image, cmin=0.0, cmax=1.0)
    # The vectorized call sees the same rays hit; where one triangle only is hit, the same colour.
    # The torch search is the single-triangle kernel's answer ray by ray; Embree's may
    # differ only for rays within a few float32 units in the last place of an outline edge.
    for backend in BACKENDS:
        _, _, index, check = odak_raytracing.intersect_w_mesh(rays, triangles, backend=backend)
        differ = check != (hits > 0)
        if backend == "torch":
            assert not bool(differ.any())
        else:
            assert int(differ.sum()) <= 3
            for k in differ.nonzero().squeeze(1).tolist():
                margins = [float(kernels.triangle_intersect(rays[k, 0], rays[k, 1], *t.unbind(0))[1].min().abs())
                           for t in triangles.detach() if raytracing.intersect_w_triangle(rays[k], t)[4].any()]
                assert margins and min(margins) < 1e-5
        single = (hits == 1) & ~differ
        assert single.sum() > 1000
        assert torch.equal(image.view(-1, 3)[single], triangles_color[index[single]])
    # Full size, vectorized, with occlusion: the play button hides the mesh behind it.
    rays, triangles = scene([500, 500])
    _, distance, index, check = odak_raytracing.intersect_w_mesh(rays, triangles)
    picture = torch.where(check[:, None], triangles_color[index.clamp(min=0)], background_color).view(500, 500, 3)
    assert odak_tools.save_image(str(tmp_path / "render.png"), picture, cmin=0.0, cmax=1.0)
    assert int((index == 0).sum()) > 1000 and 0.3 < float(check.double().mean()) < 0.8
