"""The add-on's operators in this process (the `addon` fixture in conftest.py): adding sources, elements
and detectors, marking objects, trace, clear and render, bad input and a missing torch path (an error,
nothing changed), what is saved with the .blend, and undo. What the operators leave in the scene is
read back from Blender and compared with the core run directly on the same scene.
"""
import math
import sys

import numpy as np
import pytest
import torch

bpy = pytest.importorskip("bpy", reason="Blender as a Python module (pip install bpy==5.0.1)")

import mathutils  # noqa: E402

from addon_helpers import MODULE, TORCH_MESSAGE, RecordingLayout, draw_panels  # noqa: E402
from core.detector import Detector  # noqa: E402
from core.materials import Constant, glass  # noqa: E402
from core.surfaces import Mesh  # noqa: E402
from core.scene import Element, Scene, trace  # noqa: E402
from core.sources import ConeSource  # noqa: E402
from odak_blender import blender  # noqa: E402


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
        expected = trace(reference, keep_paths=reference.drawn_rays(300))  # the rays the add-on draws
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
    "add lens, unknown glass": (lambda: None, lambda: bpy.ops.odak.add_lens(glass_1="crown"),
                                "glass 1: expected a glass name from the SCHOTT, OHARA, CDGM catalogues"),
    "add lens, zero diameter": (lambda: None, lambda: bpy.ops.odak.add_lens(diameter=0.0), "diameter"),
    "add lens, crossing surfaces": (lambda: None, lambda: bpy.ops.odak.add_lens(thickness_1=0.05),
                                    "thickness: surfaces.0. and surfaces.1. cross inside the diameter"),
    "add lens, negative thickness": (lambda: None, lambda: bpy.ops.odak.add_lens(cemented=True, thickness_2=-0.1),
                                     "T2: expected a centre thickness >= 0"),
    "trace, a lens of unknown glass": (lambda: (bpy.ops.odak.add_source(), bpy.ops.odak.add_lens(segments=16),
                                                setattr(bpy.context.object.odak_lens, "glass_1", "crown")),
                                       lambda: bpy.ops.odak.trace(), "'Lens': glass 1: expected a glass name"),
    "trace, a lens scaled unevenly": (lambda: (bpy.ops.odak.add_source(), bpy.ops.odak.add_lens(segments=16),
                                               setattr(bpy.context.object, "scale", (1.0, 2.0, 1.0))),
                                      lambda: bpy.ops.odak.trace(), "'Lens': a lens needs a uniform scale"),
    "trace, a sphere of unknown glass": (lambda: (bpy.ops.odak.add_source(), bpy.ops.odak.add_glass_sphere(medium="GLASS"),
                                                  setattr(bpy.context.object.odak, "glass", "N-BK77")),
                                         lambda: bpy.ops.odak.trace(), "'Glass sphere': glass: .*close matches: N-BK7"),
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


# ------------------------------------------------------------------ lenses

N_D = {"N-BAF10": 1.67003, "N-SF10": 1.72828, "N-BK7": 1.51680}  # n_d of the SCHOTT data sheets


def _sag(radius, r):
    """z(r) of a spherical cap of signed radius (float64 NumPy; 0: flat)."""
    if radius == 0:
        return np.zeros_like(r)
    c = 1.0 / radius
    return c * r * r / (1.0 + np.sqrt(1.0 - (c * r) ** 2))


def _pieces(obj):
    """`[(vertices [V, 3], faces [F, 3])]` of each material slot's faces (local coordinates), each
    checked to be a closed, consistently oriented manifold."""
    mesh = obj.data
    co = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
    mesh.vertices.foreach_get("co", co)
    co = co.reshape(-1, 3).astype(np.float64)
    loops = np.empty(len(mesh.loops), dtype=np.int32)
    mesh.loops.foreach_get("vertex_index", loops)
    faces = loops.reshape(-1, 3).astype(np.int64)
    slots = np.empty(len(mesh.polygons), dtype=np.int32)
    mesh.polygons.foreach_get("material_index", slots)
    out = []
    for k in range(len(mesh.materials)):
        f = faces[slots == k]
        used = np.unique(f)
        directed = np.concatenate((f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]))
        keys = directed[:, 0] * len(co) + directed[:, 1]
        assert np.unique(keys).size == keys.size and np.isin(directed[:, 1] * len(co) + directed[:, 0], keys).all()
        edges = np.unique(np.sort(directed, axis=1), axis=0)
        assert len(used) - len(edges) + len(f) == 2  # closed: a sphere's topology
        out.append((co[used], f))
    assert sum(len(f) for _, f in out) == len(faces)
    return out


def test_add_lens_makes_its_solids_and_keeps_its_prescription(addon, scene):
    scene.cursor.location = (1.0, 2.0, 3.0)
    assert bpy.ops.odak.add_lens(cemented=True, segments=64) == {"FINISHED"}
    lens = bpy.context.object
    assert lens.name == "Lens" and tuple(lens.location) == (1.0, 2.0, 3.0) and bpy.context.selected_objects == [lens]
    assert (lens.odak.role, lens.odak.interaction) == ("ELEMENT", "REFRACT") and lens.odak_lens.is_lens
    p = lens.odak_lens
    defaults = addon.properties.LENS_DEFAULTS
    radii, thickness = (defaults["radius_1"], defaults["radius_2"], defaults["radius_3"]), (defaults["thickness_1"], defaults["thickness_2"])
    assert p.cemented and (p.radius_1, p.radius_2, p.radius_3) == pytest.approx(radii)
    assert (p.thickness_1, p.thickness_2, p.diameter) == pytest.approx(thickness + (1.0,))
    assert (p.glass_1, p.glass_2) == ("N-BAF10", "N-SF10")
    # One closed solid per glass, each with its own glass's index at the d line.
    assert [m.name for m in lens.data.materials] == ["Lens N-BAF10", "Lens N-SF10"]
    for material, name in zip(lens.data.materials, ("N-BAF10", "N-SF10")):
        assert blender.ior_of(material) == pytest.approx(N_D[name], abs=2e-5)
    # Light goes along local -Z: the first vertex at the origin, the surfaces below it.
    vertex_z = (0.0, thickness[0], thickness[0] + thickness[1])
    for j, (vertices, _) in enumerate(_pieces(lens)):
        r, depth = np.hypot(vertices[:, 0], vertices[:, 1]), -vertices[:, 2]
        front, back = _sag(radii[j], r) + vertex_z[j], _sag(radii[j + 1], r) + vertex_z[j + 1]
        on = (np.abs(depth - front) < 1e-6) | (np.abs(depth - back) < 1e-6) | (np.abs(r - 0.5) < 1e-6)
        assert on.all() and r.max() == pytest.approx(0.5, abs=1e-6)
    # The first-order properties the core computed, in the panel.
    from core.elements import Lens, paraxial

    core_lens = Lens("x", [{"radius": r} for r in radii], list(thickness), ["N-BAF10", "N-SF10"], 1.0)
    first = {k: float(v) for k, v in paraxial(core_lens).items()}
    assert (p.efl, p.bfl, p.ffl, p.f_number) == pytest.approx((first["efl"], first["bfl"], first["ffl"], first["f_number"]), rel=1e-6)
    assert 1.9 < p.efl < 2.0  # the 1" f = 50 mm achromat, scaled to a diameter of 1
    drawn = draw_panels(bpy.context)
    labels = [c[1] for c in drawn["ODAK_PT_object"] if c[0] == "label"]
    assert f"EFL {p.efl:.5g}   BFL {p.bfl:.5g}" in labels and f"FFL {p.ffl:.5g}   f/{p.f_number:.3g}" in labels
    assert "Cemented doublet: N-BAF10 | N-SF10" in labels
    assert ("operator", "odak.add_lens") in drawn["ODAK_PT_elements"]
    for cemented, shown in ((True, ["radius_3", "thickness_2", "glass_2"]), (False, [])):
        class Redo:  # the operator's Adjust Last Operation panel, drawn into a checking layout
            bl_rna = bpy.ops.odak.add_lens.get_rna_type()
            layout = RecordingLayout()
        Redo.cemented = cemented
        addon.operators.ODAK_OT_add_lens.draw(Redo(), bpy.context)
        props = [c[1].split(".")[1] for c in Redo.layout.calls if c[0] == "prop"]
        assert props == ["cemented", "radius_1", "radius_2"] + shown[:1] + ["thickness_1"] + shown[1:2] + \
            ["diameter", "glass_1"] + shown[2:] + ["segments"]
    lens.scale = (2.0, 2.0, 2.0)  # a uniform scale scales every length
    bpy.context.view_layer.update()
    labels = [c[1] for c in draw_panels(bpy.context)["ODAK_PT_object"] if c[0] == "label"]
    assert f"EFL {2 * p.efl:.5g}   BFL {2 * p.bfl:.5g}" in labels
    # A singlet: the thick-lens formula (independent of the core) for its focal length.
    assert bpy.ops.odak.add_lens(cemented=False, radius_1=50.0, radius_2=-40.0, thickness_1=5.0, diameter=20.0, glass_1="N-BK7") == {"FINISHED"}
    singlet = bpy.context.object
    assert singlet.name == "Lens.001" and [m.name for m in singlet.data.materials] == ["Lens.001 N-BK7"]
    assert len(_pieces(singlet)) == 1
    n = 1.5168
    power = (n - 1) * (1 / 50.0 + 1 / 40.0 + (n - 1) * 5.0 / (n * 50.0 * -40.0))
    assert singlet.odak_lens.efl == pytest.approx(1 / power, rel=2e-4)  # n at 587.5618 nm vs n_d rounded
    assert singlet.odak_lens.f_number == pytest.approx(singlet.odak_lens.efl / 20.0, rel=1e-6)
    assert not singlet.odak_lens.cemented and singlet.odak_lens.glass_names() == ["N-BK7"]


@pytest.mark.parametrize("prescription", [dict(cemented=False, radius_1=2.5, radius_2=-2.5, thickness_1=0.12, glass_1="N-BK7"),
                                          dict(cemented=True)], ids=["singlet", "doublet"])
def test_trace_builds_the_lens_from_its_prescription_and_transform(addon, scene, prescription):
    from core.elements import Lens, paraxial
    from core.sources import CollimatedSource

    scene.cursor.location = (0.0, 0.0, 3.0)
    bpy.ops.odak.add_source(kind="COLLIMATED", rays=2000, wavelength=587.6)
    source = bpy.context.object
    source.odak.beam_size = (0.6, 0.6)
    scene.cursor.location = (0.0, 0.0, 1.0)
    assert bpy.ops.odak.add_lens(segments=32, **prescription) == {"FINISHED"}
    lens = bpy.context.object
    p = lens.odak_lens
    cemented = p.cemented
    # Tilt and scale the lens and the beam together: what the trace reads follows the transform.
    tilt = mathutils.Matrix.Rotation(0.3, 4, "X") @ mathutils.Matrix.Rotation(-0.2, 4, "Y")
    for obj in (source, lens):
        obj.matrix_world = tilt @ obj.matrix_world
    lens.scale = (1.5, 1.5, 1.5)
    source.odak.beam_size = (0.9, 0.9)
    bpy.context.view_layer.update()
    world = np.array(lens.matrix_world, dtype=np.float64)
    axis = -world[:3, 2] / np.linalg.norm(world[:3, 2])
    last = 1.5 * (p.thickness_1 + (p.thickness_2 if cemented else 0.0))
    focus = world[:3, 3] + (last + 1.5 * p.bfl) * axis
    scene.cursor.location = tuple(focus)
    bpy.ops.odak.add_detector(size=(0.06, 0.06), resolution=(24, 24))
    detector = bpy.context.object
    detector.matrix_world = mathutils.Matrix.Translation(tuple(focus)) @ tilt.to_3x3().to_4x4()
    built = addon.reading.core_scene(bpy.context, addon.deps.stack())
    element = built.scene.elements[0]
    assert isinstance(element, addon.deps.stack().elements.Lens) and element.name == "Lens"  # the zip's own core
    assert element.position.numpy() == pytest.approx(world[:3, 3], abs=1e-6)
    assert element.axis.numpy() == pytest.approx(axis, abs=1e-6)
    assert element.diameter == pytest.approx(1.5 * p.diameter)
    assert [1.0 / float(s.curvature) for s in element.lens_surfaces] == pytest.approx([1.5 * r for r in p.radii()], rel=1e-6)
    assert [g.name for g in element.glasses] == p.glass_names()
    assert float(paraxial(element)["efl"]) == pytest.approx(1.5 * p.efl, rel=1e-5)
    # The add-on's trace equals the core's on a lens built directly with that placement.
    assert bpy.ops.odak.trace() == {"FINISHED"}
    image = blender.image_pixels(addon.drawing.detector_image(detector))[..., 0]
    direct = Lens("Lens", [{"radius": 1.5 * r} for r in p.radii()], [1.5 * t for t in p.thicknesses()], p.glass_names(),
                  1.5 * p.diameter, position=world[:3, 3], axis=axis, up=world[:3, 1])
    reference = Scene([CollimatedSource(np.array(source.matrix_world)[:3, 3], -np.array(source.matrix_world)[:3, 2],
                                        size=(0.9, 0.9), rays=2000, wavelength=587.6,
                                        up=np.array(source.matrix_world)[:3, 1])], [direct],
                      detector=Detector(focus, axis * -1.0, (0.06, 0.06), (24, 24), up=np.array(detector.matrix_world)[:3, 1]))
    with torch.no_grad():
        expected = trace(reference)
    assert image == pytest.approx(expected.image.numpy(), abs=1e-5 * float(expected.image.max()))
    # Focused: every ray through the lens lands on the 0.06 x 0.06 detector at the paraxial focus.
    inside = expected.stats["detected_rays"]
    assert inside > 1000 and scene.odak.last_detected_rays == inside
    assert expected.stats["escaped_rays"] + expected.stats["absorbed_rays"] < 2000 - 1000
