"""Triangles: the one differentiable second phase of every triangle search, and a few
triangles searched exhaustively (the simple reference).

Every triangle search is split in two phases (DESIGN.md): which triangle each ray hits
is found without gradients (Embree, the torch BVH, or every triangle here), then
`second_phase` recomputes the hit for that face alone, in torch, so gradients reach ray
origins, directions and vertices at a cost of O(rays).
"""
import torch

from .. import kernels
from ..ray import Hit


CHECK_MARGIN = 2.0 ** -10


def face_table(v0, v1, v2):
    """Per face what the second phase needs, five `[..., 3]` vectors: the first vertex,
    the normal `n = (v1 - v0) x (v2 - v0)`, the two dual vectors `(e2 x n) / n.n` and
    `(n x e1) / n.n` whose dot products with `p - v0` are the barycentric weights of v1
    and v2 for a point p in the plane, and the unit normal (zero for degenerate faces)."""
    e1, e2 = v1 - v0, v2 - v0
    n = torch.linalg.cross(e1, e2)
    nn = kernels.dot3(n, n).unsqueeze(-1)
    inv = kernels.safe_divide(torch.ones_like(nn), nn)
    return v0, n, torch.linalg.cross(e2, n) * inv, torch.linalg.cross(n, e1) * inv, kernels.normalize(n)


def second_phase(rays, mesh, vertices, index, checked=True, out=None):
    """Differentiable hit record of each ray with its chosen face (`index`, -1: miss).

    The second phase: for the chosen face alone the distance to its plane, the point,
    the unit normal (right-hand rule) and the side are recomputed in torch, so gradients
    reach ray origins, directions and vertices at O(rays). Misses put no NaN into gradients. The
    per-face vectors come from the mesh's cache unless the vertices require grad. The
    work is done on the hit rows alone, as `[k, 3]` tensors whose dot products are
    taken by columns (`kernels.dot3`), and scattered back in place. Points and normals go into
    `out` `[m, 2, 3]` when it is given and nothing needs gradients.

    Where the candidates come from Embree (`checked` False) they must be confirmed:
    rays clearly inside the triangle and clearly in front (by CHECK_MARGIN) are, the
    others are judged by the watertight kernel (`core.kernels.triangle_intersect`).
    Returns then `(hit, rejected, near)`: the rows the kernel rejects (their `mask` is
    false, their other values are left for the caller to replace) and, for each, whether
    the ray passes inside the candidate but too near its start (the surface it leaves).
    """
    m = len(rays)
    origin, direction = rays.origin, rays.direction
    mask = index >= 0
    rows = mask.nonzero().squeeze(1)
    o, d, chosen = origin.index_select(0, rows), direction.index_select(0, rows), index.index_select(0, rows)
    graded = vertices.requires_grad and torch.is_grad_enabled()
    if graded:
        corners = mesh.faces.index_select(0, chosen)
        v0, n, a1, a2, normal = face_table(*(vertices.index_select(0, corners[:, k]) for k in range(3)))
    else:
        v0, n, a1, a2 = (x.index_select(0, chosen) for x in mesh.face_table(vertices.dtype)[:4])
    den = kernels.dot3(n, d)
    t = kernels.safe_divide(kernels.dot3(n, v0 - o), den)
    if not checked:
        with torch.no_grad():
            w = torch.addcmul(o, t.unsqueeze(-1), d).sub_(v0)
            u, v = kernels.dot3(w, a1), kernels.dot3(w, a2)
            # Clearly in front: the kernel's self-hit bound, in units of t, is below
            # eps (|o| + max |v - o|) / |d|_inf <= eps (2 |o| + scale) / |d|_inf.
            reach = CHECK_MARGIN / (1 - CHECK_MARGIN) * (2 * float(o.abs().max()) + mesh.scale()) if o.numel() else 0.0
            clear = ((torch.minimum(u, v) >= CHECK_MARGIN) & (u + v <= 1 - CHECK_MARGIN)
                     & (t * kernels.inf_norm(d) > reach))
            unsure = (~clear).nonzero().squeeze(1)
            rejected, near = rows[:0], clear[:0]
            if unsure.numel():
                tri = vertices.detach()[mesh.faces[chosen[unsure]]]
                _, bary, ok = kernels.triangle_intersect(o[unsure], d[unsure], tri[:, 0], tri[:, 1], tri[:, 2])
                mask.index_put_((rows[unsure],), ok)
                rejected, near = rows[unsure[~ok]], (bary >= 0).all(-1)[~ok]
    full = lambda shape, value, dtype: torch.full(shape, value, dtype=dtype, device=origin.device)
    along = full((m,), 0.0, t.dtype).index_copy_(0, rows, t)
    if t.requires_grad:
        out = None  # autograd does not write into given tensors
    # The point over every ray at once (t = 0 for a miss: the ray's start, exactly).
    point = torch.addcmul(origin, along.unsqueeze(-1), direction, **({} if out is None else {"out": out[:, 0]}))
    if graded:
        normal = full((m, 3), 0.0, normal.dtype).index_copy_(0, rows, normal)
    else:  # the unit normals after a zero row for the misses
        normal = torch.index_select(mesh.padded_normals(vertices.dtype), 0, index + 1,
                                    **({} if out is None else {"out": out[:, 1]}))
    far = full((m,), float("inf"), t.dtype).index_copy_(0, rows, t)
    hit = Hit(far, point, normal, mask,
              full((m,), False, torch.bool).index_copy_(0, rows, den < 0), index)
    return hit if checked else (hit, rejected, near)

