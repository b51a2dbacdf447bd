"""Caustic designs in Blender: the designed system as a .blend, and Cycles' own caustics.

`write_blend(scene_toml, result, path)` builds the scene of a design's caustic.toml in
Blender exactly as `python -m odak_blender render caustic.toml` does (`build.build_scene`:
the slab, the receiver showing the core's traced caustic, the camera, lights and a few
drawn rays) and saves it as a .blend, atomically. It resets the open Blender file first
(as `build_scene` does): call it from the command line's process, not inside a Blender
session whose file matters.

`cycles_caustic(scene_toml)` renders the same design with Cycles' own caustics instead of
the core's image: Cycles' manifold next-event estimation (MNEE; `object.cycles.
is_caustics_caster` on the glass, `object.cycles.is_caustics_receiver` on the receiver,
`light.cycles.is_caustics_light` on the light), for a pixel by pixel comparison with the
core's caustic (benchmarks/cycles_caustics.py). The scene it builds (`cycles_caustic_scene`):

- the receiver: the detector's rectangle, a white diffuse (Lambertian) surface;
- the lens: the height field's exit face, an open sheet drawn from the spline (exact
  normals at the vertices, smooth shading) with a Glass BSDF of the glass's index at the
  source's wavelength, roughness 0. The slab's flat entry face and its walls are left out:
  the beam meets the entry face at normal incidence, where it is not deviated (only its
  Fresnel loss, about 4 % and the same everywhere, is missed). With the closed slab, MNEE
  finds no path at all through the flat entry face (measured in Blender 5.0.1: not one lit
  pixel, even for a flat slab), so the sheet alone is the caster;
- the light: a sun (Blender's distant light) of angular diameter 0, shining along the
  collimated source's direction, irradiance 1;
- the world black; no denoiser, no clamp; a box pixel filter one pixel wide;
- the camera: orthographic, on the lit side of the receiver (the side the light comes
  from, opposite to the detector's normal: a diffuse surface shows light only on the side
  it falls on), looking along the detector's normal with the detector's `up`, its frame the
  receiver's rectangle and its resolution the detector's. Blender's image then runs along
  -right; `cycles_caustic` flips it so that it reads as the detector's image does (row 0 at
  the `up` edge, columns along `right`).

Everything is built scaled by `scale` (CYCLES_SCALE, 0.01 Blender units per scene unit):
MNEE's solver works with fixed tolerances in Blender units, and with the receiver 300 units
from the lens it found no path (measured: a flat slab lit nothing at 300 units and was lit
at 30 or 3); the caustic does not depend on the scale otherwise.

The light: a sun of angle 0 gave the caustic closest to the core's (correlation 0.83 on the
64 px ring design); a point or spot light 5000 units away lit only 10 % of the receiver
(correlation 0.45), a 1-unit area light there 16 % (0.57).

Limits of MNEE seen here (measured, not a bug of this module): each light sample finds at
most one refracted path to the light (where several parts of the lens send light to one
point, the others are missed), and the concentration of light it renders stays below about
2 (as if its geometry factor were clamped there; we did not find it documented): on the
128 px ring design the brightest pixel is 1.92 times the unlensed irradiance where the
core's is 17.9 times, the ring is a broad band of clamped brightness,
and the receiver gets 36 % of the beam's power. More samples do not help (SSIM against the
core 0.721 at 16 samples, 0.722 at 256): the difference is bias, not noise.
"""
import math
import os
import tempfile
import time

import numpy as np
import torch

CYCLES_SCALE = 0.01  # Blender units per scene unit in the Cycles-caustics scene (module notes)
DRAW_RAYS = 24       # rays drawn in the .blend when the scene file's [render] gives no draw_rays


def load(scene_toml):
    """The `core.scene.Scene` of a scene file (its relative paths, heights.npy, from its folder)."""
    from core.scene_file import load_scene

    return load_scene(os.fspath(scene_toml))


def drawn_paths(scene, count, dtype=torch.float64):
    """The traced segments (`core.scene.Paths`) of `count` of the scene's rays, picked as
    `render` picks them (`Scene.drawn_rays`), traced on their own: a drawing costs `count`
    rays, not the whole beam. None for count 0."""
    from core.tracer import trace

    if not count:
        return None
    ids = scene.drawn_rays(int(count))
    if not len(ids):
        return None
    rays = scene.emit(dtype, "cpu", 0, int(ids.max()) + 1).select(ids)
    with torch.no_grad():
        return trace(scene, rays=rays, keep_paths=len(rays), dtype=dtype).paths


def picture_result(result, paths=None):
    """A `core.tracer.TraceResult` holding `result`'s detector image (and its per-wavelength
    images, where it has them) with `paths`: what `build.build_scene` draws. `result`: any
    object with `.image` `[H, W]` (a trace's result, or a `core.caustic.Design`)."""
    from core.tracer import TraceResult

    image = getattr(result, "image", None)
    if image is None:
        raise ValueError("result: expected a traced result with a detector image (result.image), got none")
    stats = dict(getattr(result, "stats", {}) or {})
    return TraceResult(image=torch.as_tensor(image).detach(), paths=paths, stats=stats,
                       spectral=getattr(result, "spectral", None))


def build(scene_toml, result, scene=None, draw_rays=None, resolution=None):
    """Reset Blender and build the design's scene (`build.build_scene`) with `result`'s image
    on the receiver and `draw_rays` drawn rays (default: the scene file's [render] draw_rays,
    else DRAW_RAYS). scene: the loaded `Scene` of `scene_toml` (loaded here if None).
    Returns build_scene's counts."""
    from . import build as builder

    scene = load(scene_toml) if scene is None else scene
    count = scene.render.get("draw_rays", DRAW_RAYS) if draw_rays is None else int(draw_rays)
    return builder.build_scene(scene, picture_result(result, drawn_paths(scene, count)), resolution=resolution)


def write_blend(scene_toml, result, path, scene=None, draw_rays=None):
    """Build the design's scene in Blender (`build`) and save it to `path` (.blend) atomically
    (a temporary file beside it, renamed over it when complete: `blender.save_blend`).

    scene_toml: the design's caustic.toml (heights.npy beside it); result: a trace of it whose
    `.image` is the caustic (e.g. `core.scene.trace(load_scene(scene_toml))`, or the design's
    `Design`); scene: the loaded Scene, if the caller has it. Returns `{'path': absolute path,
    'counts': what was built}`."""
    from . import blender

    counts = build(scene_toml, result, scene=scene, draw_rays=draw_rays)
    return {"path": blender.save_blend(path), "counts": counts}


# --- Cycles' own caustics (MNEE) -----------------------------------------------------------

def glass_bsdf_material(ior, name="caustic glass"):
    """A Glass BSDF (not the Principled BSDF of `blender.glass_material`): index `ior`,
    roughness 0, the closure MNEE walks through."""
    import bpy

    material = bpy.data.materials.new(name)
    if material.node_tree is None:
        material.use_nodes = True
    nodes, links = material.node_tree.nodes, material.node_tree.links
    nodes.clear()
    output = nodes.new("ShaderNodeOutputMaterial")
    glass = nodes.new("ShaderNodeBsdfGlass")
    glass.inputs["IOR"].default_value = float(ior)
    glass.inputs["Roughness"].default_value = 0.0
    links.new(glass.outputs["BSDF"], output.inputs["Surface"])
    material["odak_kind"] = "glass"
    return material


def _index(element, wavelength):
    material = element.material
    return float(material.index(wavelength)) if hasattr(material, "index") else float(material)


def _beam(scene):
    """(direction [3] float64 unit, wavelength nm) of the scene's collimated source."""
    from core.sources import CollimatedSource

    beams = [s for s in scene.sources if isinstance(s, CollimatedSource)]
    if len(beams) != 1 or len(scene.sources) != 1:
        raise ValueError(f"scene: expected one collimated source (a caustic design's beam), got "
                         f"{[type(s).__name__ for s in scene.sources]}")
    beam = beams[0]
    direction = beam.direction.detach().double().cpu().numpy()
    return direction / np.linalg.norm(direction), float(beam.wavelength)


def _sheet(surface, detail):
    """The exit face of a height-field slab as an open sheet (the same spline, no thickness)."""
    from core.surfaces.heightfield import Heightfield

    return Heightfield(surface.heights.detach(), surface.size, center=surface.center.detach(),
                       normal=surface.normal.detach(), up=surface.up.detach()).tessellate(detail)


def _detector_frame(detector):
    center = detector.center.detach().double().cpu().numpy()
    normal = detector.normal.detach().double().cpu().numpy()
    up = detector.up.detach().double().cpu().numpy()
    w, h = (float(v) for v in detector.size)
    return center, normal / np.linalg.norm(normal), up / np.linalg.norm(up), w, h


def cycles_caustic_scene(scene, samples=16, seed=0, detail=None, scale=CYCLES_SCALE):
    """Reset Blender and build the Cycles-caustics scene of a design (module notes).

    scene: the design's `Scene` (one collimated source, the height-field slab, a detector).
    detail: the sheet's grid intervals (default 4 per detector pixel along the longer
    side, at least 128, at most 1024: MNEE interpolates the vertex normals linearly inside
    each triangle, and a coarse mesh shows its triangles in the caustic). Other glass and
    mirror elements are built as `render` builds them (glass with the Glass BSDF, a caster
    too); absorbers are left out (a design's only absorber is the render's bench, which no
    ray reaches; measured: with it in the scene, even black, Cycles' caustic changed, its
    centroid moving 0.3 to 0.9 mm). Returns `{'scene', 'casters', 'receiver', 'light', 'camera'}` (bpy objects).
    """
    import bpy
    import mathutils

    from core.surfaces.heightfield import Heightfield

    from . import blender

    if scene.detector is None:
        raise ValueError("scene: expected a [detector] (the receiver), got none")
    direction, wavelength = _beam(scene)
    width, height = (int(v) for v in scene.detector.resolution)
    center, normal, up, w, h = _detector_frame(scene.detector)
    if not math.isclose(w / width, h / height, rel_tol=1e-9):
        raise ValueError(f"detector: expected square pixels, got {w / width:.6g} x {h / height:.6g}")
    if detail is None:
        detail = int(min(1024, max(128, 4 * max(width, height))))
    made = blender.empty_scene(background=(0.0, 0.0, 0.0), samples=samples)
    blender.configure_cycles(made, samples=samples, seed=seed, resolution=(width, height), denoise=False, clamp=0.0)
    made.cycles.sample_clamp_direct = 0.0
    made.cycles.caustics_refractive = True
    made.cycles.pixel_filter_type = "BOX"
    made.cycles.filter_width = 1.0
    shrink = mathutils.Matrix.Scale(float(scale), 4)
    casters = []
    for element in scene.elements:
        surface = getattr(element, "surface", None)
        if element.kind == "refract" and isinstance(surface, Heightfield):
            material = glass_bsdf_material(_index(element, wavelength), name=f"{element.name} glass")
            objects = [blender.add_tessellated(_sheet(surface, detail), name=element.name, material=material)]
        elif element.kind not in ("refract", "reflect"):
            continue  # absorbers (the render's bench) are left out: see the docstring
        else:
            objects = blender.add_element(element)
            if element.kind == "refract":
                for obj in objects:
                    obj.data.materials.clear()
                    material = glass_bsdf_material(_index(element, wavelength), name=f"{obj.name} glass")
                    obj.data.materials.append(material)
        for obj in objects:
            obj.matrix_world = shrink @ obj.matrix_world
            if element.kind == "refract":
                obj.cycles.is_caustics_caster = True
                casters.append(obj)
    receiver = blender.add_detector(scene.detector, None, name="receiver")
    receiver.data.materials.clear()
    receiver.data.materials.append(blender.diffuse_material((1.0, 1.0, 1.0), name="receiver white"))
    receiver.matrix_world = shrink @ receiver.matrix_world
    receiver.cycles.is_caustics_receiver = True
    light = blender.add_light("SUN", position=(-direction).tolist(), direction=direction.tolist(), power=1.0, size=0.0,
                              name="beam")
    light.data.cycles.is_caustics_light = True
    # The camera: just before the receiver on the side the light comes from, looking along the normal.
    gap = 0.01 * max(w, h)
    data = bpy.data.cameras.new("receiver camera")
    data.type = "ORTHO"
    data.sensor_fit = "HORIZONTAL" if width >= height else "VERTICAL"
    data.ortho_scale = float(scale) * (w if width >= height else h)
    data.clip_start, data.clip_end = 0.1 * gap * scale, 10.0 * gap * scale
    camera = bpy.data.objects.new("receiver camera", data)
    made.collection.objects.link(camera)
    right = np.cross(up, -normal)  # the camera's x: its -z looks along +normal, its y is `up`
    frame = np.eye(4)
    frame[:3, 0], frame[:3, 1], frame[:3, 2] = right, up, -normal
    frame[:3, 3] = (center - gap * normal) * scale
    camera.matrix_world = mathutils.Matrix(frame.tolist())
    made.camera = camera
    made.render.resolution_x, made.render.resolution_y = width, height
    made.render.pixel_aspect_x = made.render.pixel_aspect_y = 1.0
    return {"scene": made, "casters": casters, "receiver": receiver, "light": light, "camera": camera}


def cycles_caustic(scene_toml, samples=16, seed=0, detail=None, scale=CYCLES_SCALE, scene=None, exr=None,
                   threads=None):
    """Cycles' own caustic of a design (module notes): `(image, seconds)`.

    image: `[H, W]` float64, the receiver's radiance (the mean of the RGB channels; the light
    is white) in the detector's orientation (row 0 at its `up` edge, columns along its
    `right`), in Cycles' units (compare it at equal total power). seconds: Cycles' render
    alone (not the build). exr: where to keep the rendered OpenEXR (default: a temporary
    file, removed). threads: Cycles' threads (None: all cores)."""
    from . import blender

    scene = load(scene_toml) if scene is None else scene
    cycles_caustic_scene(scene, samples=samples, seed=seed, detail=detail, scale=scale)
    folder = None
    if exr is None:
        folder = tempfile.mkdtemp(prefix="odak-cycles-caustic-")
        exr = os.path.join(folder, "caustic.exr")
    try:
        clock = time.perf_counter()
        blender.render(exr, samples=samples, seed=seed, denoise=False, threads=threads)
        seconds = time.perf_counter() - clock
        pixels = blender.read_image(exr)
    finally:
        if folder is not None:
            for name in os.listdir(folder):
                os.unlink(os.path.join(folder, name))
            os.rmdir(folder)
    image = pixels[..., :3].astype(np.float64).mean(axis=2)[:, ::-1]
    return np.ascontiguousarray(image), seconds
