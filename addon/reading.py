"""The marked objects of a Blender scene, read back into a core scene.

sources:   the object's world location; direction its local -Z axis (as Blender's lights and
           cameras point), the grid of a collimated source along its local X (width) and Y.
elements:  mesh objects, as core meshes of their evaluated triangles in world space
           (`odak_blender.blender.core_mesh_from_object`: modifiers and the transform applied);
           a lens (made by Add Lens: `obj.odak_lens.is_lens`) as a core `Lens` from its
           prescription, not its mesh: the first surface's vertex at the object's origin, light
           travelling along its local -Z axis (as a source emits), every length times the
           object's scale (which must be uniform).
detector:  one mesh object: the rectangle its local bounding box spans in the local XY plane,
           centred on the box, facing local +Z, image rows from local +Y (top) down, columns
           along local +X; `resolution` pixels.
Objects hidden in the viewport are left out. Nothing here changes the Blender scene.
"""
from dataclasses import dataclass, field
from typing import Optional

import numpy as np


class SceneError(ValueError):
    """The Blender scene cannot be traced as it stands; the message names the object and the fix."""


@dataclass
class Built:
    scene: object                      # core.scene.Scene
    sources: list = field(default_factory=list)
    elements: list = field(default_factory=list)
    detector: Optional[object] = None  # the Blender object


def marked(context, role):
    """Objects of the scene with `odak.role == role` that are visible in the view layer, by name."""
    view_layer = context.view_layer
    return sorted((o for o in context.scene.objects
                   if o.odak.role == role and o.visible_get(view_layer=view_layer)), key=lambda o: o.name)


def _world(obj):
    return np.array(obj.matrix_world, dtype=np.float64)


def _unit(vector, what, obj):
    length = float(np.linalg.norm(vector))
    if not np.isfinite(length) or length < 1e-12:
        raise SceneError(f"{obj.name!r}: its transform has no {what} (a zero scale?)")
    return vector / length


def source_from_object(obj, stack):
    settings = obj.odak
    world = _world(obj)
    position = world[:3, 3]
    direction = _unit(-world[:3, 2], "local -Z axis", obj)
    common = dict(rays=int(settings.rays), wavelength=float(settings.wavelength), power=float(settings.power))
    sources = stack.sources
    try:
        if settings.source_kind == "POINT":
            return sources.PointSource(position, **common)
        if settings.source_kind == "CONE":
            return sources.ConeSource(position, direction, half_angle=float(np.degrees(settings.cone_angle)), **common)
        up = _unit(world[:3, 1], "local Y axis", obj)
        return sources.CollimatedSource(position, direction, size=tuple(settings.beam_size), up=up, **common)
    except ValueError as error:
        raise SceneError(f"{obj.name!r} (source): {error}") from None


def _glass(obj, stack, name, what="glass"):
    """The core's glass for a name typed in the panel; a SceneError with its close matches if none."""
    try:
        return stack.materials.glass(name)
    except ValueError as error:
        text = str(error)
        text = text[len("glass: "):] if text.startswith("glass: ") else text
        raise SceneError(f"{obj.name!r}: {what}: {text}") from None


def _material(obj, stack):
    settings = obj.odak
    if settings.interaction != "REFRACT":
        return None
    if settings.medium == "GLASS":
        return _glass(obj, stack, settings.glass)
    if not settings.ior > 0:
        raise SceneError(f"{obj.name!r}: ior: expected a positive index of refraction, got {settings.ior:g}")
    return stack.materials.Constant(settings.ior)


def lens_frame(obj):
    """`(position [3], axis [3], up [3], scale)` of a lens object in world space: its origin, its
    local -Z and +Y axes (unit), and its uniform scale (SceneError where the scale is not uniform)."""
    world = _world(obj)
    lengths = np.linalg.norm(world[:3, :3], axis=0)
    scale = float(lengths.mean())
    if not np.isfinite(scale) or scale < 1e-12:
        raise SceneError(f"{obj.name!r}: its transform has no lens axis (a zero scale?)")
    if float(np.abs(lengths - scale).max()) > 1e-6 * scale:
        raise SceneError(f"{obj.name!r}: a lens needs a uniform scale, got {lengths[0]:g} x {lengths[1]:g} x "
                         f"{lengths[2]:g}: scale it evenly (or apply the scale and add the lens again)")
    return world[:3, 3], -world[:3, 2] / lengths[2], world[:3, 1] / lengths[1], scale


def lens_from_object(obj, stack):
    """A core `Lens` named after the object from its prescription (`obj.odak_lens`) and transform."""
    lens = obj.odak_lens
    position, axis, up, scale = lens_frame(obj)
    names = lens.glass_names()
    glasses = [_glass(obj, stack, name, f"glass {j + 1}") for j, name in enumerate(names)]
    surfaces = [{"radius": float(r) * scale} for r in lens.radii()]  # 0: flat, at any scale
    try:
        return stack.elements.Lens(obj.name, surfaces, [float(t) * scale for t in lens.thicknesses()], glasses,
                                   float(lens.diameter) * scale, position=position, axis=axis, up=up)
    except ValueError as error:
        text = str(error)
        text = text[len(obj.name) + 2:] if text.startswith(obj.name + ": ") else text
        raise SceneError(f"{obj.name!r} (lens): {text}") from None


def element_from_object(obj, stack, depsgraph, dtype):
    if obj.odak_lens.is_lens:
        return lens_from_object(obj, stack)
    if obj.type != "MESH":
        raise SceneError(f"{obj.name!r} is marked as an optical element but is a {obj.type.lower()} object, "
                         f"not a mesh: unmark it or use a mesh")
    mesh = stack.blender.core_mesh_from_object(obj, dtype=dtype, depsgraph=depsgraph)
    if len(mesh.faces) == 0:
        raise SceneError(f"{obj.name!r} is marked as an optical element but its mesh has no faces")
    return stack.scene.Element(obj.name, mesh, obj.odak.interaction.lower(), _material(obj, stack))


def detector_frame(obj):
    """`(center [3], normal [3], up [3], size (w, h))` in world space of a detector object."""
    world = _world(obj)
    box = np.array([tuple(corner) for corner in obj.bound_box], dtype=np.float64)
    low, high = box.min(axis=0), box.max(axis=0)
    center = world[:3, :3] @ ((low + high) / 2) + world[:3, 3]
    x_axis, y_axis = world[:3, 0], world[:3, 1]
    size = (float(np.linalg.norm(x_axis) * (high[0] - low[0])), float(np.linalg.norm(y_axis) * (high[1] - low[1])))
    normal = _unit(np.cross(x_axis, y_axis), "local XY plane", obj)
    return center, normal, _unit(y_axis, "local Y axis", obj), size


def detector_from_object(obj, stack):
    if obj.type != "MESH":
        raise SceneError(f"{obj.name!r} is marked as the detector but is a {obj.type.lower()} object, not a mesh "
                         f"(a plane)")
    center, normal, up, size = detector_frame(obj)
    if min(size) <= 0:
        raise SceneError(f"{obj.name!r} (detector): its local XY rectangle is {size[0]:g} x {size[1]:g}: expected a "
                         f"plane with a positive width and height")
    try:
        return stack.detector.Detector(center, normal, size, tuple(obj.odak.resolution), up=up)
    except ValueError as error:
        raise SceneError(f"{obj.name!r} (detector): {error}") from None


def core_scene(context, stack, dtype=None):
    """A `core.scene.Scene` of the marked objects (raises SceneError naming what is wrong)."""
    dtype = dtype or stack.torch.float32
    context.view_layer.update()  # world matrices of objects moved since the last redraw
    settings = context.scene.odak
    source_objects = marked(context, "SOURCE")
    element_objects = marked(context, "ELEMENT")
    detector_objects = marked(context, "DETECTOR")
    if not source_objects:
        raise SceneError("no light source: mark an object as a light source or add one (Odak > Sources)")
    if not element_objects and not detector_objects:
        raise SceneError("nothing for the rays to meet: mark an optical element or a detector (Odak > Elements, Detector)")
    if len(detector_objects) > 1:
        names = ", ".join(repr(o.name) for o in detector_objects)
        raise SceneError(f"{len(detector_objects)} objects are marked as the detector ({names}): the tracer takes one")
    if not settings.ambient_index > 0:
        raise SceneError(f"ambient index: expected a positive number, got {settings.ambient_index:g}")
    sources = [source_from_object(o, stack) for o in source_objects]
    depsgraph = context.evaluated_depsgraph_get()
    elements = [element_from_object(o, stack, depsgraph, dtype) for o in element_objects]
    detector = detector_from_object(detector_objects[0], stack) if detector_objects else None
    scene = stack.scene.Scene(sources, elements, detector=detector, ambient_index=float(settings.ambient_index),
                              max_bounces=int(settings.max_bounces), name=context.scene.name)
    return Built(scene, source_objects, element_objects, detector_objects[0] if detector_objects else None)
