"""The sidebar of the 3D view, tab "Odak": the active object, sources, elements, detector, tracing.

Drawing needs neither torch nor the core: the panels read the property groups and, for
torch, search the paths without importing anything.
"""
import bpy
import numpy as np

from . import deps, glasses, operators
from .properties import SOURCE_KINDS

LISTED = 12  # objects listed per section before "... and N more"


def _marked(context, role):
    return sorted((o for o in context.scene.objects if o.odak.role == role), key=lambda o: o.name)


def _list(layout, objects, draw_row):
    for obj in objects[:LISTED]:
        draw_row(layout.row(align=True), obj)
    if len(objects) > LISTED:
        layout.label(text=f"... and {len(objects) - LISTED} more")


def _glass_prop(layout, data, name, text=None):
    """A glass field, marked where the name is not one of the catalogue's."""
    row = layout.row(align=True)
    value = getattr(data, name)
    ok = glasses.match(value) is not None
    row.alert = not ok
    row.prop(data, name, **({} if text is None else {"text": text}))
    if not ok:
        row.label(text="", icon="ERROR")


def lens_scale(obj):
    """The object's uniform scale (the mean length of its axes): a lens's lengths scale with it."""
    return float(np.linalg.norm(np.array(obj.matrix_world, dtype=np.float64)[:3, :3], axis=0).mean())


def _draw_lens(layout, obj):
    """A lens's prescription and first-order properties (computed by the core when it was made)."""
    lens = obj.odak_lens
    scale = lens_scale(obj)
    box = layout.box()
    kind = "Cemented doublet" if lens.cemented else "Singlet"
    box.label(text=f"{kind}: " + " | ".join(lens.glass_names()), icon="MESH_CIRCLE")
    radii = ", ".join("flat" if r == 0 else f"{r * scale:.4g}" for r in lens.radii())
    box.label(text=f"R {radii}")
    box.label(text="T " + ", ".join(f"{t * scale:.4g}" for t in lens.thicknesses()) +
                   f"   D {lens.diameter * scale:.4g}")
    for j, name in enumerate(lens.glass_names()):
        if glasses.match(name) is None:
            box.label(text=f"Glass {j + 1} {name!r} is not in the catalogue", icon="ERROR")
    first = layout.box()
    first.label(text="Paraxial, 587.6 nm", icon="LIGHT_SUN")
    first.label(text=f"EFL {lens.efl * scale:.5g}   BFL {lens.bfl * scale:.5g}")
    first.label(text=f"FFL {lens.ffl * scale:.5g}   f/{lens.f_number:.3g}")
    layout.label(text="Light travels along the local -Z axis", icon="INFO")


def _mark_button(layout, role, text="Mark Selected"):
    layout.operator("odak.mark", text=text, icon="RESTRICT_SELECT_OFF").role = role


class _OdakPanel:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Odak"


class ODAK_PT_object(_OdakPanel, bpy.types.Panel):
    bl_label = "Active Object"
    bl_order = 0

    @classmethod
    def poll(cls, context):
        return context.object is not None

    def draw(self, context):
        layout = self.layout
        obj = context.object
        settings = obj.odak
        layout.label(text=obj.name, icon="OBJECT_DATA")
        layout.prop(settings, "role")
        if settings.role == "SOURCE":
            layout.prop(settings, "source_kind")
            layout.prop(settings, "rays")
            layout.prop(settings, "wavelength")
            layout.prop(settings, "power")
            if settings.source_kind == "CONE":
                layout.prop(settings, "cone_angle")
            elif settings.source_kind == "COLLIMATED":
                layout.prop(settings, "beam_size")
            layout.label(text="Emits along the local -Z axis", icon="INFO")
        elif settings.role == "ELEMENT" and obj.odak_lens.is_lens:
            _draw_lens(layout, obj)
        elif settings.role == "ELEMENT":
            if obj.type != "MESH":
                layout.label(text=f"A {obj.type.lower()} cannot be an element: use a mesh", icon="ERROR")
            layout.prop(settings, "interaction")
            if settings.interaction == "REFRACT":
                layout.prop(settings, "medium")
                if settings.medium == "INDEX":
                    layout.prop(settings, "ior")
                else:
                    _glass_prop(layout, settings, "glass")
        elif settings.role == "DETECTOR":
            if obj.type != "MESH":
                layout.label(text=f"A {obj.type.lower()} cannot be the detector: use a plane", icon="ERROR")
            layout.prop(settings, "resolution")
            layout.label(text="The local XY rectangle, facing +Z", icon="INFO")


class ODAK_PT_sources(_OdakPanel, bpy.types.Panel):
    bl_label = "Sources"
    bl_order = 1

    def draw(self, context):
        layout = self.layout
        row = layout.row(align=True)
        for key, name, _ in SOURCE_KINDS:
            row.operator("odak.add_source", text=name, icon="LIGHT").kind = key
        _mark_button(layout, "SOURCE")
        sources = _marked(context, "SOURCE")
        if not sources:
            layout.label(text="No light source yet", icon="INFO")

        def row_of(row, obj):
            row.label(text=obj.name, icon="LIGHT")
            row.prop(obj.odak, "source_kind", text="")
            row.prop(obj.odak, "rays", text="")
        _list(layout, sources, row_of)


class ODAK_PT_elements(_OdakPanel, bpy.types.Panel):
    bl_label = "Elements"
    bl_order = 2

    def draw(self, context):
        layout = self.layout
        row = layout.row(align=True)
        row.operator("odak.add_glass_sphere", text="Glass Sphere", icon="MESH_UVSPHERE")
        row.operator("odak.add_lens", text="Lens", icon="MESH_CIRCLE")
        row.operator("odak.add_mirror_plane", text="Mirror", icon="MESH_PLANE")
        _mark_button(layout, "ELEMENT")
        elements = _marked(context, "ELEMENT")
        if not elements:
            layout.label(text="No optical element yet", icon="INFO")

        def row_of(row, obj):
            row.label(text=obj.name, icon="MESH_CIRCLE" if obj.odak_lens.is_lens else
                      "MESH_DATA" if obj.type == "MESH" else "ERROR")
            if obj.odak_lens.is_lens:
                row.label(text=" | ".join(obj.odak_lens.glass_names()) +
                               f"  f {obj.odak_lens.efl * lens_scale(obj):.4g}")
                return
            row.prop(obj.odak, "interaction", text="")
            if obj.odak.interaction == "REFRACT":
                if obj.odak.medium == "INDEX":
                    row.prop(obj.odak, "ior", text="")
                else:
                    _glass_prop(row, obj.odak, "glass", text="")
        _list(layout, elements, row_of)
        _draw_caustic(layout.box(), context)


def _draw_caustic(box, context):
    """The Caustic Lens box: the settings Design Caustic starts with, its button, or its progress."""
    settings = context.scene.odak_caustic
    box.label(text="Caustic Lens", icon="LIGHT_SUN")
    box.prop(settings, "target")
    if settings.target == "FILE":
        box.prop(settings, "filepath")
    column = box.column(align=True)
    for name in ("resolution", "steps", "rays", "grid"):
        column.prop(settings, name)
    column = box.column(align=True)
    column.prop(settings, "distance")
    column.prop(settings, "thickness")
    _glass_prop(box, settings, "glass")
    progress = operators.caustic_progress()
    if progress is not None:
        box.label(text=progress, icon="TIME")
        box.label(text="Esc cancels (nothing is added)", icon="CANCEL")
        return
    row = box.row()
    row.scale_y = 1.3
    row.operator("odak.design_caustic", icon="PLAY")
    box.label(text="On the selected square plane; light along its +Z", icon="INFO")


class ODAK_PT_detector(_OdakPanel, bpy.types.Panel):
    bl_label = "Detector"
    bl_order = 3

    def draw(self, context):
        layout = self.layout
        layout.operator("odak.add_detector", icon="IMAGE_PLANE")
        _mark_button(layout, "DETECTOR", text="Mark Selected as Detector")
        detectors = _marked(context, "DETECTOR")
        if not detectors:
            layout.label(text="No detector: rays are traced and drawn only", icon="INFO")
        for obj in detectors[:LISTED]:
            box = layout.box()
            box.label(text=obj.name, icon="IMAGE_PLANE" if obj.type == "MESH" else "ERROR")
            box.prop(obj.odak, "resolution")
        if len(detectors) > 1:
            layout.label(text="Mark one detector only", icon="ERROR")


class ODAK_PT_tracing(_OdakPanel, bpy.types.Panel):
    bl_label = "Tracing"
    bl_order = 4

    def draw(self, context):
        layout = self.layout
        settings = context.scene.odak
        ok, text = deps.torch_status(context)
        if not ok:
            box = layout.box()
            box.alert = True
            for i, line in enumerate(_wrap(text, 42)):
                box.label(text=line, icon="ERROR" if i == 0 else "BLANK1")
        column = layout.column(align=True)
        column.prop(settings, "draw_rays")
        column.prop(settings, "max_bounces")
        column.prop(settings, "ambient_index")
        column.prop(settings, "ray_radius")
        row = layout.row(align=True)
        row.scale_y = 1.4
        row.operator("odak.trace", icon="PLAY")
        row.operator("odak.clear_rays", text="", icon="TRASH")
        if settings.traced:
            box = layout.box()
            box.label(text=f"{settings.last_rays:,} rays in {settings.last_seconds:.2f} s "
                           f"({settings.last_total_seconds:.2f} s in all)")
            box.label(text=f"detected {settings.last_detected_rays:,} rays, {settings.last_image_power:.4g} W")
            box.label(text=f"drawn: {settings.last_segments:,} segments")
        render = layout.box()
        render.label(text="Render", icon="RENDER_STILL")
        render.prop(settings, "render_path", text="")
        render.prop(settings, "render_samples")
        render.operator("odak.render", icon="RENDER_STILL")


def _wrap(text, width):
    words, lines, line = text.split(), [], ""
    for word in words:
        if line and len(line) + 1 + len(word) > width:
            lines.append(line)
            line = word
        else:
            line = f"{line} {word}" if line else word
    return lines + ([line] if line else [])


classes = (ODAK_PT_object, ODAK_PT_sources, ODAK_PT_elements, ODAK_PT_detector, ODAK_PT_tracing)
