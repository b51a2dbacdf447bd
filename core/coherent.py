"""Measured interference and diffraction figures of a coherent trace, beside the formula's.

`figures(scene, result)` recognises the classic set-ups in a coherent scene and measures
what optics books give a formula for, in scene units:

- Two openings in a stop parallel to the detector (Young's double slit): the fringe
  spacing of the detector image along the line joining them, `fringe_spacing`, against
  lambda L / d (L the stop's distance from the detector, d the openings' separation; the
  small-angle far-field formula), `fringe_spacing_expected`.
- A circular aperture (a stop's circular opening or an ideal lens's diameter) and an
  ideal lens focusing on the detector: the first dark ring of the Airy pattern,
  `first_dark_ring`, against 1.22 lambda f / D (Airy 1835; the first zero of J1, 3.8317 /
  pi = 1.2197), `first_dark_ring_expected`, and the fraction of the power through the
  aperture that falls inside it, `encircled_energy_first_ring` (1 - J0(3.8317)^2 -
  J1(3.8317)^2 = 0.838, Rayleigh 1881).

Each figure is measured on the image of the scene's first wavelength (`fringe_spacing`,
`first_dark_ring`, `encircled_energy` of `core.wave`).
"""
import math

import torch

from . import wave
from .elements import IdealLens, Stop
from .surfaces.aperture import Circular, Openings
from .tracer import UNITS_PER_MM

AIRY_FIRST_ZERO = 3.831705970207512 / math.pi  # j_{1,1} / pi: the first dark ring is at this x lambda f / D
AIRY_ENCIRCLED_FIRST_RING = 0.8378  # 1 - J0(j11)^2 - J1(j11)^2 (J1(j11) = 0, J0(j11) = -0.40276)


def _distance(detector, point):
    return abs(float((point - detector.center) @ detector.normal))


def _parallel(detector, normal, tolerance=1e-9):
    return abs(abs(float(normal @ detector.normal)) - 1.0) < tolerance


def figures(scene, result):
    """`{name: value}` of the recognised set-ups' measured and expected figures (empty where
    the scene is not coherent or none is recognised)."""
    detector = scene.detector
    if not scene.coherent or detector is None or result.image is None:
        return {}
    scene = scene.to(torch.float64)
    detector = scene.detector
    image = result.image.detach().double().cpu()
    if result.spectral:
        wavelength, image = next(iter(result.spectral.items()))
        image = image.detach().double().cpu()
    else:
        wavelength = float(scene.sources[0].wavelength)
    lam = wavelength * 1e-6 * UNITS_PER_MM[scene.unit]  # scene units
    width, height = detector.resolution
    pitch = (float(detector.size[1]) / height, float(detector.size[0]) / width)  # (dy, dx)
    out = {}
    for element in scene.elements:
        if not (isinstance(element, Stop) and isinstance(element.opening, Openings)):
            continue
        if len(element.opening.openings) == 2 and _parallel(detector, element.surface.normal):
            (_, a), (_, b) = element.opening.openings
            plane = element.surface
            ca = plane.point + a[0] * plane.right + a[1] * plane.up
            cb = plane.point + b[0] * plane.right + b[1] * plane.up
            separation = float((ca - cb).norm())
            along = (cb - ca) / separation
            L = _distance(detector, plane.point)
            across_x = abs(float(along @ detector.right)) >= abs(float(along @ detector.up))
            rows = image[height // 4: height - height // 4] if height >= 4 else image
            profile = rows.sum(0) if across_x else image[:, width // 4: width - width // 4].sum(1)
            try:
                out["fringe_spacing"] = wave.fringe_spacing(profile, pitch[1] if across_x else pitch[0])
            except ValueError:
                out["fringe_spacing"] = None
            out["fringe_spacing_expected"] = lam * L / separation
            break
    lenses = [e for e in scene.elements if isinstance(e, IdealLens) and float(e.focal_length) > 0
              and _parallel(detector, e.surface.normal)]
    if lenses:
        lens = lenses[-1]
        f = float(lens.focal_length)
        diameters = [lens.diameter] if lens.diameter else []
        for element in scene.elements:
            if isinstance(element, Stop) and isinstance(element.opening, Circular) \
                    and _parallel(detector, element.surface.normal):
                diameters.append(2.0 * element.opening.r)
        L = _distance(detector, lens.surface.point)
        if diameters and abs(L - f) <= 1e-3 * f:  # the detector in the focal plane
            D = min(diameters)
            try:
                ring = wave.first_dark_ring(image, pitch)
                out["first_dark_ring"] = ring
                # of all the power through the aperture (the detected power: on the Huygens
                # plane), not only of the part that falls on the detector
                through = result.stats["detected_power"] * float(image.sum()) / float(result.image.detach().sum())
                inside = float(wave.encircled_energy(image, pitch, ring)) * float(image.sum())
                out["encircled_energy_first_ring"] = inside / through
            except ValueError:
                out["first_dark_ring"] = out["encircled_energy_first_ring"] = None
            out["first_dark_ring_expected"] = AIRY_FIRST_ZERO * lam * f / D
            out["encircled_energy_first_ring_expected"] = AIRY_ENCIRCLED_FIRST_RING
    return out
