"""Point spread functions of a real lens by the coherent Huygens trace (`Scene(coherent=True)`,
the detector's field "huygens": rays stop on a plane just past the lens, each a
Rayleigh-Sommerfeld secondary source), against references built here:

- the angular spectrum (`core.wave.angular_spectrum`) of the lens's exit-pupil field, sampled
  on a regular grid from traced rays, propagated to the detector's plane;
- the Strehl ratio: 1 for perfect lenses (an `IdealLens` against the closed-form focal
  intensity of a uniform converging spherical wave; the plano-hyperbolic singlet, conic
  K = -n^2), and for a spherical singlet Marechal's exp(-(2 pi sigma)^2), sigma the RMS
  wavefront error from the traced optical paths across the pupil;
- autograd gradients of the PSF's peak with respect to the conic constant and the radius of
  curvature against central differences (float64);
- examples/sharpen_psf.py run with a tiny budget.

The lens: plano-convex, index 1.5 (constant), its flat face toward a collimated beam of
550 nm, its convex face of radius -25 mm (f = 50 mm), 3 mm thick; the beam 3.9 mm wide
(f/12.8) leaves about 0.24 waves of third-order spherical aberration at the paraxial focus.
"""
import importlib.util
import math
import os
import time
import warnings
from functools import lru_cache

import pytest
import torch

from core import wave
from core.detector import Detector
from core.elements import Element, IdealLens, Lens, paraxial
from core.interactions import Interaction
from core.ray import Rays
from core.scene import Scene
from core.surfaces import Plane
from core.tracer import trace

F64 = torch.float64
LAM_NM = 550.0
LAM = LAM_NM * 1e-6  # mm
K_WAVE = 2.0 * math.pi / LAM  # rad / mm
INDEX = 1.5
FOCAL = 50.0
RADIUS = -(INDEX - 1.0) * FOCAL  # the convex face's (its centre of curvature before it, toward the light)
THICKNESS = 3.0
BEAM = 1.95  # the beam's radius, mm
DIAMETER = 2.0 * BEAM + 0.5  # the clear aperture, wider than the beam
Z_PUPIL = THICKNESS + 1e-3  # the plane the field is sampled on: 1 um past the rear vertex (z = THICKNESS)
Z_FOCUS = THICKNESS + FOCAL  # the paraxial focus (flat face first: the rear principal plane is the rear vertex)
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def singlet(conic=0.0, radius=RADIUS):
    return Lens("singlet", [{"radius": math.inf}, {"radius": radius, "conic": conic}], [THICKNESS], [INDEX], DIAMETER)


def beam(spacing, radius=BEAM, z0=-1.0, power=1.0):
    """A collimated beam along +z: rays on a square grid of `spacing` through the axis inside
    a circle of `radius`, with what a coherent trace needs (wavelength, power shared
    equally, optical path 0, each tube its grid cell). Returns the rays and their grid
    indices (row, column) from the axis."""
    m = int(math.ceil(radius / spacing))
    index = torch.arange(-m, m + 1)
    rows, columns = torch.meshgrid(index, index, indexing="ij")
    y, x = rows.to(F64) * spacing, columns.to(F64) * spacing
    inside = x * x + y * y <= radius * radius
    x, y = x[inside], y[inside]
    count = x.numel()
    full = lambda value: torch.full((count,), float(value), dtype=F64)
    rays = Rays(torch.stack((x, y, full(z0)), 1), torch.tensor([0.0, 0.0, 1.0], dtype=F64).expand(count, 3).contiguous(),
                wavelength=full(LAM_NM), power=full(power / count), opl=full(0.0), area=full(spacing * spacing),
                spread=full(0.0))
    return rays, (rows[inside], columns[inside])


class Pupil(Interaction):
    """Keeps where each ray crosses its plane: the point, the optical path so far, the
    direction and the ray's id; then absorbs it."""

    kind = "absorb"

    def __init__(self):
        self.parts = []

    def apply(self, bounce, rows, hit):
        tracer = bounce.tracer
        self.parts.append((hit.point, tracer.opl.index_select(0, rows), bounce.direction.index_select(0, rows),
                           tracer.ids.index_select(0, rows) + tracer.first))
        bounce.stop(rows, "absorbed")


def to_pupil(lens, rays):
    """The rays traced through `lens` to the plane z = Z_PUPIL: (points, opl, directions), in
    the rays' order."""
    pupil = Pupil()
    scene = Scene([], [lens, Element("pupil", Plane([0.0, 0.0, Z_PUPIL], [0.0, 0.0, 1.0]), pupil)])
    result = trace(scene, rays=Rays(rays.origin, rays.direction, opl=torch.zeros(len(rays), dtype=F64)), dtype=F64)
    assert result.stats["absorbed_rays"] == len(rays)
    points, opl, direction, ids = (torch.cat([p[i] for p in pupil.parts]) for i in range(4))
    order = torch.argsort(ids)
    return points[order], opl[order], direction[order]


def huygens_image(elements, rays, z_detector, pitch, pixels, huygens_distance=None):
    """The coherent Huygens trace's image (power per pixel) on a square detector of `pixels`
    x `pixels` of `pitch` centred on the axis at z = `z_detector`, facing the lens; no
    AliasingWarning allowed. Returns (image, detector)."""
    detector = Detector([0.0, 0.0, z_detector], [0.0, 0.0, -1.0], [pixels * pitch] * 2, (pixels, pixels),
                        huygens_distance=huygens_distance)
    with warnings.catch_warnings():
        warnings.simplefilter("error", wave.AliasingWarning)
        result = trace(Scene([], list(elements), detector, coherent=True), rays=rays)
    assert result.stats["field"] == "huygens"
    return result.image, detector


# ------------------------------------------------------------------ against the angular spectrum
ASM_PITCH = 0.005  # mm: the exit field's highest frequency, a / (lambda f) = 71 / mm, is below 1 / (2 pitch) = 100 / mm
ASM_SIZE = 801  # samples a side (odd: one on the axis), 4.0 mm: the whole pupil


@lru_cache(maxsize=None)
def exit_rays():
    """Rays from the grid points (ASM_PITCH, one on the axis) of the collimated beam, and
    of a ring 3 pitches wide about it, traced through the singlet to the plane z = Z_PUPIL:
    (points, opl, directions, grid rows, grid columns, inside the beam)."""
    rays, (rows, columns) = beam(ASM_PITCH, radius=BEAM + 3 * ASM_PITCH)
    points, opl, direction = to_pupil(singlet(), rays)
    inside = rays.origin[:, 0] ** 2 + rays.origin[:, 1] ** 2 <= BEAM * BEAM
    return points, opl, direction, rows, columns, inside


@lru_cache(maxsize=None)
def exit_field(convention="physical"):
    """The singlet's field on the regular grid (ASM_SIZE^2, ASM_PITCH, centred on the axis)
    of the plane z = Z_PUPIL, from rays traced from the same grid of the collimated beam.

    How it is sampled: a ray leaves each grid point of the beam and is traced to the plane;
    there it has moved by less than a pitch (at most 0.6 of one at the rim), so every grid
    point g takes the nearest landing point q among the rays of the 5 x 5 grid points about
    it, and the ray's phase carried from q to g as the local plane wave it is:
    k (OPL + d . (g - q)) (d the ray's unit direction; index 1 after the lens). That is
    exact to second order in |g - q|: the error is about k |g - q|^2 / (2 R), R ~ 50 mm the
    wavefront's radius, 1e-6 rad here. The amplitude is the ray tube's: its power p over
    its cross-section there, A' cos theta, A' the area it covers on the plane (the cross
    product of the landing points' central differences along the grid's rows and columns),
    `convention="physical"`: U = sqrt(p / (A' cos theta)). `convention="trace"`: what the
    Huygens trace assumes, each ray a source of U dA = sqrt(p A) / cos theta with A its
    cross-section at the source (the tube not narrowed by the focusing, core.ray.Rays),
    spread over A': U = sqrt(p A) / (A' cos theta). Inside the beam's edge on the plane (the
    landing radius of the beam's rim ray), 0 outside. (A coherent binning detector on the
    plane was the other way: its bilinear splats of a slightly distorted ray grid give the
    pixels uneven shares of rays, a ripple of the amplitude, where one ray per grid point
    and its local plane wave do not.) Returns (field [N, N] complex, coordinates [N] mm,
    the rays in the beam, the edge radius)."""
    n, pitch = ASM_SIZE, ASM_PITCH
    points, opl, direction, rows, columns, beam_rays = exit_rays()
    count = int(beam_rays.sum())
    rim = Rays(torch.tensor([[BEAM, 0.0, -1.0]], dtype=F64), torch.tensor([[0.0, 0.0, 1.0]], dtype=F64))
    edge = float(to_pupil(singlet(), rim)[0][0, :2].norm())  # where the beam's rim lands
    c = n // 2
    ray_at = torch.full((n, n), -1, dtype=torch.long)
    ray_at[rows + c, columns + c] = torch.arange(points.shape[0])
    landing = torch.full((n, n, 2), math.nan, dtype=F64)
    landing[rows + c, columns + c] = points[:, :2]
    along_rows, along_columns = torch.gradient(landing, dim=0)[0], torch.gradient(landing, dim=1)[0]
    cover = (along_rows[..., 0] * along_columns[..., 1] - along_rows[..., 1] * along_columns[..., 0]).abs()
    cover = cover[rows + c, columns + c]  # A' of each ray
    u = (torch.arange(n, dtype=F64) - c) * pitch
    y, x = torch.meshgrid(u, u, indexing="ij")
    best = torch.full((n, n), math.inf, dtype=F64)
    pick = torch.full((n, n), -1, dtype=torch.long)
    padded = torch.nn.functional.pad(ray_at, (2, 2, 2, 2), value=-1)
    for di in range(5):
        for dj in range(5):
            ids = padded[di:di + n, dj:dj + n]
            q = points[ids.clamp(min=0)]
            gap = torch.where(ids >= 0, (x - q[..., 0]) ** 2 + (y - q[..., 1]) ** 2, math.inf)
            closer = gap < best
            best, pick = torch.where(closer, gap, best), torch.where(closer, ids, pick)
    inside = x * x + y * y <= edge * edge
    assert bool((pick[inside] >= 0).all()) and float(best[inside].max().sqrt()) < pitch
    j = pick.clamp(min=0)
    q, d = points[j], direction[j]
    assert bool(torch.isfinite(cover[j][inside]).all())
    phase = K_WAVE * (opl[j] + d[..., 0] * (x - q[..., 0]) + d[..., 1] * (y - q[..., 1]))
    power = 1.0 / count
    if convention == "physical":
        amplitude = torch.sqrt(power / (cover[j] * d[..., 2]))
    else:
        amplitude = math.sqrt(power) * pitch / (cover[j] * d[..., 2])
    amplitude = torch.where(inside, amplitude, torch.zeros_like(amplitude))
    return torch.polar(amplitude, torch.remainder(phase, 2.0 * math.pi)), u, count, edge


# The Huygens trace's rays: 20 um apart. (At 40 um the sum still passes its own sampling
# check, but the pupil's edge, a staircase of 40 um cells, puts the peak half a wave out of
# focus 2.1 % above the ASM's of the same field, exit_field("trace"); at 20 um the three
# cases here are within 0.05 % of it.)
HUYGENS_SPACING = 0.02


def defocus_shift(waves, distance):
    """The detector shift (mm) that adds `waves` of defocus W020 = dz a^2 / (2 z^2) at the beam's edge."""
    return 2.0 * waves * LAM * (distance / BEAM) ** 2


@pytest.mark.parametrize("waves", [0.0, 0.5, -0.75], ids=["paraxial-focus", "defocus+0.5", "defocus-0.75"])
def test_huygens_psf_of_a_singlet_matches_the_angular_spectrum_of_its_exit_pupil(waves):
    """The PSF on a 31 x 31 grid of 5 um (the ASM's own grid, cropped) at the paraxial focus
    and with half a wave and three quarters of a wave of defocus either side, against the
    ASM of the physical exit field: the centred normalized cross-correlation of the two
    intensities > 0.99 and their peaks within 2 %. Against the ASM of the field as the
    trace's unnarrowed ray tubes have it (`exit_field("trace")`): peaks within 0.2 %, which
    puts what remains of the difference on the tubes (the rays cross 0 to 0.08 mm of air
    between the convex face and the Huygens plane, where the beam narrows by up to 0.6 %
    in area)."""
    assert abs(float(paraxial(singlet())["bfl"]) - FOCAL) < 1e-9
    z = Z_FOCUS + defocus_shift(waves, Z_FOCUS - Z_PUPIL)
    clock = time.perf_counter()
    fields = {name: exit_field(name) for name in ("physical", "trace")}
    _, u, count, edge = fields["physical"]
    check = wave.sampling_check((ASM_SIZE, ASM_SIZE), ASM_PITCH, z - Z_PUPIL, LAM_NM)
    assert not check["aliased"] and check["band_fraction"] == 1.0
    pixels = 31
    rays, _ = beam(HUYGENS_SPACING)
    image, detector = huygens_image([singlet()], rays, z, ASM_PITCH, pixels, huygens_distance=z - Z_PUPIL)
    # the ASM's samples at the detector's pixel centres (the same grid: one ASM sample each)
    centres = detector.pixel_centers().reshape(-1, 3)
    c = ASM_SIZE // 2
    column, row = (torch.round(centres[:, i] / ASM_PITCH).long() + c for i in (0, 1))
    assert float((u[column] - centres[:, 0]).abs().max()) < 1e-12 and float((u[row] - centres[:, 1]).abs().max()) < 1e-12
    figures = {}
    for name, (field, _, _, _) in fields.items():
        with warnings.catch_warnings():
            warnings.simplefilter("error", wave.AliasingWarning)
            propagated = wave.angular_spectrum(field, ASM_PITCH, z - Z_PUPIL, LAM_NM)
        reference = (propagated.abs() ** 2 * ASM_PITCH ** 2)[row, column].reshape(pixels, pixels)  # power per pixel
        a, b = image - image.mean(), reference - reference.mean()
        ncc = float((a * b).sum() / torch.sqrt((a * a).sum() * (b * b).sum()))
        figures[name] = (ncc, float(image.max() / reference.max() - 1.0), float(reference.max()), float(reference.sum()))
    seconds = time.perf_counter() - clock
    (ncc, peak_error, peak, power), (ncc_t, peak_error_t, _, _) = figures["physical"], figures["trace"]
    print(f"\ndefocus {waves:+.2f} waves (z = {z:.4f} mm): NCC {ncc:.7f}, peak Huygens {float(image.max()):.5f} ASM {peak:.5f} "
          f"W/px (Huygens/ASM - 1 {peak_error:+.3%}); against the trace's tubes: NCC {ncc_t:.7f}, peak {peak_error_t:+.3%}; "
          f"window power Huygens {float(image.sum()):.4f} ASM {power:.4f}; pupil edge {edge:.5f} mm, {count} grid rays, "
          f"{len(rays)} Huygens rays, {seconds:.2f} s")
    assert ncc > 0.99 and ncc_t > 0.99
    assert abs(peak_error) < 0.02
    assert abs(peak_error_t) < 0.002


# ------------------------------------------------------------------ the Strehl ratio
STREHL_PITCH = 0.001  # the 3 x 3 detector that samples the PSF on the axis (its centre pixel)


def axial_power(elements, rays, z_detector, huygens_distance=None):
    """The PSF on the axis at z = `z_detector`: the power (W) in the centre pixel of a 3 x 3
    detector of STREHL_PITCH, which is its largest (the peak, for these on-axis PSFs)."""
    image, _ = huygens_image(elements, rays, z_detector, STREHL_PITCH, 3, huygens_distance)
    assert int(torch.argmax(image)) == 4
    return image[1, 1]


def ideal_axial_power(rays, z_detector):
    """The aberration-free PSF's peak of the same pupil and power: the same rays through an
    ideal lens on the plane z = Z_PUPIL (where the singlet's Huygens plane is) focused on
    the detector (focal length z_detector - Z_PUPIL)."""
    lens = IdealLens("ideal", [0.0, 0.0, Z_PUPIL], [0.0, 0.0, 1.0], z_detector - Z_PUPIL, diameter=DIAMETER)
    return axial_power([lens], rays, z_detector)


def strehl(lens, rays, z_detector, reference=None):
    """The PSF's peak over the aberration-free peak of the same pupil and power."""
    reference = ideal_axial_power(rays, z_detector) if reference is None else reference
    return float(axial_power([lens], rays, z_detector, z_detector - Z_PUPIL) / reference)


def test_the_strehl_ratio_of_perfect_lenses_is_one():
    """(1) An ideal lens (f = 50 mm) focusing the beam: its peak against the closed form of a
    uniform spherical wave converging from a disc of radius a onto a point z away, in the
    trace's own terms (each ray's field U0 = sqrt(p / A) over its cell, the
    Rayleigh-Sommerfeld kernel cos (1/r - i k) / (2 pi r) with the phases equal at the
    focus): U(F) = U0 [ln(1 + a^2 / z^2) / 2 - i k (sqrt(a^2 + z^2) - z)], a = sqrt(N A / pi)
    the rays' area. (2) The plano-hyperbolic singlet (K = -n^2: free of spherical aberration
    of every order, see examples/sharpen_psf.py) at its focus against the ideal lens: its
    Strehl ratio 1. Both within 1 %."""
    rays, _ = beam(0.04)
    spacing = 0.04
    lens = IdealLens("ideal", [0.0, 0.0, 0.0], [0.0, 0.0, 1.0], FOCAL, diameter=DIAMETER)
    clock = time.perf_counter()
    traced = float(axial_power([lens], rays, FOCAL))
    a2 = len(rays) * spacing * spacing / math.pi
    z = FOCAL
    u0 = math.sqrt(1.0 / (len(rays) * spacing * spacing))
    closed = u0 * u0 * ((0.5 * math.log1p(a2 / (z * z))) ** 2 + (K_WAVE * (math.sqrt(a2 + z * z) - z)) ** 2) * STREHL_PITCH ** 2
    ideal_ratio = traced / closed
    hyperbolic = strehl(singlet(conic=-INDEX ** 2), rays, Z_FOCUS)
    spherical = strehl(singlet(), rays, Z_FOCUS)
    print(f"\nideal lens: peak {traced:.6e} W/px, closed form {closed:.6e} (ratio {ideal_ratio:.6f}); Strehl ratio of the "
          f"plano-hyperbolic singlet {hyperbolic:.6f}, of the spherical one {spherical:.4f} at the paraxial focus "
          f"({len(rays)} rays, {time.perf_counter() - clock:.2f} s)")
    assert abs(ideal_ratio - 1.0) < 0.01
    assert abs(hyperbolic - 1.0) < 0.01
    assert spherical < 0.95  # (the aberrated lens is measurably worse)


@pytest.mark.parametrize("shift", [0.0, -0.06, -0.17, 0.05], ids=["paraxial-focus", "-0.06mm", "-0.17mm", "+0.05mm"])
def test_the_strehl_ratio_of_a_spherical_singlet_follows_marechal(shift):
    """The spherical singlet's Strehl ratio on the axis of detectors about the paraxial focus
    (where the RMS wavefront error sigma < 0.1 wave) against Marechal's exp(-(2 pi sigma)^2),
    within 3 %. sigma from the traced rays alone: W = OPL to the pupil plane + the distance
    from there to the detector's axial point P (the path to P, whose spread is the
    wavefront's deviation from the reference sphere about P, to second order in the rays'
    angular aberration), its RMS over the rays (equal areas of the pupil). And the Strehl
    ratio of that W, |mean exp(i k W)|^2, within 1 % (what remains is the Huygens kernel's
    1/r across the pupil and the sampling)."""
    rays, _ = beam(0.04)
    z = Z_FOCUS + shift
    clock = time.perf_counter()
    measured = strehl(singlet(), rays, z)
    points, opl, _ = to_pupil(singlet(), rays)
    path = opl + torch.linalg.vector_norm(points - torch.tensor([0.0, 0.0, z], dtype=F64), dim=1)
    sigma = float((path - path.mean()).square().mean().sqrt()) / LAM
    marechal = math.exp(-(2.0 * math.pi * sigma) ** 2)
    phasor = float(torch.polar(torch.ones_like(path), K_WAVE * (path - path.mean())).mean().abs() ** 2)
    print(f"\ndetector at the paraxial focus {shift:+.2f} mm: sigma {sigma:.4f} waves, Strehl ratio {measured:.5f}, "
          f"Marechal {marechal:.5f} ({marechal / measured - 1:+.2%}), |<exp(ikW)>|^2 {phasor:.5f} ({phasor / measured - 1:+.3%}) "
          f"({time.perf_counter() - clock:.2f} s)")
    assert sigma < 0.1
    assert abs(marechal / measured - 1.0) < 0.03
    assert abs(phasor / measured - 1.0) < 0.01


# ------------------------------------------------------------------ gradients
@pytest.mark.parametrize("conic", [0.0, -1.0], ids=["sphere", "paraboloid"])
def test_the_gradient_of_the_psf_peak_matches_central_differences(conic):
    """d(peak)/dK and d(peak)/dR (R the convex face's radius of curvature, K its conic
    constant, 0-d float64 tensors that require grad passed into the lens) by autograd
    through the coherent trace, against central differences of the traced peak (steps 1e-4):
    relative error < 1e-3. K = 0 (a sphere) is the common starting point of a design, and
    was wrong until `Sag.normal_columns` kept the normal's normalization (of unit value but
    a derivative c^2 r^2 / 2 in k) at k = 0 where k requires grad: autograd gave +4.8e-5
    against -2.39e-3 there."""
    rays, _ = beam(0.1)
    z = Z_FOCUS

    def peak(k, r):
        return axial_power([singlet(k, r)], rays, z, z - Z_PUPIL)

    clock = time.perf_counter()
    k = torch.tensor(conic, dtype=F64, requires_grad=True)
    r = torch.tensor(RADIUS, dtype=F64, requires_grad=True)
    value = peak(k, r)
    value.backward()
    h = 1e-4
    with torch.no_grad():
        dk = (float(peak(conic + h, RADIUS)) - float(peak(conic - h, RADIUS))) / (2 * h)
        dr = (float(peak(conic, RADIUS + h)) - float(peak(conic, RADIUS - h))) / (2 * h)
    errors = abs(float(k.grad) - dk) / abs(dk), abs(float(r.grad) - dr) / abs(dr)
    print(f"\nK = {conic:g}: peak {float(value.detach()):.6e}; d/dK autograd {float(k.grad):+.8e} central {dk:+.8e} (rel. error "
          f"{errors[0]:.1e}); d/dR autograd {float(r.grad):+.8e} central {dr:+.8e} (rel. error {errors[1]:.1e}) "
          f"({len(rays)} rays, {time.perf_counter() - clock:.2f} s)")
    assert errors[0] < 1e-3 and errors[1] < 1e-3


# ------------------------------------------------------------------ the example
def test_the_sharpen_psf_example_improves_the_strehl_ratio():
    """examples/sharpen_psf.py's main with a tiny budget (3 Adam steps, a coarse beam): the
    Strehl ratio rises at every step and the conic constant moves toward -n^2."""
    spec = importlib.util.spec_from_file_location("sharpen_psf", os.path.join(ROOT, "examples", "sharpen_psf.py"))
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    out = example.main(steps=3, spacing=0.2, verbose=False)
    strehls = [s for _, s in out["history"]]
    print(f"\nexample, 3 steps: Strehl {out['strehl_before']:.4f} -> {out['strehl_after']:.4f}, K 0 -> {out['conic']:.4f} "
          f"(closed form {out['conic_closed_form']:.4f}); {out['rays']} rays, {out['seconds']:.2f} s")
    assert out["strehl_after"] > out["strehl_before"] + 0.1
    assert all(b > a for a, b in zip(strehls, strehls[1:]))
    assert out["conic_closed_form"] < out["conic"] < 0.0
