"""Wave-optics kernels for coherent ray tracing: scalar fields that interfere by their phase.

What is here
- `angular_spectrum`: a sampled complex field `[..., H, W]` propagated between parallel
  planes by the angular-spectrum method with the band-limited transfer function of
  K. Matsushima and T. Shimobaba, "Band-limited angular spectrum method for numerical
  simulation of free-space propagation in far and near fields", Opt. Express 17, 19662
  (2009); `sampling_check` gives its sampling figures without propagating anything.
- `huygens`: the first Rayleigh-Sommerfeld integral summed from secondary sources (for
  instance the hit points of traced rays, which carry an optical path) to arbitrary points,
  in blocks of bounded memory (J. W. Goodman, Introduction to Fourier Optics, 3rd ed.,
  Roberts & Co. 2005, sec. 3.5); `huygens_blocks` says how it splits the work.
- Measurements on intensity images: `fringe_spacing`, `radial_profile`, `first_dark_ring`,
  `encircled_energy`.

Conventions
- Lengths (pitch, distance, points, paths) are in scene units, millimetres by default;
  `unit` is one of "mm", "um", "cm", "m", "in" (`core.tracer.UNITS_PER_MM`). Wavelengths
  are in nanometres in vacuum (the medium between the planes is vacuum or air, n = 1).
- Time dependence exp(-i omega t): a wave that travels a distance r gains the phase
  exp(+i k r), k = 2 pi / lambda. A plane wave is exp(i (kx x + ky y + kz z)).
- Images and fields are indexed [row, column] = [y, x]; the pixel (i, j) of an H x W grid
  has its centre at y = (i - (H - 1) / 2) dy, x = (j - (W - 1) / 2) dx from the grid's
  centre. A pitch is one positive number or a pair (dy, dx).
- A float64 input gives complex128 results (float32 gives complex64); tensors keep their
  device; every kernel is differentiable by autograd with respect to its tensor inputs.
- A bad argument raises a ValueError that names it, says what was expected and what came.
"""
import math
import numbers
import warnings

import torch

from ._checks import shape_error, shape_of
from .tracer import UNITS_PER_MM

__all__ = ["AliasingWarning", "angular_spectrum", "sampling_check", "huygens", "huygens_blocks",
           "fringe_spacing", "radial_profile", "first_dark_ring", "encircled_energy", "BYTES_PER_TERM",
           "BYTES_PER_TERM_GRAD"]

TWO_PI = 2.0 * math.pi
ENERGY_TOLERANCE = 1e-3  # the share of the input's energy the band limit may remove before a warning


class AliasingWarning(UserWarning):
    """The sampling of a propagation loses or aliases a measurable part of the field."""


# ------------------------------------------------------------------ argument checks

def _unit(unit):
    if not isinstance(unit, str) or unit not in UNITS_PER_MM:
        raise ValueError(f"unit: expected one of {', '.join(repr(u) for u in UNITS_PER_MM)}, got {unit!r}")
    return unit


def _number(value, name, positive=False):
    """A finite real Python float from a number or a one-element tensor."""
    if isinstance(value, torch.Tensor) and value.numel() == 1 and not value.is_complex():
        value = value.detach().item()
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value) \
            or (positive and value <= 0):
        what = "a positive finite number" if positive else "a finite number"
        got = shape_of(value) if isinstance(value, torch.Tensor) else repr(value)
        raise ValueError(f"{name}: expected {what}, got {got}")
    return float(value)


def _wavelength(wavelength, unit):
    """The wavelength in scene units from nanometres."""
    return _number(wavelength, "wavelength", positive=True) * 1e-6 * UNITS_PER_MM[_unit(unit)]


def _pitch(pitch):
    """(dy, dx) from one positive number or a pair."""
    if isinstance(pitch, torch.Tensor):
        pitch = pitch.detach().reshape(-1).tolist() if pitch.numel() in (1, 2) else pitch
    if isinstance(pitch, (list, tuple)) and len(pitch) in (1, 2):
        values = [_number(p, "pitch", positive=True) if not isinstance(p, (list, tuple)) else None for p in pitch]
        if None not in values:
            return (values[0], values[-1])
    elif not isinstance(pitch, (list, tuple, torch.Tensor)):
        p = _number(pitch, "pitch", positive=True)
        return (p, p)
    raise ValueError(f"pitch: expected a positive number or a pair (dy, dx) of positive numbers, got "
                     f"{shape_of(pitch) if isinstance(pitch, torch.Tensor) else repr(pitch)}")


def _tensor(value, name, expected, complex_ok=False, like=None):
    """A floating (or, where allowed, complex) tensor; lists become float64 (or `like`'s dtype)."""
    if not isinstance(value, torch.Tensor):
        try:
            value = torch.as_tensor(value, device=like.device if like is not None else None)
        except (TypeError, ValueError, RuntimeError):
            raise ValueError(f"{name}: expected {expected}, got a {type(value).__name__}") from None
        if value.is_complex() and complex_ok:
            value = value.to(torch.complex128)
        elif not value.is_complex():
            value = value.to(like.dtype if like is not None and like.is_floating_point() else torch.float64)
    if value.is_complex() and not complex_ok:
        raise ValueError(f"{name}: expected {expected} of real numbers, got a complex tensor ({value.dtype})")
    if not (value.is_floating_point() or value.is_complex()):
        value = value.to(torch.get_default_dtype())
    return value


def _complex_dtype(real_dtype):
    return torch.complex128 if real_dtype == torch.float64 else torch.complex64


# ------------------------------------------------------------------ angular spectrum

def _grid(shape, pad):
    """The FFT grid for a field of `shape` (H, W): doubled on both axes with padding."""
    if not (isinstance(shape, (tuple, list, torch.Size)) and len(shape) == 2
            and all(isinstance(n, int) and not isinstance(n, bool) and n >= 2 for n in shape)):
        raise ValueError(f"shape: expected (H, W), two integers >= 2, got {shape!r}")
    return (2 * shape[0], 2 * shape[1]) if pad else (int(shape[0]), int(shape[1]))


def _band_limit(n, d, z, lam):
    """Matsushima and Shimobaba (2009), eq. (13): the transfer function's phase is sampled
    without aliasing for |u| < u_limit = 1 / (lambda sqrt((2 du z)^2 + 1)), du = 1 / (n d)
    the frequency step of an FFT grid of n samples of pitch d (the paper's du = 1 / (2 S),
    S the field's extent, for its doubled grid)."""
    du = 1.0 / (n * d)
    return 1.0 / (lam * math.sqrt((2.0 * du * z) ** 2 + 1.0))


def _z_max(n, d, lam):
    """The largest |z| at which u_limit (eq. 13) is at least the grid's Nyquist frequency
    1 / (2 d), i.e. the whole grid is sampled without aliasing with no band limit:
    (2 du z)^2 + 1 <= (2 d / lambda)^2 gives z <= n d^2 / lambda * sqrt(1 - (lambda / (2 d))^2).
    For d <= lambda / 2 the grid reaches the evanescent rim 1 / lambda, near which the
    transfer function's phase varies without bound, so no z > 0 is free of aliasing: 0."""
    if 2.0 * d <= lam:
        return 0.0
    return n * d * d / lam * math.sqrt(1.0 - (lam / (2.0 * d)) ** 2)


def sampling_check(shape, pitch, distance, wavelength, unit="mm", pad=True):
    """The sampling figures of `angular_spectrum` for a field of `shape` (H, W), as a dict.

    Keys (pairs are (y, x); lengths in scene units, frequencies in cycles per scene unit):
    - "wavelength": lambda in scene units; "pitch": (dy, dx); "grid": the FFT grid (2H, 2W
      with `pad`, else (H, W)); "distance": the signed distance.
    - "pitch_limit": lambda / 2, the pitch below which the grid holds evanescent frequencies
      (and above which its highest frequencies still propagate).
    - "nyquist": (1 / (2 dy), 1 / (2 dx)), the grid's highest frequencies.
    - "band_limit": (v_limit, u_limit), Matsushima and Shimobaba (2009) eq. (13).
    - "axis_fraction": (v_limit, u_limit) / nyquist, capped at 1: the share of each axis's
      band the band limit keeps.
    - "band_fraction": the share of the grid's frequency samples that are kept (inside the
      band limit and propagating, fx^2 + fy^2 < 1 / lambda^2).
    - "z_max": (z_y, z_x), the largest |distance| at which the transfer function is sampled
      without aliasing over the whole grid with no band limit (see `_z_max`), and "aliased":
      |distance| > min(z_max), i.e. the band limit cuts into the grid's band.
    - "hopeless": the band limit keeps no frequency but zero along an axis (u_limit <= du):
      the propagated field would be constant along it; `angular_spectrum` refuses it.
    """
    lam = _wavelength(wavelength, unit)
    dy, dx = _pitch(pitch)
    z = _number(distance, "distance")
    ny, nx = _grid(tuple(shape), bool(pad))
    v_lim, u_lim = _band_limit(ny, dy, z, lam), _band_limit(nx, dx, z, lam)
    nyq = (0.5 / dy, 0.5 / dx)
    fy = torch.fft.fftfreq(ny, dy, dtype=torch.float64)
    fx = torch.fft.fftfreq(nx, dx, dtype=torch.float64)
    kept = (fy.abs()[:, None] < v_lim) & (fx.abs()[None, :] < u_lim) & (fy[:, None] ** 2 + fx[None, :] ** 2 < lam ** -2)
    z_max = (_z_max(ny, dy, lam), _z_max(nx, dx, lam))
    return {
        "wavelength": lam, "pitch": (dy, dx), "grid": (ny, nx), "distance": z,
        "pitch_limit": lam / 2.0, "nyquist": nyq, "band_limit": (v_lim, u_lim),
        "axis_fraction": (min(1.0, v_lim / nyq[0]), min(1.0, u_lim / nyq[1])),
        "band_fraction": kept.double().mean().item(),
        "z_max": z_max, "aliased": abs(z) > min(z_max),
        "hopeless": v_lim <= 1.0 / (ny * dy) or u_lim <= 1.0 / (nx * dx),
    }


def angular_spectrum(field, pitch, distance, wavelength, unit="mm", pad=True, band_limit=True, check=True):
    """Propagate a sampled complex field `[..., H, W]` a signed `distance` along +z.

    U(z) = IFFT[ FFT[U(0)] * H ], H(fx, fy) = exp(i 2 pi z sqrt(1 / lambda^2 - fx^2 - fy^2))
    on the propagating components (fx^2 + fy^2 < 1 / lambda^2); the evanescent ones are
    dropped (their decay is exp(-2 pi |z| sqrt(fx^2 + fy^2 - 1 / lambda^2)): a fair
    approximation for |z| of a few wavelengths and more). A negative distance propagates
    backwards (H(-z) = conj H(z) on the propagating band). Distance 0 returns the field.

    - `field`: real or complex `[..., H, W]` (H, W >= 2), leading dimensions a batch; a real
      field is taken as complex (float64 -> complex128). `pitch`: the sample spacing,
      a number or (dy, dx). `distance`: a number, or a one-element tensor (then the result
      is differentiable with respect to it). `wavelength` in nm, lengths in `unit`.
    - `pad=True`: zero-padded to 2H x 2W, so the FFT's circular convolution is the linear
      one over the field's window, and cropped back to H x W (light that leaves the window
      is gone, none wraps around). `pad=False`: circular convolution on the H x W grid (the
      field wraps around), and the transfer function exactly unit-modulus on the
      propagating band: the energy sum |U|^2 of a field with no evanescent content is kept
      to rounding (Parseval), and propagating by z then by -z returns the field.
    - `band_limit=True`: H is cut to |fx| < u_limit, |fy| < v_limit (Matsushima and
      Shimobaba 2009, eq. 13, on the FFT grid actually used), beyond which its phase is
      sampled too coarsely and would alias (the impulse response would wrap around the
      window). `sampling_check` gives the figures.
    - `check=True` (two host synchronisations): an `AliasingWarning` when the band limit
      removes (or, with `band_limit=False`, when the aliased part of H carries) more than
      1e-3 of the input's energy (the worst field of a batch), naming the distance, the
      pitch and the limit. Always (check or not): a ValueError when, with the band limit,
      nothing but the zero frequency survives along an axis (the result would be a constant).

    The transfer function is formed in float64, its phase k z sqrt(1 - lambda^2 f^2) as
    k z mod 2 pi plus k z (sqrt(1 - lambda^2 f^2) - 1) in a cancellation-free form, reduced
    modulo 2 pi, and only then cast to the field's precision, so float32 fields keep their
    phase at long distances. Distance 0 given as a number returns the field unchanged.
    Returns a complex tensor of the field's shape (complex64 for float32 or complex64 input).
    """
    if not isinstance(field, torch.Tensor):
        field = _tensor(field, "field", "a [..., H, W] tensor", complex_ok=True)
    if field.ndim < 2 or field.shape[-1] < 2 or field.shape[-2] < 2:
        raise shape_error("field", "[..., H, W] real or complex numbers", field, note="H, W >= 2")
    if not (field.is_floating_point() or field.is_complex()):
        raise ValueError(f"field: expected a real or complex floating tensor, got {field.dtype}")
    lam = _wavelength(wavelength, unit)
    dy, dx = _pitch(pitch)
    if isinstance(distance, torch.Tensor) and distance.numel() == 1 and not distance.is_complex():
        z_value = _number(distance, "distance")
        z = distance.reshape(())
    else:
        z = z_value = _number(distance, "distance")
    u = field if field.is_complex() else field.to(_complex_dtype(field.dtype))
    if z_value == 0.0 and not isinstance(z, torch.Tensor):
        return u.clone()
    h, w = u.shape[-2:]
    ny, nx = _grid((h, w), bool(pad))
    v_lim, u_lim = _band_limit(ny, dy, z_value, lam), _band_limit(nx, dx, z_value, lam)
    if band_limit and (v_lim <= 1.0 / (ny * dy) or u_lim <= 1.0 / (nx * dx)):
        raise ValueError(
            f"distance: the band limit of Matsushima and Shimobaba keeps no frequency but zero at distance "
            f"{z_value:g} {unit} with pitch ({dy:g}, {dx:g}) {unit} on a {ny} x {nx} grid (u_limit {u_lim:.4g}, "
            f"v_limit {v_lim:.4g} cycles/{unit}, frequency steps {1 / (nx * dx):.4g}, {1 / (ny * dy):.4g}): "
            f"expected a shorter distance or a larger grid")
    if pad:
        u = torch.nn.functional.pad(u, (0, nx - w, 0, ny - h))
    # the transfer function in float64, its phase reduced modulo 2 pi, then cast to the field's precision
    fy = torch.fft.fftfreq(ny, dy, dtype=torch.float64, device=u.device)[:, None]
    fx = torch.fft.fftfreq(nx, dx, dtype=torch.float64, device=u.device)[None, :]
    s = (lam * lam) * (fx * fx + fy * fy)  # (lambda f)^2
    propagating = s < 1.0
    limited = (fy.abs() < v_lim) & (fx.abs() < u_lim)
    keep = propagating & limited if band_limit else propagating
    # k z sqrt(1 - s) = k z + k z (sqrt(1 - s) - 1), and sqrt(1 - s) - 1 = -s / (sqrt(1 - s) + 1)
    excess = -s / (torch.sqrt(torch.clamp(1.0 - s, min=0.0)) + 1.0)
    k = TWO_PI / lam
    if isinstance(z, torch.Tensor):
        kz = k * z.to(device=u.device, dtype=torch.float64)
        phase = torch.remainder(kz * excess + torch.remainder(kz, TWO_PI), TWO_PI)
    else:
        phase = torch.remainder((k * z) * excess + math.fmod(k * z, TWO_PI), TWO_PI)
    transfer = torch.where(keep, torch.polar(torch.ones_like(phase), phase), torch.zeros((), dtype=torch.complex128,
                                                                                       device=u.device)).to(u.dtype)
    spectrum = torch.fft.fft2(u)
    if check:
        _warn_aliasing(spectrum, propagating & ~limited, band_limit, z_value, (dy, dx), (v_lim, u_lim),
                       (_z_max(ny, dy, lam), _z_max(nx, dx, lam)), unit)
    out = torch.fft.ifft2(spectrum * transfer)
    return out[..., :h, :w] if pad else out


def _warn_aliasing(spectrum, outside, band_limit, z, pitch, limits, z_max, unit):
    """Warn when the part of the input's spectrum beyond the band limit is more than
    ENERGY_TOLERANCE of its energy (the worst field of a batch)."""
    if not bool(outside.any()):
        return
    power = spectrum.detach().abs().square().reshape(-1, *spectrum.shape[-2:])
    total = power.sum(dim=(-2, -1))
    beyond = (power * outside).sum(dim=(-2, -1))
    share = torch.where(total > 0, beyond / torch.where(total > 0, total, torch.ones_like(total)), torch.zeros_like(total))
    worst = share.max().item()
    if worst > ENERGY_TOLERANCE:
        what = ("the band limit removes" if band_limit else
                "the transfer function aliases (no band limit) on the frequencies that hold")
        warnings.warn(
            f"angular_spectrum: {what} {worst:.3g} of the input field's energy (tolerance {ENERGY_TOLERANCE:g}) at "
            f"distance {z:g} {unit} with pitch ({pitch[0]:g}, {pitch[1]:g}) {unit}: the band limit is "
            f"|fy| < {limits[0]:.4g}, |fx| < {limits[1]:.4g} cycles/{unit}, and the grid is free of aliasing "
            f"without it only up to z_max ({z_max[0]:.4g}, {z_max[1]:.4g}) {unit}; use a finer pitch, a larger grid "
            f"or a shorter distance", AliasingWarning, stacklevel=3)


# ------------------------------------------------------------------ Rayleigh-Sommerfeld summation

# Bytes per source-pixel term at the peak of a block, measured as what blocks of 128^2 to
# 1431^2 terms in float64 add to the peak resident memory of a CPU process: 50 to 65 in
# the forward pass (the three [b, s] differences, then r, cos theta, the phase and the
# kernel, each dropped after use) and 170 in the backward pass (a block's graph rebuilt,
# plus its gradients), with malloc returning freed memory at once
# (MALLOC_MMAP_THRESHOLD_=4096); with glibc's default malloc, which keeps freed blocks in
# its heap, up to 160 and 490. The figures below cover the latter, so `memory` bounds the
# resident peak of either pass.
BYTES_PER_TERM = 192
BYTES_PER_TERM_GRAD = 512
# The most terms in one block, whatever the memory allows: the sum is bound by memory
# traffic, and blocks of ~1e5 terms (a few MB of float64 arrays) stay in the L2 caches;
# measured on the 2-core machine, 1e5-term blocks ran 2-3x faster than 1.4e6-term ones.
BLOCK_TERMS = 131072


def huygens_blocks(sources, pixels, chunk=None, memory=256 * 2 ** 20, grad=False):
    """How `huygens` splits S sources x P pixels: (sources per block, pixels per block),
    with their product at most `chunk` terms, or else at most memory / BYTES_PER_TERM
    terms (memory / BYTES_PER_TERM_GRAD with `grad`, where the backward pass needs them)."""
    for name, n in (("sources", sources), ("pixels", pixels)):
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ValueError(f"{name}: expected a positive integer count, got {n!r}")
    per_term = BYTES_PER_TERM_GRAD if grad else BYTES_PER_TERM
    if chunk is not None:
        if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
            raise ValueError(f"chunk: expected a positive integer (source-pixel terms per block), got {chunk!r}")
        terms = chunk
    else:
        if isinstance(memory, bool) or not isinstance(memory, numbers.Real) or not memory >= per_term:
            raise ValueError(f"memory: expected a number of bytes >= {per_term} (one term), got {memory!r}")
        terms = int(memory // per_term)
    terms = min(terms, BLOCK_TERMS)  # a block's [b, s] arrays stay in the cores' caches
    if sources * pixels <= terms:
        return sources, pixels
    # square-ish blocks, so that the per-block arrays of one pixel block ([b] results,
    # [b, 3] gradients) stay small beside the block's terms
    per_sources = min(sources, max(math.isqrt(terms), terms // pixels, 1))
    per_pixels = max(1, min(pixels, terms // per_sources))
    return per_sources, per_pixels


def _rs_block(q, a, n, opl, p, k, origin):
    """The sum over one block of sources (q [s, 3], a [s], n [s or 1, 3], opl [s] float64)
    at one block of pixels (p [b, 3]): [b] complex.

    r comes from r^2 = |p'|^2 + |q'|^2 - 2 p'.q' (three products and sums over [b, s]
    instead of three differences, squares and sums), with p' and q' taken from the
    sources' mean point, so |p'| ~ r and the rounding of r^2 (about eps |p'|^2) costs r only
    eps |p'|^2 / (2 r): 1e-13 mm at a metre, 1e-9 rad of phase at 633 nm (the bench's
    Huygens row measures the sum against a longdouble one). `origin` [3] float64: the
    sources' mean point, the same for every block (so the terms do not depend on the
    blocks)."""
    real = a.real.dtype
    q, p, n = q.double(), p.double(), n.double()  # float64: r must hold its digits for the phase
    q, p = q - origin, p - origin
    # p'.q' term by term, not by a matrix product: a product's rounding depends on where
    # an entry falls in the kernel's tiles, so the same source and pixel in blocks of other
    # shapes (a field summed in parts, `core.distributed`) came out an ulp apart, 1.4e-10 rad
    # of phase at 633 nm and 100 mm; elementwise, every entry is the same in any block
    r2 = p[:, 0:1] * q[:, 0]
    r2 += p[:, 1:2] * q[:, 1]
    r2 += p[:, 2:3] * q[:, 2]
    r2 *= -2.0
    r2 += (q * q).sum(1)[None, :]
    r2 += (p * p).sum(1)[:, None]
    r = torch.sqrt(r2.clamp_(min=torch.finfo(torch.float64).tiny))
    del r2
    if n.shape[0] == 1:  # n . (p - q) = cos(theta) r
        along = (p * n[0]).sum(1)[:, None] - (q * n[0]).sum(1)[None, :]
    else:
        along = p[:, 0:1] * n[:, 0] + p[:, 1:2] * n[:, 1] + p[:, 2:3] * n[:, 2] - (q * n).sum(1)[None, :]
    # k (opl + r) reduced modulo 2 pi in float64 before it meets a sine (see `huygens`)
    phase = torch.remainder(k * (r + opl), TWO_PI).to(real)
    inverse = (1.0 / r).to(real)
    del r
    near = along.to(real) * inverse * inverse / TWO_PI  # cos / (2 pi r)
    del along
    far = near * k
    near = near * inverse  # (1 / r - i k) cos / (2 pi r) = near - i far
    del inverse
    cs, sn = torch.cos(phase), torch.sin(phase)
    del phase
    re, im = near * cs + far * sn, near * sn - far * cs  # exp(i phase) (near - i far)
    del near, far, cs, sn
    return torch.complex(re @ a.real - im @ a.imag, re @ a.imag + im @ a.real)


def huygens(points, amplitude, pixels, wavelength, normal, opl=None, unit="mm", chunk=None, memory=256 * 2 ** 20,
            origin=None):
    """The field at `pixels` of secondary sources at `points`, by the first Rayleigh-Sommerfeld
    integral summed over the sources:

        U(P) = sum_j a_j exp(i k (opl_j + r_j)) cos(theta_j) (1 / (2 pi)) (1 / r_j - i k) / r_j,

    r_j = |P - Q_j|, cos(theta_j) = normal_j . (P - Q_j) / r_j. This is Goodman's
    U(P) = -(1 / (2 pi)) integral U(Q) dG/dn dA with G = exp(i k r) / r, whose normal derivative
    is cos(theta) (i k - 1 / r) exp(i k r) / r (Introduction to Fourier Optics, 3rd ed.,
    sec. 3.5); with 1 / r << k it is the familiar (1 / (i lambda)) exp(i k r) / r cos(theta).
    The form is exact for sources on a plane with `normal` its unit normal toward the pixels.

    - `points` `[S, 3]` real (scene units); `amplitude` `[S]` real or complex: the field at each
      source times its area element, U(Q) dA; `normal` `[3]` or `[S, 3]` unit vectors;
      `opl` `[S]` real or None: an optical path (scene units) added inside the phase, so a
      caller passes a long path (float64) instead of forming exp(i k opl) itself;
      `pixels` `[P, 3]` real. Returns complex `[P]` (complex128 for float64 `amplitude`).
    - Memory: the S x P terms are summed in blocks (`huygens_blocks`: at most `chunk` terms,
      else `memory` bytes' worth, BYTES_PER_TERM each, BYTES_PER_TERM_GRAD with autograd);
      with autograd the forward pass keeps no graph and the backward pass rebuilds each
      block's in turn (checkpointing by block), so it stays within `memory` too. Beyond
      the blocks: the inputs, the [P] result and, with autograd, the inputs' gradients.
      Nothing but a block's own temporaries is allocated in the loop: that keeps glibc's
      heap from growing block by block (with torch.utils.checkpoint per block, whose small
      per-block graphs stay alive, resident memory grew by about a block's memory per block,
      to 100 x `memory`, in a test). Double backward is not supported.
    - Phase precision: r and k (opl + r) are formed in float64 and reduced modulo 2 pi
      before the exponential, whatever the working dtype. At 1e6 wavelengths of path the
      phase is 6.3e6 rad, where float32's spacing is 0.5 rad (and r itself, near 1e6
      lambda, is off by up to 0.03 lambda = 0.2 rad); in float64 the spacing there is
      9e-10 rad. Only the reduced phase, in [0, 2 pi), is cast to a float32 working dtype.
    - `origin` `[3]`: the point the distances are taken from (r from |p'|^2 + |q'|^2 - 2 p'.q'
      with p' = P - origin, q' = Q - origin; see `_rs_block`), near the sources; default
      their mean. A field summed in parts (sources split among processes, `core.distributed`)
      equals the whole one to the rounding of the sum only where every part takes the same
      origin: the rounding of r, k x 1e-16 |p'| (1e-9 rad at a metre), moves with it.
    """
    unit = _unit(unit)
    k = TWO_PI / _wavelength(wavelength, unit)
    points = _tensor(points, "points", "a [S, 3] tensor")
    if points.ndim != 2 or points.shape[1] != 3 or points.shape[0] < 1:
        raise shape_error("points", "[S, 3]", points)
    s = points.shape[0]
    amplitude = _tensor(amplitude, "amplitude", f"a [{s}] tensor", complex_ok=True, like=points)
    if amplitude.shape != (s,):
        raise shape_error("amplitude", f"[{s}] complex numbers", amplitude, note="one per point")
    pixels = _tensor(pixels, "pixels", "a [P, 3] tensor", like=points)
    if pixels.ndim != 2 or pixels.shape[1] != 3 or pixels.shape[0] < 1:
        raise shape_error("pixels", "[P, 3]", pixels)
    normal = _tensor(normal, "normal", "a [3] or [S, 3] tensor", like=points)
    if normal.shape == (3,):
        normal = normal[None, :]
    if normal.ndim != 2 or normal.shape[1] != 3 or normal.shape[0] not in (1, s):
        raise shape_error("normal", ("[3]", f"[{s}, 3]"), normal)
    if opl is None:
        opl = torch.zeros(s, dtype=torch.float64, device=points.device)
    else:
        opl = _tensor(opl, "opl", f"a [{s}] tensor", like=points)
        if opl.shape != (s,):
            raise shape_error("opl", f"[{s}]", opl, note="one path per point")
        opl = opl.double()
    devices = {t.device for t in (points, amplitude, pixels, normal, opl)}
    if len(devices) > 1:
        raise ValueError(f"points, amplitude, pixels, normal, opl: expected tensors on one device, got {sorted(map(str, devices))}")
    real = torch.promote_types(torch.promote_types(points.dtype, pixels.dtype), amplitude.real.dtype)
    a = amplitude.to(_complex_dtype(real))
    grad = torch.is_grad_enabled() and any(t.requires_grad for t in (points, a, pixels, normal, opl))
    per_sources, per_pixels = huygens_blocks(s, pixels.shape[0], chunk, memory, grad)
    if origin is None:
        origin = points.detach().double().mean(0)
    else:
        origin = _tensor(origin, "origin", "a [3] tensor", like=points).detach().to(points.device, torch.float64)
        if origin.shape != (3,):
            raise shape_error("origin", "[3]", origin)
    if grad:
        return _Huygens.apply(points, a, normal, opl, pixels, (k, origin), per_sources, per_pixels)
    return _sum_blocks(points, a, normal, opl, pixels, (k, origin), per_sources, per_pixels)


def _blocks(s, n_pixels, per_sources, per_pixels, shared_normal):
    """The (source slice, normal slice, pixel slice) of every block."""
    for p0 in range(0, n_pixels, per_pixels):
        for q0 in range(0, s, per_sources):
            sources = slice(q0, q0 + per_sources)
            yield sources, slice(0, 1) if shared_normal else sources, slice(p0, p0 + per_pixels)


def _sum_blocks(points, a, normal, opl, pixels, k, per_sources, per_pixels):
    """The field at every pixel, block by block, into one preallocated result (no tensor
    outlives its block: allocating nothing long-lived between blocks keeps the C heap from
    fragmenting, which with per-block leftovers grows resident memory block by block)."""
    out = torch.zeros(pixels.shape[0], dtype=a.dtype, device=a.device)
    for q, n, p in _blocks(points.shape[0], pixels.shape[0], per_sources, per_pixels, normal.shape[0] == 1):
        out[p] += _rs_block(points[q], a[q], normal[n], opl[q], pixels[p], *k)
    return out


class _Huygens(torch.autograd.Function):
    """`_sum_blocks` with a backward pass that rebuilds each block's graph in turn (as
    torch.utils.checkpoint would per block, but with one graph node for the whole sum and
    the gradients accumulated into preallocated tensors, so neither pass leaves anything
    behind per block). First derivatives only."""

    @staticmethod
    def forward(ctx, points, a, normal, opl, pixels, k, per_sources, per_pixels):
        ctx.save_for_backward(points, a, normal, opl, pixels)
        ctx.settings = (k, per_sources, per_pixels)
        return _sum_blocks(points, a, normal, opl, pixels, k, per_sources, per_pixels)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        inputs = ctx.saved_tensors
        k, per_sources, per_pixels = ctx.settings
        need = ctx.needs_input_grad[:5]
        grads = [torch.zeros_like(t) if wanted else None for t, wanted in zip(inputs, need)]
        points, normal, pixels = inputs[0], inputs[2], inputs[4]
        for q, n, p in _blocks(points.shape[0], pixels.shape[0], per_sources, per_pixels, normal.shape[0] == 1):
            with torch.enable_grad():
                parts = [t[r].detach().requires_grad_(wanted) for t, r, wanted in zip(inputs, (q, q, n, q, p), need)]
                field = _rs_block(*parts, *k)
                wanted = [t for t, w in zip(parts, need) if w]
                found = iter(torch.autograd.grad(field, wanted, grad[p]))
            for i, r in enumerate((q, q, n, q, p)):
                if need[i]:
                    grads[i][r] += next(found)
        return (*grads, None, None, None)


# ------------------------------------------------------------------ measurements on intensity images

def _image(image):
    image = _tensor(image, "image", "a [H, W] tensor")
    if image.ndim != 2 or min(image.shape) < 2:
        raise shape_error("image", "[H, W] real numbers", image, note="H, W >= 2")
    return image


def _coordinates(image, pitch, center):
    """Pixel-centre coordinates (y [H, 1], x [1, W]) relative to `center` (scene units from the
    image centre; None: the intensity centroid)."""
    dy, dx = _pitch(pitch)
    h, w = image.shape
    y = (torch.arange(h, dtype=image.dtype, device=image.device) - (h - 1) / 2.0)[:, None] * dy
    x = (torch.arange(w, dtype=image.dtype, device=image.device) - (w - 1) / 2.0)[None, :] * dx
    if center is None:
        total = image.sum()
        if not total.item() > 0:
            raise ValueError("image: expected a positive total intensity to find its centroid, got "
                             f"{total.item():g}; pass center")
        cy, cx = (image * y).sum() / total, (image * x).sum() / total
    else:
        if isinstance(center, torch.Tensor):
            center = center.detach().reshape(-1).tolist()
        if not isinstance(center, (list, tuple)) or len(center) != 2:
            raise ValueError(f"center: expected a pair (y, x) in scene units from the image centre, got {center!r}")
        cy, cx = (_number(c, "center") for c in center)
    return y - cy, x - cx, (dy, dx)


def radial_profile(image, pitch, center=None, step=None):
    """The azimuthally averaged intensity of `image` `[H, W]` about `center` (a pair (y, x) in
    scene units from the image centre; default the intensity centroid): pixels are binned by
    the distance of their centres in rings `step` wide (default the smaller pitch).
    Returns (radius [n], profile [n]) for the n non-empty rings, each radius the mean of its
    pixels' distances (not the ring's middle), each value the mean of their intensities."""
    image = _image(image)
    y, x, (dy, dx) = _coordinates(image, pitch, center)
    step = min(dy, dx) if step is None else _number(step, "step", positive=True)
    r = torch.sqrt(y * y + x * x).reshape(-1)
    ring = torch.floor(r / step).long()
    count = torch.bincount(ring).to(image.dtype)
    radius = torch.bincount(ring, weights=r) if r.dtype == torch.float64 else torch.bincount(ring, weights=r.double()).to(image.dtype)
    value = torch.zeros_like(count).index_add_(0, ring, image.reshape(-1))
    full = count > 0
    return radius[full] / count[full], value[full] / count[full]


def first_dark_ring(image, pitch, center=None):
    """The radius (scene units) of the first minimum of the azimuthally averaged intensity
    out from its maximum, to sub-pixel accuracy: the first minimum of `radial_profile`
    locates it to a ring, then a least-squares cubic I = c0 + c1 t + c2 t^2 + c3 t^3 through
    the pixels themselves (each at its own distance t from the estimate) within 2 rings of it
    places the minimum, twice, re-centred on it. Fitting pixels, not ring means, avoids the
    uneven spread of distances within a ring; the cubic term takes up the asymmetry of the
    profile about its minimum, which biases a parabola's vertex (by 0.3 % for an Airy ring
    of 24 pixels' radius). ValueError if the profile has no minimum."""
    image = _image(image)
    y, x, (dy, dx) = _coordinates(image, pitch, center)
    step = min(dy, dx)
    radius, profile = (t.detach().double().cpu() for t in radial_profile(image, pitch, center))
    i = int(torch.argmax(profile))
    while i + 1 < len(profile) and profile[i + 1] <= profile[i]:
        i += 1
    if i + 1 >= len(profile) or i == 0:
        raise ValueError("image: expected a radial profile with a minimum (a dark ring) inside the image, found none")
    r = torch.sqrt(y * y + x * x).detach().double().cpu().reshape(-1)
    values = image.detach().double().cpu().reshape(-1)
    estimate = float(radius[i])
    for _ in range(2):
        near = (r - estimate).abs() < 2.0 * step
        t = (r[near] - estimate) / step  # centred and scaled, for a well-conditioned fit
        basis = torch.stack([torch.ones_like(t), t, t * t, t * t * t], dim=1)
        c = torch.linalg.lstsq(basis, values[near][:, None]).solution[:, 0].tolist()
        # the minimum of the cubic: c1 + 2 c2 t + 3 c3 t^2 = 0, the root where the curvature is positive
        if abs(3.0 * c[3]) < 1e-12 * abs(c[2]):
            shift = -c[1] / (2.0 * c[2]) if c[2] > 0 else None
        else:
            discriminant = c[2] * c[2] - 3.0 * c[1] * c[3]
            shift = (-c[2] + math.sqrt(discriminant)) / (3.0 * c[3]) if discriminant >= 0 else None
        if shift is None:
            break
        estimate += step * min(max(shift, -1.0), 1.0)
    return estimate


def encircled_energy(image, pitch, radius, center=None, supersample=32):
    """The share of the energy of `image` `[H, W]` inside a circle of `radius` (scene units)
    about `center` (as `radial_profile`), each pixel taken as uniform over its rectangle:
    pixels wholly inside count fully, those the circle crosses by the share of their
    `supersample` x `supersample` sub-pixel centres inside it. A 0-d tensor (differentiable
    with respect to the image)."""
    image = _image(image)
    radius = _number(radius, "radius", positive=True)
    if isinstance(supersample, bool) or not isinstance(supersample, int) or supersample < 1:
        raise ValueError(f"supersample: expected a positive integer, got {supersample!r}")
    y, x, (dy, dx) = _coordinates(image, pitch, center)
    y, x = y.detach().expand(image.shape), x.detach().expand(image.shape)
    near = torch.hypot(torch.clamp(y.abs() - dy / 2, min=0.0), torch.clamp(x.abs() - dx / 2, min=0.0))
    far = torch.hypot(y.abs() + dy / 2, x.abs() + dx / 2)
    cover = (far <= radius).to(image.dtype)
    crossed = (near < radius) & (far > radius)
    if bool(crossed.any()):
        offsets = (torch.arange(supersample, dtype=image.dtype, device=image.device) + 0.5) / supersample - 0.5
        sy = y[crossed][:, None, None] + offsets[None, :, None] * dy
        sx = x[crossed][:, None, None] + offsets[None, None, :] * dx
        cover[crossed] = (sy * sy + sx * sx <= radius * radius).to(image.dtype).mean(dim=(-2, -1))
    return (image * cover).sum() / image.sum()


def fringe_spacing(profile, pitch):
    """The period (scene units) of the fringes along a 1-D intensity `profile` sampled at
    `pitch`: the frequency that maximises the periodogram of the Hann-windowed, mean-removed
    profile. The periodogram's maximum is the least-squares (and maximum-likelihood) estimate
    of a single tone's frequency (D. C. Rife and R. R. Boorstyn, IEEE Trans. Inf. Theory 20,
    591 (1974)); the window keeps the DC term and the tone's negative-frequency image from
    pulling the peak. Found by a zero-padded FFT, then refined by evaluating the windowed
    discrete-time Fourier transform on ever finer grids about the peak, and a parabola.
    Needs 3 or more fringes in the profile; on a clean cos^2 pattern of 10 fringes the error
    is below 1e-5 of the period."""
    profile = _tensor(profile, "profile", "a [n] tensor")
    if profile.ndim != 1 or profile.shape[0] < 8:
        raise shape_error("profile", "[n] real numbers", profile, note="n >= 8")
    pitch = _number(pitch, "pitch", positive=True)
    v = profile.detach().double().cpu()
    n = v.shape[0]
    i = torch.arange(n, dtype=torch.float64)
    window = 0.5 - 0.5 * torch.cos(TWO_PI * (i + 0.5) / n)
    v = (v - v.mean()) * window
    pad = 16 * n
    power = torch.fft.rfft(v, n=pad).abs().square()
    first = int(math.ceil(2.5 * pad / n))  # beyond the window's main lobe about zero frequency (2 bins)
    if first >= power.shape[0] - 1 or not power[first:].max() > 0:
        raise ValueError("profile: expected a fringe pattern with 3 or more fringes, found no fringe frequency")
    f = (first + int(torch.argmax(power[first:]))) / pad  # cycles per sample
    half = 1.0 / pad

    def periodogram(freqs):
        return (torch.exp(-1j * TWO_PI * freqs[:, None] * i[None, :]) @ v.to(torch.complex128)).abs().square()

    for _ in range(8):
        freqs = f + torch.linspace(-half, half, 11, dtype=torch.float64)
        j = int(torch.argmax(periodogram(freqs)))
        f, half = float(freqs[j]), half / 5.0
    h = half  # the last grid's step (its half-width / 5)
    p0, p1, p2 = periodogram(torch.tensor([f - h, f, f + h], dtype=torch.float64)).tolist()
    curvature = p0 - 2.0 * p1 + p2
    if curvature < 0:
        f += 0.5 * h * (p0 - p2) / curvature
    return pitch / f
