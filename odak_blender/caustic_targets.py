"""Targets of caustic design: a picture the light of a designed lens should draw.

`load_target(spec, size)` takes a path to an image Pillow reads (PNG, JPEG, ...) or the
name of a built-in target, and returns the target as a `[size, size]` float64 array of
luminance in [0, 1], row 0 the picture's top. Colour becomes luminance (Rec. 709 weights
on the linear values: the picture's sRGB is decoded first), transparency is composited
over black (no light), the picture is cropped to its central square and resampled with
anti-aliasing (scikit-image's `transform.resize`).

The built-in targets are the pictures scikit-image ships inside its wheel (`skimage.data`;
nothing is downloaded) and a few drawn here. Bad input is a `TargetError` naming TARGET,
what was expected and what came, raised before any work.
"""
import os

import numpy as np

MIN_SIDE = 8  # a target smaller than this has no picture to draw
# name -> (what it is, how to make it)
BUILTIN = {
    "camera": ("the cameraman photograph (scikit-image)", lambda: _skimage("camera")),
    "astronaut": ("Eileen Collins, astronaut (scikit-image)", lambda: _skimage("astronaut")),
    "coins": ("Greek coins (scikit-image)", lambda: _skimage("coins")),
    "moon": ("the surface of the moon (scikit-image)", lambda: _skimage("moon")),
    "horse": ("a horse's silhouette (scikit-image)", lambda: _skimage("horse")),
    "text": ("printed text (scikit-image)", lambda: _skimage("text")),
    "ring": ("a bright ring on black, drawn here", lambda: _ring(256)),
    "square": ("one bright square off centre on black, drawn here", lambda: _square(256)),
}


class TargetError(ValueError):
    pass


def _skimage(name):
    from skimage import data

    return getattr(data, name)()


def _ring(n):
    y, x = np.mgrid[0:n, 0:n] / (n - 1) * 2 - 1
    r = np.hypot(x, y)
    return np.exp(-((r - 0.55) / 0.08) ** 2)


def _square(n):
    image = np.zeros((n, n))
    image[n // 5:n // 5 + n // 4, n // 2:n // 2 + n // 4] = 1.0
    return image


def _luminance(image):
    """[H, W] linear luminance in [0, 1] of an 8/16-bit or float image, grey, RGB or RGBA."""
    a = np.asarray(image)
    if a.dtype == bool:
        a = a.astype(np.float64)
    elif np.issubdtype(a.dtype, np.integer):
        a = a.astype(np.float64) / float(np.iinfo(a.dtype).max)
    else:
        a = a.astype(np.float64)
    alpha = None
    if a.ndim == 3:
        if a.shape[2] in (2, 4):
            alpha, a = a[..., -1], a[..., :-1]
        if a.shape[2] == 1:
            a = a[..., 0]
    a = np.clip(a, 0.0, 1.0)
    linear = np.where(a <= 0.04045, a / 12.92, ((a + 0.055) / 1.055) ** 2.4)  # sRGB decoding (IEC 61966-2-1)
    if linear.ndim == 3:
        linear = linear[..., :3] @ np.array([0.2126, 0.7152, 0.0722])  # Rec. 709 luminance
    return linear if alpha is None else linear * alpha


def _read(path):
    if not os.path.exists(path):
        raise TargetError(f"TARGET: no such file {path!r} (expected an image file or a built-in target: {', '.join(BUILTIN)})")
    if os.path.isdir(path):
        raise TargetError(f"TARGET: {path!r} is a folder; expected an image file")
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as picture:
            picture.load()
            if picture.mode in ("P", "PA", "CMYK", "YCbCr", "LAB", "HSV"):
                picture = picture.convert("RGBA")
            if picture.mode.startswith("I"):  # 16-bit grey (Pillow's "I;16" or "I"): full scale 65535
                return np.asarray(picture, dtype=np.float64) / 65535.0
            return np.asarray(picture)
    except UnidentifiedImageError:
        raise TargetError(f"TARGET: {path!r} is not an image Pillow can read (expected PNG, JPEG, ...)") from None
    except OSError as error:
        raise TargetError(f"TARGET: cannot read {path!r} ({error})") from None


def load_target(spec, size=256):
    """The target `[size, size]` (float64, luminance in [0, 1], its brightest pixel 1) of a
    file path or a built-in name; see the module notes."""
    if isinstance(size, bool) or not isinstance(size, int) or size < MIN_SIDE:
        raise TargetError(f"--size: expected an integer >= {MIN_SIDE}, got {size!r}")
    spec = os.fspath(spec)
    if spec in BUILTIN and not os.path.exists(spec):
        image = BUILTIN[spec][1]()
    else:
        image = _read(spec)
    image = np.asarray(image)
    if image.ndim not in (2, 3) or image.shape[0] == 0 or image.shape[1] == 0:
        raise TargetError(f"TARGET: expected a picture, got an array of shape {image.shape}")
    if min(image.shape[:2]) < MIN_SIDE:
        raise TargetError(f"TARGET: {image.shape[1]}x{image.shape[0]} pixels; expected at least {MIN_SIDE}x{MIN_SIDE}")
    light = _luminance(image)
    if not np.isfinite(light).all():
        raise TargetError("TARGET: the picture has values that are not finite numbers")
    h, w = light.shape
    side = min(h, w)
    top, left = (h - side) // 2, (w - side) // 2
    light = light[top:top + side, left:left + side]
    if side != size:
        from skimage.transform import resize

        light = resize(light, (size, size), order=1, anti_aliasing=side > size, mode="edge")
    light = np.clip(light, 0.0, None)
    peak = float(light.max())
    if not peak > 0:
        raise TargetError("TARGET: the picture is all black (no light to draw)")
    return light / peak


def describe():
    """Lines `name  what` of the built-in targets."""
    width = max(len(n) for n in BUILTIN)
    return [f"{name.ljust(width)}  {what}" for name, (what, _) in BUILTIN.items()]


__all__ = ["load_target", "TargetError", "BUILTIN", "describe", "MIN_SIDE"]
