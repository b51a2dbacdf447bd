"""The add-on registered in this process (the `addon` fixture in conftest.py: installed from the zip with
Blender's extension operator into a repository in a temporary folder): its classes and properties with
their defaults, the glass list, what its panels and preferences draw (checked against Blender's RNA by
RecordingLayout), and unregistering and registering again.

test_unregister_leaves_nothing_and_register_works_again disables and re-enables the add-on: from then
on the `addon` fixture (session-wide) is the module object from before the re-enable. It runs last in
the default order (this file sorts after tests/test_addon_operators.py); the operator tests also pass
when run after it.
"""
import sys

import pytest
import torch

bpy = pytest.importorskip("bpy", reason="Blender as a Python module (pip install bpy==5.0.1)")
import addon_utils  # noqa: E402

import addon_helpers  # noqa: E402
from addon_helpers import (MODULE, OBJECT_DEFAULTS, PANELS, SCENE_DEFAULTS,  # noqa: E402
                           RecordingLayout, _handlers, draw_panels)
from core.materials import GLASSES, catalogues, glass  # noqa: E402
from odak_blender import blender  # noqa: E402

# The operators and which of them change the scene (tests/addon_helpers.py).
OPERATORS = addon_helpers.OPERATORS
CHANGES_SCENE = addon_helpers.CHANGES_SCENE
LENS_DEFAULTS = {"is_lens": False, "cemented": False, "radius_1": 0.0, "radius_2": 0.0, "radius_3": 0.0,
                 "thickness_1": 0.0, "thickness_2": 0.0, "diameter": 0.0, "glass_1": "", "glass_2": "", "efl": 0.0,
                 "bfl": 0.0, "ffl": 0.0, "f_number": 0.0}
GLASS_FIELDS = ((lambda a: a.properties.OdakObjectSettings.bl_rna, "glass"),
                (lambda a: a.properties.OdakLensSettings.bl_rna, "glass_1"),
                (lambda a: a.properties.OdakLensSettings.bl_rna, "glass_2"),
                (lambda a: bpy.ops.odak.add_lens.get_rna_type(), "glass_1"),
                (lambda a: bpy.ops.odak.add_lens.get_rna_type(), "glass_2"),
                (lambda a: bpy.ops.odak.add_glass_sphere.get_rna_type(), "glass"))


def test_glass_list_is_the_cores_catalogue(addon):
    """The panel's glass fields search the core's whole catalogue (517 glasses, read by the add-on
    without importing the core or torch): the same names as core.materials.GLASSES, each with its
    maker and n_d, and every name one the core accepts."""
    names = addon.glasses.names()
    assert names == tuple(sorted(GLASSES)) and len(names) == len(GLASSES) >= 500
    assert set(catalogues()) == {"SCHOTT", "OHARA", "CDGM"}
    for name in names:
        assert glass(name) is GLASSES[name]
        assert addon.glasses.describe(name).startswith(GLASSES[name].catalogue or "Malitson")
    assert addon.glasses.catalogue_file().startswith(str(addon.__path__[0]))  # the zip's own copy
    for owner, name in GLASS_FIELDS:
        rna = owner(addon).properties[name]
        assert rna.type == "STRING", (owner(addon), name)
    # The search: every glass for no text; names that begin with the text first; a catalogue prefix narrows.
    assert [n for n, _ in addon.glasses.search("")] == list(names)
    found = addon.glasses.search("n-sf1")
    assert found[0] == ("N-SF1", addon.glasses.describe("N-SF1")) and "N-SF10" in dict(found)
    assert all("sf1" in n.casefold().replace("-", "") for n, _ in found)
    ohara = addon.glasses.search("OHARA:s-")
    assert ohara and all(GLASSES[n].catalogue == "OHARA" for n, _ in ohara)
    callback = addon.properties.search_glasses
    assert list(callback(None, bpy.context, "bk7"))[:1] == [("N-BK7", addon.glasses.describe("N-BK7"))]
    # A typed name: the catalogue's own, a loose spelling the core accepts, or none (the panel marks it).
    assert addon.glasses.match("N-BK7") == addon.glasses.match("n bk7") == "N-BK7"
    assert addon.glasses.match("crown") is None

# ------------------------------------------------------------------ registration

def test_every_class_and_property_is_registered_with_its_default(addon, scene):
    for cls in addon.properties.classes:
        assert cls.is_registered, cls
    for cls in addon.classes:
        assert cls.is_registered, cls
    for cls in (*addon.operators.classes, *addon.panels.classes):
        assert getattr(bpy.types, cls.__name__) is cls, cls
    assert {c.__name__ for c in addon.operators.classes} == {f"ODAK_OT_{name}" for name in OPERATORS}
    assert {c.__name__ for c in addon.panels.classes} == set(PANELS)
    for name in OPERATORS:
        assert getattr(bpy.ops.odak, name).get_rna_type().identifier == f"ODAK_OT_{name}"
    for name in CHANGES_SCENE:
        assert "UNDO" in getattr(bpy.types, f"ODAK_OT_{name}").bl_options, name
    for panel in PANELS:
        cls = getattr(bpy.types, panel)
        assert (cls.bl_space_type, cls.bl_region_type, cls.bl_category) == ("VIEW_3D", "UI", "Odak")
    prefs = bpy.context.preferences.addons[MODULE].preferences
    assert type(prefs).__name__ == "OdakPreferences" and prefs.torch_path == ""
    fresh = bpy.data.objects.new("fresh", None)
    for owner, group, defaults, fresh, pointer in (
            (bpy.types.Object, addon.properties.OdakObjectSettings, OBJECT_DEFAULTS, fresh, "odak"),
            (bpy.types.Object, addon.properties.OdakLensSettings, LENS_DEFAULTS, fresh, "odak_lens"),
            (bpy.types.Scene, addon.properties.OdakSceneSettings, SCENE_DEFAULTS, scene, "odak")):
        assert owner.bl_rna.properties[pointer].fixed_type.identifier == group.__name__
        rna = group.bl_rna.properties
        assert set(rna.keys()) - {"rna_type", "name"} == set(defaults)
        for name, expected in defaults.items():
            value = getattr(getattr(fresh, pointer), name)
            if isinstance(expected, tuple):
                assert tuple(rna[name].default_array) == pytest.approx(expected) and tuple(value) == pytest.approx(expected)
            elif isinstance(expected, float):
                assert rna[name].default == pytest.approx(expected) and value == pytest.approx(expected), name
            elif expected is None:
                assert value is None
            else:
                assert rna[name].default == expected and value == expected, name


def test_panels_poll_and_draw(addon, scene):
    drawn = draw_panels(bpy.context)
    assert set(drawn) == set(PANELS) - {"ODAK_PT_object"}  # no active object: that panel does not poll
    calls = [c for panel in drawn.values() for c in panel]
    for idname in ("odak.add_source", "odak.add_glass_sphere", "odak.add_lens", "odak.add_mirror_plane", "odak.add_detector",
                   "odak.trace", "odak.clear_rays", "odak.render", "odak.mark"):
        assert ("operator", idname) in calls, idname
    for prop in ("draw_rays", "max_bounces", "ambient_index", "ray_radius", "render_path", "render_samples"):
        assert ("prop", f"OdakSceneSettings.{prop}") in drawn["ODAK_PT_tracing"], prop
    assert ("operator property", "odak.add_source.kind=COLLIMATED") in drawn["ODAK_PT_sources"]
    assert ("label", "No light source yet") in drawn["ODAK_PT_sources"]
    assert not [c for c in drawn["ODAK_PT_tracing"] if c[0] == "label" and "torch is not" in str(c[1])]
    bpy.ops.odak.add_source(kind="COLLIMATED")
    bpy.ops.odak.add_glass_sphere(medium="GLASS")
    bpy.ops.odak.add_detector()
    for obj, expected in ((bpy.data.objects["Collimated source"], ("source_kind", "rays", "wavelength", "power",
                                                                     "beam_size")),
                          (bpy.data.objects["Glass sphere"], ("interaction", "medium", "glass")),
                          (bpy.data.objects["Detector"], ("resolution",))):
        bpy.context.view_layer.objects.active = obj
        drawn = draw_panels(bpy.context)
        props = [c[1] for c in drawn["ODAK_PT_object"] if c[0] == "prop"]
        assert props == ["OdakObjectSettings.role"] + [f"OdakObjectSettings.{p}" for p in expected], props
    prefs = bpy.context.preferences.addons[MODULE].preferences
    layout = RecordingLayout()

    class Drawn:  # the preferences, with a layout to draw into
        def __getattr__(self, name):
            return layout if name == "layout" else getattr(prefs, name)
    type(prefs).draw(Drawn(), bpy.context)
    assert ("prop", "OdakPreferences.torch_path") in layout.calls
    assert ("operator", "odak.check_torch") in layout.calls
    assert ("label", f"torch {torch.__version__}") in layout.calls
    assert ("label", "Collimated source") in drawn["ODAK_PT_sources"]
    assert ("label", "Glass sphere") in drawn["ODAK_PT_elements"]
    assert ("label", "Detector") in drawn["ODAK_PT_detector"]

def test_unregister_leaves_nothing_and_register_works_again(addon, scene):
    names = [cls.__name__ for cls in addon.classes]
    classes = (*addon.classes, *addon.properties.classes)
    addon_utils.disable(MODULE, default_set=True)
    try:
        assert addon_utils.check(MODULE) == (False, False)
        for cls in classes:
            assert not cls.is_registered and not hasattr(bpy.types, cls.__name__), cls
        assert not hasattr(bpy.types.Object, "odak") and not hasattr(bpy.types.Scene, "odak")
        assert not hasattr(bpy.types.Object, "odak_lens")
        assert "odak" not in bpy.types.Object.bl_rna.properties and "odak" not in bpy.types.Scene.bl_rna.properties
        for name in OPERATORS:
            with pytest.raises(KeyError):
                getattr(bpy.ops.odak, name).get_rna_type()
        assert MODULE not in bpy.context.preferences.addons
        assert _handlers() == addon.before["handlers"]
        assert [p for p in sys.path if p not in addon.before["path"]] == []
    finally:
        addon_utils.enable(MODULE, default_set=True)
    assert addon_utils.check(MODULE) == (True, True)
    module = sys.modules[MODULE]
    for cls in (*module.classes, *module.properties.classes):
        assert cls.is_registered, cls
    assert sorted(cls.__name__ for cls in module.classes) == sorted(names)
    assert hasattr(bpy.types.Object, "odak") and bpy.ops.odak.trace.get_rna_type().identifier == "ODAK_OT_trace"
    scene = blender.empty_scene()
    bpy.ops.odak.add_source(kind="POINT", rays=1000)
    bpy.ops.odak.add_detector(size=(4.0, 4.0), resolution=(8, 8))
    bpy.context.object.location = (0.0, 0.0, -1.0)
    assert bpy.ops.odak.trace() == {"FINISHED"}
    assert scene.odak.last_detected_rays > 0 and module.deps.preferences() is not None
