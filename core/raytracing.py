"""Odak's `learn.raytracing` functions, with Odak's names, arguments and return tuples.

A ray batch is `[m, 2, 3]` (start points, direction cosines), a normal `[m, 2, 3]`
(point, unit normal), a triangle `[3, 3]`, a sphere `[m, 4]`; angles are in degrees.
Each function is a thin adapter over `core.kernels`; see SPEC.md for where this
contract corrects Odak (propagation keeps the direction, the sphere is solved in
closed form, a hit behind the start is no hit, refraction never loops).
"""
import torch

from . import _checks, kernels
from .ray import Rays
from .surfaces import Sphere  # noqa: F401  (re-exported for the structured API)
from .tools import rotate_points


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
        raise _checks.shape_error("sphere", f"[4], [1, 4] or [{m}, 4]", sphere)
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
        raise _checks.shape_error(name, "[3, 3] or [T, 3, 3]", value)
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
            raise _checks.shape_error(name, "[3, 3] or [1, 3, 3] (use intersect_w_mesh for many)", triangle)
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
    Returns `[m]` booleans.
    """
    p = _checks.points(point_to_check, "point_to_check")
    tri = _one_triangle(triangle).to(p.dtype)
    n = torch.linalg.cross(tri[1] - tri[0], tri[2] - tri[0])
    drop = int(n.abs().argmax())
    keep = [i for i in range(3) if i != drop]
    a, b, c = tri[0, keep], tri[1, keep], tri[2, keep]
    q = p[:, keep]
    area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
    if area < 0:
        b, c = c, b
    elif area == 0:
        return torch.zeros(p.shape[0], dtype=torch.bool, device=p.device)
    inside = torch.ones(p.shape[0], dtype=torch.bool, device=p.device)
    for start, end in ((a, b), (b, c), (c, a)):
        edge = end - start
        # Evaluated from the lexicographically smaller endpoint, so that the triangle
        # across a shared edge computes the same number with the opposite sign.
        swap = bool(start[0] > end[0] or (start[0] == end[0] and start[1] > end[1]))
        low, high = (end, start) if swap else (start, end)
        e = (high[0] - low[0]) * (q[:, 1] - low[1]) - (high[1] - low[1]) * (q[:, 0] - low[0])
        e = -e if swap else e
        owned = bool(edge[1] < 0 or (edge[1] == 0 and edge[0] < 0))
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
    direction, _ = kernels.refract_direction(vector[:, 1], normvector[:, 1], n1, n2)
    return torch.stack((normvector[:, 0], direction), dim=1)


def reflect(input_ray, normal):
    """Mirror reflection about the normals (any length). Returns rays starting at the normals' points."""
    input_ray = _checks.rays(input_ray, "input_ray")
    normal = _checks.rays(normal, "normal")
    input_ray, normal = _checks.broadcast_rows("input_ray", input_ray, "normal", normal)
    direction = kernels.reflect_direction(input_ray[:, 1], normal[:, 1])
    return torch.stack((normal[:, 0], direction), dim=1)


__all__ = [
    "create_ray", "create_ray_from_two_points", "propagate_ray", "define_sphere", "intersect_w_sphere",
    "define_plane", "center_of_triangle", "get_triangle_normal", "intersect_w_surface", "is_it_on_triangle",
    "intersect_w_triangle", "refract", "reflect", "Rays",
]

# Meshes (issue #3): many triangles at once, with occlusion.
from .mesh import intersect_w_mesh, planar_mesh  # noqa: E402

__all__ += ["intersect_w_mesh", "planar_mesh"]
