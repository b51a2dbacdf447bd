"""The command line on a quiet and on a busy machine: torch's thread settings compared.

    python benchmarks/bench_threads.py [--scene achromat] [--rays 333334] [--repeats 3]

Each case runs `python -m odak_blender trace SCENE --rays N` in a fresh process and reads
the trace stage's time from its summary.json; best of `--repeats`, the cases in turn.
"Busy": a CPU hog (`python -c "while True: pass"`) runs on one of the cores for the whole
round, as another user's job would. The cases:
  - torch's threads as they are (`--threads torch`), libgomp's default wait policy;
  - the same with `OMP_WAIT_POLICY=PASSIVE` (idle threads sleep at once);
  - the same with `GOMP_SPINCOUNT=10000` (idle threads spin less before they sleep);
  - one thread (`--threads 1`);
  - `--threads auto`, the default: a few elementwise operations timed with torch's threads
    and with one before the first chunk and every 16 chunks, that guess then checked on
    the trace itself (a chunk on torch's threads, a piece of the next on a single thread),
    the faster kept.
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CASES = {
    "torch's threads, default wait policy": ({}, "torch"),
    "torch's threads, OMP_WAIT_POLICY=PASSIVE": ({"OMP_WAIT_POLICY": "PASSIVE"}, "torch"),
    "torch's threads, GOMP_SPINCOUNT=10000": ({"GOMP_SPINCOUNT": "10000"}, "torch"),
    "one thread (--threads 1)": ({}, "1"),
    "--threads auto (the default)": ({}, "auto"),
}


def once(scene, rays, env, threads):
    with tempfile.TemporaryDirectory() as out:
        done = subprocess.run([sys.executable, "-m", "odak_blender", "trace", scene, "--rays", str(rays), "--out", out,
                               "--threads", threads], cwd=ROOT, env={**os.environ, **env}, capture_output=True, text=True)
        if done.returncode:
            raise SystemExit(done.stderr)
        with open(os.path.join(out, "summary.json")) as f:
            summary = json.load(f)
    stage = next(s for s in summary["stages"] if s["stage"] == "trace")
    return stage["seconds"], summary["stats"]["rays"], summary["stats"].get("threads")


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scene", default="achromat")
    parser.add_argument("--rays", type=int, default=333334, help="rays per source")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    best = {(name, busy): float("inf") for name in CASES for busy in (False, True)}
    chosen, total = {}, 0
    for busy in (False, True):
        hog = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if busy else None
        try:
            time.sleep(0.5)
            for _ in range(args.repeats):
                for name, (env, threads) in CASES.items():
                    seconds, total, used = once(args.scene, args.rays, env, threads)
                    best[name, busy] = min(best[name, busy], seconds)
                    chosen[name, busy] = used
        finally:
            if hog is not None:
                hog.kill()
                hog.wait()
    print(f"`trace {args.scene}`, {total:,} rays, float32, {os.cpu_count()} CPUs; trace stage, best of {args.repeats}; "
          f"load average at the end {tuple(round(v, 2) for v in os.getloadavg())}\n")
    print("| setting | quiet | busy (one core taken) | busy / quiet |")
    print("|---|---|---|---|")
    for name in CASES:
        q, b = best[name, False], best[name, True]
        note = f" (auto chose {chosen[name, False]} / {chosen[name, True]} threads)" if name.startswith("--threads auto") else ""
        print(f"| {name}{note} | {q:.2f} s | {b:.2f} s | {b / q:.2f} |")


if __name__ == "__main__":
    main()
