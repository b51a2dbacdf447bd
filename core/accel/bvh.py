"""A bounding volume hierarchy searched in torch (any device, bounded memory), and the
exhaustive search: both answer *which* triangle each ray hits first, without gradients,
with the watertight kernel `core.kernels.triangle_intersect` for every test."""
import torch

from .. import _checks, kernels


def update_best(best_t, best_i, ray, t, tri):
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
                update_best(best_t, best_i, ray.reshape(-1), t.reshape(-1), tri.reshape(-1))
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
        triangles = _checks.triangles(triangles).detach()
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
            update_best(best_t, best_i, r[:, None].expand_as(ids).reshape(-1), t.reshape(-1), ids.reshape(-1))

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

