"""When to trace Embree's packets together (core.accel.packets, COHERENT_ANGLE and
COHERENT_SPREAD), and what sorting scattered rays gains.

    python benchmarks/bench_packets.py [--rays 262144] [--rounds 3] [--sort-only]

Pinned to one CPU, one thread. Rays come in packets of `packets.width()` (16 with
AVX-512, 8 with AVX2): a first ray as in bench_mitsuba.py (from a sphere of radius 3
around the mesh, aimed within 0.8 of its centre), and the others with directions lie within an angle of it and whose start points
lie within a spread (a fraction of the mesh's size) of its. For each angle and spread the
same rays are traced with every packet together (Embree's coherent flag) and with every
packet ray by ray; the table gives together / ray by ray (< 1: together is faster), the
best of `--rounds`, for the icosphere (327,680 triangles) and the seed's render scene
(3,201 triangles, the rays scaled to its size). Then the sort: bench_mitsuba.py's scattered
rays on icospheres of 5,120 to 327,680 faces, traced as they come and in `_morton_order`,
with the order's own cost, and the same rays sorted on their start point instead of their
entry into the mesh's box (the key `_morton_order` used before; the sort's cost left out).
"""
import argparse
import math
import os
import sys
import time

os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
sys.path.insert(0, HERE)

import numpy as np  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)

from core import Mesh  # noqa: E402
from core.accel import packets  # noqa: E402
from core.geometry import icosphere  # noqa: E402
from bench_mesh import render_scene  # noqa: E402


def beams(n, angle, spread, centre, radius, g):
    """n rays in packets of `packets.width()` around scattered first rays (see the module
    notes)."""
    w = packets.width()
    k = n // w
    o = torch.randn(k, 3, generator=g, dtype=torch.float64)
    o = centre + o / o.norm(dim=1, keepdim=True) * 3 * radius
    d = centre + (torch.rand(k, 3, generator=g, dtype=torch.float64) * 2 - 1) * 0.8 * radius - o
    d = d / d.norm(dim=1, keepdim=True)
    # w - 1 companions: a direction within `angle` (uniform over the cap), a start within `spread`
    cos = 1 - torch.rand(k, w, generator=g, dtype=torch.float64) * (1 - math.cos(angle))
    phi = torch.rand(k, w, generator=g, dtype=torch.float64) * 2 * math.pi
    a = torch.linalg.cross(d, torch.tensor([0.48, 0.6, 0.64], dtype=torch.float64).expand_as(d))
    a = a / a.norm(dim=1, keepdim=True)
    b = torch.linalg.cross(d, a)
    sin = torch.sqrt(1 - cos * cos)
    dd = cos[..., None] * d[:, None] + sin[..., None] * (torch.cos(phi)[..., None] * a[:, None] + torch.sin(phi)[..., None] * b[:, None])
    oo = o[:, None] + (torch.rand(k, w, 3, generator=g, dtype=torch.float64) * 2 - 1) * spread * 2 * radius
    dd[:, 0], oo[:, 0] = d, o
    return oo.reshape(-1, 3).float().numpy(), dd.reshape(-1, 3).float().numpy()


def best(fn, rounds):
    times = []
    for _ in range(rounds):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def start_order(o, d):
    """The rays in the order of a 24-bit Morton code of their start point (in the rays'
    box) and unit direction, 4 bits per coordinate (numpy)."""
    lo, hi = o.min(0), o.max(0)
    cells = [np.clip(((o - lo) / np.where(hi > lo, hi - lo, 1) * 16).astype(np.int64), 0, 15),
             np.clip(((d / np.linalg.norm(d, axis=1, keepdims=True) + 1) * 8).astype(np.int64), 0, 15)]
    key = np.zeros(len(o), np.int64)
    for bit in range(3, -1, -1):
        for c in cells:
            for j in range(3):
                key = (key << 1) | ((c[:, j] >> bit) & 1)
    return np.argsort(key, kind="stable").astype(np.int32)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rays", type=int, default=1 << 18)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--sort-only", action="store_true", help="only the table of sorted rays")
    args = parser.parse_args()
    if not packets.available():
        sys.exit("Embree packets need numba and embreex")
    print(f"load average {os.getloadavg()[0]:.2f}; {args.rays:,} rays, best of {args.rounds}", flush=True)
    v, f = icosphere(7, dtype=torch.float32)
    _, tri = render_scene()
    meshes = {"icosphere": Mesh(v, f), "render scene": Mesh(tri.float())}
    angles = (0.0, 0.01, 0.03, 0.05, 0.1, 0.3)
    spreads = (0.0, 0.01, 0.05, 0.2)
    none = np.empty(0, np.int32)
    for name, mesh in ({} if args.sort_only else meshes).items():
        scene = mesh.embree().packets
        lo, hi = mesh.bounds()
        centre, radius = ((lo + hi) / 2).double(), float((hi - lo).max()) / 2
        g = torch.Generator().manual_seed(0)
        prim = np.empty(args.rays, np.int64)
        print(f"\n{name}: together / ray by ray (rows: angle in radians; columns: spread, of the mesh's size)")
        print("| angle | " + " | ".join(f"{s:g}" for s in spreads) + " |")
        print("|---" * (len(spreads) + 1) + "|")
        for angle in angles:
            cells = []
            for spread in spreads:
                o, d = beams(args.rays, angle, spread, centre, radius, g)
                timing = {}
                for label, flag in (("together", True), ("one", False)):
                    packets.TOGETHER = flag
                    scene.query(o, d, none, scene.limits(), prim)
                    timing[label] = best(lambda: scene.query(o, d, none, scene.limits(), prim), args.rounds)
                cells.append(f"{timing['together'] / timing['one']:.2f}")
            print(f"| {angle:g} | " + " | ".join(cells) + " |", flush=True)
        packets.TOGETHER = None
    print("\nScattered rays (bench_mitsuba.py's), ray by ray, as they come and sorted (`_morton_order`, its time included):")
    print("\n| faces | rays | as they come | sorted | sorted / as they come | sorted on the start point / as they come |")
    print("|---|---|---|---|---|---|")
    none = np.empty(0, np.int32)
    for level in (4, 5, 6, 7):
        v, f = icosphere(level, dtype=torch.float32)
        scene = Mesh(v, f).embree().packets
        for n in (1 << 16, 1 << 18, 1 << 20):
            g = torch.Generator().manual_seed(0)
            o = torch.randn(n, 3, generator=g)
            o = (o / o.norm(dim=1, keepdim=True) * 3).numpy()
            d = (torch.rand(n, 3, generator=g) * 2 - 1).numpy() * 0.8 - o
            d = d / np.linalg.norm(d, axis=1, keepdims=True)
            prim = np.empty(n, np.int64)
            plain = best(lambda: scene.query(o, d, none, scene.limits(0), prim), args.rounds)
            sort = best(lambda: packets.compiled()._morton_order(o, d, scene.box), args.rounds)
            order = packets.compiled()._morton_order(o, d, scene.box)
            ordered = best(lambda: scene.query(o, d, order, scene.limits(0), prim), args.rounds)
            by_start = start_order(o, d)
            started = best(lambda: scene.query(o, d, by_start, scene.limits(0), prim), args.rounds)
            print(f"| {len(f):,} | {n:,} | {plain * 1e3:.1f} ms | {(ordered + sort) * 1e3:.1f} ms | "
                  f"{(ordered + sort) / plain:.2f}x | {started / plain:.2f}x |", flush=True)
    print(f"\nload average at the end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
