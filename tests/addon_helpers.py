"""What the add-on tests (tests/test_addon_*.py) share: the names the add-on is installed under, the
defaults its properties declare, and a layout that checks what a panel draws.

No bpy import at module level (conftest.py imports this for its fixtures, and the core tests run
without Blender); RecordingLayout and draw_panels import it where they run, so their source can be
copied into a child Blender (tests/test_addon_install.py).
"""
import math
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parent.parent
REPO = "odak_test"
MODULE = f"bl_ext.{REPO}.odak"
TORCH_MESSAGE = (f"torch is not importable: set the path in the add-on preferences to a site-packages with torch 2.x "
                 f"for Python {sys.version_info.major}.{sys.version_info.minor}")

OBJECT_DEFAULTS = {
    "role": "NONE", "source_kind": "CONE", "rays": 10000, "wavelength": 550.0, "power": 1.0,
    "cone_angle": math.radians(10.0), "beam_size": (0.5, 0.5), "interaction": "REFRACT", "medium": "INDEX",
    "ior": 1.5, "glass": "N-BK7", "resolution": (256, 256),
}
SCENE_DEFAULTS = {
    "draw_rays": 500, "ray_radius": 0.005, "max_bounces": 16, "ambient_index": 1.0, "rays_object": None,
    "render_path": "//odak_render.png", "render_samples": 32, "traced": False, "last_rays": 0,
    "last_detected_rays": 0, "last_segments": 0, "last_emitted_power": 0.0, "last_detected_power": 0.0,
    "last_image_power": 0.0, "last_seconds": 0.0, "last_total_seconds": 0.0, "last_report": "",
}
OPERATORS = ("mark", "add_source", "add_glass_sphere", "add_lens", "add_mirror_plane", "add_detector", "trace", "clear_rays",
             "render", "check_torch", "design_caustic")
CHANGES_SCENE = ("mark", "add_source", "add_glass_sphere", "add_lens", "add_mirror_plane", "add_detector", "trace", "clear_rays",
                 "design_caustic")
PANELS = ("ODAK_PT_object", "ODAK_PT_sources", "ODAK_PT_elements", "ODAK_PT_detector", "ODAK_PT_tracing")


# ------------------------------------------------------------------ a layout that checks what a panel draws

class RecordingLayout:
    """Stands in for `UILayout` where Blender has no window to draw into (headless): every
    call is checked against Blender's own RNA (the method exists on UILayout, the property
    exists on the data, the operator is registered and its properties and enum values
    exist, the icon is one of Blender's) and recorded in `calls`."""

    def __init__(self, calls=None):
        import bpy

        object.__setattr__(self, "calls", [] if calls is None else calls)
        object.__setattr__(self, "_rna", bpy.types.UILayout.bl_rna)

    def __setattr__(self, name, value):
        assert name in self._rna.properties, f"UILayout has no attribute {name!r}"
        object.__setattr__(self, name, value)

    def _icon(self, icon):
        if icon is not None:
            icons = self._rna.functions["label"].parameters["icon"].enum_items.keys()
            assert icon in icons, f"unknown icon {icon!r}"

    def _child(self, kind, **options):
        assert kind in self._rna.functions, f"UILayout has no {kind}()"
        self.calls.append((kind, options))
        return RecordingLayout(self.calls)

    def row(self, **options):
        return self._child("row", **options)

    def column(self, **options):
        return self._child("column", **options)

    def box(self, **options):
        return self._child("box", **options)

    def split(self, **options):
        return self._child("split", **options)

    def label(self, text="", icon=None, **options):
        self._icon(icon)
        self.calls.append(("label", text))

    def separator(self, **options):
        self.calls.append(("separator", None))

    def prop(self, data, name, text=None, icon=None, **options):
        self._icon(icon)
        assert name in data.bl_rna.properties, f"{data.bl_rna.identifier} has no property {name!r}"
        self.calls.append(("prop", f"{data.bl_rna.identifier}.{name}"))

    def operator(self, idname, text=None, icon=None, **options):
        import bpy

        self._icon(icon)
        group, name = idname.split(".")
        rna = getattr(getattr(bpy.ops, group), name).get_rna_type()  # KeyError where not registered
        self.calls.append(("operator", idname))
        calls = self.calls

        class Properties:
            def __setattr__(self, key, value):
                assert key in rna.properties, f"{idname} has no property {key!r}"
                prop = rna.properties[key]
                if prop.type == "ENUM":
                    assert value in prop.enum_items.keys(), f"{idname}.{key}: no item {value!r}"
                calls.append(("operator property", f"{idname}.{key}={value}"))
        return Properties()


def draw_panels(context):
    """`{panel: calls}` of every Odak panel whose poll passes, drawn into RecordingLayouts."""
    import bpy

    drawn = {}
    for name in PANELS:
        cls = getattr(bpy.types, name)
        if "poll" in cls.__dict__ and not cls.poll(context):
            continue
        layout = RecordingLayout()
        cls.draw(type("Panel", (), {"layout": layout})(), context)
        drawn[name] = layout.calls
    return drawn


def _handlers():
    import bpy

    return {name: list(getattr(bpy.app.handlers, name)) for name in dir(bpy.app.handlers)
            if isinstance(getattr(bpy.app.handlers, name), list)}
