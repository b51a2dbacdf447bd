"""Intel Embree (the `embreex` package) as the search of a triangle mesh, and the repair
pass that settles the rays whose Embree answer the watertight kernel rejects.

Embree works in float32 and is watertight along shared edges but not at shared
vertices (a ray through a vertex can slip between the triangles around it). Each
query ray is therefore moved sideways by 8 float32 units in the last place of its
coordinates (`JITTER`), and Embree's triangle is a candidate that the mesh's second
phase confirms for the original ray, in the caller's dtype. Where the kernel rejects
the candidate, `settle` takes over: a ray that starts on it (it leaves that surface)
is asked again a little further on; a ray that misses it by a hair (the move, or
float32 against float64, carried it across an edge) is settled among the faces sharing
a vertex with it, or by the exact torch search.
"""
import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch

from .. import kernels
from . import packets
from .bvh import update_best

try:  # Embree is optional: without it (or off the CPU) the torch search is used.
    from embreex import mesh_construction as _embree_mesh
    from embreex import rtcore_scene as _embree_scene
except ImportError:  # pragma: no cover - depends on the environment
    _embree_mesh = _embree_scene = None

# Embree: the distance a disputed ray is advanced before it is asked again, in units
# in the last place (float32) of its start point's coordinates and of the disputed hit
# distance; each retry multiplies it by 16.
RETRY_ULPS = 64.0
RETRIES = 2


def embree_available():
    """True when the `embreex` package (Intel Embree) can be imported."""
    return _embree_scene is not None


_POOL = None


def cpus():
    """The threads a query uses by default: the CPUs this process may run on
    (`os.sched_getaffinity`), at most torch's thread count (so a trace's thread choice,
    `core.tracer`, holds for the mesh search too)."""
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not on Linux
        usable = os.cpu_count() or 1
    return max(1, min(usable, torch.get_num_threads()))


def _shares(m, threads, most, work):
    """`work(lo, hi)` over rows 0..m in one contiguous share per thread: `threads`
    threads, at most `most` (and at least one), on the query pool."""
    threads = max(1, min(threads, most))
    bounds = [m * k // threads for k in range(threads + 1)]
    if threads == 1:
        work(0, m)
    else:
        list(_pool().map(lambda k: work(bounds[k], bounds[k + 1]), range(threads)))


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
        v = vertices.detach().to("cpu", torch.float32)
        self.scale = kernels.largest_finite(v)
        if faces is None:
            self._arrays = (v.reshape(-1, 3, 3).contiguous().numpy(), None)
            self.count = self._arrays[0].shape[0]
        else:
            self._arrays = (v.contiguous().numpy(), faces.detach().to("cpu", torch.int32).contiguous().numpy())
            self.count = self._arrays[1].shape[0]
        # Both built on first use: embreex's scene (`scene`, its one-ray query) and the one
        # asked in packets (`packets`, core.accel.packets, where numba is).
        self._scene = None
        self._packets = None

    @property
    def packets(self):
        """The `packets.PacketScene` of these triangles, built on first use; None where
        numba (or Embree's library file) is not at hand."""
        if self._packets is None:
            self._packets = False
            if packets.available():
                vv, ff = self._arrays
                if ff is None:
                    vv, ff = vv.reshape(-1, 3), np.arange(3 * self.count, dtype=np.uint32).reshape(-1, 3)
                self._packets = packets.PacketScene(vv, ff)
        return self._packets or None

    def packets_for(self, m, packed=False):
        """The packet scene for a query of `m` rays, or None for embreex's one-ray query:
        packets from `packets.FROM_RAYS` rays on (below that, loading numba, about 0.4 s
        once per process, costs more than it saves), or whenever `packed`."""
        return self.packets if (packed or m >= packets.FROM_RAYS) else None

    @property
    def scene(self):
        """embreex's scene of the same triangles (its one-ray query), built on first use."""
        if self._scene is None:
            scene = _embree_scene.EmbreeScene(robust=True)
            vv, ff = self._arrays
            self._geometry = _embree_mesh.TriangleMesh(scene, vv) if ff is None else _embree_mesh.TriangleMesh(scene, vv, ff)
            one = np.zeros((1, 3), np.float32)
            scene.run(one, one + np.float32([0, 0, 1]), output=1)  # Embree builds its hierarchy here
            self._scene = scene
        return self._scene

    def query(self, origin, direction, jitter=True, threads=None, distances=True, packed=False):
        """Nearest hit per ray (float32), the rays split over threads.

        origin, direction `[m, 3]` tensors. With `jitter`, each ray is first moved
        sideways (see the class notes). Returns CPU tensors `(primitive [m] int64, -1 for
        a miss; t [m] float32, inf for a miss)`; with `distances=False` only the
        primitives (Embree then fills no per-ray records, which saves a few percent).
        By Embree's packets where `packets_for(m, packed)` gives them, else by embreex.
        """
        o = origin.detach().to("cpu", torch.float32)
        d = direction.detach().to("cpu", torch.float32)
        m = o.shape[0]
        prim = torch.empty(m, dtype=torch.long)
        t = torch.empty(m, dtype=torch.float32) if distances else None
        if self.packets_for(m, packed) is not None:
            return self._packet_query(o, d, jitter, threads, distances, prim, t)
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

        threads = max(1, min(threads or cpus(), len(spans)))
        if threads == 1:
            work(spans)
        else:
            list(_pool().map(work, [spans[i::threads] for i in range(threads)]))
        if not distances:
            return prim
        return prim, t.masked_fill_(prim < 0, float("inf"))

    def _packet_query(self, o, d, jitter, threads, distances, prim, t):
        on, dn, pn = o.numpy(), d.contiguous().numpy(), prim.numpy()
        tn = t.numpy() if distances else None
        shift = JITTER if jitter else 0.0
        self._split(on, dn, threads, lambda oo, dd, order, limits, sl: self.packets.query(
            oo, dd, order, limits, pn[sl], None if tn is None else tn[sl], shift, self.scale))
        return (prim, t) if distances else prim

    def _split(self, o, d, threads, work):
        """`work(origin, direction, order, limits, rows)` over the rays in one share per
        thread: in the packets' order where they sort the rays (each share a run of that
        order, on all the arrays), else a contiguous slice `rows` of the arrays."""
        order, limits = self.packets.plan(o, d)
        none = np.empty(0, np.int32)

        def share(lo, hi):
            if order is None:
                work(o[lo:hi], d[lo:hi], none, limits, slice(lo, hi))
            else:
                work(o, d, order[lo:hi], limits, slice(None))
        _shares(o.shape[0], threads or cpus(), -(-o.shape[0] // QUERY_CHUNK), share)

    def intersect(self, origin, direction, faces, vertices, corners, margin, out):
        """Embree's face per ray, the second phase and the kernel where it is needed, in
        one pass (`_compiled.for_width`'s `fused`): fills `out` = (index, t, points and
        normals `[m, 6]` or empty, mask, front, status), numpy arrays; `faces` is
        `packets.face_rows` of the mesh in the rays' dtype, `vertices` its vertices in
        that dtype and `corners` its faces (tensors). Returns the rows whose status is not
        0 (int64, ascending)."""
        o, d, rows = origin.contiguous().numpy(), direction.contiguous().numpy(), faces.numpy()
        v, c = vertices.contiguous().numpy(), corners.contiguous().numpy()
        ulps = packets._ulps(vertices)
        flagged = []

        def work(oo, dd, order, limits, sl):
            into = np.empty(oo.shape[0] if sl.start is not None else order.shape[0], np.int64)  # (not touched)
            count = self.packets.intersect(oo, dd, order, limits, rows, v, c, ulps, margin, self.scale, JITTER,
                                           [x[sl] for x in out] + [into])
            flagged.append((sl.start, into[:count] + sl.start if sl.start else into[:count]))
        self._split(o, d, None, work)
        # shares of the rays as they come (a slice each) give their rows ascending, in the
        # order of their slices; shares of sorted rays (start None) do not
        flagged.sort(key=lambda part: part[0] or 0)
        found = flagged[0][1] if len(flagged) == 1 else np.concatenate([part[1] for part in flagged])
        return found if flagged[0][0] is not None else np.sort(found)

    def backward(self, origin, direction, vertices, faces, index, t, gt, gp, gn, go, gd, gv):
        """`packets.backward` (the gradients of `intersect`'s record, numpy arrays) with the
        rays split over `cpus()` threads, each adding into its own copy of `gv`."""
        m = origin.shape[0]
        sums = {}

        def share(lo, hi):
            rows = slice(lo, hi)
            into = sums.setdefault(lo, gv if lo == 0 else np.zeros_like(gv))
            part = lambda x: x[rows] if x.shape[0] else x  # (an empty gradient stays empty)
            packets.backward(origin[rows], direction[rows], vertices, faces, index[rows], t[rows], gt[rows], part(gp),
                             part(gn), part(go), part(gd), into)
        _shares(m, cpus(), m // QUERY_CHUNK, share)
        for lo, extra in sums.items():
            if lo:
                gv += extra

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


def settle(mesh, origin, direction, index, near, packed=False):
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
        t = mesh.embree().query(origin[rows], direction[rows], packed=packed)[1].to(torch.float64)
        scale = origin[rows].abs().amax(-1).to("cpu", torch.float64)
    ulps = RETRY_ULPS
    for attempt in range(RETRIES):
        if rows.numel() == 0:
            break
        step = t + ulps * torch.finfo(torch.float32).eps * (scale + t.abs())
        moved = origin[rows] + step.to(device, origin.dtype).unsqueeze(-1) * direction[rows]
        candidate, t_new = mesh.embree().query(moved, direction[rows], packed=packed)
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
        found = _ring_search(mesh, origin[lateral], direction[lateral], vertices, lateral_index, packed)
        result[lateral] = found
        exact.append(lateral[found < 0])
    exact = torch.cat(exact) if exact else lateral[:0]
    if exact.numel():
        result[exact] = _exact_search(mesh, origin[exact], direction[exact], packed)
    return result


def _ring_search(mesh, origin, direction, vertices, index, packed=False):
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
    if packed:  # the same search, compiled
        return packets.nearest_of(origin, direction, vertices, mesh.faces, ring)
    chosen = vertices[mesh.faces[ring.clamp(min=0)]]
    t, _, hit = kernels.triangle_intersect(origin[:, None], direction[:, None], chosen[:, :, 0], chosen[:, :, 1], chosen[:, :, 2])
    t = torch.where(hit & (ring >= 0), t, torch.full_like(t, float("inf")))
    best_t = torch.full((index.shape[0],), float("inf"), dtype=t.dtype, device=t.device)
    best_i = torch.full_like(index, torch.iinfo(torch.long).max)
    rows = torch.arange(index.shape[0], device=index.device)[:, None].expand_as(ring)
    update_best(best_t, best_i, rows.reshape(-1), t.reshape(-1), ring.reshape(-1))
    return torch.where(torch.isfinite(best_t), best_i, torch.full_like(best_i, -1))


def _exact_search(mesh, origin, direction, packed=False):
    """The kernel's nearest triangle: for a few rays by testing every triangle whose
    bounding sphere the ray's line passes through, else with the BVH."""
    if by_spheres(origin.shape[0], len(mesh)):
        centre, radius = mesh.bounding_spheres(origin.dtype)
        if packed:  # the same search, compiled
            return packets.nearest_all(origin, direction, mesh.vertices.detach().to(origin.dtype), mesh.faces, centre,
                                       radius, mesh.group_spheres(origin.dtype))
        return sphere_filtered_search(origin, direction, mesh.triangles.detach().to(origin.dtype), centre, radius)
    return mesh.bvh(origin.dtype).search(origin, direction)


# `_exact_search` tests every face's bounding sphere for at most SPHERE_PAIRS rays x
# faces, or on meshes of at most SPHERE_FACES faces; else it asks the BVH.
SPHERE_PAIRS = 1 << 24
SPHERE_FACES = 64


def by_spheres(rays, faces):
    """Whether `_exact_search` tests every face's bounding sphere for these many rays
    (else it asks the BVH)."""
    return rays * faces <= SPHERE_PAIRS or faces <= SPHERE_FACES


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
            update_best(best_t, best_i, r0 + ray, t, tri)
    return torch.where(torch.isfinite(best_t), best_i, torch.full_like(best_i, -1))


