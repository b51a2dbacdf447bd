"""The Blender add-on (addon/), headless.

The extension zip is built by the command line (`python -m odak_blender addon build`),
checked with Blender's own extension validator (bl_pkg's blender_ext, the code behind
`blender --command extension validate`), and installed with Blender's own operator
(`bpy.ops.extensions.package_install_files`) into a repository in a temporary folder: in
this process (a repository added for the session, never saved to the preferences) for the
operator tests, and in child processes with BLENDER_USER_RESOURCES pointing at a
temporary folder for a clean install without the source tree on the path, and for a
Blender without torch. What the operators leave in the scene is read back from Blender and
compared with the core run directly on the same scene.
"""
import ast
import inspect
import json
import math
import os
import pathlib
import subprocess
import sys
import textwrap
import tomllib
import zipfile

import numpy as np
import pytest
import torch

bpy = pytest.importorskip("bpy", reason="Blender as a Python module (pip install bpy==5.0.1)")
import addon_utils  # noqa: E402

from core.detector import Detector  # noqa: E402
from core.materials import GLASSES, Constant, glass  # noqa: E402
from core.mesh import Mesh  # noqa: E402
from core.scene import Element, Scene, trace  # noqa: E402
from core.sources import ConeSource  # noqa: E402
from odak_blender import addon_build, blender  # noqa: E402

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
OPERATORS = ("mark", "add_source", "add_glass_sphere", "add_mirror_plane", "add_detector", "trace", "clear_rays",
             "render", "check_torch")
CHANGES_SCENE = ("mark", "add_source", "add_glass_sphere", "add_mirror_plane", "add_detector", "trace", "clear_rays")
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


# ------------------------------------------------------------------ fixtures

@pytest.fixture(scope="module")
def built_zip(tmp_path_factory):
    """The zip, built by the command line as a user would."""
    out = tmp_path_factory.mktemp("addon-build")
    result = subprocess.run([sys.executable, "-m", "odak_blender", "addon", "build", "--out", str(out)], cwd=ROOT,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
    manifest = addon_build.read_manifest()
    path = out / f"{manifest['id']}-{manifest['version']}.zip"
    assert path.is_file() and f"wrote {path}" in result.stdout and "passes Blender's extension validator" in result.stdout
    return path


def _handlers():
    return {name: list(getattr(bpy.app.handlers, name)) for name in dir(bpy.app.handlers)
            if isinstance(getattr(bpy.app.handlers, name), list)}


@pytest.fixture(scope="module")
def addon(built_zip, tmp_path_factory):
    """The add-on installed from the zip with Blender's extension operator into a repository in a
    temporary folder, and enabled. Yields its module; afterwards disabled, the repository removed."""
    folder = tmp_path_factory.mktemp("extensions")
    # Blender reads these each time it needs a user folder: the extension system's caches (compat.dat)
    # and any preferences go to the temporary folder, not to ~/.config. Put back afterwards.
    saved_env = {key: os.environ.get(key) for key in ("BLENDER_USER_EXTENSIONS", "BLENDER_USER_CONFIG")}
    os.environ["BLENDER_USER_EXTENSIONS"] = str(folder / "user-extensions")
    os.environ["BLENDER_USER_CONFIG"] = str(folder / "user-config")
    before = {"handlers": _handlers(), "path": list(sys.path)}
    # This process imported torch before the add-on could ask OpenMP to wait passively (Blender
    # itself gets that, see the clean-install test); one thread keeps these traces fast when
    # other processes share the cores. Put back afterwards.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    repos = bpy.context.preferences.extensions.repos
    repo = repos.new(name="odak test", module=REPO, custom_directory=str(folder / "repo"), source="USER")
    try:
        result = bpy.ops.extensions.package_install_files(filepath=str(built_zip), repo=REPO, enable_on_install=True)
        assert result == {"FINISHED"}
        assert addon_utils.check(MODULE) == (True, True)
        module = sys.modules[MODULE]
        module.before = before
        assert module.__file__ == str(folder / "repo" / "odak" / "__init__.py")
        assert bpy.utils.user_resource("EXTENSIONS") == str(folder / "user-extensions")
        yield module
    finally:
        if addon_utils.check(MODULE)[1]:
            addon_utils.disable(MODULE, default_set=True)
        repos.remove(repo)
        blender.empty_scene()
        torch.set_num_threads(threads)
        for key, value in saved_env.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


@pytest.fixture
def scene(addon):
    scene = blender.empty_scene()
    assert addon_utils.check(MODULE)[1], "the empty file disabled the add-on"
    scene.cursor.location = (0.0, 0.0, 0.0)
    return scene


def state(scene):
    """What an operator could change: every object with its role and placement, the datablock counts."""
    bpy.context.view_layer.update()
    objects = tuple(sorted((o.name, o.type, o.odak.role, tuple(round(v, 6) for v in o.matrix_world.translation))
                           for o in bpy.data.objects))
    counts = {kind: len(getattr(bpy.data, kind)) for kind in ("objects", "meshes", "materials", "images", "lights",
                                                               "hair_curves", "cameras")}
    rays = scene.odak.rays_object.name if scene.odak.rays_object else None
    return objects, counts, rays, scene.odak.last_report, tuple(bpy.context.selected_objects)


def curve_points(obj):
    data = obj.data
    positions = np.empty(len(data.points) * 3, dtype=np.float32)
    data.attributes["position"].data.foreach_get("vector", positions)
    return positions.reshape(-1, 3)


def world_mesh(obj):
    """The object's triangles in world space, read here from the mesh data (location and a rotation about Z)."""
    mesh = obj.data
    mesh.calc_loop_triangles()
    co = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
    mesh.vertices.foreach_get("co", co)
    faces = np.empty(len(mesh.loop_triangles) * 3, dtype=np.int32)
    mesh.loop_triangles.foreach_get("vertices", faces)
    world = np.array(obj.matrix_world, dtype=np.float64)
    vertices = co.reshape(-1, 3).astype(np.float64) @ world[:3, :3].T + world[:3, 3]
    return Mesh(torch.tensor(vertices, dtype=torch.float32), torch.tensor(faces.reshape(-1, 3), dtype=torch.long))


# ------------------------------------------------------------------ the build and the manifest

def test_manifest_passes_blenders_validator_and_a_broken_one_does_not(tmp_path):
    ok, messages = addon_build.validate(ROOT / "addon")
    assert ok, messages
    manifest = addon_build.read_manifest()
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert manifest["version"] == project["version"] and manifest["blender_version_min"] == "4.2.0"
    assert manifest["id"] == "odak" and manifest["type"] == "add-on" and "wheels" not in manifest
    broken = tmp_path / "addon"
    broken.mkdir()
    (broken / "__init__.py").write_text("")
    text = (ROOT / "addon" / addon_build.MANIFEST).read_text()
    (broken / addon_build.MANIFEST).write_text(text.replace('tags = ["3D View"', 'tags = ["Optics"'))
    ok, messages = addon_build.validate(broken)
    assert not ok and any("Optics" in m for m in messages), messages


def test_build_zip_holds_the_addon_core_and_odak_blender(built_zip, tmp_path):
    with zipfile.ZipFile(built_zip) as archive:
        names = archive.namelist()
        sources = {n: archive.read(n).decode() for n in names if n.endswith(".py")}
        manifest = tomllib.loads(archive.read("blender_manifest.toml").decode())
    assert manifest == addon_build.read_manifest()
    addon_files = sorted(p.relative_to(ROOT / "addon").as_posix() for p in (ROOT / "addon").iterdir()
                         if p.is_file() and not p.name.startswith("."))
    for name in addon_files:
        assert name in names, name
    for package in addon_build.VENDORED:
        expected = sorted(p.relative_to(ROOT).as_posix() for p in (ROOT / package).rglob("*")
                          if p.is_file() and "__pycache__" not in p.parts and p.suffix != ".pyc")
        assert sorted(n for n in names if n.startswith(package + "/")) == expected
    assert "odak_blender/scenes/default.toml" in names and "core/__init__.py" in names
    assert not [n for n in names if "__pycache__" in n or n.endswith(".pyc") or "/." in n or n.startswith(".")]
    assert sorted(names) == names  # deterministic order
    for name, text in sources.items():
        compile(text, name, "exec")
        if name.split("/")[0] in addon_build.VENDORED:
            assert addon_build.absolute_imports(text) == [], name
    assert "from ...core.mesh import Mesh" in sources["odak_blender/blender/_geometry.py"]
    assert "from ..core.scene import trace" in sources["odak_blender/pipeline.py"]
    ok, messages = addon_build.validate(built_zip)
    assert ok, messages
    again = addon_build.build(tmp_path / "again.zip")
    assert again.read_bytes() == built_zip.read_bytes()  # the same sources give the same bytes


def test_a_failed_build_leaves_the_old_zip(tmp_path):
    target = tmp_path / "odak.zip"
    good = addon_build.build(target)
    before = good.read_bytes()
    broken = tmp_path / "addon"
    broken.mkdir()
    for path in (ROOT / "addon").glob("*.py"):
        (broken / path.name).write_bytes(path.read_bytes())
    text = (ROOT / "addon" / addon_build.MANIFEST).read_text()
    (broken / addon_build.MANIFEST).write_text(text.replace('tagline = "', 'tagline = "Ends with a full stop.'))
    with pytest.raises(addon_build.BuildError, match="tagline"):
        addon_build.build(target, addon_dir=broken)
    assert target.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["addon", "odak.zip"]  # no temporary file left


def test_vendoring_makes_every_import_form_relative():
    source = textwrap.dedent("""\
        import os, core
        import core.mesh as m
        import core.mesh
        from core.scene import trace  # noqa
        from core import (kernels,
                          tools)
        from odak_blender.blender import add_rays
        from .pipeline import run
        import odak_blenderish


        def later():
            from core.ray import Rays
            return resources.files("odak_blender") / "scenes", importlib.import_module("core.tools")
        """)
    text = addon_build.vendor_source(source, "odak_blender.blender._geometry")
    assert addon_build.absolute_imports(text) == []
    assert "import odak_blenderish" in text and "from .pipeline import run" in text and "# noqa" in text
    imports = {ast.unparse(node) for node in ast.walk(ast.parse(text)) if isinstance(node, (ast.Import, ast.ImportFrom))}
    for expected in ("import os", "from ... import core", "from ...core import mesh as m", "from ...core.scene import trace",
                     "from ...core import kernels, tools", "from ...odak_blender.blender import add_rays",
                     "from ...core.ray import Rays"):
        assert expected in imports, (expected, imports)
    assert "(__name__.rsplit('.', 3)[0] + '.odak_blender')" in text.replace('"', "'")
    package = addon_build.vendor_source("from core import kernels\n", "core", is_package=True)
    assert package.strip() == "from ..core import kernels"


def test_torch_env_makes_a_venv_and_names_its_site_packages(tmp_path):
    commands = []

    def run(command, **options):
        commands.append(command)
        return subprocess.CompletedProcess(command, 0, stdout="3.11\n", stderr="")

    env = tmp_path / "odak-torch"
    folder = addon_build.torch_env(env, python="/usr/bin/python3.11", run=run,
                                   index_url="https://download.pytorch.org/whl/cpu")
    assert commands[1] == ["/usr/bin/python3.11", "-m", "venv", str(env)]
    assert commands[2][1:] == ["-m", "pip", "install", "torch==2.13.0", "--index-url",
                               "https://download.pytorch.org/whl/cpu"]
    assert commands[2][0] == str(env / "bin" / "python") and folder == env / "lib" / "python3.11" / "site-packages"
    assert str(addon_build.site_packages("C:\\odak-torch", "3.11", windows=True)) == "C:\\odak-torch\\Lib\\site-packages"


def test_glass_list_is_the_cores_catalogue(addon):
    assert addon.properties.GLASSES == tuple(sorted(GLASSES))
    items = addon.properties.OdakObjectSettings.bl_rna.properties["glass"].enum_items.keys()
    assert sorted(items) == sorted(GLASSES)
    for name in GLASSES:
        glass(name)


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
    for owner, group, defaults, fresh in (
            (bpy.types.Object, addon.properties.OdakObjectSettings, OBJECT_DEFAULTS, bpy.data.objects.new("fresh", None)),
            (bpy.types.Scene, addon.properties.OdakSceneSettings, SCENE_DEFAULTS, scene)):
        assert owner.bl_rna.properties["odak"].fixed_type.identifier == group.__name__
        rna = group.bl_rna.properties
        assert set(rna.keys()) - {"rna_type", "name"} == set(defaults)
        for name, expected in defaults.items():
            value = getattr(fresh.odak, name)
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
    for idname in ("odak.add_source", "odak.add_glass_sphere", "odak.add_mirror_plane", "odak.add_detector",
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


# ------------------------------------------------------------------ the operators

def test_add_operators_make_the_objects_with_their_settings(addon, scene):
    scene.cursor.location = (1.0, 2.0, 3.0)
    assert bpy.ops.odak.add_source(kind="CONE", rays=1234, wavelength=633.0, power=2.5,
                                   cone_angle=math.radians(20.0)) == {"FINISHED"}
    source = bpy.context.object
    assert source.type == "LIGHT" and source.data.type == "SPOT" and source.data.energy == 0.0
    assert tuple(source.location) == (1.0, 2.0, 3.0) and bpy.context.selected_objects == [source]
    settings = source.odak
    assert (settings.role, settings.source_kind, settings.rays) == ("SOURCE", "CONE", 1234)
    assert (settings.wavelength, settings.power) == (pytest.approx(633.0), pytest.approx(2.5))
    assert source.data.spot_size == pytest.approx(math.radians(40.0))  # the viewport cone shows the half-angle
    settings.source_kind = "COLLIMATED"
    assert source.data.type == "SUN"
    scene.cursor.location = (0.0, 0.0, 0.0)
    assert bpy.ops.odak.add_glass_sphere(radius=0.25, subdivisions=3, ior=1.7) == {"FINISHED"}
    sphere = bpy.context.object
    assert (sphere.odak.role, sphere.odak.interaction, sphere.odak.ior) == ("ELEMENT", "REFRACT", pytest.approx(1.7))
    assert len(sphere.data.polygons) == 320
    radii = np.linalg.norm(np.array([v.co for v in sphere.data.vertices]), axis=1)
    assert radii == pytest.approx(np.full(len(radii), 0.25), abs=1e-6)
    assert blender.ior_of(sphere.data.materials[0]) == pytest.approx(1.7)
    assert bpy.ops.odak.add_glass_sphere(medium="GLASS", glass="N-SF11") == {"FINISHED"}
    assert blender.ior_of(bpy.context.object.data.materials[0]) == pytest.approx(1.78472, abs=2e-5)
    assert bpy.ops.odak.add_mirror_plane(size=0.8) == {"FINISHED"}
    mirror = bpy.context.object
    assert (mirror.odak.role, mirror.odak.interaction) == ("ELEMENT", "REFLECT")
    assert tuple(mirror.dimensions) == pytest.approx((0.8, 0.8, 0.0))
    assert mirror.data.materials[0].node_tree.nodes["Principled BSDF"].inputs["Metallic"].default_value == 1.0
    assert bpy.ops.odak.add_detector(size=(1.2, 0.6), resolution=(30, 20)) == {"FINISHED"}
    first = bpy.context.object
    image = addon.drawing.detector_image(first)
    assert (first.odak.role, tuple(first.odak.resolution)) == ("DETECTOR", (30, 20))
    assert tuple(image.size) == (30, 20) and image.packed_file is not None and blender.image_pixels(image)[..., :3].max() == 0
    assert bpy.ops.odak.add_detector() == {"FINISHED"}
    assert first.odak.role == "NONE" and bpy.context.object.odak.role == "DETECTOR"  # one detector per scene
    empty = bpy.data.objects.new("Empty", None)
    scene.collection.objects.link(empty)
    for obj in bpy.context.selected_objects:
        obj.select_set(False)
    empty.select_set(True)
    sphere.select_set(True)
    assert bpy.ops.odak.mark(role="SOURCE") == {"FINISHED"}
    assert empty.odak.role == "SOURCE" and sphere.odak.role == "SOURCE"
    assert bpy.ops.odak.mark(role="NONE") == {"FINISHED"} and empty.odak.role == sphere.odak.role == "NONE"
    spot = bpy.data.objects.new("Spot", bpy.data.lights.new("Spot", "SPOT"))
    spot.data.spot_size = math.radians(60.0)
    lamp = bpy.data.objects.new("Lamp", bpy.data.lights.new("Lamp", "POINT"))
    for obj in (spot, lamp):
        scene.collection.objects.link(obj)
    _select(spot, lamp)
    assert bpy.ops.odak.mark(role="SOURCE") == {"FINISHED"}
    assert (spot.odak.source_kind, spot.data.type) == ("CONE", "SPOT")
    assert spot.odak.cone_angle == pytest.approx(math.radians(30.0)) and spot.data.spot_size == pytest.approx(math.radians(60.0))
    assert (lamp.odak.source_kind, lamp.data.type, lamp.odak.role) == ("POINT", "POINT", "SOURCE")


def _optics_scene(rays=20000, rotation=0.0, medium="INDEX"):
    """A cone source above a glass sphere, an absorbing square beside it, a detector below, made with
    the operators; returns the objects and the same scene built directly in the core."""
    scene = bpy.context.scene
    scene.cursor.location = (0.0, 0.0, 3.0)
    bpy.ops.odak.add_source(kind="CONE", rays=rays, power=2.0, cone_angle=math.radians(12.0), wavelength=500.0)
    scene.cursor.location = (0.1, 0.0, 0.2)
    bpy.ops.odak.add_glass_sphere(radius=0.5, subdivisions=3, ior=1.5, medium=medium, glass="N-BK7")
    sphere = bpy.context.object
    scene.cursor.location = (0.45, 0.3, 1.2)
    bpy.ops.odak.add_mirror_plane(size=0.3)
    absorber = bpy.context.object
    absorber.odak.interaction = "ABSORB"
    scene.cursor.location = (0.0, 0.0, -1.5)
    bpy.ops.odak.add_detector(size=(2.0, 1.5), resolution=(40, 30))
    detector = bpy.context.object
    detector.rotation_euler = (0.0, 0.0, rotation)
    bpy.context.view_layer.update()
    up = (-math.sin(rotation), math.cos(rotation), 0.0)
    material = glass("N-BK7") if medium == "GLASS" else Constant(1.5)
    reference = Scene([ConeSource([0.0, 0.0, 3.0], [0.0, 0.0, -1.0], half_angle=12.0, rays=rays, wavelength=500.0,
                                  power=2.0)],
                      [Element("Glass sphere", world_mesh(sphere), "refract", material),
                       Element("Mirror", world_mesh(absorber), "absorb")],
                      detector=Detector([0.0, 0.0, -1.5], [0.0, 0.0, 1.0], (2.0, 1.5), (40, 30), up=up))
    return detector, reference


@pytest.mark.parametrize("rotation, medium", [(0.0, "INDEX"), (math.pi / 2, "GLASS")], ids=["index", "glass-rotated"])
def test_trace_matches_the_core_on_the_same_scene(addon, scene, rotation, medium):
    scene.odak.draw_rays = 300
    detector, reference = _optics_scene(rotation=rotation, medium=medium)
    with torch.no_grad():
        expected = trace(reference, keep_paths=300)
    drawn = int(expected.paths.ray.unique().numel())
    assert drawn == 300
    assert bpy.ops.odak.trace() == {"FINISHED"}
    settings = scene.odak
    rays = settings.rays_object
    assert rays is not None and rays.type == "CURVES" and rays.name == "Odak rays"
    segments = len(expected.paths)
    assert segments > drawn and len(rays.data.curves) == segments == settings.last_segments
    points = curve_points(rays).reshape(segments, 2, 3)
    # float32 throughout (the cone angle is stored as float32 radians: 11.9999997 degrees here): segment
    # ends agree to a few ulp of the 6 m an escaping ray is drawn, pixels to 1e-5 of the peak
    assert points[:, 0] == pytest.approx(expected.paths.start.numpy(), abs=5e-6)
    assert points[:, 1] == pytest.approx(expected.paths.end.numpy(), abs=5e-5)
    image = blender.image_pixels(addon.drawing.detector_image(detector))
    assert image.shape == (30, 40, 4)
    assert image[..., 0] == pytest.approx(expected.image.numpy(), abs=1e-5 * float(expected.image.max()))
    total = expected.stats["image_power"]
    assert 0.2 < total < 2.0 and float(image[..., 0].sum()) == pytest.approx(total, rel=1e-5)
    assert settings.last_image_power == pytest.approx(total, rel=1e-6)
    assert settings.last_rays == 20000 and settings.last_detected_rays == expected.stats["detected_rays"]
    assert expected.stats["absorbed_rays"] > 0 and settings.traced
    assert settings.last_report.startswith("traced 20,000 rays in ")
    assert f"drew 300 rays as {segments:,} segments" in settings.last_report
    emission = detector.data.materials[0].node_tree.nodes["Emission"].inputs["Strength"].default_value
    assert emission == pytest.approx(1.0 / float(expected.image.max()), rel=1e-5)


def test_trace_replaces_its_rays_and_clear_removes_them(addon, scene):
    _optics_scene(rays=2000)
    scene.odak.draw_rays = 50
    assert bpy.ops.odak.trace() == {"FINISHED"}
    first = scene.odak.last_segments
    scene.odak.draw_rays = 20
    assert bpy.ops.odak.trace() == {"FINISHED"}
    curves = [o for o in bpy.data.objects if o.type == "CURVES"]
    assert len(curves) == 1 and len(bpy.data.hair_curves) == 1 and curves[0] == scene.odak.rays_object
    assert len(curves[0].data.curves) == scene.odak.last_segments < first
    assert len(bpy.data.images) == 1  # the detector's image was reused, not added again
    materials = len(bpy.data.materials)
    assert bpy.ops.odak.clear_rays() == {"FINISHED"}
    assert scene.odak.rays_object is None and len(bpy.data.hair_curves) == 0
    assert not [o for o in bpy.data.objects if o.type == "CURVES"] and len(bpy.data.materials) == materials - 1
    before = state(scene)
    assert bpy.ops.odak.clear_rays() == {"CANCELLED"} and state(scene) == before
    scene.odak.draw_rays = 0
    assert bpy.ops.odak.trace() == {"FINISHED"} and scene.odak.rays_object is None and scene.odak.last_segments == 0


def _select(*objects):
    for obj in bpy.context.selected_objects:
        obj.select_set(False)
    for obj in objects:
        obj.select_set(True)


def _empty(name="Empty", role="NONE"):
    obj = bpy.data.objects.new(name, None)
    bpy.context.scene.collection.objects.link(obj)
    obj.odak.role = role
    return obj


def _camera():
    camera = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
    bpy.context.scene.collection.objects.link(camera)
    camera.location = (0.0, 0.0, 6.0)
    bpy.context.scene.camera = camera
    return camera


BAD_INPUT = {
    "trace, no source": (lambda: bpy.ops.odak.add_detector(), lambda: bpy.ops.odak.trace(), "no light source"),
    "trace, a source alone": (lambda: bpy.ops.odak.add_source(), lambda: bpy.ops.odak.trace(),
                              "nothing for the rays to meet"),
    "trace, a non-mesh element": (lambda: (bpy.ops.odak.add_source(), _empty("Handle", "ELEMENT")),
                                  lambda: bpy.ops.odak.trace(),
                                  "'Handle' is marked as an optical element but is a empty object, not a mesh"),
    "trace, two detectors": (lambda: (bpy.ops.odak.add_source(), bpy.ops.odak.add_detector(),
                                      bpy.ops.odak.add_mirror_plane(), setattr(bpy.context.object.odak, "role", "DETECTOR")),
                             lambda: bpy.ops.odak.trace(), "2 objects are marked as the detector"),
    "trace, a flat detector edge-on": (lambda: (bpy.ops.odak.add_source(), bpy.ops.odak.add_detector(),
                                                setattr(bpy.context.object, "scale", (1.0, 0.0, 1.0))),
                                       lambda: bpy.ops.odak.trace(), "Detector"),
    "mark, nothing selected": (lambda: (bpy.ops.odak.add_source(), _select()),
                               lambda: bpy.ops.odak.mark(role="ELEMENT"), "nothing selected"),
    "mark, an empty as element": (lambda: _select(_empty()), lambda: bpy.ops.odak.mark(role="ELEMENT"),
                                  "only meshes can be marked as an optical element: 'Empty' (empty)"),
    "mark, two detectors": (lambda: (bpy.ops.odak.add_mirror_plane(), bpy.ops.odak.add_mirror_plane(),
                                     _select(*bpy.data.objects)),
                            lambda: bpy.ops.odak.mark(role="DETECTOR"), "2 objects selected"),
    "add source, zero rays": (lambda: None, lambda: bpy.ops.odak.add_source(rays=0),
                              "rays: expected a positive integer, got 0"),
    "add source, bad wavelength": (lambda: None, lambda: bpy.ops.odak.add_source(wavelength=50.0), "wavelength"),
    "add sphere, negative index": (lambda: None, lambda: bpy.ops.odak.add_glass_sphere(ior=-1.5),
                                   "ior: expected a positive index of refraction, got -1.5"),
    "add sphere, zero radius": (lambda: None, lambda: bpy.ops.odak.add_glass_sphere(radius=0.0), "radius"),
    "add mirror, negative size": (lambda: None, lambda: bpy.ops.odak.add_mirror_plane(size=-1.0), "size"),
    "add detector, zero pixels": (lambda: None, lambda: bpy.ops.odak.add_detector(resolution=(0, 10)),
                                  "resolution: expected 1..8192 pixels each way, got 0 x 10"),
    "render, no camera": (lambda: bpy.ops.odak.add_source(), lambda: bpy.ops.odak.render(filepath="/tmp/odak-x.png"),
                          "the scene has no camera"),
    "render, unsaved relative path": (lambda: _camera(), lambda: bpy.ops.odak.render(filepath="//x.png"),
                                      "not saved yet"),
}


@pytest.mark.parametrize("case", list(BAD_INPUT))
def test_bad_input_reports_an_error_and_changes_nothing(addon, scene, case):
    setup, call, message = BAD_INPUT[case]
    setup()
    bpy.context.view_layer.update()
    before = state(scene)
    with pytest.raises(RuntimeError, match="Error: .*" + message.replace("(", r"\(").replace(")", r"\)")):
        call()
    assert state(scene) == before


def test_missing_torch_path_is_reported_and_changes_nothing(addon, scene, tmp_path):
    prefs = bpy.context.preferences.addons[MODULE].preferences
    bpy.ops.odak.add_source()
    bpy.ops.odak.add_detector()
    bpy.context.object.location = (0.0, 0.0, -1.0)
    before = state(scene)
    try:
        prefs.torch_path = str(tmp_path / "no-such-folder")
        with pytest.raises(RuntimeError, match="Error: " + TORCH_MESSAGE.replace(".", r"\.") + r" \('.*no-such-folder' is not a folder\)"):
            bpy.ops.odak.trace()
        with pytest.raises(RuntimeError, match="is not a folder"):
            bpy.ops.odak.check_torch()
        assert state(scene) == before
        prefs.torch_path = str(tmp_path)  # a real folder (torch itself comes from where it was imported)
        assert bpy.ops.odak.trace() == {"FINISHED"} and str(tmp_path) == sys.path[-1]
    finally:
        prefs.torch_path = ""
    addon.deps.remove_paths()
    assert str(tmp_path) not in sys.path


def test_render_writes_the_file_and_leaves_the_settings(addon, scene, tmp_path):
    _optics_scene(rays=2000)
    scene.odak.draw_rays = 100
    scene.odak.ray_radius = 0.02
    assert bpy.ops.odak.trace() == {"FINISHED"}
    _camera()
    scene.render.engine = "BLENDER_WORKBENCH"
    scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = 32, 24, 50
    scene.odak.render_samples = 2
    render_file = scene.render.filepath
    path = tmp_path / "render.png"
    assert bpy.ops.odak.render(filepath=str(path)) == {"FINISHED"}
    pixels = blender.read_image(path)
    assert pixels.shape == (24, 32, 4) and pixels[..., :3].max() > 0.2  # the rays and the detector glow
    assert scene.render.engine == "BLENDER_WORKBENCH" and scene.render.resolution_percentage == 50
    assert scene.render.image_settings.file_format == "PNG" and scene.render.filepath == render_file
    before = path.read_bytes()
    with pytest.raises(RuntimeError, match="Error: render: path: expected an image extension"):
        bpy.ops.odak.render(filepath=str(tmp_path / "render.xyz"))
    assert scene.render.engine == "BLENDER_WORKBENCH" and path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["render.png"]
    scene.odak.render_path = str(tmp_path / "from-settings.exr")
    assert bpy.ops.odak.render() == {"FINISHED"} and blender.read_image(tmp_path / "from-settings.exr").shape == (24, 32, 4)


def test_settings_and_image_are_saved_with_the_blend(addon, scene, tmp_path):
    detector, _ = _optics_scene(rays=3000)
    assert bpy.ops.odak.trace() == {"FINISHED"}
    pixels = blender.image_pixels(addon.drawing.detector_image(detector))
    segments = scene.odak.last_segments
    blender.save_blend(tmp_path / "scene.blend")
    scene = blender.open_blend(tmp_path / "scene.blend")
    detector = bpy.data.objects["Detector"]
    assert blender.image_pixels(addon.drawing.detector_image(detector)) == pytest.approx(pixels)
    assert (detector.odak.role, tuple(detector.odak.resolution)) == ("DETECTOR", (40, 30))
    assert bpy.data.objects["Glass sphere"].odak.interaction == "REFRACT"
    assert bpy.data.objects["Cone source"].odak.rays == 3000
    assert scene.odak.rays_object.name == "Odak rays" and len(scene.odak.rays_object.data.curves) == segments
    assert scene.odak.last_rays == 3000


def test_undo_steps(addon, scene):
    bpy.ops.ed.undo_push(message="start")  # headless Blender starts its undo system on the first push
    assert bpy.ops.odak.add_glass_sphere("EXEC_DEFAULT", True, radius=0.3) == {"FINISHED"}
    assert "Glass sphere" in bpy.data.objects
    bpy.ops.ed.undo()
    assert "Glass sphere" not in bpy.data.objects
    bpy.ops.ed.redo()
    assert bpy.data.objects["Glass sphere"].odak.role == "ELEMENT"
    assert bpy.ops.odak.add_source("EXEC_DEFAULT", True, rays=500) == {"FINISHED"}
    assert bpy.ops.odak.trace("EXEC_DEFAULT", True) == {"FINISHED"}
    assert bpy.context.scene.odak.rays_object is not None and bpy.context.scene.odak.traced
    bpy.ops.ed.undo()
    assert bpy.context.scene.odak.rays_object is None and not bpy.context.scene.odak.traced
    assert not [o for o in bpy.data.objects if o.type == "CURVES"] and "Cone source" in bpy.data.objects
    with pytest.raises(RuntimeError, match="rays: expected a positive integer"):
        bpy.ops.odak.add_source("EXEC_DEFAULT", True, rays=0)
    bpy.ops.ed.undo()  # the failed operator pushed no step: this undoes adding the source
    assert "Cone source" not in bpy.data.objects and "Glass sphere" in bpy.data.objects


def test_unregister_leaves_nothing_and_register_works_again(addon, scene):
    names = [cls.__name__ for cls in addon.classes]
    classes = (*addon.classes, *addon.properties.classes)
    addon_utils.disable(MODULE, default_set=True)
    try:
        assert addon_utils.check(MODULE) == (False, False)
        for cls in classes:
            assert not cls.is_registered and not hasattr(bpy.types, cls.__name__), cls
        assert not hasattr(bpy.types.Object, "odak") and not hasattr(bpy.types.Scene, "odak")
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


# ------------------------------------------------------------------ a clean Blender, and one without torch

PRELUDE = """\
import json, os, sys
{recorder}
{draw_panels}
PANELS = {panels!r}

def result(value):
    print("RESULT " + json.dumps(value))
"""


def run_blender(tmp_path, body, **values):
    """Run `body` in a fresh Python with bpy, Blender's user folders in `tmp_path`; returns its RESULT."""
    script = PRELUDE.format(recorder=inspect.getsource(RecordingLayout), draw_panels=inspect.getsource(draw_panels),
                            panels=PANELS) + textwrap.dedent(body).format(**values)
    path = tmp_path / "script.py"
    path.write_text(script)
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "blender"))
    for key in ("BLENDER_USER_CONFIG", "BLENDER_USER_SCRIPTS", "BLENDER_USER_EXTENSIONS", "PYTHONPATH"):
        env.pop(key, None)
    run = subprocess.run([sys.executable, str(path)], cwd=tmp_path, env=env, capture_output=True, text=True,
                         timeout=240)
    lines = [line for line in run.stdout.splitlines() if line.startswith("RESULT ")]
    assert run.returncode == 0 and lines, run.stdout[-4000:] + run.stderr[-4000:]
    return json.loads(lines[-1][len("RESULT "):])


def test_install_in_a_clean_blender_uses_the_zips_own_packages(built_zip, tmp_path):
    out = run_blender(tmp_path, """
        # No source tree: drop the editable install's finder, so only the zip's copies can be imported.
        sys.meta_path[:] = [f for f in sys.meta_path if not getattr(f, "__module__", "").startswith("__editable__")]
        sys.path[:] = [p for p in sys.path if p not in ("", {root!r})]
        for name in ("core", "odak_blender"):
            try:
                __import__(name)
                raise SystemExit(name + " is importable from outside the zip")
            except ModuleNotFoundError:
                pass
        import bpy
        import addon_utils
        name = "bl_ext.user_default.odak"
        installed = bpy.ops.extensions.package_install_files(filepath={zip!r}, repo="user_default", enable_on_install=True)
        module = sys.modules[name]
        bpy.ops.wm.read_homefile(use_empty=True)
        scene = bpy.context.scene
        scene.cursor.location = (0, 0, 2)
        bpy.ops.odak.add_source(kind="POINT", rays=4000)
        scene.cursor.location = (0, 0, 0)
        bpy.ops.odak.add_mirror_plane(size=1.0)
        bpy.context.object.odak.interaction = "ABSORB"
        scene.cursor.location = (0, 0, 3)
        bpy.ops.odak.add_detector(size=(2.0, 2.0), resolution=(16, 16))
        traced = bpy.ops.odak.trace()
        core = sys.modules[name + ".core.scene"]
        pipeline = __import__(name + ".odak_blender.pipeline", fromlist=["x"])
        first = dict(detected=scene.odak.last_detected_rays, power=scene.odak.last_image_power,
                     segments=scene.odak.last_segments)
        addon_utils.disable(name, default_set=True)
        gone = [not hasattr(bpy.types, n) for n in ("ODAK_OT_trace", "ODAK_PT_tracing", "OdakObjectSettings")]
        gone.append(not hasattr(bpy.types.Object, "odak"))
        addon_utils.enable(name, default_set=True)
        bpy.context.scene.odak.draw_rays = 10
        again = bpy.ops.odak.trace()
        detected_again = bpy.context.scene.odak.last_detected_rays
        # 100,000 rays through a glass sphere, an absorber and a tilted mirror to a detector, as from the panel
        import time
        bpy.ops.wm.read_homefile(use_empty=True)
        scene = bpy.context.scene
        for where, add in (((0, 0, 3), lambda: bpy.ops.odak.add_source(kind="CONE", rays=100000, cone_angle=0.21)),
                           ((0.1, 0, 0.2), lambda: bpy.ops.odak.add_glass_sphere(radius=0.5)),
                           ((0.45, 0.3, 1.2), lambda: bpy.ops.odak.add_mirror_plane(size=0.3)),
                           ((1.5, 0, -1.0), lambda: bpy.ops.odak.add_mirror_plane(size=1.0)),
                           ((0, 0, -1.5), lambda: bpy.ops.odak.add_detector(size=(2.0, 2.0), resolution=(128, 128)))):
            scene.cursor.location = where
            add()
        bpy.data.objects["Mirror"].odak.interaction = "ABSORB"
        bpy.data.objects["Mirror.001"].rotation_euler = (0.0, 1.05, 0.0)
        scene.odak.draw_rays = 1000
        big = []
        for run in range(2):
            clock = time.perf_counter()
            traced_big = bpy.ops.odak.trace()
            big.append(dict(wall=time.perf_counter() - clock, trace=scene.odak.last_seconds,
                            operator=scene.odak.last_total_seconds, rays=scene.odak.last_rays,
                            segments=scene.odak.last_segments, detected=scene.odak.last_detected_rays,
                            report=scene.odak.last_report))
        torch = sys.modules["torch"]
        mesh = sys.modules[name + ".core.mesh"]
        result(dict(installed=sorted(installed), traced=sorted(traced), again=sorted(again), first=first,
                    detected_again=detected_again, gone=gone, big=big, omp=os.environ.get("OMP_WAIT_POLICY"),
                    threads=torch.get_num_threads(), embree=mesh.embree_available(),
                    module_file=module.__file__, core_file=core.__file__,
                    top_level=[m for m in ("core", "odak_blender") if m in sys.modules],
                    scenes=sorted(pipeline.builtin_scenes()), extensions=bpy.utils.user_resource("EXTENSIONS")))
        """, zip=str(built_zip), root=str(ROOT))
    folder = pathlib.Path(out["extensions"]) / "user_default" / "odak"
    assert out["installed"] == out["traced"] == out["again"] == ["FINISHED"]
    assert pathlib.Path(out["extensions"]).is_relative_to(tmp_path)
    assert out["module_file"] == str(folder / "__init__.py") and out["core_file"] == str(folder / "core" / "scene.py")
    assert out["top_level"] == [] and out["scenes"] == ["default"] and all(out["gone"])
    # a point source 2 m under a 2 m detector 1 m above an absorber of 1 m: a quarter of the sphere's
    # directions reach the detector (the solid angle of a 2 x 2 square seen from 1 m: 2/3 pi sr, 1/6 of 4 pi)
    assert out["first"]["detected"] == out["detected_again"]
    assert out["first"]["power"] == pytest.approx(out["first"]["detected"] / 4000, rel=1e-5)
    assert out["first"]["detected"] / 4000 == pytest.approx(1 / 6, abs=0.01)
    assert out["omp"] == "PASSIVE"  # set by the add-on before it imported torch
    first, second = out["big"]
    print(f"\n100,000 rays from the operator in a fresh Blender ({out['threads']} torch threads, "
          f"Embree {out['embree']}): trace {first['trace']:.2f} s, operator {first['operator']:.2f} s, "
          f"again {second['trace']:.2f} s / {second['operator']:.2f} s; {first['segments']:,} segments drawn")
    for run in (first, second):
        assert run["rays"] == 100_000 and run["detected"] > 50_000 and 1000 <= run["segments"] < 20_000
        assert run["trace"] <= run["operator"] <= run["wall"] < 30.0
    assert first["detected"] == second["detected"] and first["segments"] == second["segments"]


def test_without_torch_the_panel_draws_and_the_operators_say_what_is_missing(built_zip, tmp_path):
    out = run_blender(tmp_path, """
        sys.modules["torch"] = None  # a Blender without torch: `import torch` raises ImportError
        import bpy
        name = "bl_ext.user_default.odak"
        bpy.ops.extensions.package_install_files(filepath={zip!r}, repo="user_default", enable_on_install=True)
        bpy.ops.wm.read_homefile(use_empty=True)
        drawn = draw_panels(bpy.context)
        errors = {{}}
        for call in ("trace", "add_glass_sphere", "add_detector", "check_torch"):
            try:
                getattr(bpy.ops.odak, call)()
                errors[call] = None
            except RuntimeError as error:
                errors[call] = str(error).strip()
        objects_after_errors = [o.name for o in bpy.data.objects]
        added = bpy.ops.odak.add_source()
        bpy.context.view_layer.objects.active = bpy.data.objects[0]
        drawn_with_source = draw_panels(bpy.context)
        try:
            bpy.ops.odak.trace()
        except RuntimeError as error:
            errors["trace with a source"] = str(error).strip()
        result(dict(drawn={{k: [list(map(str, c)) for c in v] for k, v in drawn.items()}}, errors=errors,
                    objects_after_errors=objects_after_errors, added=sorted(added),
                    objects=[o.name for o in bpy.data.objects], panels_with_source=sorted(drawn_with_source),
                    torch=repr(sys.modules.get("torch", "absent")),
                    core=[m for m in sys.modules if m.startswith(name + ".core")]))
        """, zip=str(built_zip))
    assert sorted(out["drawn"]) == sorted(set(PANELS) - {"ODAK_PT_object"})
    labels = " ".join(c[1] for c in out["drawn"]["ODAK_PT_tracing"] if c[0] == "label")
    assert "torch is not importable: set the path in the add-on preferences" in labels
    assert "no torch on Blender's Python path" in labels
    for call in ("trace", "add_glass_sphere", "add_detector", "check_torch"):
        assert out["errors"][call].startswith("Error: " + TORCH_MESSAGE + " (ModuleNotFoundError: import of torch halted"), out["errors"][call]
    assert out["errors"]["trace with a source"].startswith("Error: " + TORCH_MESSAGE)
    assert out["objects_after_errors"] == [] and out["added"] == ["FINISHED"] and out["objects"] == ["Cone source"]
    assert out["panels_with_source"] == sorted(PANELS)
    assert out["torch"] == "None" and out["core"] == []  # nothing imported the core, torch stayed blocked
