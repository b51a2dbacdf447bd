"""The Blender file itself: an empty scene, its world, and lights."""
import bpy
import mathutils
import numpy as np

from ._common import array, new_object, rgba, scene_of
from ._io import configure_cycles

LIGHT_KINDS = ("POINT", "SUN", "AREA", "SPOT")


WORLD_STYLES = ("uniform", "studio")

# The studio world's brightness by elevation (sin of the angle above the horizon, -1 .. 1),
# as factors of the background colour: a dark floor, a bright horizon, a sky darkening
# toward the zenith. Soft panels of light (PANELS of them around the horizon, up to
# 1 + PANEL_GAIN as bright, between PANEL_LOW and PANEL_HIGH in elevation) give glass and
# mirrors something to reflect and refract besides a gradient.
STUDIO_RAMP = ((-1.0, 0.22), (-0.02, 0.42), (0.0, 1.0), (0.3, 0.72), (1.0, 0.5))
PANELS, PANEL_GAIN, PANEL_LOW, PANEL_HIGH = 4, 1.6, (0.02, 0.12), (0.55, 0.35)


def set_background(color=(0.0, 0.0, 0.0), strength=1.0, scene=None, style="uniform", up=(0.0, 0.0, 1.0)):
    """Give the scene a world (created if missing) whose background is linear RGB `color`
    times `strength`. Returns the World.

    style: 'uniform' (one colour everywhere) or 'studio': a procedural environment around
    `color` that lets clear glass and mirrors read as objects: by elevation along `up`
    (`STUDIO_RAMP`), a floor 0.22-0.42 x `color`, a horizon 1 x, a sky fading to 0.5 x at
    the zenith, and four soft panels of light around the horizon (up to 2.6 x). It is made of
    a handful of math nodes (no image, no sky model), not sampled as a light.
    The world's node tree then holds nodes named 'Elevation', 'Studio ramp' and 'Panels'.
    """
    if style not in WORLD_STYLES:
        raise ValueError(f"style: expected one of {', '.join(WORLD_STYLES)}, got {style!r}")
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
    base = rgba(color, "background")
    background.inputs["Color"].default_value = base
    background.inputs["Strength"].default_value = float(strength)
    world.node_tree.links.new(background.outputs["Background"], output.inputs["Surface"])
    world.color = base[:3]
    if style == "studio":
        _studio(world.node_tree, background, base, up)
        # Not sampled as a light (no importance map): the environment is smooth and dim beside
        # the scene's lights, rays that scatter find it anyway. Measured on the default scene
        # (640x480, 32 samples, no denoiser): about 20 % faster than with a 1024 px map, and
        # less grainy (mean deviation from the 5x5 median 0.0058 against 0.0075).
        world.cycles.sampling_method = "NONE"
    else:
        world.cycles.sampling_method = "AUTOMATIC"
    world["odak_style"] = style
    return world


def _studio(tree, background, base, up):
    """The studio environment's nodes, feeding `background`'s colour."""
    nodes, links = tree.nodes, tree.links
    up = np.asarray(array(up, "up", (3,), np.float64), dtype=np.float64)
    if not np.linalg.norm(up) > 0:
        raise ValueError(f"up: expected a non-zero direction, got {up.tolist()}")
    up = up / np.linalg.norm(up)
    side = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    side /= np.linalg.norm(side)
    front = np.cross(up, side)

    def node(kind, name, x, y, **settings):
        made = nodes.new(kind)
        made.name = made.label = name
        made.location = (x, y)
        for key, value in settings.items():
            setattr(made, key, value)
        return made

    def dot(name, axis, y):
        made = node("ShaderNodeVectorMath", name, -900, y, operation="DOT_PRODUCT")
        links.new(coordinates.outputs["Generated"], made.inputs[0])  # the world's Generated: the ray's direction
        made.inputs[1].default_value = tuple(float(v) for v in axis)
        return made.outputs["Value"]

    def math_node(operation, name, x, y, a, b=None, clamp=False):
        made = node("ShaderNodeMath", name, x, y, operation=operation, use_clamp=clamp)
        for socket, value in ((made.inputs[0], a), (made.inputs[1], b)):
            if value is None:
                continue
            if isinstance(value, (int, float)):
                socket.default_value = float(value)
            else:
                links.new(value, socket)
        return made.outputs["Value"]

    def window(name, x, y, value, edge):
        made = node("ShaderNodeMapRange", name, x, y, interpolation_type="SMOOTHSTEP", clamp=True)
        links.new(value, made.inputs["Value"])
        made.inputs["From Min"].default_value, made.inputs["From Max"].default_value = edge
        return made.outputs["Result"]

    coordinates = node("ShaderNodeTexCoord", "Direction", -1100, 0)
    elevation = dot("Elevation", up, 200)
    across, along = dot("Side", side, 0), dot("Front", front, -200)
    # By elevation: the ramp of colours (factors of the background colour).
    fraction = node("ShaderNodeMapRange", "Elevation 0..1", -700, 200)
    links.new(elevation, fraction.inputs["Value"])
    fraction.inputs["From Min"].default_value, fraction.inputs["From Max"].default_value = -1.0, 1.0
    ramp = node("ShaderNodeValToRGB", "Studio ramp", -500, 200)
    stops = ramp.color_ramp.elements
    while len(stops) < len(STUDIO_RAMP):
        stops.new(0.5)
    for stop, (height, factor) in zip(stops, STUDIO_RAMP):
        stop.position = (height + 1.0) / 2.0
        stop.color = (base[0] * factor, base[1] * factor, base[2] * factor, 1.0)
    links.new(fraction.outputs["Result"], ramp.inputs["Factor"])
    # Panels: ((1 + cos(PANELS azimuth)) / 2)^12 between two elevations, added as a gain.
    azimuth = math_node("ARCTAN2", "Azimuth", -700, -100, along, across)
    turn = math_node("COSINE", "Panel wave", -500, -100, math_node("MULTIPLY", "Panel count", -600, -100, azimuth, float(PANELS)))
    lobe = math_node("POWER", "Panel lobe", -300, -100, math_node("MULTIPLY_ADD", "Panel 0..1", -400, -100, turn, 0.5), 12.0)
    # (MULTIPLY_ADD's third input, the addend, is 0.5 too: set below.)
    height = math_node("MULTIPLY", "Panel height", -300, -300, window("Panel bottom", -500, -300, elevation, PANEL_LOW),
                       window("Panel top", -500, -450, elevation, PANEL_HIGH))
    gain = math_node("MULTIPLY_ADD", "Panels", -100, -200, math_node("MULTIPLY", "Panel mask", -200, -200, lobe, height),
                     PANEL_GAIN)
    nodes["Panels"].inputs[2].default_value = 1.0
    nodes["Panel 0..1"].inputs[2].default_value = 0.5
    lit = node("ShaderNodeVectorMath", "Studio colour", 100, 100, operation="SCALE")
    links.new(ramp.outputs["Color"], lit.inputs[0])
    links.new(gain, lit.inputs["Scale"])
    links.new(lit.outputs["Vector"], background.inputs["Color"])
    background.location = (150, 0)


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
