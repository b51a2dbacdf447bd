"""Sharpen the point spread function of a plano-convex singlet by optimizing its conic constant.

    .venv/bin/python examples/sharpen_psf.py [--steps 30] [--lr 0.3] [--spacing 0.05]

The lens: N-BK7, flat face toward a collimated beam of 587.56 nm light 5 mm wide, convex
face behind it of radius R = -(n - 1) 50 mm (f = 50 mm, f/10), 3 mm thick. Spherical, the
convex face leaves about 0.57 waves of third-order spherical aberration (W040 = n^2 a^4 /
(8 (n - 1)^2 f^3), a the beam's radius) at the paraxial focus, where the detector sits, and
a Strehl ratio of 0.29 there.

The PSF comes from the coherent trace (`Scene(coherent=True)`, the detector's field
"huygens"): the rays stop on a plane just past the lens, each a Rayleigh-Sommerfeld
secondary source, summed at the detector's pixels. The Strehl ratio is the PSF's peak (the
centre pixel of a 3 x 3 detector on the axis) over the peak of an aberration-free PSF of
the same pupil and power: the same rays through an `IdealLens` placed where the singlet's
Huygens plane is, whose focal length is that plane's distance from the detector. Adam
climbs the Strehl ratio by its gradient with respect to the conic constant K of the convex
face, through the trace (float64), with a cosine-decayed step. It prints per step K, the
Strehl ratio and dS/dK, and at the end the Strehl ratio before and after, the K found and
the closed form's.

The closed form it is compared with: with the flat face toward the beam the plane wave
reaches the convex face unchanged, inside glass of index n; the face sends every ray to
one focus F (at distance F beyond its vertex) when the optical paths from a wavefront in
the glass to F are equal, n z + sqrt(h^2 + (F - z)^2) = F for the point (h, z) of the face
(vertex at z = 0), i.e. h^2 + 2 F (n - 1) z - (n^2 - 1) z^2 = 0. A conic of radius R and
conic constant K is h^2 - 2 R z + (1 + K) z^2 = 0, so R = -(n - 1) F and K = -n^2: the
hyperboloid of eccentricity n, free of spherical aberration of every order at any
aperture and thickness (Descartes' stigmatic refracting conics, the Cartesian ovals for an
object at infinity; e.g. E. Hecht, Optics, 4th ed., sec. 5.2.1, "Aspherical Surfaces").
Its focus is the paraxial one, where the detector is. (With the convex face toward the
beam the answer is not -n^2: there K = -1/n^2 focuses the plane wave inside the glass, and
the flat face behind it adds spherical aberration of its own in the converging beam; the
Seidel sum S_I = sum of -A^2 h Delta(u / n) over the surfaces, plus (n' - n) K c^3 h^4 for
the conic (W. T. Welford, Aberrations of Optical Systems), vanishes for a thin lens at
K = -(1 + (n - 1)^2 (n^2 - 1)) / n^2, -0.586 for N-BK7; -0.5833 at n = 1.5, where the
real-ray trace of a 0.2 mm thick lens gives -0.5830.)
"""
import argparse
import math
import time

import torch

from core import materials
from core.detector import Detector
from core.elements import IdealLens, Lens, paraxial
from core.ray import Rays
from core.scene import Scene
from core.tracer import trace

F64 = torch.float64
WAVELENGTH = 587.5618  # nm, the d line
FOCAL = 50.0  # mm
THICKNESS = 3.0  # mm
BEAM_RADIUS = 2.5  # mm (f/10)
LENS_DIAMETER = 5.2  # mm: the beam's rim inside the clear aperture


def beam(radius, spacing, z0=-1.0, power=1.0):
    """The rays of a collimated beam along +z on a square grid of `spacing` (one through the
    axis) inside a circle of `radius`, starting at z = z0, as a coherent trace needs them:
    wavelength, power shared equally, optical path 0, each ray's tube its grid cell."""
    m = int(math.ceil(radius / spacing))
    u = torch.arange(-m, m + 1, dtype=F64) * spacing
    y, x = torch.meshgrid(u, u, indexing="ij")
    inside = x * x + y * y <= radius * radius
    x, y = x[inside], y[inside]
    count = x.numel()
    full = lambda value: torch.full((count,), float(value), dtype=F64)
    origin = torch.stack((x, y, full(z0)), 1)
    direction = torch.tensor([0.0, 0.0, 1.0], dtype=F64).expand(count, 3).contiguous()
    return Rays(origin, direction, wavelength=full(WAVELENGTH), power=full(power / count), opl=full(0.0),
                area=full(spacing * spacing), spread=full(0.0))


def singlet(conic, glass):
    """The plano-convex lens, flat face first, its convex face a conic of constant `conic`
    (a number or a 0-d tensor, which may require grad)."""
    n = float(glass.index(torch.tensor(WAVELENGTH, dtype=F64)))
    return Lens("singlet", [{"radius": math.inf}, {"radius": -(n - 1.0) * FOCAL, "conic": conic}], [THICKNESS], [glass],
                LENS_DIAMETER)


def detector(z, pitch=0.001):
    """3 x 3 pixels of `pitch` centred on the axis at z (the centre pixel samples the axis)."""
    return Detector([0.0, 0.0, z], [0.0, 0.0, -1.0], [3 * pitch, 3 * pitch], (3, 3))


def peak(scene, rays):
    """The PSF on the axis (power in the centre pixel, W) and the trace's statistics."""
    result = trace(scene, rays=rays)
    return result.image[1, 1], result.stats


def main(steps=30, lr=0.3, spacing=0.05, conic=0.0, verbose=True, betas=(0.5, 0.99)):
    """Adam on the conic constant from `conic`, `steps` steps of initial size `lr` with
    `betas`, the beam's rays `spacing` mm apart; returns a dict of the figures it prints."""
    clock = time.perf_counter()
    say = print if verbose else (lambda *a, **k: None)
    glass = materials.glass("N-BK7")
    n = float(glass.index(torch.tensor(WAVELENGTH, dtype=F64)))
    closed_form = -n * n
    first = paraxial(singlet(conic, glass), WAVELENGTH)
    z_detector = THICKNESS + float(first["bfl"])  # the paraxial focus: the rear vertex is at z = THICKNESS
    rays = beam(BEAM_RADIUS, spacing)
    # The aberration-free reference: an ideal lens where the singlet's Huygens plane is (the
    # trace puts it just past the lens's rear vertex; its stats give the distance).
    _, stats = peak(Scene([], [singlet(conic, glass)], detector(z_detector), coherent=True), rays)
    distance = stats["huygens_distance"]
    ideal = IdealLens("ideal", [0.0, 0.0, z_detector - distance], [0.0, 0.0, 1.0], distance)
    reference, _ = peak(Scene([], [ideal], detector(z_detector), coherent=True), rays)
    reference = float(reference)
    efl = float(first["efl"])
    say(f"N-BK7 n = {n:.6f} at {WAVELENGTH} nm; f = {efl:.3f} mm, beam f/{efl / (2 * BEAM_RADIUS):.2f}; {len(rays)} rays; "
        f"detector at the paraxial focus, {float(first['bfl']):.4f} mm behind the lens; Huygens plane {distance:.4f} mm before it")
    K = torch.tensor(float(conic), dtype=F64, requires_grad=True)
    optimizer = torch.optim.Adam([K], lr=lr, betas=betas)
    history = []
    for step in range(steps + 1):
        optimizer.zero_grad()
        value, _ = peak(Scene([], [singlet(K, glass)], detector(z_detector), coherent=True), rays)
        strehl = value / reference
        history.append((float(K.detach()), float(strehl.detach())))
        if step == steps:
            break
        (-strehl).backward()
        gradient = -float(K.grad)
        for group in optimizer.param_groups:  # cosine decay from lr to lr / 20
            group["lr"] = lr * (0.05 + 0.95 * 0.5 * (1.0 + math.cos(math.pi * step / max(steps, 1))))
        optimizer.step()
        say(f"step {step:3d}  K = {history[-1][0]:+.5f}  Strehl = {history[-1][1]:.5f}  dS/dK = {gradient:+.4e}")
    before, after = history[0][1], history[-1][1]
    found = history[-1][0]
    closed_scene = Scene([], [singlet(closed_form, glass)], detector(z_detector), coherent=True)
    at_closed = float(peak(closed_scene, rays)[0]) / reference
    seconds = time.perf_counter() - clock
    say(f"final    K = {found:+.5f}  Strehl = {after:.6f}")
    say(f"Strehl before {before:.6f} (K = {conic:g}), after {after:.6f} (K = {found:.5f}), in {steps} steps, {seconds:.1f} s")
    say(f"closed form K = -n^2 = {closed_form:.5f} (Strehl {at_closed:.6f}); found - closed form = {found - closed_form:+.5f} "
        f"({abs(found - closed_form) / abs(closed_form):.2%} of it)")
    return {"strehl_before": before, "strehl_after": after, "conic": found, "conic_closed_form": closed_form,
            "strehl_closed_form": at_closed, "history": history, "seconds": seconds, "rays": len(rays)}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=30, help="Adam steps (default 30)")
    parser.add_argument("--lr", type=float, default=0.3, help="Adam's initial step on K (default 0.3)")
    parser.add_argument("--spacing", type=float, default=0.05, help="ray spacing across the beam, mm (default 0.05)")
    parser.add_argument("--conic", type=float, default=0.0, help="the conic constant to start from (default 0: a sphere)")
    args = parser.parse_args()
    main(args.steps, args.lr, args.spacing, args.conic)
