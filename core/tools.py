"""Odak's `learn.tools` functions used by the raytracing chapter: sampling, rotation, images."""
import os
import struct
import tempfile
import zlib

import numpy as np
import torch

from . import _checks

_AXES = {"X": 0, "Y": 1, "Z": 2}


def _rotation(angle, axis):
    """Rotation matrices `[k, 3, 3]` about one axis for angles `[k]` in degrees."""
    a = torch.deg2rad(angle)
    c, s = torch.cos(a), torch.sin(a)
    one, zero = torch.ones_like(a), torch.zeros_like(a)
    rows = {
        0: ((one, zero, zero), (zero, c, -s), (zero, s, c)),
        1: ((c, zero, s), (zero, one, zero), (-s, zero, c)),
        2: ((c, -s, zero), (s, c, zero), (zero, zero, one)),
    }[axis]
    return torch.stack([torch.stack(row, -1) for row in rows], -2)


def _axis_matrix(angle, axis):
    angle = _checks.as_tensor(angle, "angle")
    mats = _rotation(angle.reshape(-1), axis)
    return mats[0] if angle.numel() == 1 else mats


def rotmatx(angle):
    """Rotation matrix about X for an angle in degrees (`[3, 3]`, or `[k, 3, 3]` for `[k]`)."""
    return _axis_matrix(angle, 0)


def rotmaty(angle):
    """Rotation matrix about Y for an angle in degrees."""
    return _axis_matrix(angle, 1)


def rotmatz(angle):
    """Rotation matrix about Z for an angle in degrees."""
    return _axis_matrix(angle, 2)


def rotate_points(point, angles=[[0.0, 0.0, 0.0]], mode="XYZ", origin=[[0.0, 0.0, 0.0]], offset=[[0.0, 0.0, 0.0]]):
    """Rotate points about `origin`, then add `offset`.

    point `[3]` or `[m, 3]`; angles in degrees `[3]`, `[1, 3]` or one row per point
    `[m, 3]`; `mode` the order the axes are applied in ('XYZ': X first, `Rz @ Ry @ Rx`).
    Returns `(points [m, 3], rotx, roty, rotz)`, the matrices `[3, 3]` (or `[m, 3, 3]`
    for per-point angles). Differentiable with respect to points, angles, origin, offset.
    """
    point = _checks.points(point, "point")
    angles = _checks.points(angles, "angles", like=point)
    origin = _checks.points(origin, "origin", like=point)
    offset = _checks.points(offset, "offset", like=point)
    if not (isinstance(mode, str) and sorted(mode.upper()) == ["X", "Y", "Z"]):
        raise ValueError(f"mode: expected an order of the three axes such as 'XYZ' or 'ZYX', got {mode!r}")
    if angles.shape[0] not in (1, point.shape[0]):
        raise ValueError(f"angles: expected 1 or {point.shape[0]} rows (one per point), got {angles.shape[0]}")
    mats = [_rotation(angles[:, i], i) for i in range(3)]  # each [k, 3, 3]
    rotation = None
    for axis in mode.upper():
        m = mats[_AXES[axis]]
        rotation = m if rotation is None else m @ rotation
    local = (point - origin).unsqueeze(-1)
    rotated = (rotation @ local).squeeze(-1)
    squeeze = (lambda m: m[0]) if angles.shape[0] == 1 else (lambda m: m)
    return rotated + origin + offset, squeeze(mats[0]), squeeze(mats[1]), squeeze(mats[2])


def grid_sample(no=[10, 10], size=[100.0, 100.0], center=[0.0, 0.0, 0.0], angles=[0.0, 0.0, 0.0]):
    """`no[0] x no[1]` points on a plane, edges included, x-major order.

    The grid spans `size` in x and y at z = 0, is rotated by `angles` (degrees) about
    its centre and moved to `center`. Returns `(samples [no0*no1, 3], rotx, roty, rotz)`.
    """
    center = _checks.points(center, "center")
    size = _checks.as_tensor(size, "size", like=center).reshape(-1)
    if size.shape[0] != 2:
        raise _checks.shape_error("size", "[2]", size)
    try:
        n0, n1 = (int(v) for v in (no.tolist() if isinstance(no, torch.Tensor) else no))
    except (TypeError, ValueError):
        raise ValueError(f"no: expected two positive integers, got {no!r}") from None
    if n0 < 1 or n1 < 1:
        raise ValueError(f"no: expected two positive integers, got {no!r}")
    unit = torch.linspace(-0.5, 0.5, n0, dtype=center.dtype, device=center.device) if n0 > 1 else torch.zeros(1, dtype=center.dtype, device=center.device)
    x = unit * size[0]
    unit = torch.linspace(-0.5, 0.5, n1, dtype=center.dtype, device=center.device) if n1 > 1 else torch.zeros(1, dtype=center.dtype, device=center.device)
    y = unit * size[1]
    X, Y = torch.meshgrid(x, y, indexing="ij")
    samples = torch.stack((X.reshape(-1), Y.reshape(-1), torch.zeros_like(X.reshape(-1))), -1)
    return rotate_points(samples, angles=angles, offset=center)


def _png_bytes(array):
    """PNG file bytes for an `[H, W, C]` uint8 or uint16 array (C 1, 3 or 4)."""
    height, width, channels = array.shape
    depth = 16 if array.dtype == np.uint16 else 8
    colour = {1: 0, 2: 4, 3: 2, 4: 6}[channels]
    raw = array.astype(">u2" if depth == 16 else np.uint8).reshape(height, -1).view(np.uint8)
    body = np.concatenate([np.zeros((height, 1), np.uint8), raw.reshape(height, -1)], axis=1).tobytes()

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", width, height, depth, colour, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(body, 6)) + chunk(b"IEND", b"")


def image_to_array(image, cmin=0.0, cmax=255.0, color_depth=8):
    """Map `cmin..cmax` of an image tensor to the integer range of `color_depth` bits.

    Accepts HxW, HxWxC or CxHxW (C = 1, 3 or 4); returns a numpy `[H, W, C]` array.
    """
    if color_depth not in (8, 16):
        raise ValueError(f"color_depth: expected 8 or 16, got {color_depth!r}")
    if cmax <= cmin:
        raise ValueError(f"cmin, cmax: expected cmin < cmax, got {cmin} and {cmax}")
    array = image.detach().to("cpu", torch.float64).numpy() if isinstance(image, torch.Tensor) else np.asarray(image, np.float64)
    if array.ndim == 2:
        array = array[:, :, None]
    elif array.ndim == 3 and array.shape[0] in (1, 3, 4) and array.shape[2] not in (1, 3, 4):
        array = np.transpose(array, (1, 2, 0))
    if array.ndim != 3 or array.shape[2] not in (1, 3, 4):
        raise ValueError(f"image: expected HxW, HxWxC or CxHxW with C in 1, 3, 4; got shape {tuple(array.shape)}")
    top = 2 ** color_depth - 1
    scaled = np.clip((np.nan_to_num(array, nan=cmin) - cmin) / (cmax - cmin), 0.0, 1.0) * top
    return np.rint(scaled).astype(np.uint16 if color_depth == 16 else np.uint8)


def current_umask():
    """The process's file mode creation mask, read without changing it where the system shows it
    (Linux: /proc/self/status), else by setting and restoring it (`os.umask`)."""
    try:
        with open("/proc/self/status", "rb") as stream:
            for line in stream:
                if line.startswith(b"Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def default_file_mode():
    """The mode a new file gets from `open()`: 0o666 less the umask (0o644 under umask 022)."""
    return 0o666 & ~current_umask()


def write_atomic(filename, data):
    """Write bytes to a temporary file beside `filename`, then rename it into place.

    The file gets the user's normal mode (0o666 less the umask, `default_file_mode`), not the
    private 0o600 of the temporary file; an error removes the temporary file and leaves an
    existing `filename` as it was."""
    filename = os.fspath(filename)
    folder = os.path.dirname(os.path.abspath(filename))
    os.makedirs(folder, exist_ok=True)
    handle, temporary = tempfile.mkstemp(dir=folder, prefix=".tmp-", suffix=os.path.basename(filename))
    try:
        with os.fdopen(handle, "wb") as stream:
            stream.write(data)
            stream.flush()
            if hasattr(os, "fchmod"):
                os.fchmod(stream.fileno(), default_file_mode())
        if not hasattr(os, "fchmod"):
            os.chmod(temporary, default_file_mode())
        os.replace(temporary, filename)
    except BaseException:
        if os.path.exists(temporary):
            os.unlink(temporary)
        raise


def save_image(filename, image, cmin=0.0, cmax=255.0, color_depth=8):
    """Save an image tensor as a PNG file, `cmin..cmax` mapped to the full range of `color_depth` (8 or 16) bits.

    The file is written to a temporary name and renamed (`write_atomic`: an existing file is
    replaced only by a complete one; the mode follows the umask). Returns True.
    """
    if not str(filename).lower().endswith(".png"):
        raise ValueError(f"filename: expected a .png file name, got {filename!r}")
    write_atomic(filename, _png_bytes(image_to_array(image, cmin, cmax, color_depth)))
    return True
