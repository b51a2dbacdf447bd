"""The panel's operators. Each checks its input before it changes anything, reports what was
wrong with `self.report({'ERROR'}, ...)` and returns CANCELLED; every one that changes the
scene pushes an undo step."""
import math
import os
import time

import bmesh
import bpy
import numpy as np
from bpy.props import (BoolProperty, EnumProperty, FloatProperty, FloatVectorProperty, IntProperty, IntVectorProperty,
                       StringProperty)

from . import deps, drawing, reading
from .properties import (KIND_OF_LIGHT, LENS_DEFAULTS, LIGHT_TYPES, MEDIA, PATH_OPTIONS, ROLES, SOURCE_KINDS,
                         glass_property)

UNDO = {"REGISTER", "UNDO"}


def _fail(operator, message):
    operator.report({"ERROR"}, message)
    return {"CANCELLED"}


def _stack_or_report(operator, context):
    try:
        return deps.stack(context)
    except deps.MissingTorch as error:
        operator.report({"ERROR"}, str(error))
        return None


def _place(context, obj, linked=False):
    """Link a new object into the active collection (unless `linked`) at the 3D cursor, selected and
    active alone."""
    if not linked:
        (context.collection or context.scene.collection).objects.link(obj)
    obj.location = context.scene.cursor.location
    for other in context.selected_objects:
        other.select_set(False)
    obj.select_set(True)
    context.view_layer.objects.active = obj
    return obj


def _unmark_other_detectors(context, keep):
    others = [o for o in context.scene.objects if o.odak.role == "DETECTOR" and o is not keep]
    for other in others:
        other.odak.role = "NONE"
    return others


def _check_source(rays, wavelength, power, cone_angle, kind):
    if rays < 1:
        return f"rays: expected a positive integer, got {rays}"
    if not 100.0 <= wavelength <= 20000.0:
        return f"wavelength: expected nanometres in 100..20000, got {wavelength:g}"
    if not power >= 0:
        return f"power: expected a non-negative number, got {power:g}"
    if kind == "CONE" and not 0 < cone_angle <= math.pi:
        return f"cone angle: expected a half-angle in (0, 180] degrees, got {math.degrees(cone_angle):g}"
    return None


def _mesh_object(name, bm):
    mesh = bpy.data.meshes.new(name)
    bm.to_mesh(mesh)
    bm.free()
    return bpy.data.objects.new(name, mesh)


def _quad(blender, name, width, height, uv=False):
    """A `width x height` rectangle in the local XY plane, centred, facing +Z (UVs: u along +X, v along +Y)."""
    w, h = width / 2, height / 2
    corners = np.array([[-w, -h, 0], [w, -h, 0], [w, h, 0], [-w, h, 0]], dtype=np.float32)
    return bpy.data.objects.new(name, blender.quad_mesh(name, corners, uv=uv))


class ODAK_OT_mark(bpy.types.Operator):
    """Mark the selected objects as light sources, optical elements or the detector (or unmark them)"""

    bl_idname = "odak.mark"
    bl_label = "Mark Selected"
    bl_options = UNDO

    role: EnumProperty(name="Role", items=ROLES, default="SOURCE")

    def execute(self, context):
        selected = list(context.selected_objects)
        if not selected:
            return _fail(self, "nothing selected: select the objects to mark first")
        if self.role in ("ELEMENT", "DETECTOR"):
            wrong = [o for o in selected if o.type != "MESH"]
            if wrong:
                names = ", ".join(f"{o.name!r} ({o.type.lower()})" for o in wrong)
                what = "optical element" if self.role == "ELEMENT" else "detector"
                return _fail(self, f"only meshes can be marked as an {what}: {names} " +
                             ("is not one" if len(wrong) == 1 else "are not"))
        if self.role == "DETECTOR" and len(selected) > 1:
            return _fail(self, f"{len(selected)} objects selected: select the one object to mark as the detector")
        for obj in selected:
            settings = obj.odak
            if self.role == "SOURCE" and obj.type == "LIGHT" and settings.role != "SOURCE":
                settings.source_kind = KIND_OF_LIGHT[obj.data.type]  # a light becomes the source it shows
                if obj.data.type == "SPOT":
                    settings.cone_angle = obj.data.spot_size / 2
            settings.role = self.role
        note = ""
        if self.role == "DETECTOR":
            others = _unmark_other_detectors(context, selected[0])
            note = f" (unmarked the previous detector {others[0].name!r})" if others else ""
        label = dict((key, name) for key, name, _ in ROLES)[self.role].lower()
        self.report({"INFO"}, f"marked {len(selected)} object(s) as {label}{note}")
        return {"FINISHED"}


class ODAK_OT_add_source(bpy.types.Operator):
    """Add a light source at the 3D cursor (a light object, shining down its local -Z axis)"""

    bl_idname = "odak.add_source"
    bl_label = "Add Source"
    bl_options = UNDO

    kind: EnumProperty(name="Kind", items=SOURCE_KINDS, default="CONE")
    rays: IntProperty(name="Rays", default=10000, soft_min=1, soft_max=1000000)
    wavelength: FloatProperty(name="Wavelength", default=550.0, soft_min=380.0, soft_max=780.0)
    power: FloatProperty(name="Power", default=1.0, soft_min=0.0)
    cone_angle: FloatProperty(name="Cone Angle", default=math.radians(10.0), subtype="ANGLE",
                              soft_min=math.radians(0.1), soft_max=math.pi)

    def execute(self, context):
        problem = _check_source(self.rays, self.wavelength, self.power, self.cone_angle, self.kind)
        if problem:
            return _fail(self, problem)
        name = f"{dict((k, n) for k, n, _ in SOURCE_KINDS)[self.kind]} source"
        light = bpy.data.lights.new(name, LIGHT_TYPES[self.kind])
        light.energy = 0.0  # a handle for the tracer: it does not light the Cycles render
        obj = _place(context, bpy.data.objects.new(name, light))
        settings = obj.odak
        settings.role = "SOURCE"
        settings.source_kind, settings.rays = self.kind, self.rays
        settings.wavelength, settings.power, settings.cone_angle = self.wavelength, self.power, self.cone_angle
        self.report({"INFO"}, f"added {obj.name!r}: {self.kind.lower()} source of {self.rays:,} rays")
        return {"FINISHED"}


class ODAK_OT_add_glass_sphere(bpy.types.Operator):
    """Add a refracting glass sphere (an icosphere mesh) at the 3D cursor"""

    bl_idname = "odak.add_glass_sphere"
    bl_label = "Add Glass Sphere"
    bl_options = UNDO

    radius: FloatProperty(name="Radius", default=0.5, soft_min=0.001, subtype="DISTANCE")
    subdivisions: IntProperty(name="Subdivisions", default=4, soft_min=1, soft_max=6,
                              description="Icosphere subdivisions (4: 1280 triangles)")
    medium: EnumProperty(name="Medium", items=MEDIA, default="INDEX")
    ior: FloatProperty(name="IOR", default=1.5, soft_min=1.0, soft_max=4.0, precision=4)
    glass: glass_property()

    def execute(self, context):
        if not self.radius > 0:
            return _fail(self, f"radius: expected a positive length, got {self.radius:g}")
        if not 1 <= self.subdivisions <= 7:
            return _fail(self, f"subdivisions: expected 1..7, got {self.subdivisions}")
        if self.medium == "INDEX" and not self.ior > 0:
            return _fail(self, f"ior: expected a positive index of refraction, got {self.ior:g}")
        stack = _stack_or_report(self, context)
        if stack is None:
            return {"CANCELLED"}
        try:
            medium = stack.materials.glass(self.glass) if self.medium == "GLASS" else self.ior
        except ValueError as error:
            return _fail(self, str(error))
        bm = bmesh.new()
        bmesh.ops.create_icosphere(bm, subdivisions=self.subdivisions, radius=self.radius)
        obj = _mesh_object("Glass sphere", bm)
        obj.data.shade_smooth()
        obj.data.materials.append(stack.blender.glass_material(medium, name=f"{obj.name} glass"))
        _place(context, obj)
        settings = obj.odak
        settings.interaction, settings.medium, settings.ior, settings.glass = "REFRACT", self.medium, max(self.ior, 0.01), self.glass
        settings.role = "ELEMENT"
        self.report({"INFO"}, f"added {obj.name!r}: radius {self.radius:g}, {len(obj.data.polygons)} triangles")
        return {"FINISHED"}


def _radius_text(radius):
    return "flat" if radius == 0 else f"{radius:g}"


class ODAK_OT_add_lens(bpy.types.Operator):
    """Add a lens at the 3D cursor: a singlet, or a cemented doublet, from its prescription (radii,
    centre thicknesses, diameter, catalogue glasses). Light goes through it along its local -Z axis;
    the first surface's vertex is its origin. The trace builds the lens from this prescription and
    the object's transform"""

    bl_idname = "odak.add_lens"
    bl_label = "Add Lens"
    bl_options = UNDO

    cemented: BoolProperty(name="Cemented Doublet", default=True,
                           description="Three surfaces and two glasses (else a singlet: R1, R2, T1, Glass 1)")
    radius_1: FloatProperty(name="R1", default=LENS_DEFAULTS["radius_1"], precision=4, subtype="DISTANCE",
                            description="Signed radius of the first surface (positive: its centre of curvature lies "
                                        "on the side the light travels to; 0: flat)")
    radius_2: FloatProperty(name="R2", default=LENS_DEFAULTS["radius_2"], precision=4, subtype="DISTANCE",
                            description="Signed radius of the second surface (0: flat)")
    radius_3: FloatProperty(name="R3", default=LENS_DEFAULTS["radius_3"], precision=4, subtype="DISTANCE",
                            description="Signed radius of the third surface of a cemented doublet (0: flat)")
    thickness_1: FloatProperty(name="T1", default=LENS_DEFAULTS["thickness_1"], precision=4, subtype="DISTANCE",
                               description="Centre thickness of the first glass")
    thickness_2: FloatProperty(name="T2", default=LENS_DEFAULTS["thickness_2"], precision=4, subtype="DISTANCE",
                               description="Centre thickness of the second glass (a cemented doublet)")
    diameter: FloatProperty(name="Diameter", default=LENS_DEFAULTS["diameter"], precision=4, subtype="DISTANCE",
                            description="Clear diameter of every surface and of the edge")
    glass_1: glass_property("Glass 1", LENS_DEFAULTS["glass_1"], "Glass of the first element")
    glass_2: glass_property("Glass 2", LENS_DEFAULTS["glass_2"], "Glass of the second element (a cemented doublet)")
    segments: IntProperty(name="Segments", default=128, min=8, soft_max=512,
                          description="Segments around the drawn solid (the trace uses the exact surfaces)")

    def draw(self, context):
        layout = self.layout
        layout.prop(self, "cemented")
        column = layout.column(align=True)
        for name in ("radius_1", "radius_2") + (("radius_3",) if self.cemented else ()):
            column.prop(self, name)
        column = layout.column(align=True)
        for name in ("thickness_1",) + (("thickness_2",) if self.cemented else ()):
            column.prop(self, name)
        layout.prop(self, "diameter")
        for name in ("glass_1",) + (("glass_2",) if self.cemented else ()):
            layout.prop(self, name)
        layout.prop(self, "segments")

    def execute(self, context):
        count = 3 if self.cemented else 2
        radii = [self.radius_1, self.radius_2, self.radius_3][:count]
        thickness = [self.thickness_1, self.thickness_2][:count - 1]
        names = [self.glass_1.strip(), self.glass_2.strip()][:count - 1]
        if not (self.diameter > 0 and math.isfinite(self.diameter)):
            return _fail(self, f"diameter: expected a positive length, got {self.diameter:g}")
        for j, radius in enumerate(radii):
            if not math.isfinite(radius):
                return _fail(self, f"R{j + 1}: expected a finite radius (0 for a flat surface), got {radius:g}")
        for j, value in enumerate(thickness):
            if not (value >= 0 and math.isfinite(value)):
                return _fail(self, f"T{j + 1}: expected a centre thickness >= 0, got {value:g}")
        if not 8 <= self.segments <= 4096:
            return _fail(self, f"segments: expected 8..4096, got {self.segments}")
        stack = _stack_or_report(self, context)
        if stack is None:
            return {"CANCELLED"}
        chosen = []
        for j, name in enumerate(names):
            try:
                chosen.append(stack.materials.glass(name))
            except ValueError as error:
                text = str(error)
                return _fail(self, f"glass {j + 1}: {text[len('glass: '):] if text.startswith('glass: ') else text}")
        try:
            lens = stack.elements.Lens("Lens", [{"radius": r} for r in radii], thickness, chosen, self.diameter,
                                       position=(0.0, 0.0, 0.0), axis=(0.0, 0.0, -1.0), up=(0.0, 1.0, 0.0))
            first = {k: float(v) for k, v in stack.elements.paraxial(lens).items()}
            drawn = lens.drawables(self.segments)
        except ValueError as error:
            text = str(error)
            return _fail(self, text[len("Lens: "):] if text.startswith("Lens: ") else text)
        materials = [stack.blender.glass_material(glass, name=f"Lens {glass.name}") for _, glass, _ in drawn]
        obj = stack.blender.add_pieces([(m, t) for m, (_, _, t) in zip(materials, drawn)], name="Lens",
                                       collection=context.collection or context.scene.collection, kind="lens")
        for material, glass in zip(materials, chosen):
            material.name = f"{obj.name} {glass.name}"
        _place(context, obj, linked=True)
        settings = obj.odak_lens
        settings.is_lens, settings.cemented, settings.diameter = True, self.cemented, self.diameter
        settings.radius_1, settings.radius_2, settings.radius_3 = self.radius_1, self.radius_2, self.radius_3
        settings.thickness_1, settings.thickness_2 = self.thickness_1, self.thickness_2
        settings.glass_1, settings.glass_2 = names[0], names[1] if self.cemented else self.glass_2.strip()
        settings.efl, settings.bfl, settings.ffl, settings.f_number = (first["efl"], first["bfl"], first["ffl"],
                                                                       first["f_number"])
        obj.odak.interaction, obj.odak.medium, obj.odak.glass = "REFRACT", "GLASS", names[0]
        obj.odak.role = "ELEMENT"
        kind = "cemented doublet" if self.cemented else "singlet"
        self.report({"INFO"}, f"added {obj.name!r}: {kind} " + " | ".join(names) + f", R " +
                    " / ".join(_radius_text(r) for r in radii) + f", EFL {first['efl']:.4g}, BFL {first['bfl']:.4g}, "
                    f"f/{first['f_number']:.3g} (at 587.6 nm)")
        return {"FINISHED"}


class ODAK_OT_add_mirror_plane(bpy.types.Operator):
    """Add a square mirror at the 3D cursor, facing its local +Z axis"""

    bl_idname = "odak.add_mirror_plane"
    bl_label = "Add Mirror Plane"
    bl_options = UNDO

    size: FloatProperty(name="Size", default=1.0, soft_min=0.001, subtype="DISTANCE")

    def execute(self, context):
        if not self.size > 0:
            return _fail(self, f"size: expected a positive length, got {self.size:g}")
        stack = _stack_or_report(self, context)
        if stack is None:
            return {"CANCELLED"}
        obj = _quad(stack.blender, "Mirror", self.size, self.size)
        obj.data.materials.append(stack.blender.mirror_material(name=f"{obj.name} mirror"))
        _place(context, obj)
        obj.odak.interaction = "REFLECT"
        obj.odak.role = "ELEMENT"
        self.report({"INFO"}, f"added {obj.name!r}: a {self.size:g} m mirror")
        return {"FINISHED"}


class ODAK_OT_add_detector(bpy.types.Operator):
    """Add a detector plane at the 3D cursor, facing its local +Z axis (the scene's only detector)"""

    bl_idname = "odak.add_detector"
    bl_label = "Add Detector"
    bl_options = UNDO

    size: FloatVectorProperty(name="Size", size=2, default=(1.0, 1.0), subtype="XYZ", unit="LENGTH")
    resolution: IntVectorProperty(name="Resolution", size=2, default=(256, 256))

    def execute(self, context):
        width, height = self.size
        if not (width > 0 and height > 0):
            return _fail(self, f"size: expected a positive width and height, got {width:g} x {height:g}")
        columns, rows = self.resolution
        if not (1 <= columns <= 8192 and 1 <= rows <= 8192):
            return _fail(self, f"resolution: expected 1..8192 pixels each way, got {columns} x {rows}")
        stack = _stack_or_report(self, context)
        if stack is None:
            return {"CANCELLED"}
        obj = _place(context, _quad(stack.blender, "Detector", width, height, uv=True))
        obj.odak.resolution = (columns, rows)
        obj.odak.role = "DETECTOR"
        others = _unmark_other_detectors(context, obj)
        drawing.show_detector_image(obj, np.zeros((rows, columns), dtype=np.float32), stack)
        note = f"; unmarked the previous detector {others[0].name!r}" if others else ""
        self.report({"INFO"}, f"added {obj.name!r}: {width:g} x {height:g} m, {columns} x {rows} px{note}")
        return {"FINISHED"}


class ODAK_OT_trace(bpy.types.Operator):
    """Trace the marked sources through the marked elements to the detector: draw the ray paths as one
    object and show the detector's image on it"""

    bl_idname = "odak.trace"
    bl_label = "Trace"
    bl_options = UNDO

    def execute(self, context):
        clock = time.perf_counter()
        stack = _stack_or_report(self, context)
        if stack is None:
            return {"CANCELLED"}
        try:
            built = reading.core_scene(context, stack)
        except reading.SceneError as error:
            return _fail(self, str(error))
        settings = context.scene.odak
        keep = max(0, int(settings.draw_rays))  # drawn rays spread over each source's sampling
        try:
            with stack.torch.no_grad():
                result = stack.scene.trace(built.scene, keep_paths=built.scene.drawn_rays(keep) if keep else 0)
        except (ValueError, RuntimeError) as error:
            return _fail(self, f"the trace failed: {error}")
        stats = result.stats
        drawing.replace_rays(context, stack, result.paths)
        image_power = 0.0
        if built.detector is not None and result.image is not None:
            drawing.show_detector_image(built.detector, result.image, stack)
            image_power = float(result.image.sum())
        segments = 0 if result.paths is None else len(result.paths)
        drawn = 0 if result.paths is None or segments == 0 else int(result.paths.ray.unique().numel())
        total = time.perf_counter() - clock
        settings.traced = True
        settings.last_rays, settings.last_detected_rays, settings.last_segments = stats["rays"], stats["detected_rays"], segments
        settings.last_emitted_power, settings.last_detected_power = stats["emitted_power"], stats["detected_power"]
        settings.last_image_power, settings.last_seconds, settings.last_total_seconds = image_power, stats["seconds"], total
        where = (f"{stats['detected_rays']:,} on {built.detector.name!r} ({stats['detected_power']:.4g} W)"
                 if built.detector is not None else "no detector")
        message = (f"traced {stats['rays']:,} rays in {stats['seconds']:.2f} s ({total:.2f} s in all): {where}, "
                   f"{stats['absorbed_rays']:,} absorbed, {stats['escaped_rays']:,} escaped, {stats['lost_rays']:,} lost; "
                   f"drew {drawn:,} rays as {segments:,} segments")
        settings.last_report = message
        self.report({"INFO"}, message)
        return {"FINISHED"}


class ODAK_OT_clear_rays(bpy.types.Operator):
    """Delete the drawn rays of the last trace"""

    bl_idname = "odak.clear_rays"
    bl_label = "Clear Rays"
    bl_options = UNDO

    def execute(self, context):
        if not drawing.remove_rays(context.scene):
            self.report({"WARNING"}, "no traced rays to clear")
            return {"CANCELLED"}
        context.scene.odak.last_segments = 0
        self.report({"INFO"}, "cleared the traced rays")
        return {"FINISHED"}


# Render settings that `odak_blender.blender.render` sets; put back afterwards so the render leaves
# the scene as it was.
_RENDER_SETTINGS = (("render", "engine"), ("render", "resolution_percentage"), ("render", "threads_mode"),
                    ("render", "threads"), ("cycles", "device"), ("cycles", "samples"), ("cycles", "seed"),
                    ("cycles", "use_animated_seed"), ("cycles", "use_denoising"), ("cycles", "use_adaptive_sampling"))
_IMAGE_SETTINGS = ("file_format", "color_depth")


class ODAK_OT_render(bpy.types.Operator):
    """Render the scene's camera view with Cycles to an image file (written whole or not at all)"""

    bl_idname = "odak.render"
    bl_label = "Render to File"
    bl_options = {"REGISTER"}

    filepath: StringProperty(name="File", default="", subtype="FILE_PATH", options={"SKIP_SAVE"} | PATH_OPTIONS,
                             description="Image to write (default: the scene's Odak render path)")

    def execute(self, context):
        scene = context.scene
        path = self.filepath or scene.odak.render_path
        if not path:
            return _fail(self, "no file: set the render path")
        if path.startswith("//") and not bpy.data.filepath:
            return _fail(self, f"the render path {path!r} is relative to the .blend, which is not saved yet: "
                               f"save it or give an absolute path")
        path = os.path.abspath(bpy.path.abspath(path))
        if scene.camera is None:
            return _fail(self, "the scene has no camera to render from: add one (Add > Camera) and make it active")
        stack = _stack_or_report(self, context)
        if stack is None:
            return {"CANCELLED"}
        saved = [(owner, name, getattr(getattr(scene, owner), name)) for owner, name in _RENDER_SETTINGS
                 if hasattr(scene, owner)]
        image_settings = [(name, getattr(scene.render.image_settings, name)) for name in _IMAGE_SETTINGS]
        clock = time.perf_counter()
        try:
            written = stack.blender.render(path, samples=int(scene.odak.render_samples), scene=scene)
        except (ValueError, RuntimeError, OSError) as error:
            return _fail(self, f"render: {error}")
        finally:
            for owner, name, value in saved:
                setattr(getattr(scene, owner), name, value)
            for name, value in image_settings:
                try:
                    setattr(scene.render.image_settings, name, value)
                except (TypeError, ValueError):
                    pass
        self.report({"INFO"}, f"rendered {scene.render.resolution_x} x {scene.render.resolution_y} px "
                              f"({scene.odak.render_samples} samples) in {time.perf_counter() - clock:.1f} s to {written}")
        return {"FINISHED"}


class ODAK_OT_check_torch(bpy.types.Operator):
    """Import torch from the path in the preferences and say which one was found"""

    bl_idname = "odak.check_torch"
    bl_label = "Check torch"
    bl_options = {"REGISTER"}

    def execute(self, context):
        try:
            torch = deps.import_torch(context)
        except deps.MissingTorch as error:
            return _fail(self, str(error))
        self.report({"INFO"}, f"torch {torch.__version__} from {os.path.dirname(torch.__file__)}")
        return {"FINISHED"}


classes = (ODAK_OT_mark, ODAK_OT_add_source, ODAK_OT_add_glass_sphere, ODAK_OT_add_lens, ODAK_OT_add_mirror_plane,
           ODAK_OT_add_detector, ODAK_OT_trace, ODAK_OT_clear_rays, ODAK_OT_render, ODAK_OT_check_torch)
