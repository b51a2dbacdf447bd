"""A traced core scene, built in Blender: elements, detector with its image, rays, camera, lights."""

from . import blender

_last = {}


def build_scene(scene, result=None, resolution=None, ray_radius=None, detail=None):
    """Reset Blender and build `scene` (a `core.scene.Scene`) with the trace `result`.

    Every element is drawn from its own `drawables(detail)`: one object per piece, named
    by the piece (a lens: one closed solid per glass, 'achromat 1' and 'achromat 2' for a
    cemented doublet), with the piece's glass or the element's mirror or absorber material.
    resolution: `(W, H)` overriding the camera's. Returns counts of what was made
    ('elements': elements, 'objects': their Blender objects). The Blender scene holds
    exactly what the scene describes: no default cube, light or camera.
    """
    settings = scene.render
    blender.empty_scene(background=settings.get("background", (0.05, 0.05, 0.05)), samples=settings.get("samples", 32))
    counts = {"elements": 0, "objects": 0, "lights": 0, "ray segments": 0}
    for element in scene.elements:
        counts["objects"] += len(blender.add_element(element, detail=detail))
        counts["elements"] += 1
    if scene.detector is not None:
        image = None if result is None or result.image is None else result.image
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
        blender.add_camera(camera, name="camera")
        counts["camera"] = 1
        _last["size"] = (camera.width, camera.height)
    return counts


def render_size():
    w, h = _last.get("size", (0, 0))
    return f"{w}x{h}"
