"""Triangle meshes at scale: the nearest triangle in front of each ray, with gradients.

The search is split in two phases (DESIGN.md):

1. *Which triangle* each ray hits is found without gradients, by the fastest tool at
   hand: Intel Embree (the `embreex` package) for tensors on the CPU, or a bounding
   volume hierarchy searched in torch (`TorchBVH`: any device, memory bounded by
   chunks) where Embree is missing or the tensors live elsewhere. `backend='auto'`
   picks; 'embree', 'torch' or 'exhaustive' (every triangle, for a few) force one.
2. The hit is then recomputed in torch for that face alone
   (`core.surfaces.triangles.second_phase`: the distance to its plane, the point, the
   unit normal, the side), so gradients reach ray origins, directions and vertex
   positions at a cost of O(rays). For queries of `core.accel.packets.FROM_RAYS` rays or
   more, where numba is, both phases run in one compiled pass over Embree's ray
   packets instead (`Mesh._fused`, `_FusedHit`: the same faces and, to rounding, the same
   numbers, with a compiled closed-form backward pass).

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
from types import SimpleNamespace

import numpy as np
import torch

from .. import _checks, kernels
from ..accel.bvh import TorchBVH, brute_force_search
from ..accel.embree import SPHERE_FACES, SPHERE_PAIRS, EmbreeIndex, embree_available, settle
from ..accel import packets
from ..accel.packets import face_rows
from ..ray import Hit, Rays
from .base import Surface, Tessellation
from .triangles import CHECK_MARGIN, face_table, second_phase

BACKENDS = ("auto", "embree", "torch", "exhaustive")


def _backend(backend, device):
    if backend not in BACKENDS:
        raise ValueError(f"backend: expected one of {', '.join(map(repr, BACKENDS))}, got {backend!r}")
    if backend == "embree":
        if not embree_available():
            raise RuntimeError("backend='embree': the embreex package is not installed (pip install embreex)")
        return "embree"
    if backend == "auto":
        return "embree" if embree_available() and device.type == "cpu" else "torch"
    return backend


class Mesh(Surface):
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

    kind = "mesh"

    def __init__(self, vertices, faces=None, backend="auto"):
        self.soup = None
        if faces is None:
            self.soup = _checks.triangles(vertices, "vertices")
            self.faces = torch.arange(3 * self.soup.shape[0], device=self.soup.device).reshape(-1, 3)
        else:
            self.vertices = _checks.points(_checks.geometry(vertices, "vertices"), "vertices")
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

    def __getstate__(self):
        """Pickled without the acceleration structures (an Embree scene is not data to ship,
        and the keys are the tensors' ids): they are rebuilt on first use where it lands."""
        state = dict(self.__dict__)
        state["_accel"] = {}
        return state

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

    def face_rows(self, dtype=None):
        """`packets.face_rows` of `face_table(dtype)`: one row of 16 numbers per face, the
        fused pass's table (built on first use)."""
        dtype = dtype or self.dtype
        return self._cached(("rows", dtype), lambda: face_rows(*self.face_table(dtype)))

    def group_spheres(self, dtype=None):
        """`packets.group_spheres` of `bounding_spheres(dtype)` (built on first use)."""
        dtype = dtype or self.dtype
        return self._cached(("groups", dtype), lambda: packets.group_spheres(
            *(x.contiguous().numpy() for x in self.bounding_spheres(dtype))))

    def intersect(self, rays: Rays, leaving=None, backend=None) -> Hit:
        """The nearest hit of each ray (`Hit`, differentiable), see the class notes.

        `leaving` is accepted for the Surface interface and not needed: a ray starting
        on a face is told apart by the kernel's self-hit bound and Embree's retries."""
        return self._intersect(rays, backend)

    def distance(self, rays: Rays, backend=None):
        """The distance to each ray's nearest hit and the face hit: `(t [m], index [m])`,
        the `t` and `index` of `intersect` (the same numbers; +inf and -1 for a miss; t
        differentiable with respect to the rays and the vertices), without the points,
        normals and sides. For depth maps and visibility: by Embree's packets the pass
        then writes 13 bytes a ray instead of 38 (float32 rays), 1.04 times faster on the
        render scene of benchmarks/bench_mitsuba.py. Other searches (the torch BVH,
        fewer rays than `packets.FROM_RAYS`) compute the whole record and return these."""
        hit = self._intersect(rays, backend, lean=True)
        return hit.t, hit.index

    def residual(self, points, index=None):
        tri = self.triangles[index.clamp(min=0)]
        n = kernels.normalize(torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]))
        return kernels.dot3(points - tri[:, 0], n).abs()

    def bounds(self):
        v = self.vertices.detach()
        v = v[torch.isfinite(v).all(-1)]
        return v.amin(0), v.amax(0)

    def tessellate(self, detail=None):
        return Tessellation(self.vertices.detach().double().cpu(), self.faces.cpu(), None)

    def to(self, dtype=None, device=None):
        """This mesh in another dtype or device (cached: the structures built for it are
        kept while the vertices are unchanged)."""
        dtype = dtype or self.dtype
        device = torch.device(device) if device is not None else self.device
        if dtype == self.dtype and device == self.device:
            return self
        def build():
            faces = None if self.soup is not None else self.faces.to(device)
            source = self.soup if self.soup is not None else self._vertices
            return type(self)(source.to(device=device, dtype=dtype), faces, self.backend)
        return self._cached(("to", dtype, device), build)

    def _intersect(self, rays, backend=None, out=None, lean=False):
        """`intersect`; where nothing needs gradients, the points and normals are
        written into `out` `[m, 2, 3]` (Odak's layout) when given, and the hit record's
        `point` and `normal` are views of it. `lean`: by Embree's packets, the record's
        `point` and `normal` are None (`distance`)."""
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
        if backend == "embree" and self.embree().packets_for(len(rays)) is not None:
            return self._fused(rays, self.embree(), vertices, out, lean)
        with torch.no_grad():
            if backend == "exhaustive":
                index = brute_force_search(origin, direction, self.triangles.detach().to(dtype))
            elif backend == "torch":
                index = self.bvh(dtype).search(origin, direction)
            else:
                index = self.embree().query(origin, direction, distances=False).to(self.device)
        if backend in ("torch", "exhaustive"):
            return second_phase(rays, self, vertices, index, out=out)
        hit, rows, near = second_phase(rays, self, vertices, index, checked=False, out=out)
        return self._settle(hit, rays, vertices, rows, near) if rows.numel() else hit

    def _settle(self, hit, rays, vertices, rows, near, packed=False):
        """`hit` with its `rows` (whose Embree face the kernel rejects; `near`: the ray
        passes inside it too near its start) replaced by `embree.settle`'s faces, their
        hits recomputed by the second phase; `packed`: settle with the compiled searches."""
        with torch.no_grad():
            settled = settle(self, rays.origin.detach()[rows], rays.direction.detach()[rows], hit.index[rows], near,
                             packed)
        again = second_phase(rays.select(rows), self, vertices, settled)
        for n in ("mask", "front", "index"):  # no gradients: mended in place
            getattr(hit, n).index_put_((rows,), getattr(again, n))
        values = ("t", "point", "normal") if hit.point is not None else ("t",)  # (lean: `distance`)
        if any(getattr(h, n).requires_grad for h in (hit, again) for n in values):
            mended = {n: getattr(hit, n).index_put((rows,), getattr(again, n)) for n in values}
            return Hit(mended["t"], mended.get("point"), mended.get("normal"), hit.mask, hit.front, hit.index)
        for n in values:  # nothing to differentiate: mend the few disputed rows in place
            getattr(hit, n).index_put_((rows,), getattr(again, n))
        return hit

    def _fused(self, rays, index, vertices, out, lean=False):
        """`_intersect` by Embree's packets with the second phase and the kernel in the
        same compiled pass (`core.accel.packets`; with gradients through `_FusedHit`); the
        rays whose face the kernel rejects are settled as in `_intersect`."""
        origin, direction = rays.origin, rays.direction
        if torch.is_grad_enabled() and (origin.requires_grad or direction.requires_grad or vertices.requires_grad):
            *fields, rows, near = _FusedHit.apply(origin, direction, vertices, self, index, lean)
            hit = Hit(*fields)
        else:
            hit, rows, near = _fused_forward(self, index, origin.detach(), direction.detach(), vertices.detach(), out,
                                             lean)
        return self._settle(hit, rays, vertices, rows, near, packed=True) if rows.numel() else hit

    def _settle_side(self, origin, direction, vertices, record, rows, status):
        """`embree.settle` for those of the flagged `rows` (ascending) of the fused pass's
        `record` (numpy: index, t, the points and normals flat, mask, front; no
        gradients) whose ray passes just outside its Embree face (`status` 2), compiled
        in one call (`_compiled._settle_side`): the ring search, then for the rows it
        leaves the exact search where `embree._exact_search` makes it by bounding
        spheres; the records are mended in place. Returns the rows left for
        `Mesh._settle` (those near their start, status 1, and those left for the BVH's
        search) and whether each is near its start."""
        b = self._settle_arrays(vertices.dtype)
        o, d = origin.contiguous().numpy(), direction.contiguous().numpy()
        return packets.compiled()._settle_side(
            rows, status, o, d, b.vertices, b.faces, b.ulps, b.welded, b.offsets, b.around, b.centre, b.radius, b.group,
            b.table, *record, SPHERE_PAIRS, SPHERE_FACES)

    def _settle_arrays(self, dtype):
        """What `_settle_side` reads, as numpy arrays in `dtype` (built on first use): the
        vertices, faces, welded faces, rings, bounding spheres, face rows and the
        kernel's self-hit bound."""
        def build():
            offsets, around = self.rings()
            centre, radius = self.bounding_spheres(dtype)
            v = self.vertices.detach().to(dtype).contiguous()
            table = self.face_rows(dtype)
            return SimpleNamespace(vertices=v.numpy(), faces=self.faces.contiguous().numpy(), ulps=packets._ulps(v),
                                   welded=self.welded_faces().contiguous().numpy(), offsets=offsets.numpy(),
                                   around=around.numpy(), centre=centre.contiguous().numpy(),
                                   radius=radius.contiguous().numpy(), group=self.group_spheres(dtype),
                                   table=table.numpy())
        return self._cached(("settle", dtype), build)


_NUMPY = {torch.float32: np.float32, torch.float64: np.float64}  # (the dtypes of rays here)


def _fused_forward(mesh, index, origin, direction, vertices, out=None, lean=False):
    """The hit record by `EmbreeIndex.intersect` (no gradients), the `rows` (int64) left
    for `Mesh._settle` and, for each, whether its ray passes inside its face too near
    its start (`near`; see `_compiled.for_width`'s `fused`). Points and normals are
    written into `out [m, 2, 3]` if given; with `lean`, none are computed (the record's
    `point` and `normal` are None)."""
    m, dtype = origin.shape[0], origin.dtype
    # the points and normals are written in Odak's layout [m, 2, 3], contiguous: into
    # `out` where it is, else into a buffer copied into `out` at the end. All by numpy on
    # this thread (a torch fill this long would wake its OpenMP workers; and each torch
    # call costs more than numpy's, the more so with the caches cold after the pass):
    # mask all True and status all 0 to start with (see `_compiled.for_width`)
    if lean:
        work = None
        pn = np.empty((0, 6), _NUMPY[dtype])
    else:
        work = out if out is not None and out.is_contiguous() else torch.from_numpy(np.empty((m, 2, 3), _NUMPY[dtype]))
        pn = work.numpy().reshape(m, 6)
    record = [np.empty(m, np.int64), np.empty(m, pn.dtype), pn, np.ones(m, np.bool_), np.empty(m, np.bool_)]
    status = np.zeros(m, np.int8)
    table = mesh.face_rows(dtype)
    rows = index.intersect(origin, direction, table, vertices, mesh.faces, CHECK_MARGIN, record + [status])
    if rows.size:
        # the rays just outside their face, settled here (compiled; their records mended
        # in place, so that `_FusedHit` saves the final faces and distances); the rays that
        # this leaves, and those near their start, are left for `Mesh._settle`
        record[2] = pn.reshape(-1)
        rows, near = mesh._settle_side(origin, direction, vertices, record, rows, status)
    else:
        near = np.zeros(0, np.bool_)
    if work is not None and work is not out and out is not None:
        out.copy_(work)
        work = out
    hit = Hit(torch.from_numpy(record[1]), None if lean else work[:, 0], None if lean else work[:, 1],
              torch.from_numpy(record[3]), torch.from_numpy(record[4]), torch.from_numpy(record[0]))
    return hit, torch.from_numpy(rows), torch.from_numpy(near)


class _FusedHit(torch.autograd.Function):
    """The fused search and second phase with gradients: the forward pass is
    `_fused_forward`, the backward pass `core.accel._compiled._backward` (the derivatives
    of t, point and unit normal with respect to origins, directions and vertices, in
    closed form, added up per vertex in one compiled loop)."""

    @staticmethod
    def forward(ctx, origin, direction, vertices, mesh, index, lean=False):
        hit, rows, near = _fused_forward(mesh, index, origin.detach(), direction.detach(), vertices.detach(), lean=lean)
        ctx.mark_non_differentiable(hit.mask, hit.front, hit.index, rows, near)
        ctx.save_for_backward(origin.detach(), direction.detach(), vertices.detach(), hit.t)
        # (the caller mends `index` in place on the rows it settles anew, whose values it
        # also replaces, so that no gradient comes back to them here)
        ctx.faces, ctx.index, ctx.embree = mesh.faces, hit.index, index
        return hit.t, hit.point, hit.normal, hit.mask, hit.front, hit.index, rows, near

    @staticmethod
    def backward(ctx, gt, gp, gn, *_):
        origin, direction, vertices, t = ctx.saved_tensors
        zeros = lambda x: torch.from_numpy(np.zeros(tuple(x.shape), x.numpy().dtype))  # no OpenMP fill
        gt = zeros(t) if gt is None else gt.contiguous()
        # no gradient on the points or the normals: empty, and `_backward` skips their terms
        gp, gn = (origin.new_empty(0, 3) if g is None else g.contiguous() for g in (gp, gn))
        need_o, need_d, need_v = ctx.needs_input_grad[:3]
        go = zeros(origin) if need_o else origin.new_empty(0, 3)
        gd = zeros(direction) if need_d else direction.new_empty(0, 3)
        gv = zeros(vertices)
        ctx.embree.backward(origin.contiguous().numpy(), direction.contiguous().numpy(), vertices.contiguous().numpy(),
                            ctx.faces.numpy(), ctx.index.numpy(), t.numpy(), gt.numpy(), gp.numpy(), gn.numpy(),
                            go.numpy(), gd.numpy(), gv.numpy())
        return (go if need_o else None), (gd if need_d else None), (gv if need_v else None), None, None, None


class Triangles(Mesh):
    """A few triangles `[T, 3, 3]` (or one `[3, 3]`) searched exhaustively: every ray
    against every triangle with the watertight kernel, then the shared second phase.
    The simple reference; for many triangles use `Mesh` (Embree or the torch BVH)."""

    def __init__(self, triangles):
        super().__init__(_checks.triangles(triangles), None, backend="exhaustive")
