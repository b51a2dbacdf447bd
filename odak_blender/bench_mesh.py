"""Mesh intersection rows for `python -m odak_blender bench`: error against run time.

`rows(quick)` times the mesh searches on an icosphere seen from outside and measures
their distance error against an extended-precision reference (NumPy `longdouble`
Moller-Trumbore, written here, on the triangle the exact float64 search picks).
Needs no Blender.
"""
import time

import numpy as np
import torch

from core import Mesh, Rays
from core.accel import EmbreeIndex, embree_available
from core.geometry import icosphere

from .bench import best_time

LD = np.longdouble


def reference_distance(origin, direction, triangles, index):
    """Extended-precision Moller-Trumbore distance of each ray to its triangle (inf: -1)."""
    o = origin.detach().cpu().numpy().astype(LD)
    d = direction.detach().cpu().numpy().astype(LD)
    tri = triangles.detach().cpu().numpy().astype(LD)[np.maximum(index.cpu().numpy(), 0)]
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    p = np.cross(d, e2)
    det = (e1 * p).sum(-1)
    q = np.cross(o - tri[:, 0], e1)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (e2 * q).sum(-1) / det
    return np.where(index.cpu().numpy() >= 0, t, np.inf)


def scene(quick):
    subdivisions, count = (4, 20_000) if quick else (6, 200_000)
    v, f = icosphere(subdivisions, dtype=torch.float64)
    g = torch.Generator().manual_seed(11)
    o = torch.randn(count, 3, generator=g, dtype=torch.float64)
    o = o / o.norm(dim=1, keepdim=True) * 3.0
    aim = (torch.rand(count, 3, generator=g, dtype=torch.float64) * 2 - 1) * 0.8
    d = aim - o
    return v, f, o, d / d.norm(dim=1, keepdim=True)


def _row(method, dtype, count, elapsed, t, reference, note):
    t = t.detach().cpu().double().numpy()
    hit = np.isfinite(reference) & np.isfinite(t)
    differ = int((np.isfinite(reference) != np.isfinite(t)).sum())
    error = float(np.max(np.abs(t[hit] - reference[hit]) / reference[hit])) if hit.any() else 0.0
    return dict(kernel="mesh: icosphere from outside", method=method, dtype=str(dtype).replace("torch.", ""), rays=count,
                time_s=elapsed, ns_per_ray=elapsed / count * 1e9, worst_error=error,
                note=f"{note}; {differ} hit/miss differ" if differ else note)


def rows(quick=False):
    """Rows `kernel, method, dtype, rays, time_s, ns_per_ray, worst_error, note`."""
    v64, f, o64, d64 = scene(quick)
    count = o64.shape[0]
    out = []
    with torch.no_grad():
        exact = Mesh(v64, f).intersect(Rays(o64, d64), backend="torch").index
    reference = reference_distance(o64, d64, v64[f], exact)
    note = f"rel. distance error vs longdouble, {f.shape[0]:,} triangles, warm (built once)"
    methods = [("torch BVH search + re-intersection", "torch")]
    if embree_available():
        methods.insert(0, ("Embree search + torch re-intersection", "embree"))
    for dtype in (torch.float32, torch.float64):
        v, o, d = v64.to(dtype), o64.to(dtype), d64.to(dtype)
        mesh = Mesh(v, f)
        rays = Rays(o, d)
        for method, backend in methods:
            with torch.no_grad():
                elapsed = best_time(lambda: mesh.intersect(rays, backend=backend), repeats=2 if quick else 3)
                hit = mesh.intersect(rays, backend=backend)
            out.append(_row(method, dtype, count, elapsed, hit.t, reference, note))
        if embree_available() and dtype == torch.float32:
            index = EmbreeIndex(v, f)
            o32, d32 = o.contiguous().numpy(), d.contiguous().numpy()
            elapsed = best_time(lambda: index.scene.run(o32, d32, output=1), repeats=2 if quick else 3)
            raw = index.scene.run(o32, d32, output=1)
            t = torch.from_numpy(np.where(raw["primID"] >= 0, raw["tfar"], np.inf))
            out.append(_row("raw Embree (rtcIntersect1, float32, 1 thread)", dtype, count, elapsed, t, reference, note))
    # Forward and backward with gradients to the vertices.
    v = v64.float().clone().requires_grad_(True)
    rays = Rays(o64.float(), d64.float())
    mesh = Mesh(v, f)

    def step():
        hit = mesh.intersect(rays)
        (torch.where(hit.mask, hit.t, 0.0).sum() + hit.point.sum()).backward()

    elapsed = best_time(step, repeats=2 if quick else 3)
    out.append(dict(kernel="mesh: icosphere from outside", method="forward + backward to vertices (auto backend)",
                    dtype="float32", rays=count, time_s=elapsed, ns_per_ray=elapsed / count * 1e9,
                    worst_error=float("nan"), note="time only; structures built once"))
    return out


if __name__ == "__main__":  # pragma: no cover
    for row in rows(quick=True):
        print(row)
