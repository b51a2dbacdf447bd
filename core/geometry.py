"""Pure geometry shared by the core and the Blender bridge: frames, rectangles, prisms,
icospheres and solids of revolution. Torch only; float64 unless told otherwise."""
import math

import torch

from . import _checks, kernels


def orthonormal_frame(normal, up=None):
    """Unit (right, up, normal) for a plane normal; `up` is a hint for the image's up direction.

    `right = up x normal`, so (right, up) read as x to the right and y up when seen from
    the side the normal points to."""
    n = kernels.normalize(normal)
    if up is None:
        up = torch.tensor([0.0, 1.0, 0.0], dtype=n.dtype, device=n.device)
        if abs(float(kernels.dot(up, n))) > 0.99:
            up = torch.tensor([0.0, 0.0, 1.0], dtype=n.dtype, device=n.device) if abs(float(n[2])) < 0.99 else torch.tensor([1.0, 0.0, 0.0], dtype=n.dtype, device=n.device)
    up = up.to(n.dtype)
    right = torch.linalg.cross(up, n)
    if float(kernels.safe_norm(right)) == 0:
        raise ValueError("up: expected a direction not parallel to the normal")
    right = kernels.normalize(right)
    return right, torch.linalg.cross(n, right), n


def rectangle_corners(center, normal, size, up=None):
    """The four corners `[4, 3]` of a `size = (width, height)` rectangle: bottom-left,
    bottom-right, top-right, top-left, counter-clockwise seen from the side `normal`
    points to, framed by `orthonormal_frame` (right = up x normal). Differentiable."""
    center = _checks.points(center, "center")[0]
    normal = _checks.points(normal, "normal", like=center)[0]
    up = None if up is None else _checks.points(up, "up", like=center)[0]
    size = _checks.as_tensor(size, "size", like=center).reshape(-1).expand(2)
    right, upv, _ = orthonormal_frame(normal, up)
    r, u = right * (size[0] / 2), upv * (size[1] / 2)
    return torch.stack((center - r - u, center + r - u, center + r + u, center - r + u))


def rectangle_triangles(center, normal, size, up=None):
    """Two triangles `[2, 3, 3]` for a rectangle, wound so that their normal is `normal`."""
    a, b, c, d = rectangle_corners(_checks.geometry(center, "center"), normal, size, up)
    return torch.stack((torch.stack((a, b, c)), torch.stack((a, c, d))))


def prism_triangles(center, side, length, axis=(0.0, 1.0, 0.0), up=(0.0, 0.0, 1.0)):
    """A closed equilateral triangular prism `[8, 3, 3]`, outward normals.

    The triangle's edge is `side`, the prism runs `length` along `axis`, one apex points
    along `up` (which must not be parallel to `axis`).
    """
    c = _checks.points(_checks.geometry(center, "center"), "center")[0]
    a = _checks.points(axis, "axis", like=c)[0]
    right, upv, n = orthonormal_frame(a, _checks.points(up, "up", like=c)[0])
    radius = side / math.sqrt(3.0)
    corners = [c + radius * (math.cos(t) * right + math.sin(t) * upv) for t in (math.pi / 2, math.pi / 2 + 2 * math.pi / 3, math.pi / 2 + 4 * math.pi / 3)]
    half = n * length / 2
    front = [p + half for p in corners]
    back = [p - half for p in corners]
    tris = [(front[0], front[1], front[2]), (back[0], back[2], back[1])]
    for i in range(3):
        j = (i + 1) % 3
        tris += [(back[i], back[j], front[j]), (back[i], front[j], front[i])]
    tris = torch.stack([torch.stack(t) for t in tris])
    # Orient every face outward (away from the centre).
    normals = torch.linalg.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    outward = ((tris.mean(1) - c) * normals).sum(-1) > 0
    return torch.where(outward[:, None, None], tris, tris[:, [0, 2, 1]])


def icosphere(subdivisions=0, radius=1.0, dtype=None, device=None):
    """A geodesic sphere: an icosahedron whose faces are split in four `subdivisions`
    times, every vertex projected onto the sphere. Returns `(vertices [V, 3], faces [F, 3])`
    with `F = 20 * 4**subdivisions`, faces wound counter-clockwise seen from outside
    (normals by the right-hand rule point outward)."""
    dtype = dtype or torch.get_default_dtype()
    g = (1.0 + 5.0 ** 0.5) / 2.0
    v = torch.tensor([[-1, g, 0], [1, g, 0], [-1, -g, 0], [1, -g, 0], [0, -1, g], [0, 1, g], [0, -1, -g], [0, 1, -g],
                      [g, 0, -1], [g, 0, 1], [-g, 0, -1], [-g, 0, 1]], dtype=torch.float64, device=device)
    f = torch.tensor([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4], [11, 10, 2],
                      [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5],
                      [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]], device=device)
    v = v / v.norm(dim=1, keepdim=True)
    for _ in range(int(subdivisions)):
        edges = torch.cat((f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]])).sort(dim=1).values
        unique, inverse = torch.unique(edges, dim=0, return_inverse=True)
        middle = v[unique[:, 0]] + v[unique[:, 1]]
        middle = middle / middle.norm(dim=1, keepdim=True)
        m = inverse.reshape(3, -1).T + v.shape[0]
        v = torch.cat((v, middle))
        a, b, c = f.T
        ab, bc, ca = m.T
        f = torch.cat((torch.stack((a, ab, ca), 1), torch.stack((b, bc, ab), 1),
                       torch.stack((c, ca, bc), 1), torch.stack((ab, bc, ca), 1)))
    return (v * radius).to(dtype), f



def revolve(profile, normals=None, segments=128):
    """A surface of revolution about the local z axis: `(vertices [V, 3], faces [F, 3],
    normals [V, 3] or None)` in float64.

    profile `[P, 2]`: (r, z) points in order, r >= 0; a point with r = 0 becomes one
    vertex on the axis, the others a ring of `segments` vertices. The faces' normals (by
    the right-hand rule) point to the left of the profile's direction in the (r, z)
    plane: a profile running outward in r at fixed z faces +z. normals `[P, 2]`: the
    profile's unit normals (n_r, n_z) at its points, revolved with it (smooth shading).
    A point given twice in a row makes a crease: one ring for each of its two normals."""
    profile = torch.as_tensor(profile, dtype=torch.float64)
    phi = torch.arange(segments, dtype=torch.float64) * (2 * math.pi / segments)
    cos, sin = torch.cos(phi), torch.sin(phi)
    rings, vertices, vertex_normals, offset = [], [], [], 0
    for i in range(profile.shape[0]):
        r, z = float(profile[i, 0]), float(profile[i, 1])
        nr, nz = (0.0, 0.0) if normals is None else (float(normals[i][0]), float(normals[i][1]))
        if r == 0.0:
            vertices.append(torch.tensor([[0.0, 0.0, z]], dtype=torch.float64))
            vertex_normals.append(torch.tensor([[0.0, 0.0, nz]], dtype=torch.float64))
            rings.append(torch.full((segments,), offset, dtype=torch.long))
            offset += 1
        else:
            vertices.append(torch.stack((r * cos, r * sin, torch.full_like(cos, z)), -1))
            vertex_normals.append(torch.stack((nr * cos, nr * sin, torch.full_like(cos, nz)), -1))
            rings.append(torch.arange(offset, offset + segments))
            offset += segments
    faces = []
    for i, (a, b) in enumerate(zip(rings[:-1], rings[1:])):
        if bool((profile[i] == profile[i + 1]).all()):
            continue  # a repeated point is a crease (two normals), not a band
        a1, b1 = a.roll(-1), b.roll(-1)
        for tri in (torch.stack((a, b1, a1), 1), torch.stack((a, b, b1), 1)):
            keep = (tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 0] != tri[:, 2])
            faces.append(tri[keep])
    return torch.cat(vertices), torch.cat(faces), (torch.cat(vertex_normals) if normals is not None else None)
