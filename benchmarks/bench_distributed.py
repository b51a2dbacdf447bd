"""A sharded trace's scaling: one process against N under torchrun, one thread each.

    python benchmarks/bench_distributed.py [--scene achromat] [--rays 400000] [--processes 2] [--repeats 5]

Each round runs `python -m odak_blender trace SCENE --rays R --threads 1` in one process and
the same under `python -m torch.distributed.run --nproc-per-node N` (gloo, a free port), with
OMP_NUM_THREADS=1, the cases in turn, and reads the trace stage's time (rank 0's, which
includes the wait for the other ranks and the sums) from summary.json. Prints each round and
the range of the speed-up and of the efficiency (speed-up / N) over the rounds; on a shared,
busy machine the range, not one round, is the figure.
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def once(scene, rays, processes):
    launcher = [] if processes == 1 else ["-m", "torch.distributed.run", "--nnodes", "1", "--nproc-per-node",
                                          str(processes), "--rdzv-backend", "c10d", "--rdzv-endpoint", "localhost:0"]
    with tempfile.TemporaryDirectory() as out:
        command = [sys.executable, *launcher, "-m", "odak_blender", "trace", scene, "--rays", str(rays), "--threads",
                   "1", "--out", out]
        done = subprocess.run(command, cwd=ROOT, env={**os.environ, "OMP_NUM_THREADS": "1"}, capture_output=True,
                              text=True)
        if done.returncode:
            raise SystemExit(done.stdout + done.stderr)
        with open(os.path.join(out, "summary.json")) as stream:
            summary = json.load(stream)
    stage = next(s for s in summary["stages"] if s["stage"] == "trace")
    return stage["seconds"], summary["stats"]["rays"]


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="achromat")
    parser.add_argument("--rays", type=int, default=400_000, help="rays per source")
    parser.add_argument("--processes", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    ups = []
    for k in range(args.repeats):
        t1, rays = once(args.scene, args.rays, 1)
        tn, _ = once(args.scene, args.rays, args.processes)
        ups.append(t1 / tn)
        print(f"round {k + 1}: {rays:,} rays, 1 process {t1:.3f} s, {args.processes} processes {tn:.3f} s, "
              f"speed-up {t1 / tn:.2f}, efficiency {t1 / tn / args.processes:.0%}", flush=True)
    print(f"speed-up {min(ups):.2f} to {max(ups):.2f} (median {sorted(ups)[len(ups) // 2]:.2f}), efficiency "
          f"{min(ups) / args.processes:.0%} to {max(ups) / args.processes:.0%} over {len(ups)} rounds")


if __name__ == "__main__":
    main()
