"""Triangle meshes at scale: the nearest triangle in front of each ray, with gradients.

The search is split in two phases (DESIGN.md):

1. *Which triangle* each ray hits is found without gradients, by the fastest tool at
   hand: Intel Embree (the `embreex` package) for tensors on the CPU, or a bounding
   volume hierarchy searched in torch (`TorchBVH`: any device, memory bounded by
   chunks) where Embree is missing or the tensors live elsewhere. `backend='auto'`
   picks; 'embree' or 'torch' force one.
2. The hit is then recomputed in torch for that face alone (`_surface_hits`: the
   distance to its plane, the point, the unit normal, the side), so gradients reach ray
   origins, directions and vertex positions at a cost of O(rays). It gives what
   `core.surfaces.hit_on_triangles` gives for the same choice, with fewer operations.

The answer is the one of the watertight kernel `core.kernels.triangle_intersect` (edges
and vertices count, back faces count, a hit must lie a few units in the last place in
front of the start): the torch search uses it for every test, and so agrees with
`intersect_w_triangle` ray by ray, ties at shared edges aside (the lowest index wins).

Embree works in float32 and is watertight along shared edges but not at shared
vertices (a ray through a vertex can slip between the triangles around it). Each
query ray is therefore moved sideways by 8 float32 units in the last place of its
coordinates (`JITTER`), and Embree's triangle is a candidate that the second phase
confirms for the original ray, in the caller's dtype: rays clearly inside it are
accepted as they are; the others go to the kernel. Where the kernel rejects the
candidate, a ray that starts on it (it leaves that surface) is asked again a little
further on; a ray that misses it by a hair (the move, or float32 against float64,
carried it across an edge) is settled among the faces sharing a vertex with it, or by
the exact torch search. What Embree finds to miss everything is a miss: this differs
from the torch search only for rays within those few units in the last place of a
mesh's outline (boundary edges, grazing silhouettes).
"""
import os
import weakref
from concurrent.futures import ThreadPoolExecutor

import torch

from . import _checks, kernels
from .ray import Hit, Rays
from .tools import rotate_points

try:  # Embree is optional: without it (or off the CPU) the torch search is used.
    from embreex import mesh_construction as _embree_mesh
    from embreex import rtcore_scene as _embree_scene
except ImportError:  # pragma: no cover - depends on the environment
    _embree_mesh = _embree_scene = None

BACKENDS = ("auto", "embree", "torch")

# Embree: the distance a disputed ray is advanced before it is asked again, in units
# in the last place (float32) of its start point's coordinates and of the disputed hit
# distance; each retry multiplies it by 16.
RETRY_ULPS = 64.0
RETRIES = 2


def embree_available():
    """True when the `embreex` package (Intel Embree) can be imported."""
    return _embree_scene is not None


# --------------------------------------------------------------------------- checks

def _triangle_soup(value, name="triangles"):
    value = _checks.as_tensor(value, name)
    if value.ndim == 2 and tuple(value.shape) == (3, 3):
        value = value.unsqueeze(0)
    if value.ndim != 3 or tuple(value.shape[1:]) != (3, 3):
        raise _checks.shape_error(name, "[3, 3] or [T, 3, 3]", value)
    return value


def _backend(backend, device):
    if backend not in BACKENDS:
        raise ValueError(f"backend: expected one of {', '.join(map(repr, BACKENDS))}, got {backend!r}")
    if backend == "embree":
        if not embree_available():
            raise RuntimeError("backend='embree': the embreex package is not installed (pip install embreex)")
        return "embree"
    if backend == "auto":
        return "embree" if embree_available() and device.type == "cpu" else "torch"
    return "torch"


# --------------------------------------------------------------------- the geometry

class Mesh:
    """A triangle mesh surface with `intersect(rays) -> Hit` (nearest hit per ray).

    Either `vertices` `[V, 3]` and integer `faces` `[F, 3]` (indices into the vertices),
    or a triangle soup `[F, 3, 3]` (or one triangle `[3, 3]`) with `faces=None`. The
    vertex tensor may require grad: hits are differentiable with respect to it.
    `backend` picks the search ('auto': Embree on the CPU where installed, else the
    torch BVH; 'embree'; 'torch'). The acceleration structures are built on first use
    and rebuilt only when the vertex tensor is replaced or changed in place.
    Hit records: `index` is the face hit (-1 for a miss), `normal` the unit normal by
    the right-hand rule over the face's vertex order, `front` true where the ray met
    the side that normal points to (back faces are hits too).
    """

    def __init__(self, vertices, faces=None, backend="auto"):
        self.soup = None
        if faces is None:
            self.soup = _triangle_soup(vertices, "vertices")
            self.faces = torch.arange(3 * self.soup.shape[0], device=self.soup.device).reshape(-1, 3)
        else:
            self.vertices = _checks.points(vertices, "vertices")
            faces = torch.as_tensor(faces, device=self.vertices.device)
            if faces.ndim != 2 or faces.shape[1] != 3 or faces.is_floating_point() or faces.dtype == torch.bool:
                raise _checks.shape_error("faces", "[F, 3] integers", faces)
            faces = faces.long()
            if faces.numel() and (faces.min() < 0 or faces.max() >= self.vertices.shape[0]):
                raise ValueError(f"faces: indices must lie in 0..{self.vertices.shape[0] - 1}, "
                                 f"got {int(faces.min())}..{int(faces.max())}")
            self.faces = faces
        _backend(backend, self.vertices.device)
        self.backend = backend
        self._accel = {}

    @classmethod
    def from_triangles(cls, triangles, backend="auto"):
        """A mesh from a triangle soup `[T, 3, 3]`."""
        return cls(triangles, None, backend)

    def __len__(self):
        return self.faces.shape[0]

    @property
    def vertices(self):
        """Vertex positions `[V, 3]` (for a soup, its corners in order: a fresh view each time)."""
        return self._vertices if self.soup is None else self.soup.reshape(-1, 3)

    @vertices.setter
    def vertices(self, value):
        self.soup = None
        self._vertices = value

    @property
    def dtype(self):
        return self.vertices.dtype

    @property
    def device(self):
        return self.vertices.device

    @property
    def triangles(self):
        """The faces as a differentiable triangle soup `[F, 3, 3]`."""
        return self.vertices[self.faces]

    # Acceleration structures, keyed on the identity and version of the tensors they
    # were built from (an in-place change bumps the version).
    def _key(self):
        if self.soup is not None:  # the faces of a soup are implied
            return (id(self.soup), self.soup._version)
        return (id(self._vertices), self._vertices._version, id(self.faces), self.faces._version)

    def _cached(self, kind, build):
        key = self._key()
        entry = self._accel.get(kind)
        if entry is None or entry[0] != key:
            entry = (key, build())
            self._accel[kind] = entry
        return entry[1]

    def embree(self):
        """The Embree scene of this mesh (built on first use)."""
        return self._cached("embree", lambda: EmbreeIndex(self.vertices, self.faces))

    def bvh(self, dtype=None):
        """The torch BVH of this mesh in `dtype` (default the vertices'; built on first use)."""
        dtype = dtype or self.dtype
        return self._cached(("bvh", dtype), lambda: TorchBVH(self.triangles.detach().to(dtype)))

    def welded_faces(self):
        """Faces `[F, 3]` over the distinct vertex positions (equal coordinates share an index)."""
        def build():
            _, inverse = torch.unique(self.vertices.detach(), dim=0, return_inverse=True)
            return inverse[self.faces]
        return self._cached("welded", build)

    def rings(self):
        """For each welded vertex the faces around it: `(offsets [V' + 1], faces [3F])`."""
        def build():
            welded = self.welded_faces().reshape(-1)
            order = welded.argsort(stable=True)
            counts = torch.bincount(welded, minlength=int(welded.max()) + 1 if welded.numel() else 0)
            offsets = torch.cat((counts.new_zeros(1), torch.cumsum(counts, 0)))
            return offsets, order // 3
        return self._cached("rings", build)

    def face_table(self, dtype=None):
        """The per-face vectors of `face_table`, each `[F, 3]` (no gradients; built on first use)."""
        dtype = dtype or self.dtype

        def build():
            v = self.vertices.detach().to(dtype)
            return tuple(x.contiguous() for x in face_table(v[self.faces[:, 0]], v[self.faces[:, 1]], v[self.faces[:, 2]]))
        return self._cached(("faces", dtype), build)

    def scale(self):
        """The largest |coordinate| of the finite vertices (built on first use)."""
        return self._cached("scale", lambda: kernels.largest_finite(self.vertices.detach()))

    def padded_normals(self, dtype=None):
        """The unit face normals `[F + 1, 3]` after a zero row (for misses): row
        `index + 1` is the normal of a hit record's face."""
        dtype = dtype or self.dtype
        def build():
            unit = self.face_table(dtype)[4]
            return torch.cat((unit.new_zeros(1, 3), unit))
        return self._cached(("normals", dtype), build)

    def bounding_spheres(self, dtype=None):
        """Per face a centre `[F, 3]` and a radius `[F]` (widened by rounding) enclosing it."""
        dtype = dtype or self.dtype
        def build():
            tri = self.triangles.detach().to(dtype)
            centre = tri.mean(1)
            radius = (tri - centre[:, None]).norm(dim=-1).amax(-1)
            radius = radius * (1 + 64 * torch.finfo(dtype).eps) + 64 * torch.finfo(dtype).eps * centre.abs().amax(-1)
            return centre, radius  # NaN for non-finite faces: never near a ray
        return self._cached(("spheres", dtype), build)

    def search(self, rays: Rays, backend=None):
        """Index of the nearest triangle hit by each ray (-1: none), without gradients."""
        with torch.no_grad():
            return self.intersect(Rays(rays.origin.detach(), rays.direction.detach()), backend).index

    def intersect(self, rays: Rays, backend=None) -> Hit:
        """The nearest hit of each ray (`Hit`, differentiable), see the class notes."""
        return self._intersect(rays, backend)

    def _intersect(self, rays, backend=None, out=None):
        """`intersect`; where nothing needs gradients, the points and normals are
        written into `out` `[m, 2, 3]` (Odak's layout) when given, and the hit record's
        `point` and `normal` are views of it."""
        if not isinstance(rays, Rays):
            raise TypeError(f"rays: expected core.Rays, got {type(rays).__name__} (use Rays.from_odak for [m, 2, 3])")
        if rays.device != self.device:
            raise ValueError(f"rays are on {rays.device}, the mesh on {self.device}: move one of them")
        dtype = torch.promote_types(rays.dtype, self.dtype)
        if rays.dtype != dtype:
            rays = Rays(rays.origin.to(dtype), rays.direction.to(dtype))
        vertices = self.vertices.to(dtype)
        backend = _backend(self.backend if backend is None else backend, self.device)
        origin, direction = rays.origin.detach(), rays.direction.detach()
        with torch.no_grad():
            if backend == "torch":
                index = self.bvh(dtype).search(origin, direction)
            else:
                index = self.embree().query(origin, direction, distances=False).to(self.device)
        if backend == "torch":
            return _surface_hits(rays, self, vertices, index, out=out)
        hit, rows, near = _surface_hits(rays, self, vertices, index, checked=False, out=out)
        if rows.numel():
            with torch.no_grad():
                settled = _settle(self, origin[rows], direction[rows], index[rows], near)
            again = _surface_hits(rays.select(rows), self, vertices, settled)
            names = ("t", "point", "normal", "mask", "front", "index")
            if any(getattr(hit, n).requires_grad or getattr(again, n).requires_grad for n in names):
                hit = Hit(*(getattr(hit, n).index_put((rows,), getattr(again, n)) for n in names))
            else:  # nothing to differentiate: mend the few disputed rows in place
                for n in names:
                    getattr(hit, n).index_put_((rows,), getattr(again, n))
        return hit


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


# ------------------------------------------------------------------------ Embree

_POOL = None


def _pool():
    global _POOL
    if _POOL is None:
        _POOL = ThreadPoolExecutor(max_workers=max(1, os.cpu_count() or 1), thread_name_prefix="embree")
    return _POOL


# Embree's query ray is moved sideways by JITTER times the larger of its start point's
# and the mesh's coordinates (8 float32 units in the last place), see EmbreeIndex.
JITTER = 2.0 ** -20
# Two fixed sideways directions; each ray takes the one it is less aligned with.
_SIDE_A = (0.48507125, 0.72760688, 0.48507125)
_SIDE_B = (-0.6, 0.0, 0.8)
_SIDES = torch.tensor((_SIDE_B, _SIDE_A))
# Rays per Embree call. Each thread of a query works through its share in pieces this
# small, so the torch operations around each call stay below torch's parallel grain
# (32768 elements) and run on that thread alone: OpenMP workers would otherwise wake
# and spin on the cores that the other Embree threads need.
QUERY_CHUNK = 10922


class EmbreeIndex:
    """An Embree scene (float32, robust mode) over a mesh.

    `vertices` `[V, 3]` and `faces` `[F, 3]`, or a soup `[F, 3, 3]` with `faces=None`.
    Degenerate and non-finite triangles are never hit. Building copies the geometry and
    commits the scene (Embree builds its hierarchy at the commit).

    Embree's robust mode is watertight along shared edges but not at shared vertices:
    a ray through a vertex can miss every triangle around it (about one vertex in a
    hundred of an icosphere, for rays aimed at them, within a couple of float32 units
    in the last place). `query` therefore moves each ray sideways by `JITTER` of its
    coordinates' magnitude before asking Embree (so no ray is exactly aimed at a vertex),
    and the caller checks the answer for the original ray with the kernel: a ray that
    the move carried across an edge is settled among the triangles around that edge.
    """

    def __init__(self, vertices, faces=None):
        if not embree_available():
            raise RuntimeError("Embree is not available: pip install embreex")
        import numpy as np

        self.scene = _embree_scene.EmbreeScene(robust=True)
        v = vertices.detach().to("cpu", torch.float32)
        self.scale = kernels.largest_finite(v)
        if faces is None:
            soup = v.reshape(-1, 3, 3).contiguous().numpy()
            self.count = soup.shape[0]
            self._geometry = _embree_mesh.TriangleMesh(self.scene, soup)
        else:
            f = faces.detach().to("cpu", torch.int32).contiguous().numpy()
            self.count = f.shape[0]
            self._geometry = _embree_mesh.TriangleMesh(self.scene, v.contiguous().numpy(), f)
        one = np.zeros((1, 3), np.float32)
        self.scene.run(one, one + np.float32([0, 0, 1]), output=1)

    def query(self, origin, direction, jitter=True, threads=None, distances=True):
        """Nearest hit per ray (float32), the rays split over threads.

        origin, direction `[m, 3]` tensors. With `jitter`, each ray is first moved
        sideways (see the class notes). Returns CPU tensors `(primitive [m] int64, -1 for
        a miss; t [m] float32, inf for a miss)`; with `distances=False` only the
        primitives (Embree then fills no per-ray records, which saves a few percent).
        """
        o = origin.detach().to("cpu", torch.float32)
        d = direction.detach().to("cpu", torch.float32)
        m = o.shape[0]
        prim = torch.empty(m, dtype=torch.long)
        t = torch.empty(m, dtype=torch.float32) if distances else None
        bounds = list(range(0, m, QUERY_CHUNK)) + [m]
        spans = list(zip(bounds[:-1], bounds[1:]))

        def work(part):
            for lo, hi in part:
                oo, dd = o[lo:hi], d[lo:hi].contiguous()
                oo = self._jitter(oo, dd) if jitter else oo.contiguous()
                if not distances:  # -1 for a miss
                    prim[lo:hi] = torch.from_numpy(self.scene.run(oo.numpy(), dd.numpy(), query="INTERSECT"))
                    continue
                out = self.scene.run(oo.numpy(), dd.numpy(), query="INTERSECT", output=1)
                prim[lo:hi] = torch.from_numpy(out["primID"])
                t[lo:hi] = torch.from_numpy(out["tfar"])

        threads = max(1, min(threads or (os.cpu_count() or 1), len(spans)))
        if threads == 1:
            work(spans)
        else:
            list(_pool().map(work, [spans[i::threads] for i in range(threads)]))
        if not distances:
            return prim
        return prim, t.masked_fill_(prim < 0, float("inf"))

    def _jitter(self, o, d):
        """The query's start points `o` moved sideways (see the class notes), float32."""
        d0, d1, d2 = d.unbind(-1)  # by columns: see kernels.dot3
        along = (d0 * _SIDE_A[0]).add_(d1, alpha=_SIDE_A[1]).add_(d2, alpha=_SIDE_A[2]).abs_()
        side = _SIDES.index_select(0, (along < 0.75).to(torch.int32))  # faster than a broadcast where
        shift = kernels.inf_norm(o).clamp_(min=self.scale).mul_(JITTER)
        return torch.addcmul(o, shift.unsqueeze(-1), side)


def _judge(origin, direction, vertices, faces, index):
    """The kernel on each ray's candidate (-1: none): `(hit, near)`, where `near` marks
    candidates the ray passes inside of but too close to its start (or behind it) to
    count, i.e. the surface the ray leaves."""
    chosen = vertices[faces[index.clamp(min=0)]]
    _, bary, hit = kernels.triangle_intersect(origin, direction, chosen[:, 0], chosen[:, 1], chosen[:, 2])
    valid = index >= 0
    inside = (bary >= 0).all(-1) & valid
    return hit & valid, inside & ~hit


def _settle(mesh, origin, direction, index, near):
    """The kernel's nearest triangle for rays whose Embree candidate `index` it rejects;
    `near` marks the candidates that the ray passes inside of but too near its start.

    A candidate that the ray passes inside of but too near its start is the surface the
    ray leaves: Embree is asked again from a little further on (RETRIES times, the
    step growing; a ray then found to miss everything is a miss). A candidate that the
    ray misses by a hair (the sideways move, or float32 against the caller's precision,
    carried it across an edge) is settled among the triangles sharing a vertex with it,
    and failing that by the exact search, as are rays still stuck after the retries."""
    vertices, faces = mesh.vertices.detach().to(origin.dtype), mesh.faces
    device = origin.device
    result = torch.full((origin.shape[0],), -1, dtype=torch.long, device=device)
    lateral = [(~near).nonzero().squeeze(1)]
    lateral_index = [index[lateral[0]]]
    exact = []
    rows = near.nonzero().squeeze(1)
    if rows.numel():  # Embree's distances for these (the same jittered query again)
        t = mesh.embree().query(origin[rows], direction[rows])[1].to(torch.float64)
        scale = origin[rows].abs().amax(-1).to("cpu", torch.float64)
    ulps = RETRY_ULPS
    for attempt in range(RETRIES):
        if rows.numel() == 0:
            break
        step = t + ulps * torch.finfo(torch.float32).eps * (scale + t.abs())
        moved = origin[rows] + step.to(device, origin.dtype).unsqueeze(-1) * direction[rows]
        candidate, t_new = mesh.embree().query(moved, direction[rows])
        candidate = candidate.to(device)
        hit, near = _judge(origin[rows], direction[rows], vertices, faces, candidate)
        result[rows[hit]] = candidate[hit]
        side = ~hit & ~near & (candidate >= 0)
        lateral.append(rows[side])
        lateral_index.append(candidate[side])
        if attempt == RETRIES - 1:
            exact.append(rows[near])
        keep = near.cpu()
        t, scale, rows = (step + t_new.to(torch.float64))[keep], scale[keep], rows[near]
        ulps *= 16.0
    lateral, lateral_index = torch.cat(lateral), torch.cat(lateral_index)
    if lateral.numel():
        found = _ring_search(mesh, origin[lateral], direction[lateral], vertices, lateral_index)
        result[lateral] = found
        exact.append(lateral[found < 0])
    exact = torch.cat(exact) if exact else lateral[:0]
    if exact.numel():
        result[exact] = _exact_search(mesh, origin[exact], direction[exact])
    return result


def _ring_search(mesh, origin, direction, vertices, index):
    """The kernel's nearest hit among the triangles sharing a vertex (by position) with
    each ray's candidate `index`; -1 where none is hit."""
    offsets, faces_of = mesh.rings()
    corners = mesh.welded_faces()[index]  # [k, 3]
    start, count = offsets[corners], offsets[corners + 1] - offsets[corners]
    width = int(count.max()) if count.numel() else 0
    if width == 0:
        return torch.full_like(index, -1)
    slot = start[..., None] + torch.arange(width, device=index.device)  # [k, 3, width]
    valid = torch.arange(width, device=index.device) < count[..., None]
    ring = torch.where(valid, faces_of[slot.clamp(max=faces_of.numel() - 1)], torch.full_like(slot, -1)).reshape(index.shape[0], -1)
    chosen = vertices[mesh.faces[ring.clamp(min=0)]]
    t, _, hit = kernels.triangle_intersect(origin[:, None], direction[:, None], chosen[:, :, 0], chosen[:, :, 1], chosen[:, :, 2])
    t = torch.where(hit & (ring >= 0), t, torch.full_like(t, float("inf")))
    best_t = torch.full((index.shape[0],), float("inf"), dtype=t.dtype, device=t.device)
    best_i = torch.full_like(index, torch.iinfo(torch.long).max)
    rows = torch.arange(index.shape[0], device=index.device)[:, None].expand_as(ring)
    _update_best(best_t, best_i, rows.reshape(-1), t.reshape(-1), ring.reshape(-1))
    return torch.where(torch.isfinite(best_t), best_i, torch.full_like(best_i, -1))


def _exact_search(mesh, origin, direction):
    """The kernel's nearest triangle: for a few rays by testing every triangle whose
    bounding sphere the ray's line passes through, else with the BVH."""
    if origin.shape[0] * len(mesh) <= (1 << 24) or len(mesh) <= 64:
        centre, radius = mesh.bounding_spheres(origin.dtype)
        return sphere_filtered_search(origin, direction, mesh.triangles.detach().to(origin.dtype), centre, radius)
    return mesh.bvh(origin.dtype).search(origin, direction)


def sphere_filtered_search(origin, direction, triangles, centre, radius, tile=1 << 22):
    """The kernel's nearest triangle per ray (-1: none), testing only the triangles whose
    (widened) bounding sphere `centre [T, 3], radius [T]` the ray's line meets, in tiles
    of at most `tile` ray-sphere pairs."""
    m, count = origin.shape[0], triangles.shape[0]
    best_t = torch.full((m,), float("inf"), dtype=origin.dtype, device=origin.device)
    best_i = torch.full((m,), torch.iinfo(torch.long).max, dtype=torch.long, device=origin.device)
    unit = kernels.normalize(direction)
    per = max(1, tile // max(1, count))
    for r0 in range(0, m, per):
        o, d = origin[r0:r0 + per], unit[r0:r0 + per]
        rel = centre[None] - o[:, None]  # [k, T, 3]
        along = kernels.dot3(rel, d[:, None])
        gap = kernels.dot3(rel, rel) - along * along
        near = (gap <= (radius * radius)[None]) & (along >= -radius[None])
        ray, tri = near.nonzero(as_tuple=True)
        if ray.numel():
            part = triangles[tri]
            t, _, _ = kernels.triangle_intersect(origin[r0 + ray], direction[r0 + ray], part[:, 0], part[:, 1], part[:, 2])
            _update_best(best_t, best_i, r0 + ray, t, tri)
    return torch.where(torch.isfinite(best_t), best_i, torch.full_like(best_i, -1))


# Barycentric and distance margins (relative) inside which a candidate is checked with
# the watertight kernel instead of being accepted on the fast formula.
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


def _surface_hits(rays, mesh, vertices, index, checked=True, out=None):
    """Differentiable hit record of each ray with its chosen face (`index`, -1: miss).

    The second phase: for the chosen face alone the distance to its plane, the point,
    the unit normal (right-hand rule) and the side are recomputed in torch, so gradients
    reach ray origins, directions and vertices at O(rays). Values agree with
    `core.surfaces.hit_on_triangles` to rounding; misses put no NaN into gradients. The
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


# ----------------------------------------------------------------- torch search

def _update_best(best_t, best_i, ray, t, tri):
    """Fold hits `(ray, t, tri)` into the per-ray best (nearest; ties: lowest index)."""
    hit = torch.isfinite(t)
    ray, t, tri = ray[hit], t[hit], tri[hit]
    if ray.numel() == 0:
        return
    before = best_t.clone()
    best_t.scatter_reduce_(0, ray, t, reduce="amin", include_self=True)
    best_i.masked_fill_(best_t < before, torch.iinfo(torch.long).max)
    tied = t == best_t[ray]
    best_i.scatter_reduce_(0, ray[tied], tri[tied], reduce="amin", include_self=True)


def brute_force_search(origin, direction, triangles, tile=1 << 20):
    """The kernel's nearest triangle per ray (-1: none) by testing every pair, in tiles
    of at most `tile` ray-triangle pairs (bounded memory). For small meshes or few rays."""
    m, count = origin.shape[0], triangles.shape[0]
    best_t = torch.full((m,), float("inf"), dtype=origin.dtype, device=origin.device)
    best_i = torch.full((m,), torch.iinfo(torch.long).max, dtype=torch.long, device=origin.device)
    if m and count:
        rays_per = max(1, tile // count)
        tris_per = min(count, max(1, tile))
        for r0 in range(0, m, rays_per):
            o, d = origin[r0:r0 + rays_per, None], direction[r0:r0 + rays_per, None]
            for t0 in range(0, count, tris_per):
                part = triangles[t0:t0 + tris_per]
                t, _, _ = kernels.triangle_intersect(o, d, part[None, :, 0], part[None, :, 1], part[None, :, 2])
                ray = torch.arange(r0, r0 + o.shape[0], device=origin.device)[:, None].expand_as(t)
                tri = torch.arange(t0, t0 + part.shape[0], device=origin.device)[None, :].expand_as(t)
                _update_best(best_t, best_i, ray.reshape(-1), t.reshape(-1), tri.reshape(-1))
    return torch.where(torch.isfinite(best_t), best_i, torch.full_like(best_i, -1))


class TorchBVH:
    """A bounding volume hierarchy over a triangle soup `[T, 3, 3]`, searched in torch.

    Built on the triangles' device, top down and level by level with no Python loop
    over triangles: the triangles (padded to `leaf_size * 2**depth` slots) are split at
    every level into two halves of equal count along the longest axis of each node's
    centroid bounds (an object-median split: one row-wise sort per level), which makes
    a complete binary tree stored implicitly (node k of a level covers a fixed slot
    range). Boxes are reduced bottom up and widened by a few units in the last place,
    so that no ray the kernel counts as a hit is culled; empty boxes are NaN and never
    entered. The search walks the rays of a chunk down the tree together, every
    `stride` binary levels per step (a 2**stride-ary tree), as a list of (ray, node)
    pairs, splitting lists longer than `max_pairs` (memory stays bounded by `chunk` rays
    and `max_pairs` pairs whatever the scene); then each ray's leaves are tested in
    order of the distance at which the ray enters them, a few per round, until the
    nearest hit so far is nearer than the next box. Leaves are tested with
    `core.kernels.triangle_intersect`; the nearest hit wins, ties go to the lowest index.
    """

    def __init__(self, triangles, leaf_size=4, stride=2, ordered_levels=4):
        triangles = _triangle_soup(triangles).detach()
        self.dtype, self.device = triangles.dtype, triangles.device
        self.count = count = triangles.shape[0]
        self.leaf_size, self.stride = int(leaf_size), int(stride)
        if self.leaf_size < 1 or self.stride < 1:
            raise ValueError(f"leaf_size >= 1 and stride >= 1 expected, got {leaf_size}, {stride}")
        L = self.leaf_size
        depth = 0
        while (L << depth) < count:
            depth += 1
        self.depth = depth
        slots = L << depth
        finite = torch.isfinite(triangles).all(dim=(1, 2))
        inf = torch.tensor(float("inf"), dtype=self.dtype, device=self.device)
        centroid = torch.full((slots, 3), float("inf"), dtype=self.dtype, device=self.device)
        centroid[:count] = torch.where(finite[:, None], triangles.mean(1), inf)
        perm = torch.arange(slots, device=self.device)
        for level in range(depth):
            rows = 1 << level
            c = centroid[perm].reshape(rows, -1, 3)
            real = torch.isfinite(c).all(-1, keepdim=True)
            lo = torch.where(real, c, inf).amin(1)
            hi = torch.where(real, c, -inf).amax(1)
            axis = torch.nan_to_num(hi - lo, nan=-1.0, neginf=-1.0).argmax(-1)  # [rows]
            key = c.gather(2, axis.view(rows, 1, 1).expand(rows, c.shape[1], 1)).squeeze(2)
            order = key.sort(dim=1, stable=True).indices
            perm = perm.reshape(rows, -1).gather(1, order).reshape(-1)
        ids = torch.where(perm < count, perm, torch.full_like(perm, -1))
        # Triangles with a non-finite vertex are never hit (as in Embree).
        ids = torch.where(ids >= 0, torch.where(finite[ids.clamp(min=0)], ids, torch.full_like(ids, -1)), ids)
        self.ids = ids.reshape(-1, L)  # [leaves, L]: the original triangle index, -1 for padding
        verts = torch.zeros((slots, 3, 3), dtype=self.dtype, device=self.device)
        verts[ids >= 0] = triangles[ids[ids >= 0]]
        self.verts = verts.reshape(-1, L, 3, 3)
        valid = ids >= 0
        lo = torch.where(valid[:, None], verts.amin(1), inf).reshape(-1, L, 3).amin(1)
        hi = torch.where(valid[:, None], verts.amax(1), -inf).reshape(-1, L, 3).amax(1)
        # The binary levels the search visits: the leaves, then every `stride` up, and the root.
        self.levels = sorted({0} | set(range(depth, -1, -self.stride)))
        # From this step on, each ray's nearest box is walked first (see _search_chunk).
        self.ordered_from = max(1, len(self.levels) - 1 - int(ordered_levels))
        self.boxes = {}
        for level in range(depth, -1, -1):
            if level in self.levels:
                empty = ~(lo <= hi).all(-1, keepdim=True)
                pad = 16.0 * torch.finfo(self.dtype).eps * (lo.abs() + hi.abs())
                box = torch.cat((lo - pad, hi + pad), -1)
                self.boxes[level] = torch.where(empty, torch.full_like(box, float("nan")), box)
            if level:
                lo = lo.reshape(-1, 2, 3).amin(1)
                hi = hi.reshape(-1, 2, 3).amax(1)

    def search(self, origin, direction, chunk=1 << 16, max_pairs=1 << 20, per_round=2):
        """Index of the nearest triangle hit by each ray (-1: none); no gradients.

        origin, direction `[m, 3]` (converted to the BVH's dtype and device)."""
        origin = _checks.points(origin, "origin").detach().to(self.device, self.dtype)
        direction = _checks.points(direction, "direction").detach().to(self.device, self.dtype)
        m = origin.shape[0]
        out = torch.full((m,), -1, dtype=torch.long, device=self.device)
        if self.count == 0:
            return out
        with torch.no_grad():
            for start in range(0, m, chunk):
                out[start:start + chunk] = self._search_chunk(origin[start:start + chunk], direction[start:start + chunk],
                                                              max_pairs, per_round)
        return out

    def _search_chunk(self, origin, direction, max_pairs, per_round):
        R = origin.shape[0]
        # Components below 2**-60 (zero included) count as 2**-60, keeping their sign: the
        # slab distances stay finite (no inf - inf), and the tilt is far below the boxes' widening.
        floor = 2.0 ** -60
        inverse = 1.0 / torch.where(direction.abs() < floor, torch.where(direction < 0, -floor, floor), direction)
        best_t = torch.full((R,), float("inf"), dtype=self.dtype, device=self.device)
        best_i = torch.full((R,), torch.iinfo(torch.long).max, dtype=torch.long, device=self.device)
        ray = torch.arange(R, device=self.device)
        node = torch.zeros(R, dtype=torch.long, device=self.device)
        over = origin * inverse
        keep, near = self._enter(self.boxes[0][node], over, inverse)
        stack = [(0, ray[keep], node[keep], near[keep])]
        last = len(self.levels) - 1
        while stack:
            index, ray, node, near = stack.pop()
            if index:
                alive = (near <= best_t.index_select(0, ray)).nonzero().squeeze(1)
                if alive.numel() < ray.numel():
                    ray, node, near = ray.index_select(0, alive), node.index_select(0, alive), near.index_select(0, alive)
            if ray.numel() == 0:
                continue
            if index == last:
                self._test_leaves(origin, direction, ray, node, near, best_t, best_i, max_pairs, per_round)
                continue
            fan = 1 << (self.levels[index + 1] - self.levels[index])
            per = max(1, max_pairs // fan)
            if ray.numel() > per:
                for s in reversed(range(0, ray.numel(), per)):
                    stack.append((index, ray[s:s + per], node[s:s + per], near[s:s + per]))
                continue
            child = node[:, None] * fan + torch.arange(fan, device=self.device)
            boxes = self.boxes[self.levels[index + 1]].view(-1, fan, 6).index_select(0, node)
            keep, near = self._enter(boxes, over.index_select(0, ray)[:, None], inverse.index_select(0, ray)[:, None])
            keep &= near <= best_t.index_select(0, ray)[:, None]
            flat = keep.view(-1).nonzero().squeeze(1)
            ray, child, near = ray.index_select(0, flat // fan), child.view(-1).index_select(0, flat), near.view(-1).index_select(0, flat)
            if index + 1 >= self.ordered_from and index + 1 < last:
                # Each ray's nearest box first: its hit then culls the boxes behind it.
                nearest = torch.full((R,), float("inf"), dtype=near.dtype, device=self.device)
                nearest.scatter_reduce_(0, ray, near, reduce="amin")
                first = near <= nearest.index_select(0, ray)
                for part in ((~first).nonzero().squeeze(1), first.nonzero().squeeze(1)):
                    stack.append((index + 1, ray.index_select(0, part), child.index_select(0, part), near.index_select(0, part)))
            else:
                stack.append((index + 1, ray, child, near))
        return torch.where(torch.isfinite(best_t), best_i, torch.full_like(best_i, -1))

    def _test_leaves(self, origin, direction, leaf_ray, leaf, near, best_t, best_i, max_pairs, per_round):
        """Each ray's leaves, nearest box first, `per_round` at a time, until its nearest
        hit is nearer than its next box."""
        order = near.argsort()
        order = order[leaf_ray[order].argsort(stable=True)]
        leaf_ray, leaf, near = leaf_ray[order], leaf[order], near[order]
        rays, counts = torch.unique_consecutive(leaf_ray, return_counts=True)
        first = torch.cumsum(counts, 0) - counts
        step = 0
        while rays.numel():
            slot = first[:, None] + step + torch.arange(per_round, device=self.device)
            ok = slot < (first + counts)[:, None]
            slot = slot.clamp(max=leaf.numel() - 1)
            ok &= near[slot] <= best_t[rays][:, None]
            pick = slot[ok]
            self._test(origin, direction, leaf_ray[pick], leaf[pick], best_t, best_i, max_pairs)
            step += per_round
            rest = step < counts
            rays, counts, first = rays[rest], counts[rest], first[rest]
            if rays.numel():
                rest = near[first + step] <= best_t[rays]
                rays, counts, first = rays[rest], counts[rest], first[rest]

    def _test(self, origin, direction, ray, leaf, best_t, best_i, max_pairs):
        """Test the triangles of leaf `leaf[k]` against ray `ray[k]`; fold into the best."""
        L = self.leaf_size
        per = max(1, max_pairs // L)
        for s in range(0, ray.numel(), per):
            r, n = ray[s:s + per], leaf[s:s + per]
            v = self.verts[n]  # [P, L, 3, 3]
            t, _, _ = kernels.triangle_intersect(origin[r][:, None], direction[r][:, None], v[:, :, 0], v[:, :, 1], v[:, :, 2])
            ids = self.ids[n]
            t = torch.where(ids >= 0, t, torch.full_like(t, float("inf")))
            _update_best(best_t, best_i, r[:, None].expand_as(ids).reshape(-1), t.reshape(-1), ids.reshape(-1))

    @staticmethod
    def _enter(box, origin_over, inverse):
        """Slab test: `(enters, entry distance)` of each ray and box (widened; NaN = empty).

        `origin_over` is origin * inverse direction, so each slab distance is one fused
        `box * inverse - origin_over` (boxes are widened well beyond its rounding)."""
        t = torch.addcmul(-origin_over.unsqueeze(-2), box.unflatten(-1, (2, 3)), inverse.unsqueeze(-2))
        near = torch.minimum(t[..., 0, :], t[..., 1, :]).amax(-1)
        far = torch.maximum(t[..., 0, :], t[..., 1, :]).amin(-1)
        far = far * (1.0 + 4.0 * torch.finfo(far.dtype).eps)
        return (near <= far) & (far >= 0), near


def search_triangles(origin, direction, triangles, backend="auto"):
    """Index of the nearest triangle hit by each ray (-1: none), without gradients.

    origin, direction `[m, 3]`; triangles `[T, 3, 3]` or a `Mesh`."""
    mesh = triangles if isinstance(triangles, Mesh) else _mesh_for(triangles, backend)
    return mesh.search(Rays(_checks.points(origin, "origin"), _checks.points(direction, "direction")), backend)


# ------------------------------------------------------- Odak-style adapters

# Acceleration structures of triangle tensors passed to intersect_w_mesh, by the
# tensor's identity; an entry goes when its tensor is freed (the cache holds no
# reference to the tensor itself), and is rebuilt when the tensor changes in place.
_STRUCTURES = {}


def _mesh_for(triangles, backend):
    """A Mesh over a triangle tensor that reuses the structures built for that tensor."""
    triangles = _triangle_soup(triangles)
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
            raise _checks.shape_error("size", "[2]", self.size)
        try:
            n = number_of_meshes.tolist() if isinstance(number_of_meshes, torch.Tensor) else list(number_of_meshes)
            self.number_of_meshes = [int(n[0]), int(n[1])]
            if len(n) != 2 or min(self.number_of_meshes) < 1 or any(float(a) != int(a) for a in n):
                raise ValueError
        except (TypeError, ValueError, IndexError):
            raise ValueError(f"number_of_meshes: expected two positive integers, got {number_of_meshes!r}") from None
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
                raise _checks.shape_error("heights", f"[{n0 + 1}, {n1 + 1}, 1] (grid points, one more than number_of_meshes)", heights)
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

    def get_triangles(self):
        """Triangles `[2 * n0 * n1, 3, 3]`, rotated by `angles` and moved by `offset`; normals
        (right-hand rule) along +z before the rotation."""
        return self.get_vertices()[self.faces]

    def mirror(self, rays, backend="auto"):
        """Reflect rays `[m, 2, 3]` (or `[2, 3]`) off their nearest triangle.

        Returns `(reflected_rays [k, 2, 3], reflected_normals [k, 2, 3])` for the k rays
        that hit, in the rays' order: the reflected rays start at the hit points; the
        normals are the hit points and the unit normals of the hit triangles."""
        from .raytracing import reflect

        rays = _checks.rays(rays)
        normal, _, _, check = intersect_w_mesh(rays, self.get_mesh(backend))
        normal = normal[check]
        return reflect(rays[check], normal), normal
