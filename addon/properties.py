"""Settings saved with the .blend: `Object.odak` (what an object is to the tracer) and
`Scene.odak` (how the scene is traced and drawn)."""
import math

import bpy
from bpy.props import (BoolProperty, EnumProperty, FloatProperty, FloatVectorProperty, IntProperty,
                       IntVectorProperty, PointerProperty, StringProperty)

# The core's glass catalogue (core.materials.GLASSES), listed here so that the panel draws
# without importing the core (and torch); a test keeps the two lists equal.
GLASSES = ("FUSED-SILICA", "N-BK7", "N-SF11")

ROLES = (
    ("NONE", "None", "Not part of the trace"),
    ("SOURCE", "Light source", "Emits rays from the object's origin along its local -Z axis"),
    ("ELEMENT", "Optical element", "A mesh that refracts, reflects or absorbs the rays that hit it"),
    ("DETECTOR", "Detector", "A plane (the object's local XY rectangle) that records the power of the rays "
                             "that hit it as an image"),
)
SOURCE_KINDS = (
    ("POINT", "Point", "Rays in every direction from the object's origin"),
    ("CONE", "Cone", "Rays filling a cone about the object's local -Z axis"),
    ("COLLIMATED", "Collimated", "Parallel rays along the local -Z axis from a rectangle about the origin"),
)
INTERACTIONS = (
    ("REFRACT", "Refract", "Glass: Snell's law, total internal reflection where it applies"),
    ("REFLECT", "Reflect", "A mirror"),
    ("ABSORB", "Absorb", "Stops the rays that hit it"),
)
MEDIA = (
    ("INDEX", "Index", "A constant index of refraction"),
    ("GLASS", "Glass", "A catalogue glass (Sellmeier equation; the source's wavelength picks the index)"),
)
# '//' (relative to the .blend) is allowed in file paths (an option of newer Blenders; absent in 4.2)
PATH_OPTIONS = ({"PATH_SUPPORTS_BLEND_RELATIVE"} if "is_path_supports_blend_relative" in bpy.types.Property.bl_rna.properties
                else set())
# Blender light types that show each source kind in the viewport, and the kind a light marked as a
# source starts as.
LIGHT_TYPES = {"POINT": "POINT", "CONE": "SPOT", "COLLIMATED": "SUN"}
KIND_OF_LIGHT = {"POINT": "POINT", "SPOT": "CONE", "SUN": "COLLIMATED", "AREA": "COLLIMATED"}


def _sync_light(self, context):
    """Keep a point, spot or sun light used as a source looking like it: type from the kind, spot cone
    from the angle (area lights are left alone)."""
    obj = self.id_data
    if not isinstance(obj, bpy.types.Object) or obj.type != "LIGHT" or self.role != "SOURCE" \
            or obj.data.type not in LIGHT_TYPES.values():
        return
    light = obj.data
    wanted = LIGHT_TYPES[self.source_kind]
    if light.type != wanted:
        light.type = wanted
        light = obj.data
    if light.type == "SPOT":
        light.spot_size = min(max(2.0 * self.cone_angle, math.radians(1.0)), math.pi)


class OdakObjectSettings(bpy.types.PropertyGroup):
    """What an object is to the tracer."""

    role: EnumProperty(name="Role", items=ROLES, default="NONE",
                       description="What the object is to the tracer")
    # --- source
    source_kind: EnumProperty(name="Kind", items=SOURCE_KINDS, default="CONE", update=_sync_light,
                              description="How the source emits its rays")
    rays: IntProperty(name="Rays", default=10000, min=1, soft_max=1000000,
                      description="How many rays the source emits")
    wavelength: FloatProperty(name="Wavelength", default=550.0, min=100.0, max=20000.0, soft_min=380.0,
                              soft_max=780.0, precision=1, description="Wavelength in nanometres")
    power: FloatProperty(name="Power", default=1.0, min=0.0, soft_max=100.0,
                         description="Power the source emits, shared evenly by its rays (watts)")
    cone_angle: FloatProperty(name="Cone Angle", default=math.radians(10.0), min=math.radians(0.01),
                              max=math.pi, subtype="ANGLE", update=_sync_light,
                              description="Half-angle of a cone source about its axis")
    beam_size: FloatVectorProperty(name="Beam Size", size=2, default=(0.5, 0.5), min=0.0, subtype="XYZ",
                                   unit="LENGTH", description="Width (local X) and height (local Y) of a "
                                                              "collimated source's rectangle")
    # --- element
    interaction: EnumProperty(name="Interaction", items=INTERACTIONS, default="REFRACT",
                              description="What happens to a ray that hits the element")
    medium: EnumProperty(name="Medium", items=MEDIA, default="INDEX",
                         description="Where a refracting element's index of refraction comes from")
    ior: FloatProperty(name="IOR", default=1.5, min=0.01, soft_min=1.0, soft_max=4.0, precision=4,
                       description="Index of refraction inside the element (the scene's ambient index outside)")
    glass: EnumProperty(name="Glass", items=[(g, g, f"{g} (Sellmeier)") for g in GLASSES], default="N-BK7",
                        description="Catalogue glass inside the element")
    # --- detector
    resolution: IntVectorProperty(name="Resolution", size=2, default=(256, 256), min=1, max=8192,
                                  description="Image width and height in pixels")


class OdakSceneSettings(bpy.types.PropertyGroup):
    """How the scene is traced, drawn and rendered, and what the last trace found."""

    draw_rays: IntProperty(name="Drawn Rays", default=500, min=0, soft_max=10000,
                           description="How many of the emitted rays (evenly spaced) are drawn with their "
                                       "whole paths; 0 draws none")
    ray_radius: FloatProperty(name="Ray Radius", default=0.005, min=1e-6, soft_max=0.1, precision=4,
                              subtype="DISTANCE", description="Radius of the drawn rays in the render")
    max_bounces: IntProperty(name="Max Bounces", default=16, min=1, max=1000,
                             description="Rays still travelling after this many surfaces are counted as lost")
    ambient_index: FloatProperty(name="Ambient Index", default=1.0, min=0.01, soft_max=4.0, precision=4,
                                 description="Index of refraction of the medium around the elements")
    rays_object: PointerProperty(name="Rays Object", type=bpy.types.Object,
                                 description="The object the last trace drew its rays into")
    render_path: StringProperty(name="Render Path", default="//odak_render.png", subtype="FILE_PATH", options=PATH_OPTIONS,
                                description="Image file the render writes (its extension picks the format)")
    render_samples: IntProperty(name="Samples", default=32, min=1, soft_max=4096,
                                description="Cycles samples per pixel")
    # --- the last trace (for the panel)
    traced: BoolProperty(name="Traced", default=False)
    last_rays: IntProperty(name="Rays", default=0)
    last_detected_rays: IntProperty(name="Detected Rays", default=0)
    last_segments: IntProperty(name="Drawn Segments", default=0)
    last_emitted_power: FloatProperty(name="Emitted Power", default=0.0)
    last_detected_power: FloatProperty(name="Detected Power", default=0.0)
    last_image_power: FloatProperty(name="Image Power", default=0.0)
    last_seconds: FloatProperty(name="Trace Time", default=0.0, unit="TIME_ABSOLUTE")
    last_total_seconds: FloatProperty(name="Operator Time", default=0.0, unit="TIME_ABSOLUTE")
    last_report: StringProperty(name="Last Report", default="")


classes = (OdakObjectSettings, OdakSceneSettings)


def register():
    for cls in classes:
        bpy.utils.register_class(cls)
    bpy.types.Object.odak = PointerProperty(type=OdakObjectSettings, name="Odak")
    bpy.types.Scene.odak = PointerProperty(type=OdakSceneSettings, name="Odak")


def unregister():
    del bpy.types.Scene.odak
    del bpy.types.Object.odak
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
