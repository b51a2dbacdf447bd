"""Height fields at scale (issue #11): 1,000,000 rays against a 256 x 256 control grid,
forward and backward, in float32 and float64.

    python benchmarks/bench_heightfield.py [--rays 1000000] [--grid 256] [--repeats 3] [--steep]
                                           [--threads N] [--json FILE]

The surface is a caustic lens's: a gently curved freeform (a shallow paraboloid plus
smooth bumps, slopes up to about 0.25) over a 50 x 50 rectangle. Beams:
- "collimated": every ray within 1 degree of the normal, jittered over the rectangle;
- "oblique": a collimated beam at 60 degrees to the normal;
- with `--steep`, "steep": the 60-degree beam on the surface's heights times 8 (slopes up
  to about 2), where F is not monotone along the rays and they are searched: with the
  default `curved_march` and with `search = "lipschitz"` (`march.nearest_root`).
Forward is `Heightfield.intersect` with the heights requiring grad (the autograd graph is
built); backward is `loss.backward()` for loss = sum over the hits of x^2 + y^2 of the hit
point plus the normal's x (so that gradients flow through t and through the normals) to the
heights. The baseline is a `Plane.intersect` of the same rays in the same process, forward
and backward (to the plane's point), taken in turn with the height field so that a slow
spell of the shared machine falls on both: read the ratios. Also printed: the search's
statistics (`last_info`: rays found monotone, curved-march steps, Newton iterations), the
largest residual |z - h| / sqrt(1 + |grad h|^2) of the hits, and float32's largest
difference in t from float64. Times are the best of `--repeats` runs, with torch's
default threads (`--threads N` sets them: on a machine whose cores are busy with other
work, torch's threads wait on each other and one thread gives steadier figures).
"""
import argparse
import json
import math
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torch  # noqa: E402

from core.ray import Rays  # noqa: E402
from core.surfaces import Plane  # noqa: E402
from core.surfaces.heightfield import Heightfield  # noqa: E402

SIZE = 50.0


def lens_heights(n, dtype):
    """A caustic lens's control heights `[n, n]`: a shallow paraboloid and smooth bumps."""
    x = torch.linspace(-SIZE / 2, SIZE / 2, n, dtype=torch.float64)
    Y, X = torch.meshgrid(x, x, indexing="ij")
    h = -0.002 * (X * X + Y * Y) + 0.3 * torch.cos(X / 3.0) * torch.sin(Y / 4.0) + 0.1 * torch.sin((X + 2 * Y) / 2.0)
    return h.to(dtype)


def beam(kind, m, dtype, seed=0):
    g = torch.Generator().manual_seed(seed)
    target = (torch.rand(m, 2, generator=g, dtype=torch.float64) - 0.5) * (0.98 * SIZE)
    if kind == "collimated":
        tilt = torch.rand(m, generator=g, dtype=torch.float64) * math.radians(1.0)
        azimuth = torch.rand(m, generator=g, dtype=torch.float64) * 2 * math.pi
    else:
        tilt = torch.full((m,), math.radians(60.0), dtype=torch.float64)
        azimuth = torch.full((m,), 0.3, dtype=torch.float64)
    d = torch.stack((torch.sin(tilt) * torch.cos(azimuth), torch.sin(tilt) * torch.sin(azimuth), -torch.cos(tilt)), 1)
    o = torch.cat((target, torch.zeros(m, 1, dtype=torch.float64)), 1) - 10.0 * d
    return Rays(o.to(dtype).contiguous(), d.to(dtype).contiguous())


def loss_of(hit):
    keep = hit.mask
    p = torch.where(keep.unsqueeze(-1), hit.point, torch.zeros_like(hit.point))
    return (p[:, 0] * p[:, 0] + p[:, 1] * p[:, 1]).sum() + torch.where(keep, hit.normal[:, 0], torch.zeros_like(hit.t)).sum()


def run(args):
    results = {"rays": args.rays, "grid": args.grid, "threads": torch.get_num_threads(), "cases": []}
    print(f"{args.rays:,} rays, {args.grid} x {args.grid} control grid, {torch.get_num_threads()} threads, "
          f"best of {args.repeats}")
    reference = {}
    for dtype in (torch.float64, torch.float32):
        name = str(dtype).replace("torch.", "")
        heights = lens_heights(args.grid, dtype).requires_grad_(True)
        surface = Heightfield(heights, (SIZE, SIZE))
        point = torch.zeros(3, dtype=dtype, requires_grad=True)
        plane = Plane(point, torch.tensor([0.0, 0.0, 1.0], dtype=dtype))
        steep = Heightfield((8.0 * lens_heights(args.grid, dtype)).requires_grad_(True), (SIZE, SIZE)) if args.steep else None
        cases = [("collimated", None), ("oblique", None)]
        if args.steep:
            cases += [("steep", "curvature"), ("steep", "lipschitz")]
        for kind, search in cases:
            rays = beam("collimated" if kind == "collimated" else "oblique", args.rays, dtype)
            if kind == "steep":
                surface, heights = steep, steep.heights
                surface.search = search
            label = kind if search is None else f"{kind} ({search})"
            best = {k: math.inf for k in ("hf_forward", "hf_backward", "hf_nograd", "plane_forward", "plane_backward")}
            with torch.no_grad():  # warm-up (the first large allocations of a process are slow)
                surface.intersect(rays)
                plane.intersect(rays)
            for _ in range(args.repeats):
                start = time.perf_counter()
                hit = surface.intersect(rays)
                best["hf_forward"] = min(best["hf_forward"], time.perf_counter() - start)
                info = dict(surface.last_info)
                loss = loss_of(hit)
                start = time.perf_counter()
                loss.backward()
                best["hf_backward"] = min(best["hf_backward"], time.perf_counter() - start)
                heights.grad = None
                with torch.no_grad():
                    start = time.perf_counter()
                    surface.intersect(rays)
                    best["hf_nograd"] = min(best["hf_nograd"], time.perf_counter() - start)
                start = time.perf_counter()
                plane_hit = plane.intersect(rays)
                best["plane_forward"] = min(best["plane_forward"], time.perf_counter() - start)
                plane_loss = loss_of(plane_hit)
                start = time.perf_counter()
                plane_loss.backward()
                best["plane_backward"] = min(best["plane_backward"], time.perf_counter() - start)
                point.grad = None
            with torch.no_grad():
                residual = float(surface.residual(hit.point[hit.mask]).max())
            if dtype == torch.float64:
                reference[label] = hit.t.detach()
                t_error = 0.0
            else:
                both = hit.mask & torch.isfinite(reference[label])
                t_error = float((hit.t.detach().double() - reference[label])[both].abs().max())
            case = dict(dtype=name, beam=label, hits=int(hit.mask.sum()), residual=residual, t_vs_float64=t_error,
                        search={k: v for k, v in info.items()}, **{k: round(v, 4) for k, v in best.items()},
                        forward_ratio=round(best["hf_forward"] / best["plane_forward"], 2),
                        backward_ratio=round(best["hf_backward"] / best["plane_backward"], 2))
            results["cases"].append(case)
            print(f"{name:8s} {label:17s} forward {best['hf_forward']:.3f} s (no grad {best['hf_nograd']:.3f} s, "
                  f"plane {best['plane_forward']:.3f} s, x{case['forward_ratio']}), backward {best['hf_backward']:.3f} s "
                  f"(plane {best['plane_backward']:.3f} s, x{case['backward_ratio']}); hits {case['hits']:,}, "
                  f"residual {residual:.2e}, t vs float64 {t_error:.2e}")
            print(f"{'':26s} search: {info}")
    if args.json:
        with open(args.json + ".tmp", "w") as out:
            json.dump(results, out, indent=1)
        os.replace(args.json + ".tmp", args.json)
    return results


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rays", type=int, default=1_000_000)
    parser.add_argument("--grid", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--steep", action="store_true", help="also the steep surface, with both searches")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--json", default=None, help="also write the figures to this file")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    run(args)


if __name__ == "__main__":
    main()
