"""Colours for rays: wavelength to RGB, power to brightness. NumPy only, no bpy.

All colours here are *linear* RGB (Rec.709 / sRGB primaries, D65), which is what
Blender's colour attributes and shader inputs hold; Blender's view transform turns them
into display sRGB at render time.
"""
import numpy as np

# XYZ (CIE 1931, D65 white) to linear sRGB: IEC 61966-2-1:1999, the inverse of its
# RGB-to-XYZ matrix, as tabulated by B. Lindbloom (brucelindbloom.com, "RGB/XYZ Matrices").
_XYZ_TO_LINEAR_SRGB = np.array([
    [3.2404542, -1.5371385, -0.4985314],
    [-0.9692660, 1.8760108, 0.0415560],
    [0.0556434, -0.2040259, 1.0572252],
])


def _lobe(wavelength, mean, sigma_below, sigma_above):
    sigma = np.where(wavelength < mean, sigma_below, sigma_above)
    return np.exp(-0.5 * ((wavelength - mean) / sigma) ** 2)


def cie_xyz(wavelength):
    """CIE 1931 2-degree colour matching functions `[..., 3]` at wavelengths in nm.

    The multi-lobe piecewise-Gaussian fit of C. Wyman, P.-P. Sloan and P. Shirley,
    "Simple Analytic Approximations to the CIE XYZ Color Matching Functions",
    JCGT 2(2), 1-11 (2013), equation 2 (within a few percent of the tabulated CIE data).
    """
    w = np.asarray(wavelength, dtype=np.float64)
    x = 1.056 * _lobe(w, 599.8, 37.9, 31.0) + 0.362 * _lobe(w, 442.0, 16.0, 26.7) - 0.065 * _lobe(w, 501.1, 20.4, 26.2)
    y = 0.821 * _lobe(w, 568.8, 46.9, 40.5) + 0.286 * _lobe(w, 530.9, 16.3, 31.1)
    z = 1.217 * _lobe(w, 437.0, 11.8, 36.0) + 0.681 * _lobe(w, 459.0, 26.0, 13.8)
    return np.stack((x, y, z), axis=-1)


def wavelength_to_rgb(wavelength):
    """Linear RGB `[..., 3]` in [0, 1] of monochromatic light at wavelengths in nm.

    The hue is the CIE 1931 colour (Wyman-Sloan-Shirley fit above) in linear sRGB;
    spectral colours lie outside the sRGB gamut, so white is added until no channel is
    negative (desaturation toward the D65 white point), and the result is scaled to a
    largest channel of 1. Near the ends of the visible range the brightness fades as in
    D. Bruton's widely used approximation ("Color Science", 1996,
    http://www.physics.sfasu.edu/astro/color/spectra.html): a factor rising from 0.3 at
    380 nm to 1 at 420 nm and falling from 1 at 700 nm to 0.3 at 780 nm. Outside
    380-780 nm the colour is black. The fit's tails drift from the true spectral locus
    below 410 nm and above 640 nm, where the true chromaticity hardly changes (CIE 1931
    tables: x = 0.173-0.174 from 380 to 410 nm, 0.726-0.735 from 640 to 780 nm), so the
    hue is taken at the wavelength clamped to 410-640 nm.
    """
    w = np.asarray(wavelength, dtype=np.float64)
    rgb = cie_xyz(np.clip(w, 410.0, 640.0)) @ _XYZ_TO_LINEAR_SRGB.T
    rgb = rgb - np.minimum(rgb.min(axis=-1, keepdims=True), 0.0)
    rgb = rgb / np.maximum(rgb.max(axis=-1, keepdims=True), 1e-12)
    fade = np.where(w < 420.0, 0.3 + 0.7 * (w - 380.0) / 40.0, np.where(w > 700.0, 0.3 + 0.7 * (780.0 - w) / 80.0, 1.0))
    fade = np.where((w >= 380.0) & (w <= 780.0), fade, 0.0)
    return rgb * fade[..., None]


_TABLE_STEP = 0.05  # nm
_TABLE_START, _TABLE_STOP = 380.0, 780.0
_TABLE = None


def wavelength_to_rgb_fast(wavelength):
    """`wavelength_to_rgb` for large batches, float32 `[..., 3]`: the nearest entry of a
    table at 0.05 nm steps (worst channel error below 2e-3), 20-30x faster."""
    global _TABLE
    if _TABLE is None:
        count = int(round((_TABLE_STOP - _TABLE_START) / _TABLE_STEP)) + 1
        _TABLE = wavelength_to_rgb(np.linspace(_TABLE_START, _TABLE_STOP, count)).astype(np.float32)
    w = np.asarray(wavelength, dtype=np.float32)
    index = np.rint(np.clip((w - _TABLE_START) * (1.0 / _TABLE_STEP), 0, len(_TABLE) - 1)).astype(np.intp)
    out = np.take(_TABLE, index, axis=0)
    out[(w < _TABLE_START) | (w > _TABLE_STOP) | np.isnan(w)] = 0.0
    return out


def power_to_rgb(power, color=(1.0, 1.0, 1.0)):
    """Linear RGB `[..., 3]`: `color` scaled by power over the batch's largest power (0 to 1).

    Negative powers count as 0; an all-zero batch is black.
    """
    p = np.maximum(np.asarray(power, dtype=np.float64), 0.0)
    top = p.max() if p.size else 0.0
    scale = p / top if top > 0 else np.zeros_like(p)
    return scale[..., None] * np.asarray(color, dtype=np.float64)[:3]
