"""Coherent tracing end to end (`trace` of a `Scene(coherent=True)`), each figure against a
truth written here in float64 numpy, independently of core.wave's and core.coherent's own
formulas (core.coherent.figures and core.wave's measurements are what is tested where they
are called):

1. Young's double slit (the built-in double-slit scene, Huygens field): the fringe spacing
   lambda L / d; the profile against Fraunhofer's cos^2(pi d x / (lambda L)) sinc^2(pi w x /
   (lambda L)) (E. Hecht, Optics, 4th ed., sec. 10.2.2); one slit: no fringes, and a quarter
   of the two slits' central intensity.
2. The Airy pattern (the built-in airy scene): the first dark ring j11 / pi lambda f / D,
   the encircled energy 1 - J0(j11)^2 - J1(j11)^2 (Born and Wolf, Principles of Optics, 7th
   ed., sec. 8.5.2), the peak P S / (lambda f)^2.
3. Two plane waves by binning: spacing lambda / (2 sin theta), the phase of the fringes, the
   visibility, the mean intensity; two wavelengths add as intensities.
4. Two point sources on one axis: circular fringes at the radii where the exact path
   difference is a whole number of wavelengths.
5. Lloyd's mirror: the mirror's phase pi darkens the fringe at the mirror; spacing
   lambda D / (2 h).
6. float32 against float64 at 1e6 wavelengths of path.
7. The gradient of the Airy peak in the focal length, with rays stopped by the aperture,
   against central differences.
8. Bad input.

Lengths in mm, wavelengths in nm.
"""
import math
import pathlib

import numpy as np
import pytest
import torch

from core import wave
from core.coherent import figures
from core.detector import Detector
from core.elements import Element, IdealLens, Stop
from core.ray import Rays
from core.scene import Scene
from core.scene_file import load_scene
from core.sources import CollimatedSource, ConeSource
from core.surfaces.aperture import Rectangular
from core.surfaces.plane import Plane
from core.tracer import trace

F64 = torch.float64
SCENES = pathlib.Path(__file__).resolve().parent.parent / "odak_blender" / "scenes"

try:
    from scipy.special import j0, j1, jn_zeros
    J11 = float(jn_zeros(1, 1)[0])
    EE_FIRST_RING = float(1.0 - j0(J11) ** 2 - j1(J11) ** 2)
except ImportError:  # the first zero of J1, and J0 there (Abramowitz and Stegun, table 9.5)
    J11 = 3.8317059702075125
    EE_FIRST_RING = 1.0 - 0.40275939570255315 ** 2


def fringe_fit(x, profile, period):
    """Least squares I = a0 + a1 cos(2 pi x / p) + b1 sin(2 pi x / p) at the known period:
    (mean a0, visibility sqrt(a1^2 + b1^2) / a0, phase phi of I = a0 (1 + V cos(2 pi x / p + phi)))."""
    u = 2.0 * math.pi * np.asarray(x) / period
    basis = np.stack([np.ones_like(u), np.cos(u), np.sin(u)], 1)
    a0, a1, b1 = np.linalg.lstsq(basis, np.asarray(profile), rcond=None)[0]
    return a0, math.hypot(a1, b1) / a0, math.atan2(-b1, a1)


def wrap(angle):
    """An angle (array) in (-pi, pi]."""
    return np.angle(np.exp(1j * np.asarray(angle)))


def local_visibility(x, profile, half_width):
    """(max - min) / (max + min) of the profile over |x| < half_width."""
    inside = profile[np.abs(x) < half_width]
    return (inside.max() - inside.min()) / (inside.max() + inside.min())


# ------------------------------------------------------------------ 1. Young's double slit
SLIT_LAM, SLIT_L, SLIT_D, SLIT_W = 632.8e-6, 1000.0, 0.5, 0.05  # the scene file's: lambda, L, d, w (mm)
# 320 x 320 rays over the source's 2 mm: 8 rays (Huygens samples) across each 0.05 mm slit,
# the slit edges halfway between rays, so the sampled slit is 0.05 mm wide to the ray.
SLIT_GRID = 320


def young(openings=None):
    """The double-slit scene, fewer rays and pixels (512 x 8 over the same 20 x 2 mm), with
    the stop's `openings` replaced where given: (scene, result, x of the columns, the
    profile along x: the mean of the central rows)."""
    scene = load_scene(SCENES / "double-slit.toml")
    scene.sources[0].set_count(SLIT_GRID * SLIT_GRID)
    d = scene.detector
    scene.detector = Detector(d.center, d.normal, [20.0, 2.0], (512, 8), up=d.up)
    if openings is not None:
        scene.elements = [Stop("slits", [0.0, 0.0, 0.0], [0.0, 0.0, 1.0], openings=openings)]
    result = trace(scene)
    image = result.image.numpy()
    h = image.shape[0]
    x = scene.detector.to(F64).pixel_centers()[0, :, 0].numpy()
    return scene, result, x, image[h // 4: h - h // 4].mean(0)


@pytest.fixture(scope="module")
def two_slits():
    return young()


@pytest.fixture(scope="module")
def one_slit():
    return young([{"center": [-0.25, 0.0], "size": [0.05, 1.5]}])


def test_young_fringe_spacing_is_lambda_L_over_d(two_slits):
    scene, result, _, _ = two_slits
    assert result.stats["field"] == "huygens"  # a scene with elements: the Huygens field
    expected = SLIT_LAM * SLIT_L / SLIT_D  # 1.2656 mm
    measured = figures(scene, result)["fringe_spacing"]
    error = abs(measured / expected - 1.0)
    assert error < 5e-3, f"fringe spacing {measured:.6f} mm vs lambda L / d = {expected:.6f} mm: {error:.2e} (tolerance 0.5 %)"


def test_young_profile_is_cos2_under_the_sinc2_envelope_of_one_slit(two_slits):
    """Fraunhofer in x: each slit's Fresnel number w^2 / (4 lambda L) is 1e-3; the quadratic
    phase of the pair's separation only centres each slit's envelope on its own slit
    (+-0.25 mm beside 12.7 mm: 0.08 % of the peak, checked below against the direct
    integral); the slits' length (Fresnel in y) is a factor of y alone (separable), gone
    from a profile along x."""
    _, _, x, profile = two_slits
    u = x / (SLIT_LAM * SLIT_L)
    truth = np.cos(math.pi * SLIT_D * u) ** 2 * np.sinc(SLIT_W * u) ** 2  # np.sinc(t) = sin(pi t) / (pi t)
    # The closed form checked against the direct Fresnel-Kirchhoff integral along x (the exact
    # distance r, the 1 / sqrt(r) of a line source and the obliquity L / r), 1000 points a slit:
    eta = ((np.arange(1000) + 0.5) / 1000 - 0.5) * SLIT_W
    xi = np.concatenate([-SLIT_D / 2 + eta, SLIT_D / 2 + eta])
    r = np.sqrt(SLIT_L ** 2 + (x[:, None] - xi[None, :]) ** 2)
    direct = np.abs((np.exp(2j * math.pi / SLIT_LAM * (r - SLIT_L)) * SLIT_L / r ** 1.5).sum(1)) ** 2
    gap = np.abs(direct / direct.max() - truth / truth.max()).max()
    assert gap < 2e-3, f"Fraunhofer's cos^2 sinc^2 against the direct integral: {gap:.2e} of the peak (tolerance 2e-3)"
    correlation = np.corrcoef(profile, truth)[0, 1]
    assert correlation > 0.999, f"normalized correlation of the profile with cos^2 sinc^2: {correlation:.6f} (tolerance > 0.999)"
    scale = (profile @ truth) / (truth @ truth)
    period = SLIT_LAM * SLIT_L / SLIT_D
    orders = range(-7, 8)  # every bright fringe on the detector (|x| <= 8.9 mm; the envelope falls to 0.21)
    ratios = []
    for m in orders:
        near = np.abs(x - m * period) < period / 2
        ratios.append(profile[near].max() / (scale * truth[near].max()))
    worst = max(abs(r - 1.0) for r in ratios)
    # The Huygens sum of 8 samples per slit width is the envelope's midpoint rule: its array
    # factor exceeds sinc by (u / 2)^2 / 6 per amplitude, 2.5 % in intensity at 8.9 mm.
    assert worst < 0.03, (f"bright-fringe heights against the envelope: {[round(r - 1, 4) for r in ratios]} "
                          f"(worst {worst:.4f}, tolerance 3 %)")


def test_one_slit_gives_no_fringes_and_a_quarter_of_the_central_intensity(two_slits, one_slit):
    _, _, x, both = two_slits
    _, _, _, single = one_slit
    period = SLIT_LAM * SLIT_L / SLIT_D
    v_two, v_one = local_visibility(x, both, period), local_visibility(x, single, period)
    assert v_two > 0.9, f"visibility of two slits over the central fringes: {v_two:.4f} (tolerance > 0.9)"
    assert v_one < 0.1, f"visibility of one slit over the same region: {v_one:.4f} (tolerance < 0.1)"
    # two equal coherent amplitudes at the centre: (2 a)^2 = 4 a^2
    centre = np.abs(x) < 0.05
    ratio = both[centre].max() / single[centre].max()
    assert abs(ratio / 4.0 - 1.0) < 0.01, f"central intensity, two slits over one: {ratio:.4f} vs 4 (tolerance 1 %)"


# ------------------------------------------------------------------ 2. the Airy pattern
AIRY_LAM, AIRY_F, AIRY_D = 550e-6, 100.0, 2.0  # the scene file's (mm)
AIRY_PIXELS = 55  # odd: a pixel centre on the axis; the scene's pitch 0.16 / 96 mm (20 pixels to the ring)
AIRY_PITCH = 0.16 / 96


@pytest.fixture(scope="module")
def airy():
    scene = load_scene(SCENES / "airy.toml")
    scene.sources[0].set_count(100 * 100)  # a 0.02 mm grid: 7860 Huygens samples in the 2 mm pupil
    d = scene.detector
    side = AIRY_PIXELS * AIRY_PITCH
    scene.detector = Detector(d.center, d.normal, [side, side], (AIRY_PIXELS, AIRY_PIXELS), up=d.up)
    return scene, trace(scene)


def test_airy_first_dark_ring_and_encircled_energy(airy):
    scene, result = airy
    out = figures(scene, result)
    expected = J11 / math.pi * AIRY_LAM * AIRY_F / AIRY_D  # 1.2197 lambda f / D = 0.033541 mm
    error = abs(out["first_dark_ring"] / expected - 1.0)
    assert error < 0.01, f"first dark ring {out['first_dark_ring']:.6f} mm vs 1.2197 lambda f / D = {expected:.6f}: {error:.2e} (tolerance 1 %)"
    ee = out["encircled_energy_first_ring"]
    assert abs(ee - EE_FIRST_RING) < 0.005, (f"encircled energy in the first dark ring {ee:.5f} vs "
                                             f"1 - J0^2 - J1^2 = {EE_FIRST_RING:.5f} (tolerance 0.005 absolute)")


def test_airy_peak_is_the_pupil_power_times_its_area_over_lambda_f_squared(airy):
    """Fraunhofer in the focal plane: U(0) = (1 / (i lambda f)) integral of U_in over the
    pupil = U_in S / (i lambda f), so I(0) = I_in S^2 / (lambda f)^2 = P S / (lambda f)^2
    with P = I_in S the power through the pupil of area S. A pixel holds |U|^2 at its centre
    times its area (the trace's convention), the centre pixel on the axis."""
    scene, result = airy
    area = math.pi * AIRY_D ** 2 / 4.0
    source = scene.sources[0]
    power = source.power * area / float(source.size[0] * source.size[1])  # the uniform beam's share in the pupil
    expected = power * area / (AIRY_LAM * AIRY_F) ** 2 * AIRY_PITCH ** 2
    image = result.image
    peak = float(image[AIRY_PIXELS // 2, AIRY_PIXELS // 2])
    assert float(image.max()) == peak
    error = abs(peak / expected - 1.0)
    assert error < 0.01, f"peak pixel {peak:.6e} vs P S / (lambda f)^2 x pixel area = {expected:.6e}: {error:.2e} (tolerance 1 %)"


# ------------------------------------------------------------------ 3. two plane waves, binning
BEAM_NM = 632.8
BEAM_THETA = math.radians(0.5)


def beams(signs_phases, wavelengths=(BEAM_NM,), distance=10.0, width=0.5, dtype=None, device="cpu", rays_per_pixel=4):
    """Plane waves tilted by sign x BEAM_THETA about y onto a detector at z = 0 (normal -z;
    `width` x 0.01 mm, 1 um pixels), each from a rectangle `distance` away along its
    direction, its centre's ray aimed at the detector's centre: `signs_phases` [(sign,
    phase)], each at every wavelength. Rays `rays_per_pixel` per pixel side. (scene, result)."""
    pitch = 1e-3
    res = (round(width / pitch), 10)
    size = (width + 0.02, 0.015)
    grid = [round(s / (pitch / rays_per_pixel)) for s in size]
    sources = []
    for nm in wavelengths:
        for sign, phase in signs_phases:
            direction = [sign * math.sin(BEAM_THETA), 0.0, math.cos(BEAM_THETA)]
            centre = [-sign * distance * math.sin(BEAM_THETA), 0.0, -distance * math.cos(BEAM_THETA)]
            sources.append(CollimatedSource(centre, direction, size=size, rays=grid[0] * grid[1], wavelength=nm,
                                            up=[0.0, 1.0, 0.0], phase=phase))
    assert sources[0].grid() == tuple(grid)
    detector = Detector([0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [width, res[1] * pitch], res, up=[0.0, 1.0, 0.0])
    scene = Scene(sources, [], detector, coherent=True)
    return scene, trace(scene, dtype=dtype, device=device)


def beam_profile(scene, image):
    """(x, profile): the mean over the inner rows, the columns 10 pixels in from the edges
    (the outermost pixels also take the power that lands beyond their centres)."""
    x = scene.detector.to(F64).pixel_centers()[0, :, 0].cpu().numpy()
    return x[10:-10], image.detach().double().cpu().numpy()[2:-2, 10:-10].mean(0)


@pytest.fixture(scope="module")
def two_beams():
    return beams([(1, 0.0), (-1, 0.0)])


def test_two_beams_fringe_spacing_visibility_and_mean(two_beams):
    scene, result = two_beams
    assert result.stats["field"] == "binning"  # no element: binning
    x, profile = beam_profile(scene, result.image)
    lam = BEAM_NM * 1e-6
    period = lam / (2.0 * math.sin(BEAM_THETA))  # 0.036256 mm
    spacing = wave.fringe_spacing(torch.from_numpy(profile), 1e-3)
    assert abs(spacing / period - 1) < 5e-3, f"spacing {spacing:.7f} mm vs lambda / (2 sin theta) = {period:.7f} (tolerance 0.5 %)"
    mean, visibility, phase = fringe_fit(x, profile, period)
    assert visibility > 0.99, f"visibility {visibility:.5f} (tolerance > 0.99)"
    # equal paths at x = 0 (the beams' centre rays meet there): a bright fringe
    assert abs(phase) < 1e-3, f"phase of the fringes at x = 0: {phase:.2e} rad (tolerance 1e-3)"
    # each beam: power 1 over its cross-section, on the detector at cos theta of its intensity
    source = scene.sources[0]
    per_pixel = 2 * source.power * math.cos(BEAM_THETA) * 1e-6 / float(source.size[0] * source.size[1])
    assert abs(mean / per_pixel - 1) < 0.01, f"mean power per pixel {mean:.6e} vs the two beams' {per_pixel:.6e} (tolerance 1 %)"


def test_a_phase_of_pi_moves_the_fringes_by_half_a_period(two_beams):
    scene, result = two_beams
    _, shifted = beams([(1, 0.0), (-1, math.pi)])
    period = BEAM_NM * 1e-6 / (2.0 * math.sin(BEAM_THETA))
    x, a = beam_profile(scene, result.image)
    _, b = beam_profile(scene, shifted.image)
    _, _, phase_a = fringe_fit(x, a, period)
    _, visibility, phase_b = fringe_fit(x, b, period)
    moved = abs(float(wrap(phase_b - phase_a)))
    assert abs(moved - math.pi) < 1e-3, f"fringes moved by {moved:.6f} rad of the period's 2 pi (pi expected, tolerance 1e-3)"
    assert visibility > 0.99


def test_two_wavelengths_add_as_intensities():
    scene, both = beams([(1, 0.0), (-1, 0.0)], wavelengths=(500.0, 600.0), width=0.2)
    _, blue = beams([(1, 0.0), (-1, 0.0)], wavelengths=(500.0,), width=0.2)
    _, red = beams([(1, 0.0), (-1, 0.0)], wavelengths=(600.0,), width=0.2)
    assert sorted(both.fields) == sorted(both.spectral) == [500.0, 600.0] and both.field is None
    top = float(both.image.max())
    assert float((both.image - blue.image - red.image).abs().max()) < 1e-12 * top
    for nm, alone in ((500.0, blue), (600.0, red)):
        assert float((both.fields[nm] - alone.field).abs().max()) < 1e-12 * float(alone.field.abs().max())
    # and not as fields: |U_500 + U_600|^2 differs from the image by the cross terms
    assert float(((both.fields[500.0] + both.fields[600.0]).abs() ** 2 - both.image).abs().max()) > 0.1 * top


# ------------------------------------------------------------------ 4. two point sources on one axis
def test_two_point_sources_on_the_axis_make_rings_where_the_path_difference_is_whole_wavelengths():
    """Sources at z = -L - delta and -L, a screen at z = 0: the paths to a point at radius r
    differ by sqrt((L + delta)^2 + r^2) - sqrt(L^2 + r^2) (delta (1 - cos theta) short of
    delta, paraxially); with delta = N lambda the centre is bright and ring m is bright
    where the difference is (N - m) lambda, solved here by bisection in float64."""
    nm = 632.8
    lam, L, N = nm * 1e-6, 100.0, 1580
    delta = N * lam
    sources = [ConeSource([0.0, 0.0, z], [0.0, 0.0, 1.0], half_angle=8.2, rays=150_000, wavelength=nm)
               for z in (-L - delta, -L)]
    side, pixels = 20.0, 100
    detector = Detector([0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [side, side], (pixels, pixels), up=[0.0, 1.0, 0.0])
    scene = Scene(sources, [], detector, coherent=True)
    result = trace(scene)
    assert result.stats["field"] == "binning"
    radius, profile = (v.numpy() for v in wave.radial_profile(result.image, side / pixels, center=(0.0, 0.0)))
    top = np.nonzero((profile[1:-1] > profile[:-2]) & (profile[1:-1] >= profile[2:]))[0] + 1
    measured = []
    for j in top:  # the vertex of the parabola through each maximum and its neighbours
        c2, c1, _ = np.polyfit(radius[j - 1:j + 2], profile[j - 1:j + 2], 2)
        measured.append(-c1 / (2.0 * c2))
    measured = np.array([r for r in measured if 1.0 < r < side / 2])  # rings wholly on the screen, past the central spot

    def difference(r):
        return np.sqrt((L + delta) ** 2 + r ** 2) - np.sqrt(L ** 2 + r ** 2)

    truth = []
    for m in range(1, 100):
        lo, hi = 0.0, side
        if difference(hi) > (N - m) * lam:
            break
        for _ in range(80):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if difference(mid) > (N - m) * lam else (lo, mid)
        if lo >= side / 2:
            break
        truth.append(0.5 * (lo + hi))
    truth = np.array(truth)
    assert len(truth) == 7 and len(measured) == len(truth), f"bright rings: measured {measured}, expected {truth}"
    errors = measured / truth - 1.0
    assert np.abs(errors).max() < 0.01, (f"ring radii {np.round(measured, 4)} mm vs exact {np.round(truth, 4)}: "
                                         f"errors {np.round(errors, 5)} (tolerance 1 %)")


# ------------------------------------------------------------------ 5. Lloyd's mirror
def test_lloyds_mirror_has_a_dark_fringe_at_the_mirror_and_spacing_lambda_D_over_2h():
    """A cone source at height h above a mirror in the plane y = 0 (z from 50 to D), a screen
    at z = D from y = 0 up: the direct wave and the mirror's (from the image source at -h)
    interfere over y < h (D / 50 - 1) = h, with fringes lambda D / (2 h) apart; the
    reflection's phase pi makes y = 0 dark. Binning: the mirror reaches the screen's plane,
    so no Huygens plane fits between them (`huygens_plane` refuses, naming
    detector.huygens_distance), and the rays land on the screen directly."""
    nm, h, D, z0 = 632.8, 0.5, 100.0, 50.0
    lam = nm * 1e-6
    # the cone just covers both beams: y angles 0 (direct, to y = 0) to -h / z0 (reflected at z0)
    source = ConeSource([0.0, h, 0.0], [0.0, -h / (2 * z0), 1.0], half_angle=0.3, rays=200_000, wavelength=nm)
    mirror = Element("mirror", Plane([0.0, 0.0, (z0 + D) / 2], [0.0, 1.0, 0.0], aperture=Rectangular(4.0, D - z0),
                                     up=[0.0, 0.0, 1.0]), "reflect")
    rows = 100
    detector = Detector([0.0, h / 2, D], [0.0, 0.0, -1.0], [0.04, h], (4, rows), up=[0.0, 1.0, 0.0], field="binning")
    scene = Scene([source], [mirror], detector, coherent=True)
    result = trace(scene)
    y = scene.detector.to(F64).pixel_centers()[:, 0, 1].numpy()
    profile = result.image.numpy().mean(1)
    period = lam * D / (2.0 * h)  # 0.06328 mm
    spacing = wave.fringe_spacing(torch.from_numpy(profile), h / rows)
    assert abs(spacing / period - 1) < 0.01, f"spacing {spacing:.6f} mm vs lambda D / (2 h) = {period:.6f} (tolerance 1 %)"
    mean, visibility, phase = fringe_fit(y, profile, period)
    assert visibility > 0.95, f"visibility {visibility:.4f} (tolerance > 0.95)"
    # I = a0 (1 + V cos(2 pi y / p + phi)): dark at y = 0 means phi = pi
    assert abs(abs(phase) - math.pi) < 0.05, f"fringe phase at the mirror {phase:.4f} rad vs pi (dark; tolerance 0.05 rad)"
    edge = profile[np.argmin(y)] / profile.max()  # the row next to the mirror, its centre 0.0025 mm above it
    assert edge < 0.05, f"intensity at the mirror's edge: {edge:.4f} of the brightest fringe (sin^2 gives 0.015; tolerance 0.05)"
    with pytest.raises(ValueError, match="detector.huygens_distance"):
        trace(Scene([source], [mirror], Detector([0.0, h / 2, D], [0.0, 0.0, -1.0], [0.04, h], (4, rows),
                                                 up=[0.0, 1.0, 0.0]), coherent=True))


# ------------------------------------------------------------------ 6. float32 and float64
def beam_phase_error(distance, dtype):
    """The phase error (rad) of one tilted plane wave's field, traced `distance` mm from its
    source, against k d.(c - o) in float64 (c a pixel's centre, o the source's centre, d the
    direction), on the inner pixels."""
    lam = BEAM_NM * 1e-6
    scene, result = beams([(1, 0.0)], distance=distance, width=0.2, dtype=dtype)
    centres = scene.detector.to(F64).pixel_centers().numpy()[1:-1, 2:-2].reshape(-1, 3)
    direction = np.array([math.sin(BEAM_THETA), 0.0, math.cos(BEAM_THETA)])
    origin = -distance * direction
    expected = 2.0 * math.pi / lam * ((centres - origin) @ direction)
    field = result.field.to(torch.complex128).numpy()[1:-1, 2:-2].reshape(-1)
    assert result.field.dtype == (torch.complex64 if dtype == torch.float32 else torch.complex128)
    return wrap(np.angle(field) - expected)


def test_float32_loses_the_phase_at_a_million_wavelengths_and_float64_keeps_it():
    """At 632.8 mm = 1e6 wavelengths the phase k OPL is 6.3e6 rad: float32's spacing there is
    0.5 rad (and OPL's own, 6e-5 mm, is 0.6 rad), float64's 1e-9 rad. The float32 error is
    the RMS over 1568 pixels of per-ray roundings, so its size is set by those spacings, not
    by luck; at 10 mm (1.6e4 wavelengths) float32 is still good to a few mrad."""
    near32 = beam_phase_error(10.0, torch.float32)
    far32 = beam_phase_error(632.8, torch.float32)
    far64 = beam_phase_error(632.8, F64)
    rms = lambda e: float(np.sqrt(np.mean(e ** 2)))
    assert rms(near32) < 0.01, f"float32 at 10 mm: RMS phase error {rms(near32):.2e} rad (tolerance < 0.01)"
    assert rms(far32) > 0.1, f"float32 at 1e6 wavelengths: RMS phase error {rms(far32):.3f} rad (expected > 0.1)"
    worst = float(np.abs(far64).max())
    assert worst < 1e-6, f"float64 at 1e6 wavelengths: worst phase error {worst:.2e} rad (tolerance 1e-6)"


def test_float32_fringes_of_two_beams_degrade_at_a_million_wavelengths():
    period = BEAM_NM * 1e-6 / (2.0 * math.sin(BEAM_THETA))
    out = {}
    for dtype in (torch.float32, F64):
        scene, result = beams([(1, 0.0), (-1, 0.0)], distance=632.8, width=0.2, dtype=dtype)
        x, profile = beam_profile(scene, result.image)
        out[dtype] = fringe_fit(x, profile, period)
    assert out[F64][1] > 0.999 and abs(out[F64][2]) < 1e-6, f"float64: visibility, phase {out[F64][1:]}"
    assert out[torch.float32][1] < 0.98, f"float32: visibility {out[torch.float32][1]:.4f} (expected < 0.98)"


# ------------------------------------------------------------------ 7. gradients
def airy_peak(focal_length, pixels=5, device="cpu"):
    """The centre pixel of an Airy scene (a 2 mm square beam, a 2 mm stop that absorbs its
    corners, a lens of `focal_length`, the detector at 100 mm) and the result."""
    source = CollimatedSource([0.0, 0.0, -5.0], [0.0, 0.0, 1.0], size=(2.0, 2.0), rays=100 * 100, wavelength=550.0)
    stop = Stop("aperture", [0.0, 0.0, -1.0], [0.0, 0.0, 1.0], diameter=2.0)
    lens = IdealLens("lens", [0.0, 0.0, 0.0], [0.0, 0.0, 1.0], focal_length, diameter=4.0)
    detector = Detector([0.0, 0.0, 100.0], [0.0, 0.0, -1.0], [pixels * AIRY_PITCH] * 2, (pixels, pixels), up=[0.0, 1.0, 0.0])
    result = trace(Scene([source], [stop, lens], detector, coherent=True), device=device)
    return result.image[pixels // 2, pixels // 2], result


def test_the_airy_peak_is_differentiable_in_the_focal_length_with_rays_stopped():
    f0, step = 101.0, 1e-3  # 1 mm out of focus, where the peak changes with f
    f = torch.tensor(f0, dtype=F64, requires_grad=True)
    peak, result = airy_peak(f)
    assert result.stats["absorbed_rays"] > 2000 and result.stats["detected_rays"] > 7000  # the stop takes the corners
    (grad,) = torch.autograd.grad(peak, f)
    with torch.no_grad():
        plus = airy_peak(torch.tensor(f0 + step, dtype=F64))[0]
        minus = airy_peak(torch.tensor(f0 - step, dtype=F64))[0]
    fd = float((plus - minus) / (2 * step))
    error = abs(float(grad) / fd - 1.0)
    assert torch.isfinite(grad) and fd < 0
    # float64: rounding ~1e-8 and the step's h^2 term ~3e-8 (measured 3.5e-8)
    assert error < 1e-6, f"d peak / d f: autograd {float(grad):.10e}, central difference {fd:.10e}: {error:.2e} (tolerance 1e-6)"


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_on_cuda_the_binned_and_huygens_fields_are_the_cpus():
    _, cpu = beams([(1, 0.0), (-1, 0.0)], width=0.2)
    _, gpu = beams([(1, 0.0), (-1, 0.0)], width=0.2, device="cuda")
    assert gpu.field.device.type == "cuda" and gpu.field.dtype == torch.complex128
    assert float((gpu.field.cpu() - cpu.field).abs().max()) < 1e-9 * float(cpu.field.abs().max())
    peak_cpu, _ = airy_peak(101.0)
    peak_gpu, result = airy_peak(101.0, device="cuda")
    assert result.image.device.type == "cuda"
    assert abs(float(peak_gpu) / float(peak_cpu) - 1) < 1e-9


# ------------------------------------------------------------------ 8. bad input
def rays_without(*missing):
    """Three float64 rays along +z with wavelength, opl, area and spread, less `missing`."""
    origin = torch.tensor([[0.0, 0.0, -1.0], [0.1, 0.0, -1.0], [0.0, 0.1, -1.0]], dtype=F64)
    fields = dict(wavelength=torch.full((3,), 550.0, dtype=F64), opl=torch.zeros(3, dtype=F64),
                  area=torch.full((3,), 1e-2, dtype=F64), spread=torch.zeros(3, dtype=F64))
    for name in missing:
        fields.pop(name)
    return Rays(origin, torch.tensor([[0.0, 0.0, 1.0]] * 3, dtype=F64), **fields)


def coherent_screen(**detector):
    return Scene([CollimatedSource([0.0, 0.0, -1.0], [0.0, 0.0, 1.0], rays=100)], [],
                 Detector([0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [1.0, 1.0], (4, 4), **detector), coherent=True)


@pytest.mark.parametrize("missing, named", [
    (("area", "spread"), "area, spread"),
    (("spread",), "spread"),
    (("opl",), "opl"),
])
def test_rays_without_their_tubes_or_paths_are_refused_naming_them(missing, named):
    with pytest.raises(ValueError, match=f"coherent trace needs each ray's {named} "):
        trace(coherent_screen(), rays=rays_without(*missing))
    assert trace(coherent_screen(), rays=rays_without()).fields is not None  # all given: traced


def test_rays_without_a_few_wavelengths_are_refused():
    with pytest.raises(ValueError, match="at most 64 distinct wavelengths .* got none"):
        trace(coherent_screen(), rays=rays_without("wavelength"))
    rays = rays_without()
    rays.wavelength = torch.tensor([500.0, 501.0, 502.0], dtype=F64)
    with pytest.raises(ValueError, match="got one per ray"):
        trace(coherent_screen(), rays=rays)


def test_a_huygens_field_with_no_element_needs_its_distance():
    with pytest.raises(ValueError, match=r"^detector\.huygens_distance: .*give its distance"):
        trace(coherent_screen(field="huygens"))
    with pytest.raises(ValueError, match=r"^field: expected one of 'binning', 'huygens'"):
        coherent_screen(field="fresnel")
