"""Settings saved with the .blend: `Object.odak` (what an object is to the tracer),
`Object.odak_lens` (a lens's prescription, for objects made by Add Lens), `Scene.odak` (how the
scene is traced and drawn) and `Scene.odak_caustic` (what Design Caustic starts with)."""
import math

import bpy
from bpy.props import (BoolProperty, EnumProperty, FloatProperty, FloatVectorProperty, IntProperty,
                       IntVectorProperty, PointerProperty, StringProperty)

from . import deps, glasses


def search_glasses(self, context, edit_text):
    """The search list of a glass field: the core's catalogue (the 516 glasses of SCHOTT, OHARA
    and CDGM, and FUSED-SILICA), read without importing the core; see glasses.py."""
    return glasses.search(edit_text)


def glass_property(name="Glass", default="N-BK7", description="Catalogue glass inside the element", options=None):
    """A glass name: type to search the catalogue (name, maker, n_d, V_d; names that begin with the
    text first). Any text is kept (a search that has to match would run on every redraw); the panel
    marks a name the catalogue lacks, and the trace refuses it with the core's close matches."""
    return StringProperty(name=name, default=default, search=search_glasses, search_options={"SUGGESTION"},
                          description=description + " (type to search the SCHOTT, OHARA and CDGM catalogues)",
                          **({} if options is None else {"options": options}))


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
    glass: glass_property()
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


# A lens as Add Lens makes it: its prescription in the object's local frame. Light travels along the
# object's local -Z axis (as a source emits); the first surface's vertex is the object's origin.
LENS_DEFAULTS = dict(radius_1=1.311, radius_2=-0.8772, radius_3=-11.4594, thickness_1=0.3543, thickness_2=0.0984,
                     diameter=1.0, glass_1="N-BAF10", glass_2="N-SF10")  # a 1" f = 50 mm achromat, scaled to 1


class OdakLensSettings(bpy.types.PropertyGroup):
    """A lens's prescription (in the object's local units, scaled with a uniform object scale) and its
    first-order properties at 587.6 nm, computed by the core when the lens was made."""

    is_lens: BoolProperty(name="Lens", default=False,
                          description="The object is a lens: the trace builds it from this prescription and the "
                                      "object's transform, not from its mesh")
    cemented: BoolProperty(name="Cemented Doublet", default=False,
                           description="Three surfaces and two glasses (else a singlet: two surfaces, one glass)")
    radius_1: FloatProperty(name="R1", default=0.0, precision=4, description="Signed radius of curvature of the "
                            "first surface (positive: its centre lies on the side the light goes to; 0: flat)")
    radius_2: FloatProperty(name="R2", default=0.0, precision=4, description="Signed radius of the second surface")
    radius_3: FloatProperty(name="R3", default=0.0, precision=4, description="Signed radius of the third surface "
                            "(a cemented doublet)")
    thickness_1: FloatProperty(name="T1", default=0.0, min=0.0, precision=4,
                               description="Centre thickness between the first and second surfaces")
    thickness_2: FloatProperty(name="T2", default=0.0, min=0.0, precision=4,
                               description="Centre thickness between the second and third surfaces")
    diameter: FloatProperty(name="Diameter", default=0.0, min=0.0, precision=4,
                            description="Clear diameter of every surface and of the edge")
    glass_1: glass_property("Glass 1", "", "Glass between the first and second surfaces")
    glass_2: glass_property("Glass 2", "", "Glass between the second and third surfaces")
    efl: FloatProperty(name="EFL", default=0.0, precision=4, description="Effective focal length at 587.6 nm")
    bfl: FloatProperty(name="BFL", default=0.0, precision=4,
                       description="Back focal distance at 587.6 nm: last vertex to the rear focus")
    ffl: FloatProperty(name="FFL", default=0.0, precision=4,
                       description="Front focal distance at 587.6 nm: first vertex to the front focus")
    f_number: FloatProperty(name="f-number", default=0.0, precision=3, description="EFL / diameter")

    def radii(self):
        return [self.radius_1, self.radius_2] + ([self.radius_3] if self.cemented else [])

    def thicknesses(self):
        return [self.thickness_1] + ([self.thickness_2] if self.cemented else [])

    def glass_names(self):
        return [self.glass_1] + ([self.glass_2] if self.cemented else [])


# ------------------------------------------------------------------ caustic design (Design Caustic)
# The built-in targets of odak_blender.caustic_targets (read without torch: that module needs numpy only).
CAUSTIC_BUILTINS = tuple(deps.vendored("odak_blender.caustic_targets").BUILTIN.items())
CAUSTIC_TARGETS = (("FILE", "Image File", "The picture in the image file chosen below"),) + tuple(
    (name, name.capitalize(), f"Built-in target: {what}") for name, (what, _) in CAUSTIC_BUILTINS)
# The core's proportions (core.caustic: a 50 mm lens, receiver 300 mm away, 5 mm thick) for Blender's
# default 2 m plane; lengths are the scene's (the design has no scale of its own).
CAUSTIC_DEFAULTS = dict(target="FILE", filepath="", resolution=128, steps=50, rays=50_000, grid=64, distance=12.0,
                        thickness=0.2, glass="N-BK7")


def caustic_properties(operator=False):
    """The settings of a caustic design, as annotations: shared by `Scene.odak_caustic` (what the panel
    shows and the button starts with) and the Design Caustic operator (`operator`: not remembered
    between calls; what is not given comes from the scene's settings when it is invoked)."""
    skip = {"SKIP_SAVE"} if operator else set()
    d = CAUSTIC_DEFAULTS
    return {
        "target": EnumProperty(name="Target", items=CAUSTIC_TARGETS, default=d["target"], options=skip,
                               description="The picture the lens's light draws: an image file or a built-in one"),
        "filepath": StringProperty(name="Image", default=d["filepath"], subtype="FILE_PATH",
                                   options=skip | PATH_OPTIONS,
                                   description="Image file of the target (PNG, JPEG, ...: its luminance, the central "
                                               "square)"),
        "resolution": IntProperty(name="Resolution", default=d["resolution"], min=8, soft_max=512, options=skip,
                                  description="Pixels along each side of the target and of the receiver's image"),
        "steps": IntProperty(name="Steps", default=d["steps"], min=0, soft_max=1000, options=skip,
                             description="Adam steps through the refracting trace after the optimal-transport "
                                         "start (0: the start alone)"),
        "rays": IntProperty(name="Rays per Step", default=d["rays"], min=1, soft_max=1_000_000, options=skip,
                            description="Rays traced in each step (fresh, jittered); the final image uses as many"),
        "grid": IntProperty(name="Grid", default=d["grid"], min=4, soft_max=256, options=skip,
                            description="Control heights along each side of the height-field face"),
        "distance": FloatProperty(name="Distance", default=d["distance"], min=0.0, soft_max=100.0, precision=4,
                                  subtype="DISTANCE", options=skip,
                                  description="From the plane to the receiver along the plane's local +Z axis"),
        "thickness": FloatProperty(name="Thickness", default=d["thickness"], min=0.0, soft_max=10.0, precision=4,
                                   subtype="DISTANCE", options=skip,
                                   description="The slab's thinnest: its flat entry face lies this far below the "
                                               "plane"),
        "glass": glass_property(default=d["glass"], description="Catalogue glass of the lens", options=skip),
    }


class OdakCausticSettings(bpy.types.PropertyGroup):
    """What Design Caustic starts with (the panel's Caustic Lens box)."""

    __annotations__ = caustic_properties()


classes = (OdakObjectSettings, OdakLensSettings, OdakSceneSettings, OdakCausticSettings)


def register():
    for cls in classes:
        bpy.utils.register_class(cls)
    bpy.types.Object.odak = PointerProperty(type=OdakObjectSettings, name="Odak")
    bpy.types.Object.odak_lens = PointerProperty(type=OdakLensSettings, name="Odak Lens")
    bpy.types.Scene.odak = PointerProperty(type=OdakSceneSettings, name="Odak")
    bpy.types.Scene.odak_caustic = PointerProperty(type=OdakCausticSettings, name="Odak Caustic")


def unregister():
    del bpy.types.Scene.odak_caustic
    del bpy.types.Scene.odak
    del bpy.types.Object.odak_lens
    del bpy.types.Object.odak
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
