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


def _png_header(data):
    """(width, height, bit depth, colour type, interlace) of PNG file bytes, or None for another format."""
    if data[:8] != b"\x89PNG\r\n\x1a\n" or data[12:16] != b"IHDR":
        return None
    width, height, depth, colour, _, _, interlace = struct.unpack(">IIBBBBB", data[16:29])
    return width, height, depth, colour, interlace


def _paeth(a, b, c):
    p = a + b - c
    pa, pb, pc = np.abs(p - a), np.abs(p - b), np.abs(p - c)
    return np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, c))


def _decode_png16(data, width, height, channels):
    """The samples `[H, W, C]` uint16 of a non-interlaced 16-bit PNG (Pillow reduces colour
    ones to 8 bits): its IDAT chunks inflated and each row's filter undone."""
    chunks, position = [], 8
    while position < len(data):
        length, kind = struct.unpack(">I4s", data[position:position + 8])
        if kind == b"IDAT":
            chunks.append(data[position + 8:position + 8 + length])
        if kind == b"IEND":
            break
        position += 12 + length
    raw = np.frombuffer(zlib.decompress(b"".join(chunks)), np.uint8)
    stride, step = width * channels * 2, channels * 2
    raw = raw[:height * (stride + 1)].reshape(height, stride + 1)
    out = np.zeros((height, stride), np.int64)
    prior = np.zeros(stride, np.int64)
    for row in range(height):
        kind, line = raw[row, 0], raw[row, 1:].astype(np.int64)
        if kind == 0:
            current = line
        elif kind == 2:
            current = (line + prior) % 256
        elif kind == 1:
            current = np.cumsum(line.reshape(-1, step), axis=0).reshape(-1) % 256
        elif kind in (3, 4):
            current = line.copy()
            for x in range(0, stride, step):  # each pixel depends on the one to its left
                left = current[x - step:x] if x else np.zeros(step, np.int64)
                up = prior[x:x + step]
                if kind == 3:
                    current[x:x + step] = (line[x:x + step] + (left + up) // 2) % 256
                else:
                    corner = prior[x - step:x] if x else np.zeros(step, np.int64)
                    current[x:x + step] = (line[x:x + step] + _paeth(left, up, corner)) % 256
        else:
            raise ValueError(f"image: a PNG row with the unknown filter type {int(kind)}")
        out[row] = current
        prior = current
    pairs = out.reshape(height, width, channels, 2)
    return (pairs[..., 0] * 256 + pairs[..., 1]).astype(np.uint16)


def load_image(fn, normalizeby=0.0, torch_style=False):
    """Read an image file (PNG, JPEG, or any format Pillow reads) into a float32 tensor.

    The samples keep their stored values (0..255 for 8 bits, 0..65535 for 16-bit PNGs;
    no gamma or EXIF rotation is applied): `[H, W]` for a grey image, `[H, W, C]` with the
    channels in R, G, B (, A) order otherwise (palette images become RGB, or RGBA where
    they have transparency). `normalizeby` (not 0) divides every sample; `torch_style`
    puts the channels first, `[C, H, W]` (a grey image stays `[H, W]`). As Odak's
    `load_image`, which reads through OpenCV; this reads through Pillow, and decodes a
    16-bit colour PNG itself so that it keeps all 16 bits.
    """
    from PIL import Image

    try:
        with open(os.fspath(fn), "rb") as stream:
            data = stream.read()
    except (OSError, TypeError) as error:
        raise ValueError(f"fn: could not read an image file from {fn!r} ({error})") from None
    header = _png_header(data)
    if header is not None and header[2] == 16 and header[3] in (2, 4, 6) and header[4] == 0:
        width, height, _, colour, _ = header
        array = _decode_png16(data, width, height, {2: 3, 4: 2, 6: 4}[colour])
    else:
        import io

        try:
            picture = Image.open(io.BytesIO(data))
            picture.load()
        except Exception as error:  # Pillow raises many kinds for a file it cannot read
            raise ValueError(f"fn: {fn!r} is not an image file that can be read ({error})") from None
        mode = picture.mode
        if mode == "P":
            picture = picture.convert("RGBA" if "transparency" in picture.info else "RGB")
        elif mode == "PA":
            picture = picture.convert("RGBA")
        elif mode == "1":
            picture = picture.convert("L")
        elif mode in ("CMYK", "YCbCr", "LAB", "HSV"):
            picture = picture.convert("RGB")
        array = np.asarray(picture)
    image = torch.from_numpy(array.astype(np.float64)).float()
    if normalizeby != 0.0:
        image = image / float(normalizeby)
    if torch_style and image.ndim > 2:
        image = image.permute(2, 0, 1).contiguous()
    return image
