"""Odak's `learn.raytracing` functions, with Odak's names, arguments and return tuples.

A ray batch is `[m, 2, 3]` (start points, direction cosines), a normal `[m, 2, 3]`
(point, unit normal), a triangle `[3, 3]`, a sphere `[m, 4]`; angles are in degrees.
Each function is a thin adapter over `core.kernels`; docs/API.md is the reference for
every function here and says where this module departs from Odak (propagation keeps
the direction, the sphere is solved in closed form, a hit behind the start is no hit,
refraction never loops).
"""
import weakref

import torch

from . import _checks, kernels
from .ray import Rays
from .surfaces import Mesh, Sphere  # noqa: F401  (Sphere re-exported for the structured API)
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
    given; a given leaf tensor is used as is, with `requires_grad` switched on). Lists
    or tensors are accepted. Unlike Odak's version, `mirror` finds the nearest hit of
    each ray with `intersect_w_mesh` instead of visiting every triangle.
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


__all__ = [
    "create_ray", "create_ray_from_two_points", "propagate_ray", "define_sphere", "intersect_w_sphere",
    "define_plane", "center_of_triangle", "get_triangle_normal", "intersect_w_surface", "is_it_on_triangle",
    "intersect_w_triangle", "refract", "reflect", "intersect_w_mesh", "planar_mesh", "Rays",
]
