"""The two bounce loops of `core.tracer.trace` side by side, on the CPU: time and host reads.

    python benchmarks/bench_syncs.py [--rays 200000] [--repeats 3]

For each scene (the built-in achromat, default and freeform scenes, with `--rays` rays per
source, float64), the compacting loop (`masked=False`, the CPU's default) and the masked
loop (`masked=True`, the default on CUDA) are timed in turn, best of `--repeats`, and the
host synchronisations inside the loop of one chunk are counted with
`core.syncs.CountSyncs` (the operations that make a host wait for a CUDA device). Read
the ratio masked / compacting: what the masked loop costs on a CPU, which has no device
to wait for; on a GPU the reads it saves are what counts (each one stalls the stream).
"""
import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import torch  # noqa: E402

from core import tracer as tracer_module  # noqa: E402
from core.scene_file import load_scene  # noqa: E402
from core.syncs import counting  # noqa: E402

SCENES = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "odak_blender", "scenes")


def counted(scene, masked):
    """(host reads inside the loop over the trace, bounces)."""
    with counting(tracer_module.Tracer, "run_masked" if masked else "run") as calls, torch.no_grad():
        result = tracer_module.trace(scene, dtype=torch.float64, masked=masked)
    return sum(c.count for c in calls), result.stats["bounces"]


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rays", type=int, default=200000, help="rays per source")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; float64, {args.rays:,} rays per source; "
          f"load average {os.getloadavg()[0]:.2f}")
    print("| scene | rays | loop | bounces | host reads in the loop | reads / bounce | time | masked / compacting |")
    print("|---|---|---|---|---|---|---|---|")
    for name in ("achromat", "default", "freeform"):
        scene = load_scene(os.path.join(SCENES, f"{name}.toml"))
        for source in scene.sources:
            source.set_count(args.rays)
        times = {False: float("inf"), True: float("inf")}
        with torch.no_grad():
            tracer_module.trace(scene, dtype=torch.float64, chunk=1024)  # (warm: caches, Embree scenes)
            for _ in range(args.repeats):
                for masked in (False, True):
                    start = time.perf_counter()
                    tracer_module.trace(scene, dtype=torch.float64, masked=masked)
                    times[masked] = min(times[masked], time.perf_counter() - start)
        for masked in (False, True):
            reads, bounces = counted(scene, masked)
            print(f"| {name} | {scene.ray_count():,} | {'masked' if masked else 'compacting'} | {bounces} | {reads:,} | "
                  f"{reads / max(bounces + 1, 1):.1f} | {times[masked]:.3f} s | "
                  f"{times[True] / times[False]:.2f} |" if masked else
                  f"| {name} | {scene.ray_count():,} | compacting | {bounces} | {reads:,} | "
                  f"{reads / max(bounces + 1, 1):.1f} | {times[False]:.3f} s | 1 |")
    print(f"load average at the end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
