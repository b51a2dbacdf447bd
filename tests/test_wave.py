"""Wave-optics kernels (core.wave) against closed forms written here in float64 numpy/scipy:

- the paraxial Gaussian beam (A. E. Siegman, Lasers, University Science Books 1986, ch. 17),
  for the angular spectrum;
- the exact axial field of a circular aperture under the first Rayleigh-Sommerfeld integral,
  U(z) = exp(ikz) - z / sqrt(z^2 + a^2) exp(ik sqrt(z^2 + a^2)) for a unit plane wave
  (A. Dubra and J. A. Ferrari, Am. J. Phys. 67, 87 (1999); J. C. Heurtley, JOSA 63, 1003 (1973)),
  derived again in `test_huygens_circular_aperture_on_axis`;
- the Airy pattern [2 J1(v) / v]^2, its first zero v = 3.8317 (r = 1.22 lambda f / D) and
  Rayleigh's encircled energy 1 - J0(v)^2 - J1(v)^2 (M. Born and E. Wolf, Principles of
  Optics, 7th ed., sec. 8.5.2);
- Young's fringes of spacing lambda L / d (E. Hecht, Optics, 4th ed., sec. 9.3);
- Parseval's theorem, finite differences (gradcheck), and the geometry of a disc.
"""
import contextlib
import math
import os
import subprocess
import sys
import warnings

import numpy as np
import pytest
import torch

from core import wave
from core.wave import AliasingWarning

F64, C128 = torch.float64, torch.complex128
LAM_NM = 500.0
LAM = LAM_NM * 1e-6  # mm
K = 2 * math.pi / LAM

try:
    from scipy.special import j0, j1
except ImportError:  # the series J_n(x) = sum_m (-1)^m / (m! (m + n)!) (x / 2)^(2m + n)
    def _bessel(n, x):
        x = np.asarray(x, dtype=float)
        total, term = np.zeros_like(x), (x / 2) ** n / math.factorial(n)
        for m in range(80):
            total = total + term
            term = -term * (x / 2) ** 2 / ((m + 1) * (m + 1 + n))
        return total

    def j0(x):
        return _bessel(0, x)

    def j1(x):
        return _bessel(1, x)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
AIRY_ZERO = 3.8317059702075125  # the first zero of J1 (Abramowitz and Stegun, table 9.5)


def grid(n, pitch, device="cpu"):
    """Pixel-centre coordinates (Y, X) of an n x n grid about its centre, as core.wave has them."""
    c = (torch.arange(n, dtype=F64, device=device) - (n - 1) / 2) * pitch
    return torch.meshgrid(c, c, indexing="ij")


def plane_points(x, y, z):
    x, y = x.reshape(-1), y.reshape(-1)
    return torch.stack([x, y, torch.full_like(x, z)], dim=-1)


def disc_quadrature(radius, radial, azimuthal):
    """Gauss-Legendre nodes in the radius times uniform azimuths: points [n, 3] on z = 0 and
    their area elements [n] (exact for polynomials in rho, trigonometric ones in phi)."""
    x, w = np.polynomial.legendre.leggauss(radial)
    rho, w_rho = (x + 1) / 2 * radius, w * radius / 2
    phi = (np.arange(azimuthal) + 0.5) * 2 * np.pi / azimuthal
    r, p = np.meshgrid(rho, phi, indexing="ij")
    area = (w_rho * rho)[:, None] * (2 * np.pi / azimuthal) * np.ones_like(p)
    pts = np.stack([r * np.cos(p), r * np.sin(p), np.zeros_like(r)], axis=-1).reshape(-1, 3)
    return torch.tensor(pts), torch.tensor(area.reshape(-1))


@contextlib.contextmanager
def no_aliasing_warning():
    with warnings.catch_warnings():
        warnings.simplefilter("error", AliasingWarning)
        yield


# ------------------------------------------------------------------ angular spectrum

def test_gaussian_beam(device):
    """A waist w0 = 0.1 mm = 200 lambda propagated one Rayleigh range (62.8 mm): the paraxial
    beam (w0 / w) exp(-r^2 / w^2) exp(i (k z + k r^2 / (2 R) - atan(z / zR))). What the
    paraxial beam leaves out is a phase of the order of k z theta^4 / 8 at the ray angle
    theta = r / R (3e-6 rad at the 1 % amplitude contour); measured, the difference there is
    7.6e-6 rad and scales as (lambda / w0)^2 (4 times as much for w0 = 50 um), as the
    paraxial error does. Tolerances: 2e-6 of the peak in amplitude, 2e-5 rad in phase
    where the amplitude is above 1 % of the peak."""
    n, pitch, w0 = 512, 0.004, 0.1
    z_r = math.pi * w0 ** 2 / LAM
    y, x = grid(n, pitch, device)
    r2 = x ** 2 + y ** 2
    with no_aliasing_warning():
        u = wave.angular_spectrum(torch.exp(-r2 / w0 ** 2), pitch, z_r, LAM_NM)
    assert u.dtype == C128 and u.device.type == torch.device(device).type and u.shape == (n, n)
    w, curvature, gouy = w0 * math.sqrt(2), 2 * z_r, math.pi / 4
    amplitude = (w0 / w) * torch.exp(-r2 / w ** 2)
    phase = K * z_r + K * r2 / (2 * curvature) - gouy
    assert (u.abs() - amplitude).abs().max().item() < 2e-6
    bright = amplitude > 1e-2 * amplitude.max()
    error = torch.angle(u * torch.exp(-1j * phase))[bright]
    assert error.abs().max().item() < 2e-5
    # float32: the transfer function's phase (k z = 7.9e5 rad) is formed in float64 first
    single = wave.angular_spectrum(torch.exp(-r2 / w0 ** 2).float(), pitch, z_r, LAM_NM)
    assert single.dtype == torch.complex64
    assert (single.to(C128) - u).abs().max().item() < 1e-5


def test_parseval_and_inverse():
    """pad=False, band_limit=False: the transfer function is unit-modulus on the propagating
    band, so a field with no evanescent content (pitch 2 um > lambda / 2) keeps sum |U|^2 to
    1e-10, and -z undoes +z; a batch is propagated field by field."""
    gen = torch.Generator().manual_seed(3)
    field = torch.randn(2, 48, 64, dtype=C128, generator=gen)
    for distance in (5.0, -0.7):
        out = wave.angular_spectrum(field, 0.002, distance, LAM_NM, pad=False, band_limit=False, check=False)
        energy_in, energy_out = field.abs().square().sum((-2, -1)), out.abs().square().sum((-2, -1))
        assert ((energy_out - energy_in).abs() / energy_in).max().item() < 1e-10
        back = wave.angular_spectrum(out, 0.002, -distance, LAM_NM, pad=False, band_limit=False, check=False)
        assert (back - field).abs().max().item() < 1e-10 * field.abs().max().item()
        single = wave.angular_spectrum(field[1], 0.002, distance, LAM_NM, pad=False, band_limit=False, check=False)
        assert torch.allclose(single, out[1], rtol=0, atol=1e-12)
    assert torch.equal(wave.angular_spectrum(field, 0.002, 0.0, LAM_NM), field)


def test_units():
    """The same propagation in um and in mm gives the same field."""
    y, x = grid(64, 0.004)
    field = torch.exp(-(x ** 2 + y ** 2) / 0.02 ** 2)
    a = wave.angular_spectrum(field, 0.004, 2.0, LAM_NM)
    b = wave.angular_spectrum(field, 4.0, 2000.0, LAM_NM, unit="um")
    assert (a - b).abs().max().item() < 1e-10


def test_sampling_check_figures():
    """The figures against Matsushima and Shimobaba's band limit, written out here:
    u_limit = 1 / (lambda sqrt((2 z / (N dx))^2 + 1)), and z_max = N dx^2 / lambda
    sqrt(1 - (lambda / (2 dx))^2), at which u_limit is the Nyquist frequency 1 / (2 dx)."""
    shape, pitch, z = (40, 50), (0.003, 0.002), 3.0
    s = wave.sampling_check(shape, pitch, z, LAM_NM)
    assert s["grid"] == (80, 100) and s["pitch_limit"] == pytest.approx(LAM / 2)
    for axis, (n, d) in enumerate(((80, 0.003), (100, 0.002))):
        limit = 1 / (LAM * math.sqrt((2 * z / (n * d)) ** 2 + 1))
        assert s["band_limit"][axis] == pytest.approx(limit, rel=1e-12)
        z_max = n * d ** 2 / LAM * math.sqrt(1 - (LAM / (2 * d)) ** 2)
        assert s["z_max"][axis] == pytest.approx(z_max, rel=1e-12)
        at_max = wave.sampling_check(shape, pitch, z_max, LAM_NM)["band_limit"][axis]
        assert at_max == pytest.approx(1 / (2 * d), rel=1e-9)
        assert s["axis_fraction"][axis] == pytest.approx(min(1, limit * 2 * d), rel=1e-12)
    fy = np.fft.fftfreq(80, 0.003)[:, None]
    fx = np.fft.fftfreq(100, 0.002)[None, :]
    kept = (abs(fy) < s["band_limit"][0]) & (abs(fx) < s["band_limit"][1]) & (fx ** 2 + fy ** 2 < LAM ** -2)
    assert s["band_fraction"] == pytest.approx(kept.mean(), rel=1e-12)
    assert s["aliased"] and not s["hopeless"]
    assert not wave.sampling_check(shape, pitch, 0.5, LAM_NM)["aliased"]
    assert wave.sampling_check(shape, 0.0002, 1.0, LAM_NM)["z_max"] == (0.0, 0.0)  # pitch < lambda / 2


def test_aliasing_warns_and_refuses():
    """A 10 um beam (its spectrum reaching 1 / (pi w0) ~ 32 cycles/mm and beyond) on a
    64 x 64 grid of 4 um at 200 mm: the band limit (about 10 cycles/mm) cuts into its
    spectrum, a warning names the figures; without the band limit the transfer function
    aliases there, a warning too; at 1 m with 1 um pitch nothing but zero frequency survives:
    ValueError. The same beam at 1 mm passes silently."""
    y, x = grid(64, 0.004)
    beam = torch.exp(-(x ** 2 + y ** 2) / 0.01 ** 2)
    with pytest.warns(AliasingWarning, match=r"removes .* distance 200 mm with pitch \(0.004, 0.004\) mm.*band limit"):
        wave.angular_spectrum(beam, 0.004, 200.0, LAM_NM)
    with pytest.warns(AliasingWarning, match=r"aliases.*distance 200 mm.*z_max"):
        wave.angular_spectrum(beam, 0.004, 200.0, LAM_NM, band_limit=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error", AliasingWarning)
        wave.angular_spectrum(beam, 0.004, 200.0, LAM_NM, check=False)
        wave.angular_spectrum(beam, 0.004, 1.0, LAM_NM)
    assert wave.sampling_check((64, 64), 0.001, 1000.0, LAM_NM)["hopeless"]
    with pytest.raises(ValueError, match=r"^distance: .*keeps no frequency but zero at distance 1000 mm"):
        wave.angular_spectrum(beam, 0.001, 1000.0, LAM_NM)
    with pytest.raises(ValueError, match=r"^distance:"):
        wave.angular_spectrum(beam, 0.001, 1000.0, LAM_NM, check=False)


# ------------------------------------------------------------------ Rayleigh-Sommerfeld

def test_huygens_circular_aperture_on_axis():
    """On the axis of a disc of radius a lit by a unit plane wave, r^2 = z^2 + rho^2 and
    cos theta = z / r turn the RS-I integral into z (1 / r^2 - i k / r) exp(i k r) dr
    = -z d[exp(i k r) / r], so U(z) = exp(ikz) - (z / R) exp(ikR), R = sqrt(z^2 + a^2).
    a = 10 lambda, so the exact kernel's 1 / r term matters (1 / (k z) up to 1.6 %);
    Fresnel numbers a^2 / (lambda z) of 1, 2, 5 and 25; Gauss-Legendre in the radius makes
    the quadrature exact to rounding, so 1e-9."""
    a = 10 * LAM
    points, area = disc_quadrature(a, 200, 6)
    for fresnel in (1, 2, 5, 25):
        z = a * a / (LAM * fresnel)
        u = wave.huygens(points, area.to(C128), torch.tensor([[0.0, 0.0, z]], dtype=F64), LAM_NM, [0.0, 0.0, 1.0])
        r = math.sqrt(z * z + a * a)
        exact = np.exp(1j * K * z) - z / r * np.exp(1j * K * r)
        assert abs(u[0].item() - exact) < 1e-9 * abs(exact), (fresnel, u[0].item(), exact)
        blocked = wave.huygens(points, area.to(C128), torch.tensor([[0.0, 0.0, z]], dtype=F64), LAM_NM, [0, 0, 1.0],
                               chunk=7)
        assert abs(blocked[0].item() - u[0].item()) < 1e-12


def test_huygens_matches_angular_spectrum(device):
    """A 4 um square with soft edges, tilted by sin(alpha) = 0.2, sampled at lambda / 2 (so the
    point sources' spectral replicas are all evanescent and the two methods see one field),
    propagated 5 um by both: correlation > 0.9999, largest difference < 1e-3 of the peak."""
    n, pitch, z = 64, LAM / 2, 0.005
    y, x = grid(n, pitch, device)

    def edge(s):
        return 0.5 * (1 + torch.tanh((0.002 - s.abs()) / 0.0004))

    field = edge(x) * edge(y) * torch.exp(1j * K * 0.2 * x)
    with no_aliasing_warning():
        by_asm = wave.angular_spectrum(field, pitch, z, LAM_NM)
    lit = field.abs() > 1e-6
    sources = torch.stack([x[lit], y[lit], torch.zeros_like(x[lit])], dim=-1)
    by_rs = wave.huygens(sources, field[lit] * pitch ** 2, plane_points(x, y, z), LAM_NM,
                         torch.tensor([0.0, 0.0, 1.0], dtype=F64, device=device)).reshape(n, n)
    correlation = (by_asm * by_rs.conj()).sum().abs() / torch.sqrt(by_asm.abs().square().sum() * by_rs.abs().square().sum())
    assert correlation.item() > 0.9999
    assert (by_asm - by_rs).abs().max().item() < 1e-3 * by_asm.abs().max().item()


def test_airy_pattern():
    """A pupil of D = 0.5 mm with a perfect lens, f = 10 mm (phase exp(-i k sqrt(rho^2 + f^2))
    passed as the optical path), summed to the focal plane: the first dark ring at
    1.22 lambda f / D within 1 %, and the energy inside it 1 - J0(3.8317)^2 = 0.838 of the
    power through the pupil (pi D^2 / 4 for a unit field) within 0.005."""
    diameter, focal = 0.5, 10.0
    points, area = disc_quadrature(diameter / 2, 32, 48)
    path = -torch.sqrt(points[:, 0] ** 2 + points[:, 1] ** 2 + focal ** 2)
    n, pitch = 96, 0.0005  # the first ring 24 pixels out, the image 2 rings wide
    y, x = grid(n, pitch)
    u = wave.huygens(points, area.to(C128), plane_points(x, y, focal), LAM_NM, [0.0, 0.0, 1.0], opl=path).reshape(n, n)
    image = u.abs().square()
    expected = AIRY_ZERO / math.pi * LAM * focal / diameter  # 1.2197 lambda f / D
    ring = wave.first_dark_ring(image, pitch)
    assert abs(ring / expected - 1) < 0.01
    inside = wave.encircled_energy(image, pitch, ring).item() * image.sum().item() * pitch ** 2
    rayleigh = 1 - j0(AIRY_ZERO) ** 2 - j1(AIRY_ZERO) ** 2
    assert rayleigh == pytest.approx(0.838, abs=5e-4)
    assert abs(inside / (math.pi * diameter ** 2 / 4) - rayleigh) < 0.005


def test_young_fringes():
    """Two slits 20 um wide, d = 0.1 mm apart (sampled 20 x 21 points each, 0.1 mm long), a
    unit plane wave, a screen at L = 200 mm = 10 d^2 / lambda: fringes lambda L / d = 1 mm
    apart within 0.5 %."""
    d, width, length, screen = 0.1, 0.02, 0.1, 200.0
    across = (torch.arange(20, dtype=F64) + 0.5) / 20 * width - width / 2
    along = (torch.arange(21, dtype=F64) + 0.5) / 21 * length - length / 2
    xs, ys = torch.meshgrid(torch.cat([across - d / 2, across + d / 2]), along, indexing="ij")
    sources = plane_points(xs, ys, 0.0)
    area = torch.full((sources.shape[0],), width / 20 * length / 21, dtype=C128)
    pitch = 0.0048
    x = (torch.arange(2001, dtype=F64) - 1000) * pitch
    screen_points = torch.stack([x, torch.zeros_like(x), torch.full_like(x, screen)], dim=-1)
    u = wave.huygens(sources, area, screen_points, LAM_NM, [0.0, 0.0, 1.0])
    spacing = wave.fringe_spacing(u.abs().square(), pitch)
    assert abs(spacing / (LAM * screen / d) - 1) < 0.005


# ------------------------------------------------------------------ measurements

def test_fringe_spacing_synthetic():
    """cos^2 fringes of known period, 10.37 and 31.2 fringes in the profile, any phase:
    better than 1e-4 (0.01 %) of the period."""
    rng = np.random.default_rng(5)
    for fringes, n, pitch in ((10.37, 1000, 0.01), (31.2, 777, 0.002), (12.0, 400, 1.0)):
        period = n * pitch / fringes
        x = np.arange(n) * pitch
        profile = np.cos(np.pi * x / period + rng.uniform(0, np.pi)) ** 2
        measured = wave.fringe_spacing(torch.tensor(profile), pitch)
        assert abs(measured / period - 1) < 1e-4, (fringes, measured, period)


def airy_image(n, pitch, kappa, center=(0.0, 0.0)):
    """[2 J1(v) / v]^2, v = kappa r, about `center` (y, x) from the image centre."""
    c = (np.arange(n) - (n - 1) / 2) * pitch
    y, x = np.meshgrid(c, c, indexing="ij")
    v = kappa * np.hypot(y - center[0], x - center[1])
    v = np.where(v == 0, 1e-30, v)
    return torch.tensor((2 * j1(v) / v) ** 2)


def test_first_dark_ring_and_encircled_energy_synthetic():
    """On [2 J1(v) / v]^2 with its first zero 24 pixels out, centred and 0.3 pixel off
    centre (given as center): the ring within 1e-3, and the energy inside radii about the
    ring, 0.5 and 1.7 of it against 1 - J0^2 - J1^2 times the pattern's whole energy
    (the integral of [2 J1(v) / v]^2 over the plane is 4 pi / kappa^2), within 1e-3."""
    n, pitch = 128, 0.5
    zero = 24 * pitch
    kappa = AIRY_ZERO / zero
    for center in ((0.0, 0.0), (0.15, -0.1)):
        image = airy_image(n, pitch, kappa, center)
        assert abs(wave.first_dark_ring(image, pitch, center=center) / zero - 1) < 1e-3
        whole = 4 * math.pi / kappa ** 2
        for radius in (0.5 * zero, zero, 1.7 * zero):
            share = wave.encircled_energy(image, pitch, radius, center=center).item() * image.sum().item() * pitch ** 2 / whole
            v = kappa * radius
            assert abs(share - (1 - j0(v) ** 2 - j1(v) ** 2)) < 1e-3, (center, radius)
    image = airy_image(n, pitch, kappa)
    assert wave.first_dark_ring(image, (pitch, pitch)) == pytest.approx(wave.first_dark_ring(image, pitch, (0.0, 0.0)), rel=1e-6)


def test_encircled_energy_of_a_uniform_image():
    """A uniform image: the share inside a circle is its area over the image's, to the
    supersampling's resolution, for radii that cut pixels anywhere, rectangular pixels too."""
    image = torch.ones(40, 50, dtype=F64)
    for radius, pitch, center in ((7.3, 0.5, (0.0, 0.0)), (4.05, (0.3, 0.4), (0.21, -0.37))):
        dy, dx = (pitch, pitch) if isinstance(pitch, float) else pitch
        share = wave.encircled_energy(image, pitch, radius, center=center).item()
        assert abs(share - math.pi * radius ** 2 / (40 * dy * 50 * dx)) < 2e-4


def test_radial_profile():
    """The profile of I = r^2 about the centre: each ring's value is the mean of its pixels'
    r^2, its radius their mean r (so value >= radius^2, equal within the ring's spread)."""
    y, x = grid(31, 0.2)
    radius, profile = wave.radial_profile(x ** 2 + y ** 2, 0.2, center=(0.0, 0.0))
    assert radius[0].item() == 0.0 and profile[0].item() == 0.0
    assert torch.all(radius[1:] > radius[:-1])
    assert torch.all(profile >= radius ** 2 - 1e-12) and torch.all(profile - radius ** 2 < 0.2 ** 2 / 4)


# ------------------------------------------------------------------ gradients, blocks, precision

def test_gradients():
    """gradcheck (finite differences in float64) of huygens with respect to the points,
    amplitudes, optical paths, pixels and normals, over several checkpointed blocks; and of
    angular_spectrum with respect to the field and the distance."""
    gen = torch.Generator().manual_seed(1)
    points = (torch.rand(3, 3, dtype=F64, generator=gen) * 2e-3).requires_grad_()
    amplitude = torch.randn(3, dtype=C128, generator=gen).requires_grad_()
    path = (torch.rand(3, dtype=F64, generator=gen) * 1e-3).requires_grad_()
    pixels = (torch.rand(2, 3, dtype=F64, generator=gen) * 2e-3 + torch.tensor([0, 0, 5e-3], dtype=F64)).requires_grad_()
    normal = torch.tensor([0.1, -0.2, 1.0], dtype=F64)
    normal = (normal / normal.norm()).requires_grad_()

    def rs(p, a, o, q, nrm):
        return wave.huygens(p, a, q, LAM_NM, nrm, opl=o, chunk=2)  # three blocks

    assert torch.autograd.gradcheck(rs, (points, amplitude, path, pixels, normal), eps=1e-9, atol=1e-6, rtol=1e-5)
    field = torch.randn(2, 6, 5, dtype=C128, generator=gen).requires_grad_()
    distance = torch.tensor(0.01, dtype=F64, requires_grad=True)

    def asm(u, z):
        return wave.angular_spectrum(u, 0.001, z, LAM_NM, check=False)

    assert torch.autograd.gradcheck(asm, (field, distance), eps=1e-7, atol=1e-6, rtol=1e-5)


def test_blocks_agree_and_bound_memory():
    """Any chunk gives the same field (1e-12) and the same gradients; the blocks' terms stay
    within chunk, or within memory / BYTES_PER_TERM."""
    gen = torch.Generator().manual_seed(2)
    points = torch.rand(50, 3, dtype=F64, generator=gen) * 0.01
    amplitude = torch.randn(50, dtype=C128, generator=gen)
    pixels = torch.rand(70, 3, dtype=F64, generator=gen) * 0.01 + torch.tensor([0, 0, 1.0], dtype=F64)
    reference = wave.huygens(points, amplitude, pixels, LAM_NM, [0, 0, 1.0])
    scale = reference.abs().max().item()
    grads = []
    for chunk in (1, 7, 64, 3499, 10 ** 6):
        out = wave.huygens(points, amplitude, pixels, LAM_NM, [0, 0, 1.0], chunk=chunk)
        assert (out - reference).abs().max().item() < 1e-12 * scale
        a = amplitude.clone().requires_grad_()
        wave.huygens(points, a, pixels, LAM_NM, [0, 0, 1.0], chunk=chunk).abs().square().sum().backward()
        grads.append(a.grad)
        s, p = wave.huygens_blocks(50, 70, chunk=chunk)
        assert s * p <= max(chunk, 1) and 1 <= s <= 50 and 1 <= p <= 70
    for g in grads[1:]:
        assert (g - grads[0]).abs().max().item() < 1e-12 * grads[0].abs().max().item()
    for memory in (2 ** 12, 2 ** 20, 256 * 2 ** 20):
        for grad, per_term in ((False, wave.BYTES_PER_TERM), (True, wave.BYTES_PER_TERM_GRAD)):
            s, p = wave.huygens_blocks(10 ** 5, 10 ** 6, memory=memory, grad=grad)
            # within the budget, and using most of it up to the cache-sized block's cap
            terms = min(memory // per_term, wave.BLOCK_TERMS)
            assert s * p * per_term <= memory and terms // 2 < s * p <= terms
    assert wave.huygens_blocks(3, 4) == (3, 4)


@pytest.mark.parametrize("normals", ["shared", "per source"])
def test_a_field_summed_in_parts_is_the_whole_one(normals):
    """Sources split in parts of other sizes (as `core.distributed` splits them), with one
    origin: the parts' fields add up to the whole one to the rounding of the sum, at 100 mm
    (a phase of 1e6 rad at 633 nm, where an ulp of r is 1e-10 rad). With r^2's cross term
    from a matrix product, an entry's rounding followed the block's shape: 2.6e-11 here."""
    gen = torch.Generator().manual_seed(5)
    q = torch.randn(1200, 3, dtype=F64, generator=gen) * 0.1
    q[:, 2] = 0
    a = torch.randn(1200, dtype=C128, generator=gen)
    p = torch.randn(500, 3, dtype=F64, generator=gen)
    p[:, 2] = 100.0
    n = torch.tensor([0.0, 0.0, 1.0], dtype=F64)
    if normals == "per source":
        n = n.expand(1200, 3) + torch.randn(1200, 3, dtype=F64, generator=gen) * 1e-3
    origin = q.mean(0)
    whole = wave.huygens(q, a, p, 633.0, n, origin=origin)
    cuts = (0, 377, 1000, 1200)
    parts = sum(wave.huygens(q[i:j], a[i:j], p, 633.0, n if n.ndim == 1 else n[i:j], origin=origin, chunk=chunk)
                for (i, j), chunk in zip(zip(cuts, cuts[1:]), (5000, 40000, None)))
    assert float((parts - whole).abs().max() / whole.abs().max()) < 1e-13


MEASURE = """
import resource, sys, torch
from core import wave
torch.set_num_threads(1)
gen = torch.Generator().manual_seed(0)
memory = 32 * 2 ** 20
q = (torch.rand(2000, 3, dtype=torch.float64, generator=gen) * 0.01).requires_grad_()
a = torch.ones(2000, dtype=torch.complex128)
p = torch.rand(10000, 3, dtype=torch.float64, generator=gen) + torch.tensor([0, 0, 1.0], dtype=torch.float64)
wave.huygens(q[:10], a[:10], p[:10], 500.0, [0, 0, 1.0]).abs().sum().backward()  # warm up torch
def peak():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
start = max(peak(), int(open('/proc/self/statm').read().split()[1]) * 4096)
with torch.no_grad():
    wave.huygens(q, a, p, 500.0, [0, 0, 1.0], memory=memory)
forward = peak() - start
wave.huygens(q, a, p, 500.0, [0, 0, 1.0], memory=memory).abs().sum().backward()
print(forward / memory, (peak() - start) / memory)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc and ru_maxrss in bytes / 1024")
def test_block_memory_on_the_cpu():
    """2000 sources x 10000 pixels (2e7 terms: 1.3 GB at once) with memory = 32 MB, in a fresh
    process: the peak resident memory the sum adds stays within 1.1 x memory without
    autograd, and with its backward pass."""
    result = subprocess.run([sys.executable, "-c", MEASURE], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    forward, backward = map(float, result.stdout.split())
    assert forward < 1.1 and backward < 1.1, (forward, backward)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_block_memory_on_cuda():
    """The peak CUDA memory of a forward pass stays within `memory` (plus 2 MB for the output)."""
    dev = torch.device("cuda")
    points = torch.rand(4000, 3, dtype=F64, device=dev) * 0.01
    amplitude = torch.ones(4000, dtype=C128, device=dev)
    pixels = torch.rand(20000, 3, dtype=F64, device=dev) + torch.tensor([0, 0, 1.0], dtype=F64, device=dev)
    memory = 64 * 2 ** 20
    torch.cuda.synchronize()
    torch.cuda.reset_peak_memory_stats()
    base = torch.cuda.memory_allocated()
    wave.huygens(points, amplitude, pixels, LAM_NM, [0, 0, 1.0], memory=memory)
    torch.cuda.synchronize()
    assert torch.cuda.max_memory_allocated() - base < memory + 2 * 2 ** 20


def test_phase_precision_float32():
    """Float32 geometry and amplitudes with a float64 path of 1e6 wavelengths plus a bit:
    the phase is reduced in float64, so the result matches float64 to float32's resolution
    of the kernel (1e-5), where forming k * (opl + r) in float32 would miss by ~0.5 rad."""
    gen = torch.Generator().manual_seed(4)
    points = (torch.rand(30, 3, generator=gen) * 0.01).float()
    points[:, 2] = 0
    amplitude = torch.randn(30, dtype=torch.complex64, generator=gen)
    pixels = (torch.rand(20, 3, generator=gen) * 0.01 + torch.tensor([0, 0, 0.5])).float()
    path = 1e6 * LAM + torch.rand(30, dtype=F64, generator=gen) * LAM
    low = wave.huygens(points, amplitude, pixels, LAM_NM, [0, 0, 1.0], opl=path)
    high = wave.huygens(points.double(), amplitude.to(C128), pixels.double(), LAM_NM, [0, 0, 1.0], opl=path)
    assert low.dtype == torch.complex64 and high.dtype == C128
    assert (low.to(C128) - high).abs().max().item() < 1e-5 * high.abs().max().item()
    phase32 = (torch.tensor(K, dtype=torch.float32) * (path.float() + 0.5)).double()
    assert (phase32 - K * (path + 0.5)).abs().max().item() > 0.05  # what float32 alone would do


# ------------------------------------------------------------------ bad input

FIELD = torch.ones(8, 8, dtype=C128)
PTS = torch.zeros(4, 3, dtype=F64)
AMP = torch.ones(4, dtype=C128)
PIX = torch.tensor([[0.0, 0.0, 1.0]], dtype=F64)
BAD = [
    ("field", lambda: wave.angular_spectrum(torch.ones(8, dtype=C128), 0.01, 1.0, LAM_NM)),
    ("field", lambda: wave.angular_spectrum(torch.ones(8, 8, dtype=torch.int64), 0.01, 1.0, LAM_NM)),
    ("field", lambda: wave.angular_spectrum("field", 0.01, 1.0, LAM_NM)),
    ("pitch", lambda: wave.angular_spectrum(FIELD, -0.01, 1.0, LAM_NM)),
    ("pitch", lambda: wave.angular_spectrum(FIELD, (0.01, 0.01, 0.01), 1.0, LAM_NM)),
    ("pitch", lambda: wave.angular_spectrum(FIELD, "0.01", 1.0, LAM_NM)),
    ("distance", lambda: wave.angular_spectrum(FIELD, 0.01, float("nan"), LAM_NM)),
    ("wavelength", lambda: wave.angular_spectrum(FIELD, 0.01, 1.0, -500.0)),
    ("unit", lambda: wave.angular_spectrum(FIELD, 0.01, 1.0, LAM_NM, unit="km")),
    ("shape", lambda: wave.sampling_check((8,), 0.01, 1.0, LAM_NM)),
    ("points", lambda: wave.huygens(torch.zeros(4, 2, dtype=F64), AMP, PIX, LAM_NM, [0, 0, 1.0])),
    ("points", lambda: wave.huygens(PTS.to(C128), AMP, PIX, LAM_NM, [0, 0, 1.0])),
    ("amplitude", lambda: wave.huygens(PTS, torch.ones(3, dtype=C128), PIX, LAM_NM, [0, 0, 1.0])),
    ("pixels", lambda: wave.huygens(PTS, AMP, torch.zeros(3, dtype=F64), LAM_NM, [0, 0, 1.0])),
    ("normal", lambda: wave.huygens(PTS, AMP, PIX, LAM_NM, [0, 1.0])),
    ("normal", lambda: wave.huygens(PTS, AMP, PIX, LAM_NM, torch.zeros(3, 3, dtype=F64))),
    ("opl", lambda: wave.huygens(PTS, AMP, PIX, LAM_NM, [0, 0, 1.0], opl=torch.zeros(5, dtype=F64))),
    ("wavelength", lambda: wave.huygens(PTS, AMP, PIX, 0.0, [0, 0, 1.0])),
    ("chunk", lambda: wave.huygens(PTS, AMP, PIX, LAM_NM, [0, 0, 1.0], chunk=0)),
    ("memory", lambda: wave.huygens(PTS, AMP, PIX, LAM_NM, [0, 0, 1.0], memory=10)),
    ("profile", lambda: wave.fringe_spacing(torch.ones(4, 4, dtype=F64), 0.1)),
    ("pitch", lambda: wave.fringe_spacing(torch.ones(16, dtype=F64), 0.0)),
    ("image", lambda: wave.first_dark_ring(torch.ones(16, dtype=F64), 0.1)),
    ("image", lambda: wave.first_dark_ring(torch.ones(16, 16, dtype=F64), 0.1)),  # no dark ring
    ("center", lambda: wave.radial_profile(torch.ones(16, 16, dtype=F64), 0.1, center=(1.0,))),
    ("radius", lambda: wave.encircled_energy(torch.ones(16, 16, dtype=F64), 0.1, -1.0)),
]


@pytest.mark.parametrize("name, call", BAD, ids=[f"{i}-{name}" for i, (name, _) in enumerate(BAD)])
def test_bad_input(name, call):
    with pytest.raises(ValueError) as error:
        call()
    message = str(error.value)
    assert message.startswith(f"{name}:") and "expected" in message, message
