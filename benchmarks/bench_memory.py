"""Peak memory and time of a trace against its ray count: streaming in chunks keeps the
memory flat while the time grows linearly.

    python benchmarks/bench_memory.py [--scene achromat] [--counts 1e6,1e7,1e8]
                                      [--memory 2e9] [--dtype float64]

Each count runs in a fresh process (`python -c`), which loads the built-in scene, sets
every source's ray count so that the total is the count, and traces it under
torch.no_grad() with `core.tracer.trace(..., memory=BUDGET)`. Reported per count: the
wall time of the trace, rays per second, the process's peak resident memory (getrusage
ru_maxrss) and its growth over the same process's memory before the trace (the
interpreter, torch and the scene), and the power balance error of the trace. A second
table, `--per-ray`, measures the working memory per ray of a chunk (the slope of the
peak over chunk sizes 2^14 ... 2^18 at 2^20 rays), the figure behind
`core.tracer.BYTES_PER_RAY`.
"""
import argparse
import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

CHILD = r'''
import json, resource, sys, time
sys.path.insert(0, {root!r})
import torch
from core.scene_file import load_scene
from core.tracer import trace
from odak_blender.pipeline import resolve_scene
count, memory, chunk, dtype = {count}, {memory}, {chunk}, getattr(torch, {dtype!r})
scene = load_scene(resolve_scene({scene!r}))
share = count // len(scene.sources)
for s in scene.sources:
    s.count = share
total = scene.ray_count()
with torch.no_grad():
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    start = time.perf_counter()
    kwargs = dict(memory=memory) if memory else {{}}
    if chunk:
        kwargs["chunk"] = chunk
    result = trace(scene, dtype=dtype, **kwargs)
    seconds = time.perf_counter() - start
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps(dict(rays=total, seconds=seconds, peak_kib=peak, before_kib=before, chunk=result.stats["chunk"],
                      threads=result.stats["threads"], balance=result.stats["power_balance_error"],
                      detected=result.stats["detected_rays"])))
'''


def child(scene, count, memory, dtype, chunk=None):
    code = CHILD.format(root=ROOT, count=int(count), memory=memory, chunk=chunk, dtype=dtype, scene=scene)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    if out.returncode:
        raise SystemExit(out.stderr)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scene", default="achromat")
    parser.add_argument("--counts", default="1e6,1e7,1e8")
    parser.add_argument("--memory", type=float, default=2e9, help="the trace's memory budget in bytes (default 2e9)")
    parser.add_argument("--dtype", default="float64", choices=("float32", "float64"))
    parser.add_argument("--per-ray", action="store_true", help="also measure the working memory per ray of a chunk")
    args = parser.parse_args()
    print(f"scene {args.scene!r}, {args.dtype}, memory budget {args.memory:.3g} bytes, torch threads as set by the trace")
    print("\n| rays | chunk | threads | trace time | rays / s | peak RSS | RSS before the trace | growth | power balance error |")
    print("|---|---|---|---|---|---|---|---|---|")
    for text in args.counts.split(","):
        r = child(args.scene, float(text), args.memory, args.dtype)
        growth = (r["peak_kib"] - r["before_kib"]) / 1024
        print(f"| {r['rays']:,} | {r['chunk']:,} | {r['threads']} | {r['seconds']:.2f} s | {r['rays'] / r['seconds'] / 1e6:.2f} M | "
              f"{r['peak_kib'] / 1024:.0f} MiB | {r['before_kib'] / 1024:.0f} MiB | {growth:.0f} MiB | {r['balance']:.1e} |", flush=True)
    if args.per_ray:
        print("\n| chunk | peak RSS growth | per ray |")
        print("|---|---|---|")
        rows = []
        for e in range(14, 19):
            r = child(args.scene, 2 ** 20, 0, args.dtype, chunk=2 ** e)
            growth = (r["peak_kib"] - r["before_kib"]) * 1024
            rows.append((2 ** e, growth))
            print(f"| {2 ** e:,} | {growth / 2 ** 20:.0f} MiB | {growth / 2 ** e:.0f} B |", flush=True)
        (c0, g0), (c1, g1) = rows[0], rows[-1]
        print(f"slope: {(g1 - g0) / (c1 - c0):.0f} bytes per ray of a chunk")


if __name__ == "__main__":
    main()
