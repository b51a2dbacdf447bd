"""Lenses: 1,000,000 rays through a cemented achromat, against optiland 0.6.3.

    python benchmarks/bench_lens.py [--rays 1000000] [--repeats 5] [--busy]
                                    [--optiland-python /tmp/optiland-venv/bin/python]

The lens: `core.elements.Lens` at the origin along +z, diameter 25.4 mm, radii 33.3,
-22.28 and -291.07 mm, centre thicknesses 9.0 and 2.5 mm, N-BAF10 then N-SF6HT
(SCHOTT). A collimated beam of one wavelength (587.6 nm) fills 0.9 of its aperture:
the rays start on the plane z = -5 mm at the points of a Vogel (sunflower) spiral,
r = 0.9 R sqrt((i + 1/2) / m), theta = i x the golden angle, which covers the disc evenly
with exactly m rays; a detector plane sits at the paraxial focus (`core.elements.paraxial`).

Timed, for the project (`core.tracer.trace`, prepared `Rays`, traced `--chunk` rays at a time):
  - float64 and float32, forward only, under torch.no_grad();
  - float64 forward with all the rays in one chunk (what chunking gains: a chunk's
    columns stay in the cores' caches);
  - float64 forward on one thread (numpy's element-wise kernels, optiland's, use one core);
  - float64 forward with the compiled loops off (`core.compiled.ENABLED = False`): the
    torch path that gradients take, what the loops gain in the same run;
  - float64 forward through an aspheric doublet (`ASPHERE`: the same beam over 0.9 of its
    24 mm, onto a detector at z = 60 mm), with the loops and without;
  - float64 and float32, forward + backward: the lens built with its first radius a 0-d
    tensor that requires grad, the loss the detector image's second moment,
    sum over pixels of power x (x^2 + y^2) at the pixel centre (the power-weighted sum of
    the squared landing radii, to the bilinear splat's interpolation), backward to the radius.

The peer, optiland 0.6.3 (numpy backend, float64, sequential), runs in its own
interpreter (`--optiland-python`: a venv with optiland, which needs numpy >= 2) as a
subprocess that waits for orders on stdin, on the same lens (its own SCHOTT data: the
indices agree with the project's to the last bit) and the same rays:
  - `Optic.trace_generic(Hx=0, Hy=0, Px, Py, 0.5876)` with Px, Py = x / 12.7, y / 12.7 (its
    public API: ray aiming and generation, then the trace, with its per-surface records);
  - the bare trace: `RealRays` made from the very origins, `surfaces.trace(record=False)`.
The image surface of the optiland system sits at the project's paraxial back focal distance.

Each case is taken once per round, the cases in turn, for `--repeats` rounds, and the best
of each is kept: a slow spell of the shared machine falls on all of them alike, so read
the ratios (project time / optiland time, < 1: the project is faster). `--busy` starts a
CPU hog (`python -c "while True: pass"`) in a background process for the whole run and
kills it after. The landing points of both, float64, on all the rays and at a few heights,
must agree to about 1e-9 mm: the worst difference is printed.
"""
import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
import warnings

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from core import compiled  # noqa: E402
from core.detector import Detector  # noqa: E402
from core.elements import Lens, paraxial  # noqa: E402
from core.ray import Rays  # noqa: E402
from core.scene import Scene  # noqa: E402
from core.tracer import CHUNK, trace  # noqa: E402
from peer import Peer, rounds  # noqa: E402  (benchmarks/, the script's folder)

# Lens() reads float(...) of its sag at the rim from a radius that may require grad.
warnings.filterwarnings("ignore", message="Converting a tensor with requires_grad=True to a scalar")

RADII = (33.3, -22.28, -291.07)
THICKNESS = (9.0, 2.5)
GLASS = ("N-BAF10", "N-SF6HT")
DIAMETER = 25.4
WAVELENGTH = 587.6  # nm
FILL = 0.9  # the beam's radius over the lens's
START_Z = -5.0
DETECTOR_SIZE = 2.0  # mm, square
DETECTOR_PIXELS = 256
REST = 0.5  # s between timed cases (see `rounds`)
HEIGHTS = (0.0, 0.1, 0.3, 0.5, 0.7, 0.8, 0.9)
# An aspheric doublet: conic k = -0.6 with A4..A8 in front, A4, A6 on the cemented face.
ASPHERE = dict(surfaces=[{"radius": 28.0, "conic": -0.6, "aspheric": [2e-5, -3e-8, 1e-11]},
                         {"radius": -40.0, "aspheric": [-1e-5, 4e-8]}, {"radius": -120.0, "conic": 2.0}],
               thickness=[8.0, 3.0], glass=["N-BK7", "N-SF6HT"], diameter=24.0)  # of the lens's radius, along y, for the printed agreement


def core_version():
    """The commit of the checkout and whether core/ has uncommitted changes (for the record)."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True,
                              timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "core"], cwd=root, capture_output=True, text=True,
                               timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return (head or "unknown") + (" + uncommitted changes in core/" if dirty else "")


def make_lens(first_radius=RADII[0]):
    surfaces = [{"radius": first_radius}] + [{"radius": r} for r in RADII[1:]]
    return Lens("achromat", surfaces, list(THICKNESS), list(GLASS), DIAMETER)


def focus():
    """(back focal distance, z of the paraxial focus, efl) at the wavelength."""
    p = paraxial(make_lens(), WAVELENGTH)
    bfl = float(p["bfl"])
    return bfl, sum(THICKNESS) + bfl, float(p["efl"])


def make_scene(lens, z_focus):
    detector = Detector([0.0, 0.0, z_focus], [0.0, 0.0, -1.0], [DETECTOR_SIZE, DETECTOR_SIZE],
                        [DETECTOR_PIXELS, DETECTOR_PIXELS])
    return Scene(sources=[], elements=[lens], detector=detector)


def spiral(count):
    """Origins `[m, 3]` (float64) of the beam: a Vogel spiral over the disc of radius FILL x R."""
    i = np.arange(count, dtype=np.float64)
    r = FILL * DIAMETER / 2 * np.sqrt((i + 0.5) / count)
    theta = i * (math.pi * (3.0 - math.sqrt(5.0)))
    return np.stack((r * np.cos(theta), r * np.sin(theta), np.full(count, START_Z)), 1)


def make_rays(origins, dtype):
    o = torch.from_numpy(origins).to(dtype)
    d = torch.zeros_like(o)
    d[:, 2] = 1.0
    return Rays(o, d, wavelength=torch.full((o.shape[0],), WAVELENGTH, dtype=dtype))


def pixel_r2(dtype):
    """x^2 + y^2 at the detector's pixel centres `[H, W]`."""
    n = DETECTOR_PIXELS
    c = ((torch.arange(n, dtype=dtype) + 0.5) / n - 0.5) * DETECTOR_SIZE
    return c.unsqueeze(0) ** 2 + c.flip(0).unsqueeze(1) ** 2


def landing_points(scene, origins):
    """float64 landing points `[m, 3]` of each ray on the detector (from its last kept segment)."""
    rays = make_rays(origins, torch.float64)
    with torch.no_grad():
        result = trace(scene, rays, keep_paths=len(rays), dtype=torch.float64)
    paths = result.paths
    out = np.full((len(rays), 3), np.nan)
    ray = paths.ray.numpy()
    # Segments are appended in trace order: the last one of each ray ends on the detector.
    order = np.arange(ray.shape[0])
    last = np.full(len(rays), -1)
    np.maximum.at(last, ray, order)
    kept = last >= 0
    out[kept] = paths.end.numpy()[last[kept]]
    return out, result.stats


# --------------------------------------------------------------------------- optiland
OPTILAND_CHILD = r'''
import json, sys, time, warnings
from importlib.metadata import version
warnings.filterwarnings("ignore")
import numpy as np
import optiland.backend as be
from optiland import optic
from optiland.materials import Material
from optiland.rays import RealRays

cfg = json.loads(sys.stdin.readline())
be.set_backend("numpy")
glasses = [Material(name, "schott") for name in cfg["glass"]]
lens = optic.Optic()
lens.surfaces.add(index=0, radius=be.inf, thickness=be.inf)
lens.surfaces.add(index=1, radius=cfg["radii"][0], thickness=cfg["thickness"][0], is_stop=True, material=glasses[0])
lens.surfaces.add(index=2, radius=cfg["radii"][1], thickness=cfg["thickness"][1], material=glasses[1])
lens.surfaces.add(index=3, radius=cfg["radii"][2], thickness=cfg["bfl"])
lens.surfaces.add(index=4)
lens.set_aperture(aperture_type="EPD", value=cfg["diameter"])
lens.fields.set_type(field_type="angle")
lens.fields.add(y=0)
w = cfg["wavelength_um"]
lens.wavelengths.add(value=w, is_primary=True)
semi = cfg["diameter"] / 2
origins = np.load(cfg["grid"])
Px, Py = origins[:, 0] / semi, origins[:, 1] / semi


def bare(o):
    m = o.shape[0]
    rays = RealRays(o[:, 0].copy(), o[:, 1].copy(), o[:, 2].copy(), np.zeros(m), np.zeros(m), np.ones(m),
                    intensity=np.ones(m), wavelength=np.full(m, w))
    lens.surfaces.trace(rays, record=False)
    last = lens.surfaces[-1]
    last.material_post.propagation_model.propagate(rays, last.thickness)
    return rays


def generic(px, py):
    return lens.trace_generic(0.0, 0.0, px, py, w)


def send(obj):
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()


send(dict(version=version("optiland"), numpy=np.__version__, backend=be.get_backend(), precision=str(be.get_precision()),
          n=[float(g.n(w)[0]) for g in glasses], efl=float(lens.paraxial.f2())))
for line in sys.stdin:
    order = json.loads(line)
    what = order["do"]
    if what == "quit":
        break
    if what in ("generic", "bare"):
        start = time.perf_counter()
        rays = generic(Px, Py) if what == "generic" else bare(origins)
        elapsed = time.perf_counter() - start
        send(dict(seconds=elapsed, rays=int(rays.x.shape[0])))
    elif what == "land":
        o = np.load(order["input"])
        a = bare(o)
        b = generic(o[:, 0] / semi, o[:, 1] / semi)
        np.save(order["output"], np.stack((a.x, a.y, a.z, b.x, b.y, b.z), 1))
        send(dict(ok=True))
'''


class Optiland(Peer):
    """optiland in its own interpreter, waiting for orders on stdin."""

    def __init__(self, python, workdir, grid_path, bfl):
        super().__init__("optiland", python, OPTILAND_CHILD, workdir,
                         dict(grid=grid_path, radii=list(RADII), thickness=list(THICKNESS), glass=list(GLASS), bfl=bfl,
                              diameter=DIAMETER, wavelength_um=WAVELENGTH / 1000))


# --------------------------------------------------------------------------- timing
def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rays", type=int, default=1_000_000)
    parser.add_argument("--repeats", type=int, default=5, help="timed rounds (after one warm-up round)")
    parser.add_argument("--optiland-python", default=None, help="an interpreter with optiland 0.6.3 installed")
    parser.add_argument("--busy", action="store_true", help="keep a CPU hog running in the background during the run")
    parser.add_argument("--json", default=None, help="write the figures to this file")
    parser.add_argument("--chunk", type=int, default=CHUNK, help=f"rays traced at a time (default {CHUNK:,}, the tracer's)")
    args = parser.parse_args()

    threads = torch.get_num_threads()
    bfl, z_focus, efl = focus()
    origins = spiral(args.rays)
    report = dict(rays=args.rays, torch=torch.__version__, threads=threads, efl=efl, bfl=bfl, busy=args.busy,
                  chunk=args.chunk, cpus=os.cpu_count(), load_average_start=os.getloadavg(), commit=core_version())
    print(f"Cemented achromat (radii {RADII}, thickness {THICKNESS}, {GLASS[0]} / {GLASS[1]}, diameter {DIAMETER}):")
    print(f"  paraxial efl {efl:.6f} mm, back focal distance {bfl:.6f} mm; detector at z = {z_focus:.6f} mm")
    print(f"  {args.rays:,} collimated rays at {WAVELENGTH} nm filling {FILL:.0%} of the aperture; torch {torch.__version__}, "
          f"{threads} threads, {os.cpu_count()} CPUs{'; a CPU hog running' if args.busy else ''}; "
          f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', '(unset)')}; checkout {report['commit']}", flush=True)

    hog = None
    workdir = tempfile.mkdtemp(prefix="bench_lens_")
    grid_path = os.path.join(workdir, "grid.npy")
    np.save(grid_path, origins)
    peer = None
    try:
        if args.busy:
            hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
            time.sleep(0.5)
        if args.optiland_python:
            if os.path.exists(args.optiland_python):
                peer = Optiland(args.optiland_python, workdir, grid_path, bfl)
                print(f"  optiland {peer.info['version']} (numpy {peer.info['numpy']}, backend {peer.info['backend']}): "
                      f"efl {peer.info['efl']:.6f} mm")
                report["optiland"] = peer.info
            else:
                print(f"  (no optiland column: {args.optiland_python} not found)")

        scenes = {dtype: make_scene(make_lens(), z_focus).to(dtype) for dtype in (torch.float64, torch.float32)}
        rays = {dtype: make_rays(origins, dtype) for dtype in scenes}
        r2 = {dtype: pixel_r2(dtype) for dtype in scenes}
        grads = {}

        def forward(dtype, chunk=args.chunk):
            def run():
                with torch.no_grad():
                    trace(scenes[dtype], rays[dtype], dtype=dtype, chunk=chunk)
            return run

        def forward_one_thread():
            torch.set_num_threads(1)
            try:
                forward(torch.float64)()
            finally:
                torch.set_num_threads(threads)

        def without_loops(run):
            """`run` with the compiled loops off (`core.compiled.ENABLED = False`)."""
            def off():
                compiled.ENABLED = False
                try:
                    run()
                finally:
                    compiled.ENABLED = True
            return off

        # An aspheric doublet (the lens of tests/test_compiled.py): what the loops gain where
        # each aspheric face's hit is a Newton iteration.
        asphere = Lens("aspheric doublet", ASPHERE["surfaces"], ASPHERE["thickness"], ASPHERE["glass"],
                       ASPHERE["diameter"])
        asphere_scene = Scene(sources=[], elements=[asphere], detector=Detector(
            [0.0, 0.0, 60.0], [0.0, 0.0, -1.0], [DETECTOR_SIZE * 10, DETECTOR_SIZE * 10], [DETECTOR_PIXELS] * 2))
        scaled = spiral(args.rays)
        scaled[:, :2] *= ASPHERE["diameter"] / DIAMETER
        asphere_rays = make_rays(scaled, torch.float64)

        def forward_asphere():
            with torch.no_grad():
                trace(asphere_scene, asphere_rays, dtype=torch.float64, chunk=args.chunk)

        def forward_backward(dtype):
            def run():
                radius = torch.tensor(RADII[0], dtype=torch.float64, requires_grad=True)
                scene = make_scene(make_lens(radius), z_focus)
                result = trace(scene, rays[dtype], dtype=dtype, chunk=args.chunk)
                loss = (result.image * r2[dtype]).sum()
                loss.backward()
                grads[dtype] = (float(loss), float(radius.grad), result.stats["detected_rays"])
            return run

        cases = {
            "project float64 forward": forward(torch.float64),
            "project float32 forward": forward(torch.float32),
            "project float64 forward, 1 thread": forward_one_thread,
            "project float64 forward, all rays in one chunk": forward(torch.float64, max(args.rays, 1)),
            "project float64 forward, torch only (core.compiled off)": without_loops(forward(torch.float64)),
            "project float64 forward, aspheric doublet": forward_asphere,
            "project float64 forward, aspheric doublet, torch only": without_loops(forward_asphere),
            "project float64 forward + backward": forward_backward(torch.float64),
            "project float32 forward + backward": forward_backward(torch.float32),
        }
        if peer is not None:
            cases["optiland trace_generic"] = lambda: peer.ask({"do": "generic"})["seconds"]
            cases["optiland bare trace (RealRays, record=False)"] = lambda: peer.ask({"do": "bare"})["seconds"]
        best = rounds(cases, args.repeats, REST)
        report["seconds"] = best
        report["gradients"] = {str(k).replace("torch.", ""): dict(loss=v[0], d_loss_d_radius=v[1], detected=v[2])
                               for k, v in grads.items()}

        def loss_at(radius):
            with torch.no_grad():
                result = trace(make_scene(make_lens(radius), z_focus), rays[torch.float64], dtype=torch.float64)
                return float((result.image * r2[torch.float64]).sum())

        h = 1e-4
        report["gradients"]["float64"]["central_difference"] = (loss_at(RADII[0] + h) - loss_at(RADII[0] - h)) / (2 * h)

        # Agreement of the landing points (float64), all rays and a few heights.
        scene64 = make_scene(make_lens(), z_focus)
        ours, stats = landing_points(scene64, origins)
        report["project_detected"] = stats["detected_rays"]
        heights = np.array([[0.0, h * DIAMETER / 2, START_Z] for h in HEIGHTS])
        ours_h, _ = landing_points(scene64, heights)
        agreement = None
        if peer is not None:
            out_all, out_h = os.path.join(workdir, "land_all.npy"), os.path.join(workdir, "land_h.npy")
            in_h = os.path.join(workdir, "heights.npy")
            np.save(in_h, heights)
            peer.ask({"do": "land", "input": grid_path, "output": out_all})
            peer.ask({"do": "land", "input": in_h, "output": out_h})
            theirs, theirs_h = np.load(out_all), np.load(out_h)
            diff = np.abs(ours[:, :2] - theirs[:, :2]).max()
            diff_generic = np.abs(ours[:, :2] - theirs[:, 3:5]).max()
            diff_h = np.abs(ours_h[:, :2] - theirs_h[:, :2]).max(1)
            agreement = dict(worst_all_bare=float(diff), worst_all_generic=float(diff_generic),
                             worst_z=float(np.abs(ours[:, 2] - theirs[:, 2]).max()),
                             heights={f"{h:g}": dict(project_y=float(ours_h[k, 1]), optiland_y=float(theirs_h[k, 1]),
                                                     difference=float(diff_h[k])) for k, h in enumerate(HEIGHTS)})
            report["agreement"] = agreement
    finally:
        if peer is not None:
            peer.close()
        if hog is not None:
            hog.kill()
            hog.wait()

    m = args.rays
    report["load_average_end"] = os.getloadavg()
    print(f"\nload average (1, 5, 15 min) at the start {report['load_average_start']}, at the end {report['load_average_end']}")
    print(f"\n| case | time ({m:,} rays) | rays / s | time / optiland trace_generic | time / optiland bare trace |")
    print("|---|---|---|---|---|")
    generic, bare = best.get("optiland trace_generic"), best.get("optiland bare trace (RealRays, record=False)")
    for name, seconds in best.items():
        ratio_g = f"{seconds / generic:.3g}" if generic else "-"
        ratio_b = f"{seconds / bare:.3g}" if bare else "-"
        print(f"| {name} | {seconds:.3f} s | {m / seconds / 1e6:.2f} M | {ratio_g} | {ratio_b} |")
    for dtype, v in report["gradients"].items():
        fd = f" (central difference, h = 1e-4: {v['central_difference']:.9g})" if "central_difference" in v else ""
        print(f"  {dtype}: loss (image second moment) {v['loss']:.9g} mm^2, d loss / d radius[0] {v['d_loss_d_radius']:.9g} mm{fd}, "
              f"{v['detected']:,} rays detected")
    if agreement is not None:
        print(f"\nLanding points, float64: worst |difference| in x, y over all {m:,} rays: {agreement['worst_all_bare']:.3g} mm "
              f"(optiland's bare trace), {agreement['worst_all_generic']:.3g} mm (its trace_generic); in z {agreement['worst_z']:.3g} mm")
        print("| height / R | project y (mm) | optiland y (mm) | difference (mm) |")
        print("|---|---|---|---|")
        for h, v in agreement["heights"].items():
            print(f"| {h} | {v['project_y']:.15f} | {v['optiland_y']:.15f} | {v['difference']:.2g} |")
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(report, handle, indent=1)
        print(f"written to {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
