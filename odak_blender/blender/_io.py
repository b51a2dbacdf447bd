"""Headless Cycles rendering and .blend files, every output written atomically.

Each writer produces a temporary file in the destination's own folder (same file
system) and renames it over the destination with `os.replace` only once it is complete,
so a failed or interrupted run leaves an existing good file untouched. The file gets the
user's normal mode (0o666 less the umask), as Blender's own writer gives it.
"""
import contextlib
import os
import tempfile

import bpy
import numpy as np

from core.tools import default_file_mode

from ._common import scene_of

IMAGE_FORMATS = {".png": "PNG", ".exr": "OPEN_EXR", ".jpg": "JPEG", ".jpeg": "JPEG", ".tif": "TIFF",
                 ".tiff": "TIFF", ".bmp": "BMP", ".hdr": "HDR", ".webp": "WEBP"}


@contextlib.contextmanager
def atomic_path(path, create=False):
    """Yield a temporary path beside `path`; on success rename it to `path`, on any
    error remove it (and any Blender backup `.blend1` of it) and re-raise. The file is given
    the mode a new file gets under the umask (`core.tools.default_file_mode`) before the rename.

    create: leave an empty temporary file in place (else the path does not exist yet).
    """
    path = os.path.abspath(os.fspath(path))
    folder, base = os.path.split(path)
    os.makedirs(folder, exist_ok=True)
    root, ext = os.path.splitext(base)
    handle, temporary = tempfile.mkstemp(dir=folder, prefix=f".{root}.", suffix=f".tmp{ext}")
    os.close(handle)
    if not create:
        os.unlink(temporary)
    try:
        yield temporary
        if not os.path.isfile(temporary) or os.path.getsize(temporary) == 0:
            raise RuntimeError(f"{path}: the writer produced no file")
        os.chmod(temporary, default_file_mode())
        os.replace(temporary, path)
    finally:
        for leftover in (temporary, temporary + "1"):
            if os.path.exists(leftover):
                os.unlink(leftover)


def configure_cycles(scene=None, samples=16, seed=0, resolution=None, denoise=False, threads=None, clamp=None):
    """Cycles on the CPU with `samples` per pixel, noise `seed`, `resolution` (W, H) at
    100 %, the denoiser off unless asked. threads: a fixed count (None: all cores).
    denoise: True: OpenImageDenoise (shipped with Blender, runs on the CPU) after the last
    sample, guided by albedo and normal passes; False: off; None: as the scene has it.
    clamp: the brightest an indirect sample may be (Cycles' `sample_clamp_indirect`, which
    removes the white speckles of rare caustic paths; 0 is no clamp); None: as it is."""
    scene = scene_of(scene)
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = int(samples)
    scene.cycles.seed = int(seed)
    scene.cycles.use_animated_seed = False
    if denoise is not None:
        scene.cycles.use_denoising = bool(denoise)
        if denoise:
            scene.cycles.denoiser = "OPENIMAGEDENOISE"
            scene.cycles.denoising_input_passes = "RGB_ALBEDO_NORMAL"
            scene.cycles.denoising_prefilter = "FAST"  # as clean as ACCURATE here, a third of the passes
    if clamp is not None:
        scene.cycles.sample_clamp_indirect = float(clamp)
    scene.cycles.use_adaptive_sampling = False
    if resolution is not None:
        width, height = (int(v) for v in resolution)
        if width < 1 or height < 1:
            raise ValueError(f"resolution: expected two positive integers (W, H), got {resolution!r}")
        scene.render.resolution_x, scene.render.resolution_y = width, height
    scene.render.resolution_percentage = 100
    if threads is not None:
        scene.render.threads_mode = "FIXED"
        scene.render.threads = int(threads)
    return scene


def _write_render(scene, filepath):
    """Render `scene` with Cycles and write the still to `filepath` (the file format is set already)."""
    scene.render.filepath = filepath
    bpy.ops.render.render(write_still=True, scene=scene.name)


def render(path, samples=16, seed=0, resolution=None, denoise=None, scene=None, threads=None):
    """Render the scene's camera view with Cycles on the CPU and write it to `path`, atomically.

    path: the image file; its extension picks the format (.png 8-bit RGBA, .exr
    float32, .jpg, .tif, ...). samples, seed, resolution (W, H), denoise, threads: see
    `configure_cycles` (denoise None: as the scene has it, off after `empty_scene`, on in a
    scene made by `build_scene`). Returns the absolute path.
    """
    scene = configure_cycles(scene, samples, seed, resolution, denoise, threads)
    if scene.camera is None:
        raise ValueError("scene: expected a camera to render from (add_camera), got none")
    ext = os.path.splitext(os.fspath(path))[1].lower()
    if ext not in IMAGE_FORMATS:
        raise ValueError(f"path: expected an image extension ({', '.join(sorted(IMAGE_FORMATS))}), got {os.fspath(path)!r}")
    settings = scene.render.image_settings
    settings.file_format = IMAGE_FORMATS[ext]
    if ext == ".exr":
        settings.color_depth = "32"
    old_path, old_extension = scene.render.filepath, scene.render.use_file_extension
    scene.render.use_file_extension = False
    try:
        with atomic_path(path) as temporary:
            _write_render(scene, temporary)
    finally:
        scene.render.filepath, scene.render.use_file_extension = old_path, old_extension
    return os.path.abspath(os.fspath(path))


def read_image(path):
    """Pixels of an image file as float32 `[H, W, 4]`, row 0 at the top (values as stored:
    display-encoded for 8-bit files, linear for EXR). The image datablock is removed again."""
    image = bpy.data.images.load(os.fspath(path), check_existing=False)
    try:
        width, height = image.size
        pixels = np.empty(width * height * image.channels, dtype=np.float32)
        image.pixels.foreach_get(pixels)
        pixels = pixels.reshape(height, width, image.channels)[::-1]
        if image.channels != 4:
            full = np.ones((height, width, 4), dtype=np.float32)
            full[..., :image.channels] = pixels
            pixels = full
        return np.ascontiguousarray(pixels)
    finally:
        bpy.data.images.remove(image)


def _write_blend(filepath, compress):
    bpy.ops.wm.save_as_mainfile(filepath=filepath, copy=True, compress=compress)


def save_blend(path, compress=False):
    """Save the open Blender file to `path` atomically (a copy: the session's own file path
    is unchanged; no `.blend1` backup is left). Images are kept only if packed or on disk.
    Returns the absolute path."""
    path = os.fspath(path)
    if not path.endswith(".blend"):
        raise ValueError(f"path: expected a file name ending in .blend, got {path!r}")
    with atomic_path(path) as temporary:
        _write_blend(temporary, bool(compress))
    return os.path.abspath(path)


def open_blend(path):
    """Open a .blend file (replacing the open one; earlier Python references to its
    datablocks become invalid). Returns the file's active scene."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"path: no .blend file at {path!r}")
    bpy.ops.wm.open_mainfile(filepath=path)
    return bpy.context.scene
