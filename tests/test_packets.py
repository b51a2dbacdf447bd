"""Embree's packet queries with the fused second phase (`core.accel.packets`), checked
against embreex's own one-ray query, the torch BVH with the torch second phase under
autograd, finite differences, and the same search with packets switched off."""
import math

import numpy as np
import pytest
import torch

from core import Mesh, Rays
from core.accel import embree as embree_module
from core.accel import packets
from core.geometry import icosphere

pytestmark = pytest.mark.skipif(not packets.available(), reason="Embree packets need numba and embreex")
K = packets.compiled()  # the compiled loops (core.accel._compiled)


@pytest.fixture(autouse=True)
def packets_for_every_query(monkeypatch):
    """Packets for queries of any size here (by default only from FROM_RAYS rays on)."""
    monkeypatch.setattr(packets, "FROM_RAYS", 0)


def scattered_rays(n, dtype=torch.float64, seed=0, radius=3.0, target=0.8):
    g = torch.Generator().manual_seed(seed)
    o = torch.randn(n, 3, generator=g, dtype=torch.float64)
    o = o / o.norm(dim=1, keepdim=True) * radius
    d = (torch.rand(n, 3, generator=g, dtype=torch.float64) * 2 - 1) * target - o
    return o.to(dtype), (d / d.norm(dim=1, keepdim=True)).to(dtype)


def camera_rays(side, dtype=torch.float64):
    """A pinhole camera at z = -4 looking at the origin: rows of neighbouring rays."""
    u = torch.linspace(-0.3, 0.3, side, dtype=torch.float64)
    y, x = torch.meshgrid(u, u, indexing="ij")
    d = torch.stack((x, y, torch.ones_like(x)), -1).reshape(-1, 3)
    o = torch.tensor([0.0, 0.0, -4.0], dtype=torch.float64).expand_as(d).contiguous()
    return o.to(dtype), (d / d.norm(dim=1, keepdim=True)).to(dtype)


def force(monkeypatch, together):
    """Every packet traced together, or every one ray by ray."""
    monkeypatch.setattr(packets, "TOGETHER", together)


def assert_same_hits(a, b, rtol):
    """The same face on all rays but ties (a shared edge or vertex: the same distance)."""
    assert torch.equal(a.mask, b.mask)
    same = a.index == b.index
    assert float(same.double().mean()) >= 0.9999
    assert torch.allclose(a.t[~same], b.t[~same], rtol=rtol)
    both = same & a.mask
    assert torch.allclose(a.t[both], b.t[both], rtol=rtol, atol=0)
    assert torch.allclose(a.point[both], b.point[both], rtol=rtol, atol=rtol)
    assert torch.equal(a.normal[both], b.normal[both]) and torch.equal(a.front[both], b.front[both])


def test_the_mesh_uses_packets_from_from_rays_rays_on(monkeypatch):
    v, f = icosphere(2)
    index = Mesh(v, f).embree()
    assert index.packets is not None
    monkeypatch.setattr(packets, "FROM_RAYS", 1000)
    assert index.packets_for(999) is None and index.packets_for(1000) is index.packets
    assert index.packets_for(10, packed=True) is index.packets


def test_packet_query_matches_embreex_one_ray_query(monkeypatch):
    """The same Embree scene asked by embreex ray by ray (rtcIntersect1) and in packets
    of 16: the same faces (ties aside) and the same float32 distances."""
    v, f = icosphere(5)
    o, d = scattered_rays(20000, torch.float32, seed=2)
    index = Mesh(v, f).embree()
    out = index.scene.run(o.numpy(), d.numpy(), query="INTERSECT", output=1)
    ref_prim, ref_t = out["primID"].astype(np.int64), out["tfar"]
    for together in (False, True):
        prim, t = np.empty(len(o), np.int64), np.empty(len(o), np.float32)
        force(monkeypatch, together)
        index.packets.query(o.numpy(), d.numpy(), np.empty(0, np.int32), index.packets.limits(), prim, t)
        assert np.array_equal(prim >= 0, ref_prim >= 0)
        same = prim == ref_prim
        assert same.mean() >= 0.9999
        hit = prim >= 0
        np.testing.assert_allclose(t[hit], ref_t[hit], rtol=1e-6)
        assert np.all(np.isinf(t[~hit]))


@pytest.mark.parametrize("rays", ["camera", "scattered"])
def test_packets_of_4_8_and_16_rays_give_one_record(monkeypatch, rays):
    """rtcIntersect4, 8 and 16 on the same scene (whichever this CPU runs natively; the
    others Embree emulates): the same faces, ties aside, so the same hit records, on
    camera rays traced together and on scattered rays traced one by one."""
    v, f = icosphere(4)
    o, d = camera_rays(120, torch.float32) if rays == "camera" else scattered_rays(15000, torch.float32, seed=5)
    hits = {}
    for w in (4, 8, 16):
        monkeypatch.setattr(packets, "WIDTH", w)
        mesh = Mesh(v, f)
        assert mesh.embree().packets.width == w
        with torch.no_grad():
            hits[w] = mesh.intersect(Rays(o, d))
    assert hits[4].mask.any() and not hits[4].mask.all()
    for w in (8, 16):
        assert_same_hits(hits[4], hits[w], rtol=1e-6)


def test_packet_width_is_the_widest_native_one_or_as_set(monkeypatch):
    assert packets.width() in (4, 8, 16)
    monkeypatch.setattr(packets, "WIDTH", 8)
    assert packets.width() == 8
    monkeypatch.setattr(packets, "WIDTH", 12)
    with pytest.raises(ValueError, match=r"packets.WIDTH: expected None, 4, 8 or 16, got 12"):
        packets.width()


def test_a_camera_row_is_coherent_and_a_cone_of_the_same_angle_is_not():
    """`_coherent` on packets made by hand: 16 directions along a line (a row of a
    camera) within 0.08 rad, and 16 scattered in a cone of 0.08 rad; the start points
    the same, then spread sideways."""
    scene = Mesh(*icosphere(1)).embree().packets
    limits = scene.limits(2)
    assert scene.limits()[4] == 2 and scene.limits(0)[4] == 0
    g = np.random.default_rng(0)
    row = np.stack((np.linspace(-0.04, 0.04, 16), np.zeros(16), np.ones(16)), 1)
    cone = np.concatenate((np.zeros((1, 3)), g.uniform(-0.04, 0.04, (15, 3)))) + [0, 0, 1]
    cone[:, 2] = 1
    start = np.zeros((16, 3)) + [0, 0, -3]

    def coherent(o, d):
        ray, iray, valid, _ = K._buffers(16)
        K._load_packet(ray, iray, valid, 16, o.astype(np.float32).reshape(-1), d.astype(np.float32).reshape(-1), 0, 16,
                       np.float32(0.0), np.float32(0.0))
        return K._coherent(ray, 16, 16, limits)
    assert coherent(start, row)
    assert not coherent(start, cone)
    spread = start + np.stack((np.zeros(16), np.linspace(0, 1, 16), np.zeros(16)), 1) * 0.05 * scene.extent
    assert coherent(spread, row)
    sideways = spread + g.uniform(0, 0.05 * scene.extent, (16, 3))
    assert not coherent(sideways, row)
    bad = row.copy()
    bad[5] = np.nan
    assert not coherent(start, bad)


def test_plan_sorts_scattered_rays_and_keeps_a_camera_s(monkeypatch):
    v, f = icosphere(3)
    scene = Mesh(v, f).embree().packets
    monkeypatch.setattr(packets, "SORT_FACES", 0)  # (a small mesh, to keep the test short)
    o, d = camera_rays(300, torch.float32)  # 90,000 rays in rows
    order, limits = scene.plan(o.numpy(), d.numpy())
    assert order is None and limits[4] == 1  # all together
    o, d = scattered_rays(1 << 17, torch.float32, seed=4)
    order, limits = scene.plan(o.numpy(), d.numpy())
    assert order is not None and np.array_equal(np.sort(order), np.arange(len(o)))
    assert limits[4] == 2
    # Neighbours in that order are near in where they enter the mesh's box (the slab
    # entry, in float64 here) and in direction.
    jump = lambda x: float(np.abs(np.diff(x, axis=0)).sum(1).mean())
    lo, hi = scene.box[:3], scene.box[3:]
    o64, d64 = o.numpy().astype(np.float64), d.numpy().astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        a, b = (lo - o64) / d64, (hi - o64) / d64
    near = np.nanmax(np.minimum(a, b), 1).clip(min=0)
    enters = near <= np.nanmin(np.maximum(a, b), 1)
    entry = o64 + near[:, None] * d64
    assert enters.mean() > 0.9
    assert jump(entry[order][enters[order]]) < 0.2 * jump(entry[enters])
    assert jump(d.numpy()[order]) < 0.2 * jump(d.numpy())
    # Stiff rays get a place in the order too: starting inside the box, parallel to a
    # slab outside it, of zero length, NaN, infinite.
    odd = np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0], [0.0, 0.0, 0.0], [np.nan, 0.0, 0.0], [np.inf, 1.0, 1.0]],
                   np.float32)
    way = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]], np.float32)
    mixed_o, mixed_d = np.concatenate((o.numpy(), odd)), np.concatenate((d.numpy(), way))
    odd_order = K._morton_order(mixed_o, mixed_d, scene.box)
    assert odd_order.dtype == np.int32 and np.array_equal(np.sort(odd_order), np.arange(len(mixed_o)))
    # Few rays are traced as they come.
    order, limits = scene.plan(o.numpy()[:1000], d.numpy()[:1000])
    assert order is None and limits[4] == 0  # each ray by itself
    monkeypatch.setattr(packets, "SORT_FACES", len(f) + 1)  # on a small mesh they are not sorted
    assert scene.plan(o.numpy(), d.numpy())[0] is None
    # Half camera rows, half scattered: each packet as its rays say.
    oc, dc = camera_rays(100, torch.float32)
    mixed = [np.concatenate((a.numpy(), b.numpy()[:10000])) for a, b in ((oc, o), (dc, d))]
    assert scene.plan(*mixed)[1][4] == 2


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_sorted_coherent_and_one_by_one_paths_agree_with_the_torch_search(dtype, monkeypatch):
    v, f = icosphere(4, dtype=dtype)
    mesh = Mesh(v, f)
    o, d = scattered_rays(1 << 17, dtype, seed=6)
    rays = Rays(o, d)
    with torch.no_grad():
        reference = mesh.intersect(rays, backend="torch")
        monkeypatch.setattr(packets, "SORT_FACES", 0)
        sorted_ = mesh.intersect(rays)
        monkeypatch.setattr(packets, "SORT_BELOW", 1 << 40)
        plain = mesh.intersect(rays)
        force(monkeypatch, True)
        together = mesh.intersect(rays)
    rtol = 1e-5 if dtype == torch.float32 else 1e-12
    for hit in (sorted_, plain, together):
        assert_same_hits(hit, reference, rtol)


def grid_and_edge_rays(n=24):
    """A flat grid of 2 n^2 triangles and rays from one eye aimed exactly at its inner
    vertices and edge midpoints (most of which Embree's float32 query, moved sideways,
    answers with a face the ray just misses: status 2)."""
    u = torch.linspace(-1, 1, n + 1, dtype=torch.float64)
    y, x = torch.meshgrid(u, u, indexing="ij")
    v = torch.stack((x, y, torch.zeros_like(x)), -1).reshape(-1, 3)
    k = torch.arange(n * (n + 1)).reshape(n, n + 1)[:, :n].reshape(-1)
    f = torch.cat((torch.stack((k, k + 1, k + n + 2), 1), torch.stack((k, k + n + 2, k + n + 1), 1)))
    inner = v[(v[:, :2].abs() < 0.999).all(1)]
    mids = (inner[:-1] + inner[1:]) / 2
    targets = torch.cat((inner, mids[(mids[:, :2].abs() < 0.999).all(1)]))
    eye = torch.tensor([0.013, -0.021, -3.0], dtype=torch.float64)
    d = targets - eye
    return v, f, eye.expand_as(d).contiguous(), d / d.norm(dim=1, keepdim=True), targets


@pytest.mark.parametrize("together", [False, True])
def test_camera_rays_through_a_grid_s_edges_and_vertices_all_hit(together, monkeypatch):
    """Packets on a flat grid of triangles, ray by ray or together, the rays aimed
    exactly at its vertices and edge midpoints: watertight, each ray hits, at the aimed
    point."""
    force(monkeypatch, together)
    v, f, o, d, targets = grid_and_edge_rays()
    for dtype in (torch.float32, torch.float64):
        mesh = Mesh(v.to(dtype), f)
        with torch.no_grad():
            hit = mesh.intersect(Rays(o.to(dtype), d.to(dtype)))
        assert bool(hit.mask.all()), f"{int((~hit.mask).sum())} rays passed through"
        tol = 1e-5 if dtype == torch.float32 else 1e-12
        assert float((hit.point.double() - targets).abs().max()) < tol


@pytest.mark.parametrize("soup", [False, True])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_compiled_ring_settle_gives_the_torch_settle_s_record(dtype, soup, monkeypatch):
    """The rays whose Embree face the kernel rejects as just missed (status 2) are
    settled by the compiled ring search (`Mesh._settle_side`): the same faces, distances,
    normals and sides, bit for bit, as the torch settle gives them, and the same points
    to the last bit (torch's o + t d may round once, with a fused multiply-add), on a
    shared-vertex grid and on the same grid as a soup (the ring found by position). Each
    ray hits, at its aimed point."""
    v, f, o, d, targets = grid_and_edge_rays()
    if soup:
        v, f = v[f].reshape(-1, 3), torch.arange(3 * len(f)).reshape(-1, 3)
    mesh = Mesh(v.to(dtype), f)
    rays = Rays(o.to(dtype), d.to(dtype))
    seen = spy_on_settle_side(monkeypatch)
    with torch.no_grad():
        compiled = mesh.intersect(rays)
        monkeypatch.setattr(Mesh, "_settle_side", unsettled)
        by_torch = mesh.intersect(rays)
    assert seen[0] > 100  # the case under test happens
    for name in ("t", "normal", "mask", "front", "index"):
        assert torch.equal(getattr(compiled, name), getattr(by_torch, name)), name
    ulp = torch.finfo(dtype).eps * (1 + compiled.point.abs())
    assert bool(((compiled.point - by_torch.point).abs() <= ulp).all())
    assert bool(compiled.mask.all())
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    assert float((compiled.point.double() - targets).abs().max()) < tol


def unsettled(self, origin, direction, vertices, record, rows, status):
    """`Mesh._settle_side` settling none of the rows (all left for the torch settle)."""
    return rows, status[rows] == 1


def spy_on_settle_side(monkeypatch):
    """How many rows (whose ray passes just outside its face) each call of
    `Mesh._settle_side` gets (a list, filled as it runs)."""
    seen, real = [], Mesh._settle_side

    def spy(self, origin, direction, vertices, record, rows, status):
        seen.append(int((status[rows] == 2).sum()))
        return real(self, origin, direction, vertices, record, rows, status)
    monkeypatch.setattr(Mesh, "_settle_side", spy)
    return seen


def test_gradients_through_the_compiled_ring_settle_match_the_torch_settle_s(monkeypatch):
    """With gradients, the rays just outside their Embree face are settled compiled
    inside `_FusedHit`'s forward pass, whose closed-form backward pass then differentiates
    their new faces: the vertex, origin and direction gradients equal (to 1e-12) those
    of the torch settle, which recomputes those rows by the autograd second phase."""
    v, f, o, d, _ = grid_and_edge_rays()
    g = torch.Generator().manual_seed(3)
    weights = torch.randn(len(o), 7, generator=g, dtype=torch.float64)

    def grads():
        vv, oo, dd = (x.clone().requires_grad_() for x in (v, o, d))
        hit = Mesh(vv, f).intersect(Rays(oo, dd))
        loss(hit, weights).backward()
        return hit, vv.grad, oo.grad, dd.grad
    seen = spy_on_settle_side(monkeypatch)
    compiled = grads()
    assert seen[0] > 100
    monkeypatch.setattr(Mesh, "_settle_side", unsettled)
    by_torch = grads()
    assert torch.equal(compiled[0].index, by_torch[0].index) and bool(compiled[0].mask.all())
    for a, b in zip(compiled[1:], by_torch[1:]):
        assert float((a - b).abs().max()) <= 1e-12 * float(b.abs().max())


def torch_reference(v, f, o, d, weights, over=("t", "point", "normal")):
    """The hit record and gradients by the torch BVH and the torch second phase, under autograd."""
    vv, oo, dd = (x.clone().requires_grad_() for x in (v, o, d))
    hit = Mesh(vv, f, backend="torch").intersect(Rays(oo, dd))
    loss(hit, weights, over).backward()
    return hit, vv.grad, oo.grad, dd.grad


def loss(hit, weights, over=("t", "point", "normal")):
    """A weighted sum over the fields named in `over` (the others get no gradient)."""
    terms = dict(t=lambda: (torch.where(hit.mask, hit.t, 0) * weights[:, 0]).sum(),
                 point=lambda: (hit.point * weights[:, 1:4]).sum(), normal=lambda: (hit.normal * weights[:, 4:7]).sum())
    return sum(terms[name]() for name in over)


@pytest.mark.parametrize("over", [("t",), ("point",), ("normal",), ("t", "normal")])
def test_fused_gradients_of_a_loss_over_some_fields(over):
    """A loss over some of t, points and normals (the others get no gradient, and the
    compiled backward skips their terms): the same gradients as autograd through the
    torch second phase."""
    v, f = icosphere(3, dtype=torch.float64)
    o, d = scattered_rays(6000, seed=11, target=1.3)
    weights = torch.randn(len(o), 7, generator=torch.Generator().manual_seed(12), dtype=torch.float64)
    _, gv_ref, go_ref, gd_ref = torch_reference(v, f, o, d, weights, over)
    vv, oo, dd = (x.clone().requires_grad_() for x in (v, o, d))
    loss(Mesh(vv, f).intersect(Rays(oo, dd)), weights, over).backward()
    assert float((vv.grad - gv_ref).norm() / gv_ref.norm()) < 1e-12
    for ours, theirs in ((oo.grad, go_ref), (dd.grad, gd_ref)):
        if over == ("normal",):  # the normals do not depend on the rays
            assert theirs is None and (ours is None or not ours.any())
        else:
            assert float((ours - theirs).norm() / theirs.norm()) < 1e-12


@pytest.mark.parametrize("rays", ["scattered", "camera"])
def test_fused_gradients_match_autograd_of_the_torch_second_phase(rays):
    """d(loss)/d(vertices, origins, directions) of a loss over t, points and normals, some
    rays missing: the compiled backward against autograd through the torch second phase.
    Camera rays on a coarse sphere come in long runs on one face, whose sums the
    backward adds to the face's vertices once per run."""
    if rays == "camera":
        v, f = icosphere(1, dtype=torch.float64)
        o, d = camera_rays(80)
    else:
        v, f = icosphere(3, dtype=torch.float64)
        o, d = scattered_rays(6000, seed=8, target=1.3)  # about a third miss
    weights = torch.randn(len(o), 7, generator=torch.Generator().manual_seed(9), dtype=torch.float64)
    ref, gv_ref, go_ref, gd_ref = torch_reference(v, f, o, d, weights)
    assert 0.2 < float((~ref.mask).double().mean()) < 0.6
    faces = ref.index[ref.mask]
    runs = 1 + int((faces[1:] != faces[:-1]).sum())
    assert (len(faces) / runs > 5) == (rays == "camera")
    vv, oo, dd = (x.clone().requires_grad_() for x in (v, o, d))
    hit = Mesh(vv, f).intersect(Rays(oo, dd))
    loss(hit, weights).backward()
    assert_same_hits(hit, ref, 1e-12)
    for ours, theirs in ((vv.grad, gv_ref), (oo.grad, go_ref), (dd.grad, gd_ref)):
        assert torch.isfinite(ours).all()
        assert float((ours - theirs).norm() / theirs.norm()) < 1e-12
    # A miss's point is its origin: its origin's gradient is the point's weight.
    miss = ~hit.mask
    assert torch.equal(oo.grad[miss], weights[miss, 1:4])


def test_fused_gradient_matches_a_central_difference():
    v, f = icosphere(2, dtype=torch.float64)
    o, d = scattered_rays(400, seed=10, target=0.5)
    weights = torch.randn(len(o), 7, generator=torch.Generator().manual_seed(11), dtype=torch.float64)
    vv = v.clone().requires_grad_()
    loss(Mesh(vv, f).intersect(Rays(o, d)), weights).backward()
    hit = Mesh(v, f).intersect(Rays(o, d))
    vertex = int(f[hit.index[hit.mask][0]][1])
    for axis in range(3):
        h = 1e-6
        plus, minus = v.clone(), v.clone()
        plus[vertex, axis] += h
        minus[vertex, axis] -= h
        with torch.no_grad():
            numeric = (loss(Mesh(plus, f).intersect(Rays(o, d)), weights)
                       - loss(Mesh(minus, f).intersect(Rays(o, d)), weights)) / (2 * h)
        assert abs(float(vv.grad[vertex, axis]) - float(numeric)) < 1e-6 * max(1.0, abs(float(numeric)))


def test_without_packets_the_embreex_path_gives_the_same_hits(monkeypatch):
    v, f = icosphere(4)
    o, d = scattered_rays(30000, torch.float32, seed=12)
    with torch.no_grad():
        fused = Mesh(v, f).intersect(Rays(o, d))
        monkeypatch.setattr(packets, "_lib", False)  # as if numba were missing
        mesh = Mesh(v, f)
        assert mesh.embree().packets is None
        plain = mesh.intersect(Rays(o, d))
    assert_same_hits(fused, plain, 1e-5)  # float32: the two round t differently


def test_two_threads_give_the_same_numbers_as_one():
    v, f = icosphere(4)
    o, d = scattered_rays(1 << 17, torch.float32, seed=13)
    mesh = Mesh(v, f)
    before = torch.get_num_threads()
    try:
        results = []
        for threads in (1, 2):
            torch.set_num_threads(threads)
            assert embree_module.cpus() <= threads
            with torch.no_grad():
                results.append(mesh.intersect(Rays(o, d)))
    finally:
        torch.set_num_threads(before)
    for name in ("t", "point", "normal", "mask", "front", "index"):
        assert torch.equal(getattr(results[0], name), getattr(results[1], name))


def test_two_threads_give_the_same_gradients_as_one():
    """The backward pass split over threads, each adding into its own copy of the
    vertex gradients: the same sums, to rounding."""
    v, f = icosphere(4, dtype=torch.float64)
    o, d = scattered_rays(1 << 16, seed=14)
    before = torch.get_num_threads()
    grads = []
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            vv, oo = v.clone().requires_grad_(), o.clone().requires_grad_()
            hit = Mesh(vv, f).intersect(Rays(oo, d))
            (torch.where(hit.mask, hit.t, 0).sum() + hit.normal.sum()).backward()
            grads.append((vv.grad, oo.grad))
    finally:
        torch.set_num_threads(before)
    assert torch.allclose(grads[0][0], grads[1][0], rtol=1e-12, atol=1e-12)
    assert torch.equal(grads[0][1], grads[1][1])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_compiled_kernel_is_the_torch_kernel_bit_for_bit(dtype):
    """`_compiled._woop` against `kernels.triangle_intersect` on 200,000 rays: aimed at
    edge points, vertices and inside points, some starting on the triangle, some in random
    directions; the same hits, the same 'passes inside' answers and the same distances
    (bit for bit) on every ray."""
    import numba

    from core import kernels

    @numba.njit
    def judge(o, d, vertices, ulps, hit, near, t):
        for i in range(o.shape[0]):
            hit[i], near[i], t[i] = K._woop_t(o[i, 0], o[i, 1], o[i, 2], d[i, 0], d[i, 1], d[i, 2], vertices,
                                              3 * i, 3 * i + 1, 3 * i + 2, ulps)

    g = torch.Generator().manual_seed(15)
    n = 200_000
    tri = torch.randn(n, 3, 3, generator=g, dtype=torch.float64)
    w = torch.rand(n, 1, generator=g, dtype=torch.float64)
    edge = tri[:, 0] * w + tri[:, 1] * (1 - w)
    inner = tri.mean(1) + 0.3 * torch.randn(n, 3, generator=g, dtype=torch.float64)
    target = torch.where(torch.rand(n, 1, generator=g) < 0.5, edge, inner)
    target[::7] = tri[::7, 2]
    o = torch.randn(n, 3, generator=g, dtype=torch.float64) * 3
    o[::5] = target[::5]  # starting on the triangle's plane (on it, for the edge points)
    d = target - o
    d[::5] = torch.randn(n // 5, 3, generator=g, dtype=torch.float64)
    tri, o, d = tri.to(dtype), o.to(dtype), d.to(dtype)
    t, bary, hit = kernels.triangle_intersect(o, d, tri[:, 0], tri[:, 1], tri[:, 2])
    vertices = tri.reshape(-1, 3).numpy()
    ours, near, ours_t = np.empty(n, bool), np.empty(n, bool), np.empty(n, vertices.dtype)
    judge(o.numpy(), d.numpy(), vertices, vertices.dtype.type(kernels.SELF_HIT_ULPS * torch.finfo(dtype).eps), ours,
          near, ours_t)
    assert 0.2 < hit.double().mean() < 0.8
    assert np.array_equal(ours, hit.numpy())
    assert np.array_equal(near, (bary >= 0).all(-1).numpy())
    assert np.array_equal(ours_t, t.numpy())  # inf where no hit, the same bits where one


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_compiled_exact_and_ring_searches_match_the_torch_ones(dtype):
    """The settling searches compiled (`nearest_all`, `nearest_of`) against the torch
    ones (`sphere_filtered_search`, every pair by `brute_force_search`): the same face
    per ray, on a soup with rays aimed at its vertices and edges among random ones."""
    from core.accel.bvh import brute_force_search

    g = torch.Generator().manual_seed(16)
    tri = (torch.rand(300, 1, 3, generator=g, dtype=torch.float64) * 4 - 2
           + 0.5 * torch.randn(300, 3, 3, generator=g, dtype=torch.float64)).to(dtype)
    mesh = Mesh(tri)
    o, d = scattered_rays(3000, dtype, seed=17, radius=5.0, target=2.0)
    aims = torch.cat((tri[:200, 0], (tri[:200, 1] + tri[:200, 2]) / 2))
    o2 = torch.full_like(aims, 6.0)
    o, d = torch.cat((o, o2)), torch.cat((d, aims - o2))
    vertices = mesh.vertices.detach()
    centre, radius = mesh.bounding_spheres(dtype)
    ours = packets.nearest_all(o, d, vertices, mesh.faces, centre, radius)
    theirs = embree_module.sphere_filtered_search(o, d, mesh.triangles.detach(), centre, radius)
    assert torch.equal(ours, theirs)
    assert torch.equal(ours, brute_force_search(o, d, mesh.triangles.detach()))
    assert 0.2 < float((ours >= 0).double().mean()) < 0.95
    # Among given faces per ray (-1 padding): every face, then a random half.
    every = torch.arange(len(mesh)).expand(len(o), -1)
    assert torch.equal(packets.nearest_of(o, d, vertices, mesh.faces, every), theirs)
    half = torch.where(torch.rand(every.shape, generator=g) < 0.5, every, -1)
    pick = packets.nearest_of(o, d, vertices, mesh.faces, half)
    for i in range(0, len(o), 97):
        allowed = half[i][half[i] >= 0]
        best = brute_force_search(o[i:i + 1], d[i:i + 1], mesh.triangles.detach()[allowed])
        assert int(pick[i]) == (int(allowed[best]) if int(best) >= 0 else -1)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_distance_gives_intersect_s_t_and_index(dtype, monkeypatch):
    """`Mesh.distance` (no points or normals written) against `Mesh.intersect`, bit for
    bit: rays aimed at a grid's vertices and edges (the compiled side settle, status 2),
    rays that start on the grid and leave it (the retries of `Mesh._settle`, status 1)
    and rays that miss; and by the torch BVH."""
    v, f, o, d, targets = grid_and_edge_rays()
    g = torch.Generator().manual_seed(21)
    leave = torch.randn(500, 3, generator=g, dtype=torch.float64)
    leave[:, 2] = -leave[:, 2].abs() - 0.1  # from a point on the grid back towards the eye
    on = torch.cat((targets[:250], torch.rand(250, 3, generator=g, dtype=torch.float64) * 1.8 - 0.9))
    on[:, 2] = 0.0
    wide = torch.cat((o[:300], torch.tensor([[5.0, 5.0, -3.0]], dtype=torch.float64).expand(300, 3)))
    away = torch.cat((d[:300], torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64).expand(300, 3)))
    rays = Rays(torch.cat((o, on, wide)).to(dtype), torch.cat((d, leave / leave.norm(dim=1, keepdim=True),
                                                                away)).to(dtype))
    mesh = Mesh(v.to(dtype), f)
    lean_settles, real = [], Mesh._settle

    def spy(self, hit, *args, **kw):
        if hit.point is None:
            lean_settles.append(len(args[2]))
        return real(self, hit, *args, **kw)
    monkeypatch.setattr(Mesh, "_settle", spy)
    with torch.no_grad():
        hit = mesh.intersect(rays)
        t, index = mesh.distance(rays)
    assert lean_settles and lean_settles[0] >= 500  # the leaving rays were settled without points
    with torch.no_grad():
        t_bvh, index_bvh = mesh.distance(rays, backend="torch")
    assert torch.equal(t, hit.t) and torch.equal(index, hit.index)
    assert t.dtype == dtype and index.dtype == torch.long
    by_bvh = mesh.intersect(rays, backend="torch")  # (ties on shared edges may go another way)
    assert torch.equal(index_bvh, by_bvh.index) and torch.equal(t_bvh, by_bvh.t)
    # every case under test happens: hits, misses, and rays leaving the grid that miss it
    assert int((index >= 0).sum()) > 500 and int((index < 0).sum()) >= 300
    assert bool(torch.isinf(t[len(o):len(o) + 500]).all())


def test_distance_gradients_are_intersect_s():
    """Gradients of a weighted sum of `distance`'s t with respect to the vertices,
    origins and directions equal those through `intersect` (float64, to 1e-12),
    rays just missing their Embree face (settled in the pass) among them."""
    v, f, o, d, _ = grid_and_edge_rays()
    o2, d2 = camera_rays(40)
    o, d = torch.cat((o, o2 * 0.5)), torch.cat((d, d2))
    w = torch.randn(len(o), generator=torch.Generator().manual_seed(22), dtype=torch.float64)

    def grads(lean):
        vv, oo, dd = (x.clone().requires_grad_() for x in (v, o, d))
        mesh = Mesh(vv, f)
        t = mesh.distance(Rays(oo, dd))[0] if lean else mesh.intersect(Rays(oo, dd)).t
        (torch.where(torch.isfinite(t), t, 0.0) * w).sum().backward()
        return vv.grad, oo.grad, dd.grad
    for a, b in zip(grads(True), grads(False)):
        assert float(a.abs().max()) > 0
        assert torch.allclose(a, b, rtol=1e-12, atol=1e-12)


def test_group_spheres_enclose_their_faces_spheres():
    """`packets.group_spheres`: every face is in one group, every finite face's sphere
    lies inside its group's (checked in float64 against the distances computed here),
    a face that is not finite is left out, and a group of such faces only is NaN."""
    g = torch.Generator().manual_seed(23)
    centre = torch.randn(1000, 3, generator=g, dtype=torch.float64) * torch.tensor([1.0, 100.0, 1e-3],
                                                                                   dtype=torch.float64)
    radius = torch.rand(1000, generator=g, dtype=torch.float64) * 0.1
    centre[[3, 500]] = float("nan")  # two faces never hit (among finite ones)
    radius[[3, 500]] = float("nan")
    centre, radius = centre.numpy(), radius.numpy()
    nan_group = np.full((packets.GROUP, 3), np.nan)
    group = packets.group_spheres(np.concatenate((centre, nan_group)), np.concatenate((radius, nan_group[:, 0])))
    members = group.members
    assert sorted(members.tolist()) == list(range(1000 + packets.GROUP))
    finite = np.isfinite(radius)
    for k in range(len(group.radius) - 1):
        faces = members[k * group.size:(k + 1) * group.size]
        faces = faces[(faces < 1000)]
        faces = faces[finite[faces]]
        reach = np.linalg.norm(centre[faces] - group.centre[k], axis=1) + radius[faces]
        assert (reach <= group.radius[k]).all() and np.isfinite(group.radius[k])
    assert np.isnan(group.radius[-1]) and np.isnan(group.centre[-1]).all()  # the faces that are not finite
