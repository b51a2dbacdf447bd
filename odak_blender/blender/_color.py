"""Colours for rays and detector images: wavelength to RGB, power to brightness. NumPy only, no bpy.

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


DETECTOR_MODES = ("color", "intensity")


def detector_rgb(images, wavelengths=None):
    """Linear RGB `[H, W, 3]` of detector images `[G, H, W]` (or one `[H, W]`) of power per
    pixel, image `g` of light of `wavelengths[g]` nm: each adds its power times its
    wavelength's colour (`wavelength_to_rgb`, largest channel 1 from 420 to 700 nm, dimmer
    toward 380 and 780 nm), so a channel of a pixel holds watts. A wavelength outside
    380-780 nm, which has no colour, counts as white. wavelengths None: grey (the power in
    every channel)."""
    images = np.asarray(images, dtype=np.float64)
    if images.ndim == 2:
        images = images[None]
    if wavelengths is None:
        return np.repeat(images.sum(0)[..., None], 3, axis=-1)
    colors = wavelength_to_rgb(np.asarray(wavelengths, dtype=np.float64).reshape(-1))
    colors[colors.max(axis=-1) == 0] = 1.0
    if colors.shape[0] != images.shape[0]:
        raise ValueError(f"wavelengths: expected one per image ({images.shape[0]}), got {colors.shape[0]}")
    return np.einsum("ghw,gc->hwc", images, colors)


def detector_picture(result, sources=(), mode="color"):
    """What `detector.png` shows of a trace's detector: `(pixels, scale, described)`.

    result: a `core.tracer.TraceResult` with an image; sources: the scene's sources (their
    wavelengths colour a trace that kept one image). mode 'color': each wavelength's power
    in its colour (`detector_rgb`) from the trace's per-wavelength images (`spectral`), or
    from its one image where all the sources share a wavelength; grey where the trace kept
    one image of several wavelengths (described['mode'] then says 'intensity'). 'intensity':
    the power alone, grey. pixels: `[H, W, 3]` linear RGB ('color') or `[H, W]`, divided by
    `scale`, the power per pixel (W/px) that shows at full brightness: the largest channel of
    any pixel (a pixel's power for grey), so the brightest pixel's brightest channel is 1.
    described: `{'mode', 'scale_w_per_px', 'wavelengths_nm'}` (the wavelengths given colours).
    """
    if mode not in DETECTOR_MODES:
        raise ValueError(f"mode: expected one of {', '.join(DETECTOR_MODES)}, got {mode!r}")
    image = np.asarray(result.image.detach().double().cpu(), dtype=np.float64)
    wavelengths, pixels = [], image
    if mode == "color":
        if result.spectral is not None:
            wavelengths = sorted(float(w) for w in result.spectral)
            stack = np.stack([np.asarray(result.spectral[w].detach().double().cpu()) for w in sorted(result.spectral)])
            pixels = detector_rgb(stack, wavelengths)
        elif len({float(s.wavelength) for s in sources}) == 1:
            wavelengths = [float(sources[0].wavelength)]
            pixels = detector_rgb(image, wavelengths)
    scale = float(pixels.max()) if pixels.size else 0.0
    shown = pixels / scale if scale > 0 else np.zeros_like(pixels)
    return shown, scale, {"mode": "color" if wavelengths else "intensity", "scale_w_per_px": scale,
                          "wavelengths_nm": [float(f"{w:.6g}") for w in wavelengths]}
