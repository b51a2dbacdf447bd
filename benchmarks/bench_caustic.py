"""The caustic design bar (issue 12): every built-in target designed at 256 x 256 by the
command a user runs, `python -m odak_blender caustic NAME`, its quality measured by the
command's own independent check (caustic.toml re-traced by the general tracer with 4x the
rays, on positions the design never used, Fresnel on; SSIM and PSNR of the caustic,
normalised to the target's power, against the target), with the wall time of the whole
command; then the plain approach a user would try first, Adam from a flat face with the
same steps and rays (`--init flat`), in the same run.

    python benchmarks/bench_caustic.py [--targets ring,camera] [--flat ring,camera] [--out DIR]
                                       [--size 256] [--extra "--steps 200"]
    python benchmarks/bench_caustic.py --report DIR     # the table of designs already made

Prints a Markdown table; each design is left in DIR/NAME (and DIR/NAME-flat). The time is
the whole command's wall time (with --report: summary.json's `seconds`, the command's own
clock from the target's loading to the last output).
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def run(name, out, size, extra):
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    clock = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "odak_blender", "caustic", name, "--out", out, "--size", str(size),
                           *extra], capture_output=True, text=True, env=env)
    seconds = time.perf_counter() - clock
    if done.returncode != 0:
        raise SystemExit(f"{name}: the command failed:\n{done.stderr[-2000:]}")
    with open(os.path.join(out, "summary.json")) as stream:
        return json.load(stream), seconds


HEADER = ("| target | start | SSIM | PSNR (dB) | SSIM, Fresnel by roulette | SSIM of the start | command (s) | "
          "steepest slope (deg) | thickness (mm) |\n|---|---|---|---|---|---|---|---|---|")


def row(name, init, summary, seconds):
    roulette = summary["check"]["roulette"]["ssim"]
    start = summary.get("ssim_start")
    return (f"| {name} | {init} | {summary['ssim']:.3f} | {summary['psnr_db']:.1f} | {roulette:.3f} | "
            f"{'-' if start is None else f'{start:.3f}'} | {seconds:.0f} | {summary['steepest_slope_deg']:.2f} | "
            f"{summary['thickness_mm']['min']:.3g} to {summary['thickness_mm']['max']:.3g} |")


def main():
    from odak_blender.caustic_targets import BUILTIN

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--targets", default=",".join(BUILTIN), help="comma-separated built-in targets (default: all)")
    parser.add_argument("--flat", default="", help="targets to design from a flat face too (default: none)")
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--out", default=None, help="where the designs go (default: a temporary folder)")
    parser.add_argument("--extra", default="", help="more options for the command, e.g. \"--steps 100\"")
    parser.add_argument("--report", default=None, help="only print the table of the designs already in this folder "
                                                        "(the command's time: summary.json's seconds)")
    args = parser.parse_args()
    if args.report:
        print(HEADER)
        for name in sorted(os.listdir(args.report)):
            path = os.path.join(args.report, name, "summary.json")
            if os.path.exists(path):
                with open(path) as stream:
                    summary = json.load(stream)
                print(row(summary["target"], summary["init"], summary, summary["seconds"]))
        return
    out = args.out or tempfile.mkdtemp(prefix="odak-caustic-bench-")
    extra = args.extra.split()
    flat = [t for t in args.flat.split(",") if t]
    print(f"designs in {out}; {os.cpu_count()} CPUs; options: --size {args.size} {args.extra}".rstrip())
    print()
    print(HEADER)
    for name in [t for t in args.targets.split(",") if t]:
        for init in ("transport", "flat") if name in flat else ("transport",):
            folder = os.path.join(out, name if init == "transport" else f"{name}-flat")
            summary, seconds = run(name, folder, args.size, extra + (["--init", "flat"] if init == "flat" else []))
            print(row(name, init, summary, seconds), flush=True)


if __name__ == "__main__":
    main()
