"""The Blender file itself: an empty scene, its world, and lights."""
import bpy
import mathutils
import numpy as np

from ._common import array, new_object, rgba, scene_of
from ._io import configure_cycles

LIGHT_KINDS = ("POINT", "SUN", "AREA", "SPOT")


def set_background(color=(0.0, 0.0, 0.0), strength=1.0, scene=None):
    """Give the scene a world (created if missing) whose background is linear RGB `color`
    times `strength`. Returns the World."""
    scene = scene_of(scene)
    world = scene.world
    if world is None:
        world = bpy.data.worlds.new("World")
        scene.world = world
    if world.node_tree is None:  # Blender before 5.0 creates worlds without nodes
        world.use_nodes = True
    nodes = world.node_tree.nodes
    nodes.clear()
    background = nodes.new("ShaderNodeBackground")
    output = nodes.new("ShaderNodeOutputWorld")
    output.location = (300, 0)
    background.inputs["Color"].default_value = rgba(color, "background")
    background.inputs["Strength"].default_value = float(strength)
    world.node_tree.links.new(background.outputs["Background"], output.inputs["Surface"])
    world.color = rgba(color, "background")[:3]
    return world


def empty_scene(background=(0.0, 0.0, 0.0), strength=1.0, samples=16, curve_shape="THICK_LINEAR"):
    """Reset Blender to an empty file: no objects, cameras, lights or materials (not even
    the default cube), one scene with a world of the given background.

    The scene renders with Cycles on the CPU (`samples`, denoiser off), colour management
    'Standard' (a linear value v shows as sRGB(v), so emission colours come out as given),
    no dither noise in 8-bit files, curves drawn as `curve_shape` ('THICK_LINEAR': round
    tubes along straight segments).
    Python references to datablocks made before the call become invalid. The factory
    startup file is loaded but the preferences are kept (inside Blender, add-ons stay on).
    Returns the scene.
    """
    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    scene = bpy.context.scene
    configure_cycles(scene, samples=samples)
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"
    scene.view_settings.exposure = 0.0
    scene.view_settings.gamma = 1.0
    scene.render.film_transparent = False
    scene.render.dither_intensity = 0.0  # 8-bit files hold the rendered values, not added noise
    scene.cycles_curves.shape = curve_shape
    set_background(background, strength, scene)
    return scene


def _track(direction):
    """Rotation (quaternion) turning an object's local -Z toward `direction`, +Y up where possible."""
    vector = mathutils.Vector(array(direction, "direction", (3,), np.float64).tolist())
    if vector.length == 0:
        raise ValueError("direction: expected a non-zero vector, got zeros")
    return vector.to_track_quat("-Z", "Y")


def add_light(kind="POINT", position=(0.0, 0.0, 0.0), direction=None, power=10.0, color=(1.0, 1.0, 1.0), size=0.1,
              name=None, collection=None):
    """A Blender light.

    kind: 'POINT', 'SUN', 'AREA' or 'SPOT' (or a `core.scene.Light`, whose fields are used).
    position `[3]`; direction `[3]`: where a sun, area or spot light shines (default
    toward the origin, or straight down if it sits there). power: watts (point, area,
    spot) or irradiance in W/m^2 (sun). color: linear RGB. size: the radius of a point
    or spot, the side of a square area light, a sun's angular diameter in radians.
    Returns the object (type 'LIGHT').
    """
    if not isinstance(kind, str):  # a core.scene.Light
        light = kind
        kind, position, power, color, size = light.kind, light.position, light.power, light.color, light.size
        direction = getattr(light, "direction", direction)
    kind = kind.upper()
    if kind not in LIGHT_KINDS:
        raise ValueError(f"kind: expected one of {', '.join(LIGHT_KINDS)}, got {kind!r}")
    position = array(position, "position", (3,), np.float64)
    if direction is None:
        direction = -position if np.any(position != 0) else np.array([0.0, 0.0, -1.0])
    data = bpy.data.lights.new(name or kind.lower(), kind)
    data.color = rgba(color)[:3]
    data.energy = float(power)
    if kind in ("POINT", "SPOT"):
        data.shadow_soft_size = float(size)
    elif kind == "AREA":
        data.shape = "SQUARE"
        data.size = float(size)
    else:
        data.angle = float(size)
    obj = new_object(name or kind.lower(), data, collection, kind="light")
    # matrix_world (not location / rotation) so that it reads right before a depsgraph update
    obj.matrix_world = mathutils.Matrix.Translation(position.tolist()) @ _track(direction).to_matrix().to_4x4()
    return obj
