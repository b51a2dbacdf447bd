"""Odak's `learn.raytracing` functions, with Odak's names, arguments and return tuples.

A ray batch is `[m, 2, 3]` (start points, direction cosines), a normal `[m, 2, 3]`
(point, unit normal), a triangle `[3, 3]`, a sphere `[m, 4]`; angles are in degrees.
Each function is a thin adapter over the structured core (`core.kernels`, the mesh
search, `core.detector.Detector`, the cone sources of `core.sources`); docs/API.md is the
reference for every function here and says where this module departs from Odak
(propagation keeps the direction, the sphere is solved in closed form, a hit behind the
start is no hit, refraction never loops, the detector's image is differentiable).
"""
import weakref

import torch

from . import _checks, kernels
from .ray import Rays
from .surfaces import Mesh, Sphere  # noqa: F401  (Sphere re-exported for the structured API)
from .tools import grid_sample, rotate_points


def create_ray(xyz, abg, direction=False):
    """Rays from start points `[3]`/`[m, 3]` and angles `abg` to the X, Y, Z axes in degrees.

    With `direction=True`, `abg` holds the direction cosines themselves. Returns `[m, 2, 3]`.
    The cosines of three arbitrary angles need not have unit length; they are kept as given.
    """
    points = _checks.points(xyz, "xyz")
    abg = _checks.points(abg, "abg", like=points)
    points, abg = _checks.broadcast_rows("xyz", points, "abg", abg)
    cosines = abg if direction else torch.cos(torch.deg2rad(abg))
    return torch.stack((points, cosines), dim=1)


def create_ray_from_two_points(x0y0z0, x1y1z1):
    """Rays from start points toward end points (`[3]` or `[m, 3]` each; a single point is broadcast).

    Coincident points give NaN directions. Returns `[m, 2, 3]`.
    """
    start = _checks.points(x0y0z0, "x0y0z0")
    end = _checks.points(x1y1z1, "x1y1z1", like=start)
    start, end = _checks.broadcast_rows("x0y0z0", start, "x1y1z1", end)
    delta = end - start
    length = kernels.safe_norm(delta)
    cosines = torch.where((length > 0).unsqueeze(-1), delta / torch.where(length > 0, length, torch.ones_like(length)).unsqueeze(-1),
                          torch.full_like(delta, float("nan")))
    return torch.stack((start, cosines), dim=1)


def propagate_ray(ray, distance):
    """Move each start point `distance` (`[m]`, `[m, 1]` or one value) along its direction; the direction is kept."""
    single = isinstance(ray, torch.Tensor) and ray.ndim == 2
    ray = _checks.rays(ray)
    distance = _checks.per_ray(distance, "distance", ray.shape[0], ray)
    out = torch.stack((ray[:, 0] + distance.unsqueeze(-1) * ray[:, 1], ray[:, 1]), dim=1)
    return out[0] if single else out


def define_sphere(center=[[0.0, 0.0, 0.0]], radius=[1.0]):
    """Spheres `[m, 4]` (centre x, y, z, radius) from centres `[3]`/`[m, 3]` and radii."""
    center = _checks.points(center, "center")
    radius = _checks.as_tensor(radius, "radius", like=center).reshape(-1, 1)
    center, radius = _checks.broadcast_rows("center", center, "radius", radius)
    return torch.cat((center, radius), dim=1)


def _spheres(sphere, m, like):
    sphere = _checks.as_tensor(sphere, "sphere", like=like)
    if sphere.ndim == 1 and sphere.shape[0] == 4:
        sphere = sphere.unsqueeze(0)
    if sphere.ndim != 2 or sphere.shape[1] != 4 or sphere.shape[0] not in (1, m):
        raise _checks.shape_error("sphere", ("[4]", "[1, 4]", f"[{m}, 4]"), sphere)
    return sphere


def intersect_w_sphere(ray, sphere, learning_rate=None, number_of_steps=None, error_threshold=None):
    """Nearest intersection in front of each ray with a sphere, in closed form.

    ray `[m, 2, 3]`; sphere `[4]`, `[1, 4]` or one per ray `[m, 4]`. The optimizer
    keywords of Odak's iterative version are accepted and ignored (the root is exact).
    Returns `(intersecting_ray [k, 2, 3], intersecting_normal [k, 2, 3], distance [m], check [m])`:
    the hitting rays moved to their hit points (directions kept), the hit points with the
    outward unit normals, the distance along each ray (+inf for a miss; in units of the
    direction vector's length), and the hit mask.
    """
    ray = _checks.rays(ray)
    sphere = _spheres(sphere, ray.shape[0], ray)
    center, radius = sphere[:, :3], sphere[:, 3]
    distance, check = kernels.sphere_intersect(ray[:, 0], ray[:, 1], center, radius)
    safe = torch.where(check, distance, torch.zeros_like(distance))
    points = ray[:, 0] + safe.unsqueeze(-1) * ray[:, 1]
    normals = kernels.sphere_normal(points, center, radius)
    intersecting_ray = torch.stack((points, ray[:, 1]), dim=1)[check]
    intersecting_normal = torch.stack((points, normals), dim=1)[check]
    return intersecting_ray, intersecting_normal, distance, check


def define_plane(point, angles=[0.0, 0.0, 0.0]):
    """A `[3, 3]` triangle spanning the plane through `point`, tilted by `angles` (degrees).

    The untilted plane is z = point's z with its normal along +z.
    """
    point = _checks.points(point, "point")
    base = torch.tensor([[10.0, 10.0, 0.0], [0.0, 10.0, 0.0], [0.0, 0.0, 0.0]], dtype=point.dtype, device=point.device)
    plane, _, _, _ = rotate_points(base, angles=angles, offset=point)
    return plane


def center_of_triangle(triangle):
    """Centroids: `[3]` for a `[3, 3]` triangle, `[T, 3]` for `[T, 3, 3]`."""
    triangle = _triangles(triangle, "triangle")
    return triangle.mean(dim=-2)


def _triangles(value, name):
    value = _checks.as_tensor(value, name)
    if value.ndim not in (2, 3) or tuple(value.shape[-2:]) != (3, 3):
        raise _checks.shape_error(name, ("[3, 3]", "[T, 3, 3]"), value)
    return value


def get_triangle_normal(triangle, triangle_center=None):
    """Centroid (or `triangle_center`) and unit normal by the right-hand rule over the vertex order.

    Returns `[2, 3]` for one triangle `[3, 3]`, `[T, 2, 3]` for `[T, 3, 3]`. Zero-area triangles give a NaN normal.
    """
    triangle = _triangles(triangle, "triangle")
    normal = kernels.triangle_normal(triangle[..., 0, :], triangle[..., 1, :], triangle[..., 2, :])
    center = triangle.mean(dim=-2) if triangle_center is None else _checks.as_tensor(triangle_center, "triangle_center", like=triangle).expand_as(normal)
    return torch.stack((center, normal), dim=-2)


def _one_triangle(triangle, name="triangle"):
    triangle = _triangles(triangle, name)
    if triangle.ndim == 3:
        if triangle.shape[0] != 1:
            raise _checks.shape_error(name, ("[3, 3]", "[1, 3, 3]"), triangle, note="intersect_w_mesh takes many triangles")
        triangle = triangle[0]
    return triangle


def intersect_w_surface(ray, points):
    """Intersection with the plane through a triangle's three points.

    Returns `(normal [m, 2, 3], distance [m, 1])`: the hit points with the plane's unit
    normal, and the distance along each ray. Rays parallel to the plane give NaN.
    """
    ray = _checks.rays(ray)
    triangle = _one_triangle(points, "points")
    normal = kernels.triangle_normal(triangle[0], triangle[1], triangle[2])
    # NaN (a zero-area triangle's normal, a parallel ray's distance) is put into the
    # outputs with torch.where, never multiplied in: 0 * NaN would reach the gradients.
    has_plane = ~torch.isnan(normal).any(-1)
    distance, den = kernels.plane_intersect(ray[:, 0], ray[:, 1], triangle[0],
                                            torch.where(has_plane, normal, torch.zeros_like(normal)))
    meets = (den != 0).unsqueeze(-1)
    hit = ray[:, 0] + torch.where(meets[:, 0], distance, torch.zeros_like(distance)).unsqueeze(-1) * ray[:, 1]
    hit = torch.where(meets, hit, torch.full_like(hit, float("nan")))
    return torch.stack((hit, normal.expand_as(hit)), dim=1), distance.unsqueeze(-1)


def is_it_on_triangle(point_to_check, triangle):
    """True for points inside a triangle, judged in the triangle's plane.

    Points `[3]` or `[m, 3]` (assumed on or near the plane), triangle `[3, 3]`. The test
    is done in the coordinate plane that the triangle's normal is closest to, with 2-D
    edge functions; a point exactly on an edge is inside for exactly one of two
    triangles that share that edge (a top-left rule), so in a mesh it counts once.
    Returns `[m]` booleans. The one-triangle case of `is_it_on_triangle_batch`.
    """
    p = _checks.points(point_to_check, "point_to_check")
    tri = _one_triangle(triangle)
    return is_it_on_triangle_batch(p, tri.unsqueeze(0))[0]


def _points_per_triangle(value, name, like=None):
    """Points as `[T or 1, n, 3]` from `[3]`, `[n, 3]` or `[T, n, 3]`."""
    value = _checks.as_tensor(value, name, like=like)
    if value.ndim == 1 and value.shape[0] == 3:
        return value.reshape(1, 1, 3)
    if value.ndim == 2 and value.shape[1] == 3:
        return value.unsqueeze(0)
    if value.ndim == 3 and value.shape[2] == 3:
        return value
    raise _checks.shape_error(name, ("[3]", "[n, 3]", "[T, n, 3]"), value)


def is_it_on_triangle_batch(point_to_check, triangle):
    """`is_it_on_triangle` for many triangles at once.

    point_to_check `[T, n, 3]` (n points per triangle), or `[n, 3]` / `[3]` for the same
    points against every triangle; triangle `[T, 3, 3]` (or `[3, 3]`). Returns `[T, n]`
    booleans, each the answer `is_it_on_triangle` gives for that point and triangle (the
    same top-left rule on shared edges; zero-area triangles hold no point).
    """
    tri = _checks.triangles(triangle, "triangle")
    p = _points_per_triangle(point_to_check, "point_to_check", like=tri)
    tri = tri.to(p.dtype)
    if p.shape[0] not in (1, tri.shape[0]) and tri.shape[0] != 1:
        raise ValueError(f"point_to_check, triangle: expected one set of points per triangle ({tri.shape[0]}) or one "
                         f"set for all, got {p.shape[0]}")
    count = max(p.shape[0], tri.shape[0])
    tri = tri.expand(count, 3, 3)
    p = p.expand(count, *p.shape[1:])
    with torch.no_grad():
        n = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        drop = n.abs().argmax(-1)
        # The two coordinates kept, in increasing order: drop x -> (y, z), y -> (x, z), z -> (x, y).
        first = torch.where(drop == 0, 1, 0)
        second = torch.where(drop == 2, 1, 2)
        keep = torch.stack((first, second), -1)  # [T, 2]
        corners = tri.gather(2, keep.unsqueeze(1).expand(count, 3, 2))  # [T, 3, 2]
        q = p.detach().gather(2, keep.unsqueeze(1).expand(count, p.shape[1], 2))  # [T, n, 2]
        a, b, c = corners[:, 0], corners[:, 1], corners[:, 2]
        area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
        flip = (area < 0).unsqueeze(-1)
        b, c = torch.where(flip, c, b), torch.where(flip, b, c)
        inside = (area != 0).unsqueeze(-1).expand(count, p.shape[1]).clone()
        for start, end in ((a, b), (b, c), (c, a)):
            edge = end - start
            # Evaluated from the lexicographically smaller endpoint, so that the triangle
            # across a shared edge computes the same number with the opposite sign.
            swap = (start[:, 0] > end[:, 0]) | ((start[:, 0] == end[:, 0]) & (start[:, 1] > end[:, 1]))
            low = torch.where(swap.unsqueeze(-1), end, start).unsqueeze(1)
            high = torch.where(swap.unsqueeze(-1), start, end).unsqueeze(1)
            e = (high[..., 0] - low[..., 0]) * (q[..., 1] - low[..., 1]) - (high[..., 1] - low[..., 1]) * (q[..., 0] - low[..., 0])
            e = torch.where(swap.unsqueeze(-1), -e, e)
            owned = ((edge[:, 1] < 0) | ((edge[:, 1] == 0) & (edge[:, 0] < 0))).unsqueeze(-1)
            inside &= (e > 0) | ((e == 0) & owned)
    return inside


def intersect_w_triangle(ray, triangle):
    """Intersection with one triangle `[3, 3]` or `[1, 3, 3]`.

    Returns `(normal [m, 2, 3], distance [m, 1], intersecting_ray [k, 2, 3],
    intersecting_normal [k, 2, 3], check [1, m])`: the plane hit and distance of every
    ray (as `intersect_w_surface`), the rays that hit the triangle in front of their
    start and their normals, and the hit mask. The inside test is watertight (shared
    edges and vertices never let a ray through).
    """
    ray = _checks.rays(ray)
    tri = _one_triangle(triangle)
    normal, distance = intersect_w_surface(ray, tri)
    _, _, check = kernels.triangle_intersect(ray[:, 0], ray[:, 1], tri[0], tri[1], tri[2])
    return normal, distance, ray[check], normal[check], check.unsqueeze(0)


def _plane_batch(ray, tri):
    """Plane distances `[T, n]` of every ray against every triangle's plane, with the unit
    normals `[T, 3]` (NaN for zero-area triangles) and the mask of pairs that meet."""
    normal = kernels.triangle_normal(tri[:, 0], tri[:, 1], tri[:, 2])
    has_plane = ~torch.isnan(normal).any(-1, keepdim=True)
    plane = torch.where(has_plane, normal, torch.zeros_like(normal))
    # t = n . (v0 - o) / (n . d) for all pairs at once, as two small matrix products.
    den = torch.einsum("tk,nk->tn", plane, ray[:, 1])
    num = torch.einsum("tk,nk->tn", plane, ray[:, 0]).neg_().add_((plane * tri[:, 0]).sum(-1, keepdim=True))
    meets = den != 0
    if torch.is_grad_enabled() and (ray.requires_grad or tri.requires_grad):
        distance = torch.where(meets, num / torch.where(meets, den, torch.ones_like(den)), torch.full_like(den, float("nan")))
    else:  # the same numbers, in place
        distance = num.div_(den).masked_fill_(~meets, float("nan"))
    return distance, normal, meets


def _plane_hits(ray, distance, normal, meets):
    """`[T, n, 2, 3]`: the plane hit of every pair (NaN where the ray runs parallel) and the normals."""
    count, m = distance.shape
    out = torch.empty((count, m, 2, 3), dtype=distance.dtype, device=distance.device)
    grad = torch.is_grad_enabled() and (ray.requires_grad or normal.requires_grad)
    parallel = not bool(meets.all())
    if grad or parallel:
        # Put NaN in with torch.where, never through the product: 0 * NaN would reach the gradients.
        safe = torch.where(meets, distance, torch.zeros_like(distance))
        hit = torch.addcmul(ray[:, 0].unsqueeze(0), safe.unsqueeze(-1), ray[:, 1].unsqueeze(0))
        hit = torch.where(meets.unsqueeze(-1), hit, torch.full_like(hit, float("nan")))
        return torch.stack((hit, normal.unsqueeze(1).expand_as(hit)), dim=2)
    torch.addcmul(ray[:, 0].unsqueeze(0), distance.unsqueeze(-1), ray[:, 1].unsqueeze(0), out=out[:, :, 0])
    out[:, :, 1] = normal.unsqueeze(1)
    return out


def intersect_w_surface_batch(ray, triangle):
    """`intersect_w_surface` for every pair of a ray and a triangle's plane.

    ray `[n, 2, 3]` (or `[2, 3]`), triangle `[T, 3, 3]` (or `[3, 3]`). Returns
    `(normal [T, n, 2, 3], distance [T, n])`: per pair the point where the ray's line
    meets the triangle's plane with the plane's unit normal (right-hand rule), and the
    distance along the ray (in units of its direction's length; behind the start too).
    Pairs where the ray runs parallel to the plane, and zero-area triangles, give NaN.
    """
    ray = _checks.rays(ray)
    tri = _checks.triangles(triangle, "triangle").to(ray.dtype)
    distance, normal, meets = _plane_batch(ray, tri)
    return _plane_hits(ray, distance, normal, meets), distance


def intersect_w_triangle_batch(ray, triangle):
    """Every ray against every triangle (Odak's batch form of `intersect_w_triangle`).

    ray `[n, 2, 3]` (or `[2, 3]`), triangle `[T, 3, 3]` (or `[3, 3]`). Returns
    `(normal [T, n, 2, 3], distance, intersecting_ray, intersecting_normal, check [T, n])`:
    the plane hits of all pairs (as `intersect_w_surface_batch`), and per triangle (a
    list of T entries, in the triangles' order, empty where no ray hits) the distances
    `[k]`, the rays `[k, 2, 3]` and the normals `[k, 2, 3]` of the k rays that hit it, in
    the rays' order; `check` is true where a ray hits the triangle in front of its start.
    Each pair is decided by the watertight triangle kernel of `intersect_w_triangle`
    (edges count, parallel rays miss); only pairs whose ray passes through the
    triangle's bounding sphere are handed to it. Every triangle a ray crosses counts,
    not only the nearest (`intersect_w_mesh` finds the nearest).
    """
    ray = _checks.rays(ray)
    tri = _checks.triangles(triangle, "triangle").to(ray.dtype)
    distance, normal, meets = _plane_batch(ray, tri)
    with torch.no_grad():
        # Candidates: the triangles whose bounding sphere (about the centroid, 1% larger) the
        # ray's line passes through: |(c - o) x u|^2 = |c - o|^2 - ((c - o) . u)^2 <= R^2 for
        # the unit direction u, from float64 matrix products, in place (at millions of pairs
        # the passes over memory are the cost). The kernel then decides each candidate.
        o, v = ray[:, 0].detach().double(), tri.detach().double()
        u = kernels.normalize(ray[:, 1].detach().double())
        c = v.mean(1)
        reach = (v - c.unsqueeze(1)).norm(dim=-1).amax(-1, keepdim=True) * 1.01
        squared = (c @ o.t()).mul_(-2.0).add_((o * o).sum(-1)).add_((c * c).sum(-1, keepdim=True))  # |c - o|^2
        along = (c @ u.t()).sub_((o * u).sum(-1))  # (c - o) . u
        squared.sub_(along.square_())
        # The expansion's rounding: a few ulps of (|c| + |o|)^2.
        slack = 1e-12 * float(c.norm(dim=-1).max() + o.norm(dim=-1).max()) ** 2 if c.numel() and o.numel() else 0.0
        near = (squared <= reach.square_().add_(slack)).logical_and_(meets)
        pair_tri, pair_ray = near.nonzero(as_tuple=True)
        w = tri.detach()[pair_tri]
        _, _, hit = kernels.triangle_intersect(ray[pair_ray, 0].detach(), ray[pair_ray, 1].detach(), w[:, 0], w[:, 1], w[:, 2])
        check = torch.zeros_like(near)
        pair_tri, pair_ray = pair_tri[hit], pair_ray[hit]  # triangle-major, then the rays' order
        check[pair_tri, pair_ray] = True
        counts = check.sum(1).tolist()
    normal = _plane_hits(ray, distance, normal, meets)
    intersecting_ray = list(torch.split(ray[pair_ray], counts))
    intersecting_normal = list(torch.split(normal[pair_tri, pair_ray], counts))
    hit_distance = list(torch.split(distance[pair_tri, pair_ray], counts))
    return normal, hit_distance, intersecting_ray, intersecting_normal, check


def refract(vector, normvector, n1, n2, error=0.01):
    """Snell's law from medium `n1` into `n2` (numbers or per-ray `[m]` tensors).

    vector `[m, 2, 3]` incident rays, normvector `[m, 2, 3]` hit points and normals
    (either orientation). Returns rays `[m, 2, 3]` starting at the normals' points.
    Closed form: `error` (Odak's Newton tolerance) is accepted and unused. Rays under
    total internal reflection come back with NaN directions.
    """
    vector = _checks.rays(vector, "vector")
    normvector = _checks.rays(normvector, "normvector")
    vector, normvector = _checks.broadcast_rows("vector", vector, "normvector", normvector)
    m = vector.shape[0]
    n1 = _checks.per_ray(n1, "n1", m, vector)
    n2 = _checks.per_ray(n2, "n2", m, vector)
    for name, n in (("n1", n1), ("n2", n2)):
        if n.numel() and not bool((n.detach() > 0).all()):
            raise ValueError(f"{name}: expected indices of refraction > 0, got {float(n.detach().min())}")
    direction, _ = kernels.refract_direction(vector[:, 1], normvector[:, 1], n1, n2)
    return torch.stack((normvector[:, 0], direction), dim=1)


def reflect(input_ray, normal):
    """Mirror reflection about the normals (any length). Returns rays starting at the normals' points."""
    input_ray = _checks.rays(input_ray, "input_ray")
    normal = _checks.rays(normal, "normal")
    input_ray, normal = _checks.broadcast_rows("input_ray", input_ray, "normal", normal)
    direction = kernels.reflect_direction(input_ray[:, 1], normal[:, 1])
    return torch.stack((normal[:, 0], direction), dim=1)


# Meshes: many triangles at once, with occlusion.

# Acceleration structures of triangle tensors passed to intersect_w_mesh, by the
# tensor's identity; an entry goes when its tensor is freed (the cache holds no
# reference to the tensor itself), and is rebuilt when the tensor changes in place.
_STRUCTURES = {}


def _mesh_for(triangles, backend):
    """A Mesh over a triangle tensor that reuses the structures built for that tensor."""
    triangles = _checks.triangles(triangles)
    mesh = Mesh(triangles, None, backend)
    key = id(triangles)
    entry = _STRUCTURES.get(key)
    if entry is not None and entry[0]() is triangles:
        mesh._accel = entry[1]
    else:
        try:
            ref = weakref.ref(triangles, lambda _, key=key: _STRUCTURES.pop(key, None))
        except TypeError:  # pragma: no cover
            return mesh
        _STRUCTURES[key] = (ref, mesh._accel)
    return mesh


def intersect_w_mesh(ray, triangles, backend="auto"):
    """The nearest triangle in front of each ray (occlusion), differentiable.

    ray `[m, 2, 3]` or `[2, 3]`; triangles `[T, 3, 3]` (or `[3, 3]`, or a `core.Mesh`).
    `backend`: 'auto' (Embree on the CPU where installed, else the torch BVH), 'embree'
    or 'torch'; all give the same triangles except for ties at shared edges.
    Returns `(normal [m, 2, 3], distance [m], index [m], check [m])`: per ray the hit
    point and the unit normal of the hit triangle (right-hand rule over its vertex
    order, whichever side was hit), the distance along the ray (+inf for a miss), the
    triangle's index (-1 for a miss) and the hit mask. For a miss the point is the
    ray's start and the normal zero. Gradients reach the rays and the vertices.
    """
    ray = _checks.rays(ray)
    mesh = triangles if isinstance(triangles, Mesh) else _mesh_for(triangles, backend)
    # Directions are used as given (as intersect_w_triangle does): distances are in units
    # of their length, and each ray's answer is the single-triangle kernel's.
    # The rows of `ray` as they are (views): Embree's query makes the copies it needs.
    rays = Rays(ray[:, 0], ray[:, 1])
    out = torch.empty_like(ray, dtype=torch.promote_types(ray.dtype, mesh.dtype))
    hit = mesh._intersect(rays, None if isinstance(triangles, Mesh) and backend == "auto" else backend, out)
    if hit.point.requires_grad:  # then it was not written into out
        out = torch.stack((hit.point, hit.normal), dim=1)
    return out, hit.t, hit.index, hit.mask


class planar_mesh:
    """A height-field mirror of `2 * n0 * n1` triangles (Odak's `planar_mesh`).

    size `[2]`: the extent in x and y; number_of_meshes `[2]`: squares per side (each
    square is two triangles); angles `[3]` (degrees, about X then Y then Z, via
    `rotate_points`) and offset `[3]` place the plane; heights `[n0 + 1, n1 + 1, 1]`:
    the z of each grid point before the rotation, a trainable leaf tensor (zeros if not
    given; a given leaf tensor is used as is, with `requires_grad` switched on). Odak's
    own layout, `[n0, n1, 1]` (Odak counts grid points), is taken as a grid of n0 x n1
    points, and `number_of_meshes` becomes `[n0 - 1, n1 - 1]`. Lists or tensors are
    accepted. Unlike Odak's version, `mirror` finds the nearest hit of each ray with
    `intersect_w_mesh` instead of visiting every triangle.
    """

    def __init__(self, size=[1.0, 1.0], number_of_meshes=[10, 10], angles=[0.0, 0.0, 0.0], offset=[0.0, 0.0, 0.0],
                 device=torch.device("cpu"), heights=None):
        self.device = torch.device(device)
        dtype = heights.dtype if isinstance(heights, torch.Tensor) and heights.is_floating_point() else torch.get_default_dtype()
        like = torch.empty(0, dtype=dtype, device=self.device)
        self.size = _checks.as_tensor(size, "size", like=like).to(self.device, dtype).reshape(-1)
        if self.size.shape[0] != 2:
            raise _checks.shape_error("size", ("[2]",), self.size)
        try:
            n = number_of_meshes.tolist() if isinstance(number_of_meshes, torch.Tensor) else list(number_of_meshes)
            self.number_of_meshes = [int(n[0]), int(n[1])]
            if len(n) != 2 or min(self.number_of_meshes) < 1 or any(float(a) != int(a) for a in n):
                raise ValueError
        except (TypeError, ValueError, IndexError):
            raise ValueError(f"number_of_meshes: expected two integers >= 1, got {number_of_meshes!r}") from None
        self.angles = _checks.as_tensor(angles, "angles", like=like).to(self.device, dtype).reshape(1, 3)
        self.offset = _checks.as_tensor(offset, "offset", like=like).to(self.device, dtype).reshape(1, 3)
        self.init_heights(heights)

    def init_heights(self, heights=None):
        """Set `self.heights` (zeros when None) and the grid it lives on."""
        n0, n1 = self.number_of_meshes
        dtype = self.size.dtype
        if heights is None:
            self.heights = torch.zeros((n0 + 1, n1 + 1, 1), dtype=dtype, device=self.device, requires_grad=True)
        else:
            heights = _checks.as_tensor(heights, "heights")
            if tuple(heights.shape) == (n0, n1, 1) and min(n0, n1) >= 2:
                # Odak's layout: number_of_meshes counts grid points, (n0 - 1) x (n1 - 1) squares.
                self.number_of_meshes = n = [n0 - 1, n1 - 1]
                n0, n1 = n
            if tuple(heights.shape) not in ((n0 + 1, n1 + 1, 1), (n0 + 1, n1 + 1)):
                raise _checks.shape_error("heights", (f"[{n0 + 1}, {n1 + 1}, 1]", f"[{n0 + 1}, {n1 + 1}]"), heights,
                                          note="one height per grid point: number_of_meshes + 1 per side")
            heights = heights.to(self.device)
            if not heights.is_leaf:
                heights = heights.detach().clone()
            self.heights = heights.requires_grad_(True)
        x = torch.linspace(-0.5, 0.5, n0 + 1, dtype=dtype, device=self.device) * self.size[0]
        y = torch.linspace(-0.5, 0.5, n1 + 1, dtype=dtype, device=self.device) * self.size[1]
        self.X, self.Y = torch.meshgrid(x, y, indexing="ij")
        i, j = torch.meshgrid(torch.arange(n0, device=self.device), torch.arange(n1, device=self.device), indexing="ij")
        i, j = i.reshape(-1), j.reshape(-1)
        point = lambda a, b: a * (n1 + 1) + b
        first = torch.stack((point(i + 1, j), point(i + 1, j + 1), point(i, j + 1)), 1)
        second = torch.stack((point(i + 1, j), point(i, j + 1), point(i, j)), 1)
        # Odak's order: all first triangles of the squares, then all second ones.
        self.faces = torch.cat((first, second))

    def save_heights(self, filename="heights.pt"):
        """Save the heights with torch.save."""
        torch.save(self.heights.detach().clone(), filename)

    def save_heights_as_PLY(self, filename="mesh.ply"):
        """Save the mirror as it is now as an ASCII PLY mesh: the grid points (rotated and
        moved) as vertices and the triangles as faces, in `get_triangles()`'s order."""
        if not str(filename).lower().endswith(".ply"):
            raise ValueError(f"filename: expected a .ply file name, got {filename!r}")
        with torch.no_grad():
            vertices = self.get_vertices().double().cpu().tolist()
        faces = self.faces.cpu().tolist()
        lines = ["ply", "format ascii 1.0", "comment planar_mesh heights", f"element vertex {len(vertices)}",
                 "property float x", "property float y", "property float z", f"element face {len(faces)}",
                 "property list uchar int vertex_indices", "end_header"]
        lines += [f"{x:.9g} {y:.9g} {z:.9g}" for x, y, z in vertices]
        lines += [f"3 {a} {b} {c}" for a, b, c in faces]
        from .tools import write_atomic

        write_atomic(filename, ("\n".join(lines) + "\n").encode("ascii"))

    def get_vertices(self):
        """Grid points `[(n0 + 1) * (n1 + 1), 3]`, rotated and moved (differentiable)."""
        h = self.heights.reshape(self.X.shape)
        points = torch.stack((self.X, self.Y, h), -1).reshape(-1, 3)
        points, _, _, _ = rotate_points(points, angles=self.angles, offset=self.offset)
        return points

    def get_mesh(self, backend="auto"):
        """The mirror as a `core.Mesh` over the current heights."""
        return Mesh(self.get_vertices(), self.faces, backend)

    kind = "planar mesh"

    def tessellate(self, detail=None):
        """The current mirror for drawing: `(vertices, faces, None)` (flat faces)."""
        from .surfaces import Tessellation

        with torch.no_grad():
            return Tessellation(self.get_vertices().double().cpu(), self.faces.cpu(), None)

    def get_triangles(self):
        """Triangles `[2 * n0 * n1, 3, 3]`, rotated by `angles` and moved by `offset`; normals
        (right-hand rule) along +z before the rotation."""
        return self.get_vertices()[self.faces]

    def mirror(self, rays, backend="auto"):
        """Reflect rays `[m, 2, 3]` (or `[2, 3]`) off their nearest triangle.

        Returns `(reflected_rays [k, 2, 3], reflected_normals [k, 2, 3])` for the k rays
        that hit, in the rays' order: the reflected rays start at the hit points; the
        normals are the hit points and the unit normals of the hit triangles."""
        rays = _checks.rays(rays)
        normal, _, _, check = intersect_w_mesh(rays, self.get_mesh(backend))
        normal = normal[check]
        return reflect(rays[check], normal), normal


# The rest of Odak's names: more ray generators, circles, plane meshes, a detector.

def create_ray_from_all_pairs(x0y0z0, x1y1z1):
    """Rays from every start point to every end point: `[m, 3]` and `[n, 3]` (or `[3]`)
    give `[m * n, 2, 3]`, start-major (ray `i * n + j` runs from start i toward end j).
    Coincident points give NaN directions (as `create_ray_from_two_points`)."""
    start = _checks.points(x0y0z0, "x0y0z0")
    end = _checks.points(x1y1z1, "x1y1z1", like=start)
    m, n = start.shape[0], end.shape[0]
    return create_ray_from_two_points(start.repeat_interleave(n, 0), end.repeat(m, 1))


def _float_like(value, name):
    """A floating tensor; integers take the default dtype (Odak's scripts pass `torch.tensor([0, 0, 0])`)."""
    return _checks.as_tensor(value, name)


def _cone(count, tilt, angle_limit, like, name):
    """`count` unit directions spread evenly in solid angle within `angle_limit` degrees of
    +z turned by `tilt` (degrees about X, then Y, then Z): a `ConeSource`'s directions."""
    from .sources import MAX_RAYS, ConeSource

    value = count.item() if isinstance(count, torch.Tensor) and count.numel() == 1 else count
    if isinstance(value, bool) or not isinstance(value, (int, float)) or value != int(value) or not 1 <= value <= MAX_RAYS:
        raise ValueError(f"{name}: expected an integer from 1 to {MAX_RAYS:,}, got {count!r}")
    count = int(value)
    limit = float(angle_limit.detach() if isinstance(angle_limit, torch.Tensor) else angle_limit)
    if not 0.0 <= limit <= 180.0:
        raise ValueError(f"angle_limit: expected degrees in [0, 180], got {limit!r}")
    tilt = _checks.as_tensor(tilt, "tilt", like=like).reshape(-1)
    if tilt.shape[0] != 3:
        raise _checks.shape_error("tilt", ("[3]",), tilt)
    axis, _, _, _ = rotate_points(torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), angles=tilt.detach().double().cpu())
    if limit == 0.0:
        return axis.to(like.dtype).expand(count, 3).to(like.device)
    source = ConeSource([0.0, 0.0, 0.0], axis[0], half_angle=limit, rays=count)
    return source.emit(dtype=like.dtype, device=like.device).direction


def create_ray_from_point_w_luminous_angle(origin, num_ray, tilt, angle_limit):
    """`num_ray` rays from one point `origin` `[3]` into a cone of half-angle `angle_limit`
    degrees about +z tilted by `tilt` `[3]` (degrees about X, then Y, then Z).

    Returns `[num_ray, 2, 3]`. The directions are a cone source's (`core.sources.ConeSource`):
    spread evenly in solid angle over the cone, the same for the same arguments (Odak
    draws them at random, and from a cap wider than `angle_limit`). Gradients reach `origin`.
    """
    origin = _checks.points(_float_like(origin, "origin"), "origin")
    if origin.shape[0] != 1:
        raise _checks.shape_error("origin", ("[3]", "[1, 3]"), origin)
    direction = _cone(num_ray, tilt, angle_limit, origin, "num_ray")
    return torch.stack((origin.expand_as(direction), direction), dim=1)


def create_ray_from_grid_w_luminous_angle(center, size, no, tilt, num_ray_per_light, angle_limit):
    """A `no[0] x no[1]` grid of point lights over `size` (as `tools.grid_sample`, turned by
    `tilt` and moved to `center`), each sending `num_ray_per_light` rays into a cone of
    half-angle `angle_limit` degrees about the grid's normal (+z turned by `tilt`).

    Returns `[num_ray_per_light * no[0] * no[1], 2, 3]`, in Odak's order: ray `r * L + l`
    is ray r of light l (L lights). Each light sends the same cone source's directions
    (`create_ray_from_point_w_luminous_angle`). Gradients reach `center`.
    """
    center = _float_like(center, "center")
    samples, _, _, _ = grid_sample(no=no, size=size, center=center, angles=tilt)
    direction = _cone(num_ray_per_light, tilt, angle_limit, samples, "num_ray_per_light")
    lights, count = samples.shape[0], direction.shape[0]
    return torch.stack((samples.repeat(count, 1), direction.repeat_interleave(lights, 0)), dim=1)


def get_points_along_a_ray_segment(ray, distances):
    """Points at `distances` `[d]` (or `[1, d]`) along a ray.

    One ray (`[2, 3]` or `[1, 2, 3]`) gives `[d, 3]`, as in Odak. A batch `[m, 2, 3]`
    gives `[m, d, 3]`, with `distances` `[d]` for all rays or `[m, d]` one row per ray
    (Odak's version fails for more than one ray). Differentiable.
    """
    ray = _checks.rays(ray)
    distances = _checks.as_tensor(distances, "distances", like=ray)
    m = ray.shape[0]
    if distances.ndim == 0:
        distances = distances.reshape(1)
    if distances.ndim == 2 and distances.shape[0] == 1:
        distances = distances[0]
    if distances.ndim == 1:
        distances = distances.unsqueeze(0).expand(m, -1)
    if distances.ndim != 2 or distances.shape[0] != m:
        raise _checks.shape_error("distances", ("[d]", "[1, d]", f"[{m}, d]"), distances)
    d = distances.shape[1]
    points = propagate_ray(ray.repeat_interleave(d, 0), distances.reshape(-1))[:, 0].reshape(m, d, 3)
    return points[0] if m == 1 else points


def get_sphere_normal_torch(point, sphere):
    """Unit normals of a sphere at points on it: point `[3]` or `[m, 3]`, sphere `[4]`,
    `[1, 4]` or `[m, 4]`. Returns `[m, 2, 3]`: the points and the outward normals (Odak's
    point the other way, toward the centre; `intersect_w_sphere`'s point outward). A point
    at the centre gives a NaN normal."""
    point = _checks.points(point, "point")
    sphere = _spheres(sphere, point.shape[0], point)
    direction = create_ray_from_two_points(sphere[:, :3], point)[:, 1]
    return torch.stack((point.expand_as(direction), direction), dim=1)


def define_circle(center, radius, angles):
    """A circle in Odak's packed form: `[plane [3, 3], center [3], radius [1]]`, the plane
    through `center` tilted by `angles` (degrees, as `define_plane`)."""
    center = _checks.as_tensor(center, "center")
    radius = _checks.as_tensor(radius, "radius", like=center).reshape(-1)
    if radius.shape[0] != 1:
        raise _checks.shape_error("radius", ("a number", "[1]"), radius)
    return [define_plane(center, angles=angles), center, radius]


def intersect_w_circle(ray, circle):
    """Intersection with a circle from `define_circle`.

    Returns `(normal, distance)` as `intersect_w_surface` (`[m, 2, 3]` and `[m, 1]`; a
    `[2, 3]` ray gives a `[2, 3]` normal), with the distance set to 0 for every ray that
    misses the disc: its plane hit farther than the radius from the centre (the rim
    counts as inside), behind its start, or parallel to the plane (Odak leaves those two
    as they are: a negative distance, NaN).
    """
    single = isinstance(ray, torch.Tensor) and ray.ndim == 2
    try:
        plane, center, radius = circle
    except (TypeError, ValueError):
        raise ValueError("circle: expected [plane, center, radius], as define_circle returns") from None
    normal, distance = intersect_w_surface(ray, plane)
    center = _checks.points(center, "center", like=normal)[0]
    radius = _checks.as_tensor(radius, "radius", like=normal).reshape(-1)[:1]
    with torch.no_grad():
        reach = (normal[:, 0] - center).norm(dim=-1) <= radius
        inside = (reach & (distance[:, 0] > 0)).unsqueeze(-1)
    distance = torch.where(inside, distance, torch.zeros_like(distance))
    return (normal[0] if single else normal), distance


def define_plane_mesh(number_of_meshes=[10, 10], size=[1.0, 1.0], angles=[0.0, 0.0, 0.0], offset=[[0.0, 0.0, 0.0]]):
    """A flat mesh of `2 * n0 * n1` triangles covering `size` (n0 x n1 squares, two triangles
    each), turned by `angles` (degrees) about the origin, then moved by `offset` (`[3]`,
    `[1, 3]`, or one row per triangle `[2 * n0 * n1, 3]`). Returns `[2 * n0 * n1, 3, 3]`:
    the triangles at each square's (-x, -y) corner first, then the others, all with
    normals along +z before the turn. The grid of `planar_mesh` with zero heights (Odak's
    version fills only (n0 - 1) x (n1 - 1) squares, steps y by x's step and leaves the rest
    as zero-area triangles at the offset).
    """
    surface = planar_mesh(size=size, number_of_meshes=number_of_meshes, angles=angles)
    with torch.no_grad():
        triangles = surface.get_triangles()
    half = triangles.shape[0] // 2
    triangles = torch.cat((triangles[half:], triangles[:half]))
    offset = _checks.as_tensor(offset, "offset", like=triangles)
    if offset.ndim == 1:
        offset = offset.unsqueeze(0)
    if offset.ndim != 2 or offset.shape[1] != 3 or offset.shape[0] not in (1, triangles.shape[0]):
        raise _checks.shape_error("offset", ("[3]", "[1, 3]", f"[{triangles.shape[0]}, 3]"), offset)
    return triangles + offset.unsqueeze(1)


class detector:
    """Odak's image detector: a `size` rectangle through `center`, turned by `tilt`, of
    `resolution` pixels and `colors` channels, built on the differentiable `core.Detector`.

    Pixel `[c, i, j]` lies at the i-th step along the detector's x (`size[0]`,
    `resolution[0]`) and the j-th along its y (`size[1]`, `resolution[1]`), as in Odak
    (x and y are the plane's axes after the turn by `tilt`, the normal +z turned).
    `intersect(rays, color=0)` adds the rays that meet the rectangle in front of them to
    channel `color`, each ray one unit of intensity shared bilinearly among its four
    nearest pixel centres (differentiable with respect to the rays), and returns
    `(points [m, 3], values [P], distance_image [m, P])`: every ray's hit on the plane
    (NaN for a ray parallel to it), this call's image flattened (P pixels), and the
    squared distance of each point to each pixel centre. `get_image()` is the image
    scaled to 0..1 (zeros where it is flat), `clear()` empties it.
    """

    def __init__(self, colors=3, center=[0.0, 0.0, 0.0], tilt=[0.0, 0.0, 0.0], size=[10.0, 10.0],
                 resolution=[100, 100], device=torch.device("cpu")):
        from .detector import Detector

        self.device = torch.device(device)
        if isinstance(colors, bool) or not isinstance(colors, int) or colors < 1:
            raise ValueError(f"colors: expected an integer >= 1, got {colors!r}")
        self.colors = colors
        like = torch.empty(0, device=self.device)
        self.surface_center = _checks.points(_checks.as_tensor(center, "center", like=like), "center")[0].to(self.device)
        like = self.surface_center
        self.surface_tilt = _checks.as_tensor(tilt, "tilt", like=like).reshape(-1).to(self.device)
        if self.surface_tilt.shape[0] != 3:
            raise _checks.shape_error("tilt", ("[3]",), self.surface_tilt)
        self.size = _checks.as_tensor(size, "size", like=like).reshape(-1).to(self.device)
        if self.size.shape[0] != 2 or not bool((self.size > 0).all()):
            raise ValueError(f"size: expected two positive numbers, got {self.size.tolist()}")
        try:
            res = resolution.tolist() if isinstance(resolution, torch.Tensor) else list(resolution)
            if len(res) != 2 or any(float(r) != int(r) or int(r) < 1 for r in res):
                raise ValueError
        except (TypeError, ValueError):
            raise ValueError(f"resolution: expected two integers >= 1, got {resolution!r}") from None
        self.resolution = torch.tensor([int(r) for r in res], device=self.device)
        self.pixel_size = self.size / self.resolution.to(self.size.dtype)
        self.pixel_diagonal_size = self.pixel_size.norm()
        self.pixel_diagonal_half_size = self.pixel_diagonal_size / 2.0
        self.plane = define_plane(self.surface_center, angles=self.surface_tilt)
        axes, _, _, _ = rotate_points(torch.eye(3, dtype=like.dtype, device=self.device), angles=self.surface_tilt)
        self._axes = axes.detach()  # rows: the detector's x, y and normal
        n0, n1 = int(res[0]), int(res[1])
        # core.Detector's rows run against its `up` and its columns along `right = up x normal`:
        # up = -x and right = y give Odak's layout, rows along x and columns along y.
        self._surface = Detector(self.surface_center.detach(), self._axes[2], (self.size[1].detach(), self.size[0].detach()),
                                 (n1, n0), up=-self._axes[0])
        steps = [((torch.arange(k, dtype=like.dtype, device=self.device) + 0.5) / k - 0.5) * self.size[i].detach()
                 for i, k in enumerate((n0, n1))]
        self._steps = steps
        self.pixel_locations = (self.surface_center.detach() + steps[0].view(-1, 1, 1) * self._axes[0]
                                + steps[1].view(1, -1, 1) * self._axes[1]).reshape(-1, 3)
        self.clear()

    def intersect(self, rays, color=0):
        """Register rays `[m, 2, 3]` (or `[2, 3]`) in channel `color`; returns `(points, values, distance_image)`."""
        if isinstance(color, bool) or not isinstance(color, int) or not 0 <= color < self.colors:
            raise ValueError(f"color: expected a channel from 0 to {self.colors - 1}, got {color!r}")
        rays = _checks.rays(rays)
        normals, _ = intersect_w_surface(rays, self.plane.to(rays.dtype))
        points = normals[:, 0]
        surface = self._surface.to(dtype=rays.dtype, device=rays.device)
        hit = surface.intersect(Rays(rays[:, 0], rays[:, 1]))
        landed = hit.point[hit.mask]
        image = surface.splat(landed, torch.ones(landed.shape[0], dtype=rays.dtype, device=rays.device))  # [n0, n1]
        channel = torch.arange(self.colors, device=image.device).view(-1, 1, 1) == color
        self.image = self.image.to(image.dtype) + torch.where(channel, image, torch.zeros_like(image))
        axes = self._axes.to(rays.dtype)
        local = (points - self.surface_center.to(rays.dtype)) @ axes.t()  # [m, 3]: x, y, off the plane
        dx = (local[:, :1] - self._steps[0].to(rays.dtype)) ** 2  # [m, n0]
        dy = (local[:, 1:2] - self._steps[1].to(rays.dtype)) ** 2  # [m, n1]
        distance_image = (dx.unsqueeze(-1) + dy.unsqueeze(1) + (local[:, 2:] ** 2).unsqueeze(-1)).reshape(points.shape[0], -1)
        return points, image.reshape(-1), distance_image

    def get_image(self):
        """The image `[colors, resolution[0], resolution[1]]` scaled to 0..1 (all zeros where it is flat)."""
        low, high = self.image.min(), self.image.max()
        span = high - low
        return torch.where(span > 0, (self.image - low) / torch.where(span > 0, span, torch.ones_like(span)),
                           torch.zeros_like(self.image))

    def clear(self):
        """Empty the image: zeros `[colors, resolution[0], resolution[1]]`."""
        self.image = torch.zeros(self.colors, int(self.resolution[0]), int(self.resolution[1]),
                                 dtype=self.surface_center.dtype, device=self.device)


__all__ = [
    "create_ray", "create_ray_from_two_points", "create_ray_from_all_pairs", "create_ray_from_point_w_luminous_angle",
    "create_ray_from_grid_w_luminous_angle", "propagate_ray", "get_points_along_a_ray_segment", "define_sphere",
    "intersect_w_sphere", "get_sphere_normal_torch", "define_plane", "define_plane_mesh", "define_circle",
    "center_of_triangle", "get_triangle_normal", "intersect_w_surface", "intersect_w_surface_batch", "intersect_w_circle",
    "is_it_on_triangle", "is_it_on_triangle_batch", "intersect_w_triangle", "intersect_w_triangle_batch", "refract",
    "reflect", "intersect_w_mesh", "planar_mesh", "detector", "grid_sample", "rotate_points", "Rays",
]
