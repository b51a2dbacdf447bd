"""A traced core scene, built in Blender: elements, detector with its image, rays, camera, lights."""

from . import blender
from .blender import _color

_last = {}
DEFAULT_BACKGROUND = (0.3, 0.32, 0.36)  # the studio world's horizon colour (linear RGB)
DEFAULT_CLAMP = 4.0  # indirect samples clamped here: no white speckles of rare caustic paths


def build_scene(scene, result=None, resolution=None, ray_radius=None, detail=None):
    """Reset Blender and build `scene` (a `core.scene.Scene`) with the trace `result`.

    Every element is drawn from its own `drawables(detail)`: one object per piece, named
    by the piece (a lens: one closed solid per glass, 'achromat 1' and 'achromat 2' for a
    cemented doublet), with the piece's glass or the element's mirror or absorber material.
    resolution: `(W, H)` overriding the camera's. Returns counts of what was made
    ('elements': elements, 'objects': their Blender objects). The Blender scene holds
    exactly what the scene describes: no default cube, light or camera. What each element
    became (its objects, vertex and face counts, measured drawing error) is `last_drawn()`.

    From the scene's `render` settings: the world ('studio' by default, a procedural
    environment around `background` with its floor away from `world_up`, or 'uniform'),
    Cycles' denoiser (`denoise`, on by default) and indirect clamp (`clamp`, 4 by default),
    the detector's picture (`detector_image`: 'color' by wavelength, or 'intensity').
    """
    settings = scene.render
    background = settings.get("background", DEFAULT_BACKGROUND)
    made = blender.empty_scene(background=background, samples=settings.get("samples", 32))
    blender.set_background(background, scene=made, style=settings.get("world", "studio"), up=settings.get("world_up", (0.0, 0.0, 1.0)))
    blender.configure_cycles(made, samples=settings.get("samples", 32), seed=settings.get("seed", 0),
                             denoise=settings.get("denoise", True), clamp=settings.get("clamp", DEFAULT_CLAMP))
    counts = {"elements": 0, "objects": 0, "lights": 0, "ray segments": 0}
    drawn = {}
    for element in scene.elements:
        objects = blender.add_element(element, detail=detail)
        figures = drawn_figures(objects)
        figures["bound"] = getattr(getattr(element, "surface", None), "draw_error", None)  # the stated bound, if any
        drawn[_unique(drawn, element.name)] = figures
        counts["objects"] += len(objects)
        counts["elements"] += 1
    _last["drawn"] = drawn
    if scene.detector is not None:
        image = None
        if result is not None and result.image is not None:  # as detector.png shows it: by wavelength or grey
            image = _color.detector_picture(result, scene.sources, settings.get("detector_image", "color"))[0]
        blender.add_detector(scene.detector, image, name="detector")
        counts["detector"] = 1
    if result is not None and result.paths is not None and len(result.paths):
        radius = ray_radius or settings.get("ray_radius", 0.01)
        color_by = "wavelength" if result.paths.wavelength is not None and len({round(float(w), 3) for w in result.paths.wavelength[:1000]}) > 1 else "power"
        blender.add_ray_paths(result.paths, name="rays", color_by=color_by, radius=radius)
        counts["ray segments"] = len(result.paths)
    for light in scene.lights:
        blender.add_light(light)
        counts["lights"] += 1
    if scene.camera is not None:
        camera = scene.camera
        if resolution is not None:
            camera = type(camera)(resolution=tuple(resolution), fov=camera.fov, fov_axis=camera.fov_axis,
                                  camera_to_world=camera.camera_to_world)
        blender.add_camera(camera, name="camera", clip=(0.01, _far_clip(scene, camera)))
        counts["camera"] = 1
        _last["size"] = (camera.width, camera.height)
    return counts


def _far_clip(scene, camera, least=1000.0):
    """The camera's far clipping distance: 1.5 times the farthest corner of the elements' and
    the detector's boxes (infinite ones left out), and at least `least`."""
    import torch

    eye = torch.as_tensor(camera.camera_to_world, dtype=torch.float64)[:3, 3]
    corners = []
    for element in scene.elements:
        try:
            lo, hi = (torch.as_tensor(b, dtype=torch.float64).detach().cpu() for b in element.bounds())
        except (AttributeError, NotImplementedError):
            continue
        if bool(torch.isfinite(lo).all() and torch.isfinite(hi).all()):
            corners += [torch.stack([hi[i] if k >> i & 1 else lo[i] for i in range(3)]) for k in range(8)]
    if scene.detector is not None:
        corners += list(torch.as_tensor(scene.detector.corners(), dtype=torch.float64).detach().cpu().reshape(-1, 3))
    if not corners:
        return least
    return max(least, 1.5 * float((torch.stack(corners) - eye.cpu()).norm(dim=1).max()))


def drawn_figures(objects):
    """`{objects: [names], vertices: V, faces: F, max_distance: d or None}` of an element's
    Blender objects: V and F as the meshes hold them (after welding), d the largest measured
    distance of the drawn triangles from the true surface (`obj['odak_drawn_error']`) where a
    piece was drawn to an error bound, else None."""
    errors = [float(obj["odak_drawn_error"]) for obj in objects if "odak_drawn_error" in obj]
    meshes = [obj.data for obj in objects if obj.type == "MESH"]
    return {"objects": [obj.name for obj in objects],
            "vertices": sum(len(mesh.vertices) for mesh in meshes),
            "faces": sum(len(mesh.polygons) for mesh in meshes),
            "max_distance": max(errors) if errors else None}


def _unique(found, name):
    key, n = name, 2
    while key in found:
        key, n = f"{name} ({n})", n + 1
    return key


def last_drawn():
    """`{element name: drawn_figures(...) and 'bound'}` of the latest `build_scene` ({} before
    any); `bound` is the surface's stated `draw_error` (None for the surfaces drawn exactly)."""
    return dict(_last.get("drawn", {}))


def drawn_figure(drawn):
    """The build stage's text for the drawings' error, 'max drawn distance 3.1e-04' (the
    largest over the elements drawn to an error bound; '' where there are none)."""
    errors = [d["max_distance"] for d in drawn.values() if d["max_distance"] is not None]
    return f"max drawn distance {max(errors):.1e}" if errors else ""


def render_size():
    w, h = _last.get("size", (0, 0))
    return f"{w}x{h}"
