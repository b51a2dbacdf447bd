"""The panel's operators. Each checks its input before it changes anything, reports what was
wrong with `self.report({'ERROR'}, ...)` and returns CANCELLED; every one that changes the
scene pushes an undo step."""
import math
import os
import threading
import time

import bmesh
import bpy
import mathutils
import numpy as np
from bpy.props import (BoolProperty, EnumProperty, FloatProperty, FloatVectorProperty, IntProperty, IntVectorProperty,
                       StringProperty)

from . import deps, drawing, reading
from .properties import (CAUSTIC_DEFAULTS, KIND_OF_LIGHT, LENS_DEFAULTS, LIGHT_TYPES, MEDIA, PATH_OPTIONS, ROLES,
                         SOURCE_KINDS, caustic_properties, glass_property)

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


# ------------------------------------------------------------------ caustic design

CAUSTIC_FIELDS = tuple(CAUSTIC_DEFAULTS)
POLL_SECONDS = 0.2  # how often the modal operator looks at the running design
_active = []  # the CausticRun the modal operator is driving (at most one)


class CausticError(ValueError):
    """A caustic design cannot start as the settings and the selection stand; the message says why."""


class CausticJob:
    """A caustic design run one Adam step at a time, in a thread of its own (`start`) or in the
    caller's (`run`). Nothing here touches bpy: `make_designer()` builds the core's
    `core.caustic.Designer` (its optimal-transport start), then `steps` calls of its `step()`, with
    a look at `cancel()` between them, then `finish(final_rays)`.

    phase: 'waiting', 'starting' (building the designer), 'stepping', 'finishing' (the final
    trace), then 'done' (`design` holds the core's Design), 'cancelled' or 'failed' (`error`).
    steps_done, loss: the steps so far and the last one's loss. on_step(job): called in the job's
    thread after each step."""

    def __init__(self, make_designer, steps, final_rays=None, on_step=None):
        self.make_designer = make_designer
        self.steps = int(steps)
        self.final_rays = final_rays
        self.on_step = on_step
        self.phase = "waiting"
        self.steps_done = 0
        self.loss = None
        self.design = None
        self.error = None
        self.seconds = 0.0
        self._step_seconds = []
        self._cancel = threading.Event()
        self._thread = None

    def start(self):
        """Run the design in a new (daemon) thread; returns self at once."""
        self._begin()
        self._thread = threading.Thread(target=self._work, name="odak caustic design", daemon=True)
        self._thread.start()
        return self

    def run(self):
        """Run the design to the end in this thread; returns the final phase."""
        self._begin()
        self._work()
        return self.phase

    def _begin(self):
        if self.phase != "waiting":
            raise RuntimeError(f"the caustic job has run already ({self.phase})")
        self.phase = "starting"

    def cancel(self):
        """Ask the job to stop: it does after the step under way (nothing it made is kept)."""
        self._cancel.set()

    @property
    def cancelling(self):
        return self._cancel.is_set()

    @property
    def running(self):
        return self.phase in ("starting", "stepping", "finishing")

    def wait(self, timeout=None):
        """Wait for the thread to end (at most `timeout` s); True when the job has ended."""
        if self._thread is not None:
            self._thread.join(timeout)
        return not self.running

    def seconds_left(self):
        """About how long the rest takes (the mean step so far times the steps left, and half a step
        for the final trace, which has no backward pass); None before the first step."""
        if not self._step_seconds:
            return None
        mean = sum(self._step_seconds) / len(self._step_seconds)
        return mean * (self.steps - self.steps_done + 0.5)

    def progress(self):
        """One line of text: where the design is."""
        if self.phase in ("waiting", "starting"):
            text = "optimal-transport start"
        elif self.phase in ("stepping", "finishing"):
            text = f"step {self.steps_done}/{self.steps}"
            if self.loss is not None:
                text += f", loss {self.loss:.4g}"
            left = self.seconds_left()
            if self.phase == "finishing":
                text += ", the final trace"
            elif left is not None:
                text += f", about {left:.0f} s left"
        else:
            text = f"{self.phase} after {self.steps_done}/{self.steps} steps"
        return text + (" (cancelling after this step)" if self.cancelling and self.running else "")

    def _work(self):
        clock = time.perf_counter()
        try:
            designer = self.make_designer()
            while self.steps_done < self.steps and not self._cancel.is_set():
                self.phase = "stepping"
                tick = time.perf_counter()
                loss = designer.step()
                self._step_seconds.append(time.perf_counter() - tick)
                self.loss = loss
                self.steps_done += 1
                if self.on_step is not None:
                    self.on_step(self)
            if self._cancel.is_set():
                self.phase = "cancelled"
                return
            self.phase = "finishing"
            self.design = designer.finish(self.final_rays)
            self.phase = "done"
        except Exception as error:  # reported by the operator that drives the job
            self.error = error
            self.phase = "failed"
        finally:
            self.seconds = time.perf_counter() - clock


def _caustic_plane(context):
    """`(object, frame [4, 4], side)` of the one selected plane: the frame's origin is the centre of
    the mesh's local bounding box, its axes the object's local X, Y (unit, orthogonalised) and the
    normal (local +Z); side its world-space size (square). CausticError where it is not one."""
    selected = list(context.selected_objects)
    if not selected:
        raise CausticError("nothing selected: select the plane (a mesh) to design the caustic lens on")
    if len(selected) > 1:
        raise CausticError(f"{len(selected)} objects selected: select the one plane to design the caustic lens on")
    obj = selected[0]
    if obj.type != "MESH":
        raise CausticError(f"{obj.name!r} is a {obj.type.lower()} object, not a plane: select a mesh plane")
    mesh = obj.data
    if len(mesh.vertices) < 3:
        raise CausticError(f"{obj.name!r} has {len(mesh.vertices)} vertices: select a plane")
    co = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
    mesh.vertices.foreach_get("co", co)
    co = co.reshape(-1, 3).astype(np.float64)
    low, high = co.min(axis=0), co.max(axis=0)
    span = high - low
    if not (span[0] > 0 and span[1] > 0) or span[2] > 1e-6 * max(span[0], span[1]):
        raise CausticError(f"{obj.name!r} is not a plane: its mesh spans {span[0]:g} x {span[1]:g} x {span[2]:g} along "
                           f"its local X, Y, Z (expected a flat rectangle in its local XY plane)")
    world = np.array(obj.matrix_world, dtype=np.float64)
    axes = np.linalg.norm(world[:3, :2], axis=0)
    sx, sy = span[0] * axes[0], span[1] * axes[1]
    if not (sx > 1e-12 and sy > 1e-12):
        raise CausticError(f"{obj.name!r}: its transform flattens it (a zero scale?)")
    if abs(sx - sy) > 1e-4 * max(sx, sy):
        raise CausticError(f"{obj.name!r} is {sx:g} x {sy:g}: the caustic lens is square, give the plane equal X and Y "
                           f"sizes")
    ex = world[:3, 0] / axes[0]
    ez = np.cross(ex, world[:3, 1] / axes[1])
    if not np.linalg.norm(ez) > 1e-9:
        raise CausticError(f"{obj.name!r}: its transform has no plane (local X and Y are parallel)")
    ez /= np.linalg.norm(ez)
    frame = np.eye(4)
    frame[:3, 0], frame[:3, 1], frame[:3, 2] = ex, np.cross(ez, ex), ez
    frame[:3, 3] = world[:3, :3] @ ((low + high) / 2) + world[:3, 3]
    return obj, frame, float(0.5 * (sx + sy))


def _caustic_numbers(settings):
    """A CausticError for the first setting out of range."""
    checks = (("resolution", settings.resolution, 8 <= settings.resolution <= 4096, "8..4096 pixels"),
              ("steps", settings.steps, settings.steps >= 0, "an integer >= 0"),
              ("rays", settings.rays, settings.rays >= 1, "a positive integer"),
              ("grid", settings.grid, 4 <= settings.grid <= 1024, "4..1024 control heights"),
              ("distance", settings.distance, math.isfinite(settings.distance) and settings.distance > 0,
               "a positive length"),
              ("thickness", settings.thickness, math.isfinite(settings.thickness) and settings.thickness > 0,
               "a positive length"))
    for name, value, ok, expected in checks:
        if not ok:
            raise CausticError(f"{name}: expected {expected}, got {value:g}")


def _caustic_target(settings):
    """`(picture [n, n], what)` of the settings' target, resampled to `resolution`; CausticError
    naming the property where it cannot be read."""
    targets = deps.vendored("odak_blender.caustic_targets")
    if settings.target == "FILE":
        prop, path = "filepath", settings.filepath.strip()
        if not path:
            raise CausticError("filepath: no target image chosen: pick an image file (or a built-in target)")
        if path.startswith("//") and not bpy.data.filepath:
            raise CausticError(f"filepath: {path!r} is relative to the .blend, which is not saved yet: save it or give "
                               f"an absolute path")
        spec = os.path.abspath(bpy.path.abspath(path))
        what = os.path.basename(spec)
    else:
        prop, spec, what = "target", settings.target, f"the built-in {settings.target!r}"
    try:
        picture = targets.load_target(spec, int(settings.resolution))
    except targets.TargetError as error:
        text = str(error)
        raise CausticError(f"{prop}: {text[len('TARGET: '):] if text.startswith('TARGET: ') else text}") from None
    except ImportError as error:
        raise CausticError(f"{prop}: reading the target needs Pillow and scikit-image beside torch "
                           f"(pip install scikit-image): {error}") from None
    return picture, what


class CausticRun:
    """One Design Caustic from its start to what it leaves in the scene: the plane and its frame as
    they were when it started (the lens goes there even if the plane moves meanwhile), the settings,
    and the job. `conclude(context)` makes the objects of a finished job (nothing for a cancelled or
    failed one) and returns `(operator status, report level, message)`."""

    def __init__(self, plane, frame, size, settings, target, what, material, stack, job):
        self.plane_name, self.frame, self.size = plane.name, frame, size
        self.settings = {name: getattr(settings, name) for name in CAUSTIC_FIELDS}
        self.settings["glass"] = self.settings["glass"].strip()
        self.target, self.what, self.material, self.stack, self.job = target, what, material, stack, job

    def conclude(self, context):
        job = self.job
        if job.running:
            raise RuntimeError("the caustic design is still running")
        if job.phase == "cancelled" or job.cancelling:
            return ({"CANCELLED"}, "WARNING", f"caustic design cancelled after {job.steps_done} of {job.steps} steps: "
                                              f"nothing was added")
        if job.phase == "failed":
            return {"CANCELLED"}, "ERROR", f"the caustic design failed: {type(job.error).__name__}: {job.error}"
        lens, receiver, plane = self._build(context, job.design)
        losses = job.design.losses
        loss = f", loss {losses[0]:.4g} -> {losses[-1]:.4g}" if losses else ""
        hidden = f"; hid {plane.name!r}" if plane is not None else ""
        return ({"FINISHED"}, "INFO",
                f"designed {lens.name!r} for {self.what}: {job.steps} steps of {self.settings['rays']:,} rays in "
                f"{job.seconds:.1f} s{loss}; {receiver.name!r} shows its caustic "
                f"({float(job.design.image.sum()):.3g} of the beam's power){hidden}")

    def _build(self, context, design):
        stack, s = self.stack, self.settings
        collection = context.collection or context.scene.collection
        frame = mathutils.Matrix(self.frame.tolist())
        glass = stack.blender.glass_material(self.material, name="Caustic lens glass")
        lens = stack.blender.add_tessellated(design.surface.tessellate(), name="Caustic lens", material=glass,
                                             collection=collection, kind="caustic lens")
        glass.name = f"{lens.name} {s['glass']}"
        lens.matrix_world = frame
        lens.odak.interaction, lens.odak.medium, lens.odak.glass = "REFRACT", "GLASS", s["glass"]
        lens.odak.role = "ELEMENT"
        lens["odak_caustic"] = {"target": self.what, "size": self.size, "distance": s["distance"],
                                "thickness": s["thickness"], "grid": s["grid"], "steps": len(design.losses),
                                "rays": s["rays"], "loss": design.losses[-1] if design.losses else 0.0}
        receiver = _quad(stack.blender, "Caustic receiver", self.size, self.size, uv=True)
        collection.objects.link(receiver)
        receiver.matrix_world = frame @ mathutils.Matrix.Translation((0.0, 0.0, s["distance"]))
        receiver.odak.resolution = (s["resolution"], s["resolution"])
        receiver.odak.role = "DETECTOR"
        _unmark_other_detectors(context, receiver)
        drawing.show_detector_image(receiver, design.image, stack)
        plane = bpy.data.objects.get(self.plane_name)
        if plane is not None:
            plane.hide_render = True
            try:
                plane.hide_set(True)
            except RuntimeError:  # not in this view layer
                pass
        for other in context.selected_objects:
            other.select_set(False)
        lens.select_set(True)
        context.view_layer.objects.active = lens
        return lens, receiver, plane


def start_caustic(context, settings, on_step=None):
    """A CausticRun (its job not started) for the selected plane and `settings` (anything with the
    Design Caustic properties: the operator, `scene.odak_caustic`). CausticError, with the property
    and what was wrong, before anything is made; MissingTorch where torch is not importable."""
    _caustic_numbers(settings)
    plane, frame, size = _caustic_plane(context)
    target, what = _caustic_target(settings)
    stack = deps.stack(context)
    try:
        material = stack.materials.glass(settings.glass.strip())
    except ValueError as error:
        text = str(error)
        raise CausticError(f"glass: {text[len('glass: '):] if text.startswith('glass: ') else text}") from None
    caustic = deps.vendored("core.caustic")
    grid, rays = int(settings.grid), int(settings.rays)
    distance, thickness = float(settings.distance), float(settings.thickness)

    def make_designer():
        return caustic.Designer(target, size=size, distance=distance, grid=grid, glass=material, thickness=thickness,
                                rays=rays, seed=0, steps=int(settings.steps))  # Adam's step: the core's, scale-free

    job = CausticJob(make_designer, int(settings.steps), final_rays=rays, on_step=on_step)
    return CausticRun(plane, frame, size, settings, target, what, material, stack, job)


def caustic_progress():
    """The running Design Caustic's progress line (for the panel), or None."""
    return _active[0].job.progress() if _active else None


def _redraw_3d_views(context):
    for window in context.window_manager.windows:
        for area in (window.screen.areas if window.screen is not None else ()):
            if area.type == "VIEW_3D":
                area.tag_redraw()


class ODAK_OT_design_caustic(bpy.types.Operator):
    """Design a caustic lens on the selected plane: a glass slab whose height-field face makes a beam along
    the plane's local +Z axis draw the target picture on a receiver beyond it. Runs step by step, Blender
    stays usable; Esc cancels"""

    bl_idname = "odak.design_caustic"
    bl_label = "Design Caustic"
    bl_options = {"UNDO"}  # no redo panel: a redo would run the whole design again, blocking

    __annotations__ = caustic_properties(operator=True)

    def invoke(self, context, event):
        settings = context.scene.odak_caustic
        for name in CAUSTIC_FIELDS:  # what the caller did not give comes from the panel's settings
            if not self.properties.is_property_set(name):
                setattr(self, name, getattr(settings, name))
        if context.window is None:  # no window to run in: to the end, here
            return self.execute(context)
        run = self._prepare(context)
        if isinstance(run, set):
            return run
        run.job.start()
        _active.append(run)
        self._run = run
        wm = context.window_manager
        self._timer = wm.event_timer_add(POLL_SECONDS, window=context.window)
        wm.modal_handler_add(self)
        self._show(context)
        return {"RUNNING_MODAL"}

    def _show(self, context):
        text = f"Design Caustic: {self._run.job.progress()}   Esc: cancel"
        if context.workspace is not None:
            context.workspace.status_text_set(text)
        _redraw_3d_views(context)

    def _stop(self, context):
        if getattr(self, "_timer", None) is not None:
            context.window_manager.event_timer_remove(self._timer)
            self._timer = None
        if context.workspace is not None:
            context.workspace.status_text_set(None)
        if self._run in _active:
            _active.remove(self._run)
        _redraw_3d_views(context)

    def modal(self, context, event):
        run = self._run
        if event.type == "ESC" and event.value == "PRESS":
            run.job.cancel()
            self._show(context)
            return {"RUNNING_MODAL"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        if run.job.running:
            self._show(context)
            return {"PASS_THROUGH"}
        self._stop(context)
        status, level, message = run.conclude(context)
        self.report({level}, message)
        return status

    def cancel(self, context):
        """Blender ends the operator (a file is loaded, the window closes): stop the design, keep nothing."""
        self._run.job.cancel()
        self._stop(context)

    def _prepare(self, context):
        """The CausticRun of these settings, or the operator's {'CANCELLED'} with the reason reported."""
        if _active:
            return _fail(self, "a caustic design is running: wait for it or press Esc to cancel it")
        try:
            return start_caustic(context, self)
        except (CausticError, deps.MissingTorch) as error:
            return _fail(self, str(error))

    def execute(self, context):
        run = self._prepare(context)
        if isinstance(run, set):
            return run
        run.job.run()
        status, level, message = run.conclude(context)
        self.report({level}, message)
        return status


classes = (ODAK_OT_mark, ODAK_OT_add_source, ODAK_OT_add_glass_sphere, ODAK_OT_add_lens, ODAK_OT_add_mirror_plane,
           ODAK_OT_add_detector, ODAK_OT_trace, ODAK_OT_clear_rays, ODAK_OT_render, ODAK_OT_check_torch,
           ODAK_OT_design_caustic)
