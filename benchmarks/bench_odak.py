"""Odak's batch names against odak 0.2.7 itself: `intersect_w_triangle_batch` and the `detector`.

    python benchmarks/bench_odak.py [--repeats 5] [--passive] [--odak-python /tmp/odak-venv/bin/python]

The peer, odak 0.2.7 from PyPI (it needs numpy >= 2: `python3.11 -m venv /tmp/odak-venv &&
/tmp/odak-venv/bin/pip install torch==2.13.0 odak==0.2.7`), runs in its own interpreter as a
subprocess that waits for orders on stdin; both sides get the very same float32 tensors
(written to .npy files here) and the same torch (2.13, CPU, the same number of threads).

Cases (float32, forward only, no autograd graph):
  - `intersect_w_triangle_batch(rays, triangles)`: a 40 x 40 grid of rays, converging from
    z = 0 onto a flat mesh of 2 x 20 x 20 triangles at z = 0.1 (Odak's mirror example), and
    a 50 x 50 grid against 2 x 40 x 40 triangles; all five outputs are computed by both;
  - `detector.intersect(rays)` then `get_image()` on a 100 x 100 detector, 1600 and 10000 rays
    crossing it (the detector example's rays and more).

Each case is taken once per round, the two sides in turn, for `--repeats` rounds after a
warm-up round, and the best of each is kept; ratios are odak's time / the project's
(> 1: the project is faster). The hit masks of the triangle case are compared pair by
pair (they may differ only for pairs on a shared edge or vertex, which the project decides
by its watertight kernel and Odak by barycentric u >= 0, v >= 0, u + v < 1), and the
detector's distance images are compared (Odak's pixel centres sit on a linspace that
includes the edges, the project's at the centres of the pixels: the difference is bounded).
"""
import argparse
import json
import math
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from core import raytracing as rt  # noqa: E402
from core import tools  # noqa: E402
from peer import Peer  # noqa: E402  (benchmarks/, the script's folder)

REST = 0.3  # s between timed cases: let the other process's worker threads go idle

ODAK_CHILD = r'''
import json, sys, time, warnings
from importlib.metadata import version
warnings.filterwarnings("ignore")
import logging
import numpy as np
import torch
import odak
logging.disable(logging.CRITICAL)
torch.set_num_threads(json.loads(sys.stdin.readline())["threads"])


def send(obj):
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()


send(dict(odak=version("odak"), torch=torch.__version__, threads=torch.get_num_threads()))
detectors = {}
for line in sys.stdin:
    order = json.loads(line)
    what = order["do"]
    if what == "quit":
        break
    rays = torch.from_numpy(np.load(order["rays"]))
    with torch.no_grad():
        if what == "batch":
            triangles = torch.from_numpy(np.load(order["triangles"]))
            start = time.perf_counter()
            out = odak.learn.raytracing.intersect_w_triangle_batch(rays, triangles)
            elapsed = time.perf_counter() - start
            if order.get("save"):
                np.save(order["save"], out[4].numpy())
        else:
            key = order["resolution"]
            if key not in detectors:
                detectors[key] = odak.learn.raytracing.detector(
                    colors=1, center=torch.tensor([0.0, 0.0, 0.0]), tilt=torch.tensor([0.0, 0.0, 0.0]),
                    size=torch.tensor([0.1, 0.1]), resolution=torch.tensor([key, key]))
            det = detectors[key]
            det.clear()
            start = time.perf_counter()
            points, values, distance_image = det.intersect(rays)
            image = det.get_image()
            elapsed = time.perf_counter() - start
            if order.get("save"):
                np.save(order["save"], distance_image.numpy())
    send(dict(seconds=elapsed))
'''


class Odak(Peer):
    """odak 0.2.7 in its own interpreter, waiting for orders on stdin."""

    def __init__(self, python, workdir, threads):
        super().__init__("odak", python, ODAK_CHILD, workdir, dict(threads=threads), cwd=workdir)


def mirror_case(grid, squares):
    """Rays of a `grid` x `grid` grid converging from z = 0 onto a flat mesh of
    `2 * squares ** 2` triangles, 0.1 wide, at z = 0.1 (float32)."""
    starts, _, _, _ = tools.grid_sample(no=[grid, grid], size=[0.095, 0.095], center=[0.0, 0.0, 0.0])
    ends, _, _, _ = tools.grid_sample(no=[grid, grid], size=[0.06, 0.06], center=[0.0, 0.0, 0.1])
    rays = rt.create_ray_from_two_points(starts, ends)
    triangles = rt.define_plane_mesh(number_of_meshes=[squares, squares], size=[0.1, 0.1], offset=[[0.0, 0.0, 0.1]])
    return rays.contiguous(), triangles.contiguous()


def detector_rays(count):
    """`count` rays crossing the 0.1-wide detector at z = 0 from z = 0.1, at random points."""
    generator = torch.Generator().manual_seed(7)
    starts = torch.rand(count, 3, generator=generator) * torch.tensor([0.1, 0.1, 0.0]) + torch.tensor([-0.05, -0.05, 0.1])
    ends = torch.rand(count, 3, generator=generator) * torch.tensor([0.098, 0.098, 0.0]) - torch.tensor([0.049, 0.049, 0.0])
    return rt.create_ray_from_two_points(starts, ends).contiguous()


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--odak-python", default="/tmp/odak-venv/bin/python")
    parser.add_argument("--json", default=None, help="write the figures to this file")
    parser.add_argument("--passive", action="store_true",
                        help="run both sides with OMP_WAIT_POLICY=PASSIVE (torch's idle threads sleep instead of "
                             "spinning: steadier figures on a shared machine)")
    args = parser.parse_args()
    if args.passive and os.environ.get("OMP_WAIT_POLICY") != "PASSIVE":  # it must be set before torch starts
        os.execve(sys.executable, [sys.executable] + sys.argv, dict(os.environ, OMP_WAIT_POLICY="PASSIVE"))
    threads = torch.get_num_threads()
    with tempfile.TemporaryDirectory() as workdir:
        odak = Odak(args.odak_python, workdir, threads)
        print(f"odak {odak.info['odak']} (torch {odak.info['torch']}, {odak.info['threads']} threads) against the project "
              f"(torch {torch.__version__}, {threads} threads), OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', 'unset')}")
        cases = {}
        for grid, squares in ((40, 20), (50, 40)):
            rays, triangles = mirror_case(grid, squares)
            paths = {k: os.path.join(workdir, f"{k}_{grid}_{squares}.npy") for k in ("rays", "triangles", "check")}
            np.save(paths["rays"], rays.numpy())
            np.save(paths["triangles"], triangles.numpy())
            name = f"intersect_w_triangle_batch: {rays.shape[0]} rays x {triangles.shape[0]} triangles"

            def ours(rays=rays, triangles=triangles):
                with torch.no_grad():
                    start = time.perf_counter()
                    out = rt.intersect_w_triangle_batch(rays, triangles)
                    return time.perf_counter() - start, out

            cases[name] = (ours, dict(do="batch", rays=paths["rays"], triangles=paths["triangles"]), paths["check"])
        for count in (1600, 10000):
            rays = detector_rays(count)
            path = os.path.join(workdir, f"detector_{count}.npy")
            np.save(path, rays.numpy())
            det = rt.detector(colors=1, center=torch.tensor([0.0, 0.0, 0.0]), tilt=torch.tensor([0.0, 0.0, 0.0]),
                              size=torch.tensor([0.1, 0.1]), resolution=torch.tensor([100, 100]))
            name = f"detector.intersect + get_image: {count} rays, 100 x 100 pixels"

            def ours(rays=rays, det=det):
                with torch.no_grad():
                    det.clear()
                    start = time.perf_counter()
                    points, values, distance_image = det.intersect(rays)
                    det.get_image()
                    return time.perf_counter() - start, (points, values, distance_image)

            cases[name] = (ours, dict(do="detector", rays=path, resolution=100), os.path.join(workdir, f"dist_{count}.npy"))
        best = {name: [math.inf, math.inf] for name in cases}
        outputs = {}
        for r in range(args.repeats + 1):
            for name, (ours, order, save) in cases.items():
                time.sleep(REST)
                seconds, out = ours()
                time.sleep(REST)
                theirs = odak.ask(dict(order, save=save if r == 0 else None))["seconds"]
                if r == 0:
                    outputs[name] = out
                else:
                    best[name][0] = min(best[name][0], seconds)
                    best[name][1] = min(best[name][1], theirs)
        odak.close()
        figures = {}
        for name, (_, order, save) in cases.items():
            ours_s, odak_s = best[name]
            line = f"{name}: project {ours_s * 1e3:.1f} ms, odak {odak_s * 1e3:.1f} ms, ratio {odak_s / ours_s:.1f}x"
            figure = dict(project_s=ours_s, odak_s=odak_s, ratio=odak_s / ours_s)
            if order["do"] == "batch":
                theirs = np.load(save)
                mine = outputs[name][4].numpy()
                differ = int((theirs != mine).sum())
                line += f"; hit masks: {int(mine.sum())} hits, {differ} of {mine.size} pairs differ"
                figure.update(hits=int(mine.sum()), differ=differ)
            else:
                theirs = np.load(save)
                mine = outputs[name][2].numpy()
                worst = float(np.abs(np.sqrt(theirs) - np.sqrt(mine)).max())
                line += f"; distance images (sqrt) differ by at most {worst:.2e} (a pixel is 1e-3 wide)"
                figure.update(distance_difference=worst)
            figures[name] = figure
            print(line)
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(figures, handle, indent=2)


if __name__ == "__main__":
    main()
