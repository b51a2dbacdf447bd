"""The differentiable detector at caustic-design scale: `Detector.splat` of 1,000,000 rays
onto 512 x 512 pixels, forward and backward, and the memory it takes.

    python benchmarks/bench_detector.py [--repeats 5] [--dtype float32|float64]

Rows: forward (the image), backward (d loss / d points and power for a loss that weighs
every pixel), for 1M rays on 512^2, 4M rays on 512^2 and 1M rays on 1024^2, so that time
and memory can be read against rays and pixels. The baseline is the bare operation the
splat is built on, one `index_add` of the rays' power into the image, timed in turn in the
same process (the machine is shared: read the ratios). Memory: the peak of torch's CPU
allocations during forward + backward, measured with the profiler's memory accounting is
not available on every build, so the figure is the growth of the process' peak resident
set (`resource.getrusage`) over what the inputs take, per case run in a fresh process.
"""
import argparse
import json
import os
import resource
import subprocess
import sys
import time

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from core.detector import Detector  # noqa: E402


def case(rays, side, dtype, repeats):
    g = torch.Generator().manual_seed(0)
    detector = Detector([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [10.0, 10.0], (side, side)).to(dtype)
    xy = (torch.rand(rays, 2, generator=g, dtype=dtype) - 0.5) * 10.0
    points = torch.cat((xy, torch.zeros(rays, 1, dtype=dtype)), 1).requires_grad_(True)
    power = torch.rand(rays, generator=g, dtype=dtype).requires_grad_(True)
    weight = torch.rand(side, side, generator=g, dtype=dtype)
    index = torch.randint(0, side * side, (rays,), generator=g)
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    best = {"forward": float("inf"), "backward": float("inf"), "index_add": float("inf")}
    for _ in range(repeats):
        start = time.perf_counter()
        image = detector.splat(points, power)
        best["forward"] = min(best["forward"], time.perf_counter() - start)
        start = time.perf_counter()
        (image * weight).sum().backward()
        best["backward"] = min(best["backward"], time.perf_counter() - start)
        points.grad = power.grad = None
        start = time.perf_counter()
        torch.zeros(side * side, dtype=dtype).index_add_(0, index, power.detach())
        best["index_add"] = min(best["index_add"], time.perf_counter() - start)
    grown = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base) / 1024  # MiB (ru_maxrss is KiB on Linux)
    return dict(rays=rays, pixels=side * side, dtype=str(dtype).replace("torch.", ""), threads=torch.get_num_threads(),
                **{k + "_s": v for k, v in best.items()}, peak_growth_mib=grown)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--dtype", default="float32", choices=("float32", "float64"))
    parser.add_argument("--case", default=None, help=argparse.SUPPRESS)  # one case, in a child process
    args = parser.parse_args()
    dtype = getattr(torch, args.dtype)
    if args.case:
        rays, side = (int(v) for v in args.case.split("x"))
        print("RESULT " + json.dumps(case(rays, side, dtype, args.repeats)))
        return
    print(f"Detector.splat, {args.dtype}, best of {args.repeats}, torch {torch.__version__}")
    print("| rays | pixels | forward | backward | index_add alone | forward / index_add | peak RSS growth |")
    print("|---|---|---|---|---|---|---|")
    for rays, side in ((1_000_000, 512), (4_000_000, 512), (1_000_000, 1024)):
        done = subprocess.run([sys.executable, __file__, "--case", f"{rays}x{side}", "--dtype", args.dtype,
                               "--repeats", str(args.repeats)], capture_output=True, text=True, check=True)
        r = json.loads(done.stdout.split("RESULT ")[-1])
        print(f"| {rays:,} | {side} x {side} | {r['forward_s'] * 1e3:.1f} ms | {r['backward_s'] * 1e3:.1f} ms | "
              f"{r['index_add_s'] * 1e3:.1f} ms | {r['forward_s'] / r['index_add_s']:.1f} | {r['peak_growth_mib']:.0f} MiB |")


if __name__ == "__main__":
    main()
