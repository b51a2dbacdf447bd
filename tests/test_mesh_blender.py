"""Blender as the independent truth for mesh intersection (issue #3).

Meshes are built with bmesh (no operators), Blender's own BVHTree (epsilon 0) casts the
same rays, and the core must find the same hit or miss and the same face for at least
99.99 % of them, with distances equal within 1e-5 relative. Where the face differs it
must be a tie: the core's kernel hits Blender's face at the same distance.
"""

import numpy as np
import pytest
import torch

bpy = pytest.importorskip("bpy")
import bmesh  # noqa: E402
from mathutils import Vector  # noqa: E402
from mathutils.bvhtree import BVHTree  # noqa: E402

from core import Mesh, Rays, kernels, raytracing, tools  # noqa: E402
from core.accel import embree_available  # noqa: E402

BACKENDS = ["embree", "torch"] if embree_available() else ["torch"]


def blender_cast(tree, origin, direction):
    """Per ray: Blender's face index (-1 for a miss) and distance (inf)."""
    index = np.full(len(origin), -1, np.int64)
    distance = np.full(len(origin), np.inf)
    for k, (o, d) in enumerate(zip(origin.tolist(), direction.tolist())):
        location, normal, face, dist = tree.ray_cast(Vector(o), Vector(d))
        if location is not None:
            index[k], distance[k] = face, dist
    return index, distance


def random_rays(n, radius, spread, seed):
    rng = np.random.default_rng(seed)
    o = rng.normal(size=(n, 3))
    o = o / np.linalg.norm(o, axis=1, keepdims=True) * radius
    d = rng.uniform(-1, 1, (n, 3)) * spread - o
    return o, d / np.linalg.norm(d, axis=1, keepdims=True)


def compare(triangles, face_of_triangle, tree, origin, direction, backend):
    """Core vs Blender on the same rays; `face_of_triangle` maps our triangles to Blender's faces."""
    o = torch.tensor(origin, dtype=torch.float64)
    d = torch.tensor(direction, dtype=torch.float64)
    hit = Mesh.from_triangles(triangles).intersect(Rays(o, d), backend=backend)
    ours = torch.where(hit.index >= 0, torch.as_tensor(face_of_triangle)[hit.index.clamp(min=0)], -1).numpy()
    theirs, distance = blender_cast(tree, origin, direction)
    assert (ours >= 0).mean() > 0.3 and (ours < 0).mean() > 0.01  # both hits and misses are tested
    assert ((ours >= 0) == (theirs >= 0)).mean() >= 0.9999
    same = ours == theirs
    assert same.mean() >= 0.9999
    both = (ours >= 0) & (theirs >= 0)
    t = hit.t.numpy()
    np.testing.assert_allclose(t[both], distance[both], rtol=1e-5)
    # Different faces only at ties: the kernel hits Blender's face at the same distance.
    for k in np.nonzero(both & ~same)[0]:
        candidates = [i for i in range(len(face_of_triangle)) if face_of_triangle[i] == theirs[k]]
        tk = [float(kernels.triangle_intersect(o[k], d[k], *triangles[i].unbind(0))[0]) for i in candidates]
        assert min(abs(x - t[k]) for x in tk) <= 1e-5 * t[k]
    return same.mean()


def bmesh_triangles(bm):
    """Triangles of a bmesh's tessellation (the one BVHTree.FromBMesh uses) and the face of each."""
    bm.faces.ensure_lookup_table()
    loops = bm.calc_loop_triangles()
    triangles = torch.tensor([[list(l.vert.co) for l in tri] for tri in loops], dtype=torch.float64)
    faces = [tri[0].face.index for tri in loops]
    return triangles, faces


@pytest.mark.parametrize("backend", BACKENDS)
def test_icosphere_against_blender(backend):
    bm = bmesh.new()
    bmesh.ops.create_icosphere(bm, subdivisions=4, radius=1.0)
    triangles, faces = bmesh_triangles(bm)
    assert triangles.shape[0] == len(bm.faces) == 1280
    tree = BVHTree.FromBMesh(bm, epsilon=0.0)
    origin, direction = random_rays(20000, 3.0, 1.0, seed=1)
    assert compare(triangles, faces, tree, origin, direction, backend) >= 0.9999
    bm.free()


@pytest.mark.parametrize("backend", BACKENDS)
def test_subdivided_monkey_with_quads_against_blender(backend):
    """Suzanne subdivided once keeps her quads: Blender's face index is a polygon's, ours a
    triangle's; the tessellation maps one to the other."""
    bm = bmesh.new()
    bmesh.ops.create_monkey(bm)
    bmesh.ops.subdivide_edges(bm, edges=bm.edges[:], cuts=1, use_grid_fill=True)
    triangles, faces = bmesh_triangles(bm)
    assert len(bm.faces) < triangles.shape[0]  # there are quads
    tree = BVHTree.FromBMesh(bm, epsilon=0.0)
    origin, direction = random_rays(30000, 3.0, 1.2, seed=2)
    assert compare(triangles, faces, tree, origin, direction, backend) >= 0.9999
    bm.free()


@pytest.mark.parametrize("backend", BACKENDS)
def test_random_triangle_soup_against_blender(backend):
    rng = np.random.default_rng(3)
    centre = rng.uniform(-1, 1, (1500, 1, 3))
    soup = centre + 0.25 * rng.normal(size=(1500, 3, 3))
    tree = BVHTree.FromPolygons([tuple(v) for v in soup.reshape(-1, 3)], [(3 * i, 3 * i + 1, 3 * i + 2) for i in range(1500)],
                                all_triangles=True, epsilon=0.0)
    origin, direction = random_rays(30000, 4.0, 1.2, seed=4)
    assert compare(torch.tensor(soup), list(range(1500)), tree, origin, direction, backend) >= 0.9999


def test_seed_render_scene_against_blender():
    """The seed's camera scene: the triangle seen at every pixel, by the core and by Blender."""
    start_points, _, _, _ = tools.grid_sample(no=[500, 500], size=[10.0, 10.0], center=[0.0, 0.0, -10.0])
    rays = raytracing.create_ray_from_two_points(start_points, torch.tensor([0.0, 0.0, 0.0]))
    mesh = raytracing.planar_mesh(size=torch.tensor([10.0, 10.0]), number_of_meshes=torch.tensor([40, 40]),
                                  angles=torch.tensor([0.0, -70.0, 0.0]), offset=torch.tensor([-2.0, 0.0, 5.0]))
    play_button = torch.tensor([[[1.0, 0.5, 3.0], [0.0, 0.5, 3.0], [0.5, -0.5, 3.0]]])
    triangles = torch.cat((play_button, mesh.get_triangles().detach()), dim=0)
    _, distance, index, check = raytracing.intersect_w_mesh(rays, triangles)
    # Blender: one polygon per triangle, in the same order, so polygon index = triangle index.
    verts = triangles.reshape(-1, 3).double().tolist()
    tree = BVHTree.FromPolygons([tuple(v) for v in verts], [(3 * i, 3 * i + 1, 3 * i + 2) for i in range(triangles.shape[0])],
                                all_triangles=True, epsilon=0.0)
    theirs, their_distance = blender_cast(tree, rays[:, 0].double().numpy(), rays[:, 1].double().numpy())
    ours = index.numpy()
    assert (ours == 0).sum() > 1000  # the play button is in front of the mesh
    assert ((ours >= 0) == (theirs >= 0)).mean() >= 0.9999
    same = ours == theirs
    assert same.mean() >= 0.9999
    both = (ours >= 0) & (theirs >= 0)
    np.testing.assert_allclose(distance.numpy()[both], their_distance[both], rtol=1e-5)
    for k in np.nonzero(both & ~same)[0]:  # ties only
        t, _, h = kernels.triangle_intersect(rays[k, 0], rays[k, 1], *triangles[theirs[k]].unbind(0))
        assert bool(h) and abs(float(t) - float(distance[k])) <= 1e-5 * float(distance[k])
    # A hit on one side and a miss on the other only for rays on an outline edge: the
    # face one of them hits has the ray within 1e-5 (barycentric) of its edge.
    for k in np.nonzero((ours >= 0) != (theirs >= 0))[0]:
        face = ours[k] if ours[k] >= 0 else theirs[k]
        _, bary, _ = kernels.triangle_intersect(rays[k, 0].double(), rays[k, 1].double(), *triangles[face].double().unbind(0))
        assert float(bary.min().abs()) < 1e-5
