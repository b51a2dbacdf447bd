"""A caustic design in Blender (odak_blender/caustic_render.py), headless and in-process: the
scene.blend of a design reopened and read back (the slab's mesh against the heights it was
made from, the receiver's pixels against the core's trace, the camera's view of both), and
the Cycles-caustics scene (MNEE flags, glass index, orthographic receiver camera) with its
render compared with the core's caustic."""
import os

import numpy as np
import pytest
import torch

bpy = pytest.importorskip("bpy", reason="Blender as a Python module (pip install bpy==5.0.1)")
from bpy_extras.object_utils import world_to_camera_view  # noqa: E402
import mathutils  # noqa: E402

from core.scene import trace  # noqa: E402
from core.scene_file import load_scene  # noqa: E402
from odak_blender import blender, caustic_render  # noqa: E402
from odak_blender.caustic import scene_text  # noqa: E402

SIZE, DISTANCE, THICKNESS = 50.0, 300.0, 5.0
N_D_BK7 = 1.5168  # SCHOTT's catalogue n_d of N-BK7 (587.56 nm)


def write_design(folder, heights, resolution=(16, 16), rays=4096, wavelength=587.5618):
    """caustic.toml and heights.npy in `folder`, as `python -m odak_blender caustic` writes them."""
    np.save(folder / "heights.npy", np.asarray(heights, dtype=np.float64))
    path = folder / "caustic.toml"
    path.write_text(scene_text(SIZE, DISTANCE, THICKNESS, "N-BK7", SIZE, resolution, rays, wavelength))
    return path


def ramp(grid=8, a=0.02, b=0.01):
    """Heights a (x + w/2) + b (y + h/2) at the control nodes (row 0 the -y edge): a plane, which
    the B-spline reproduces exactly, lowest (0) at the (-x, -y) corner."""
    nodes = np.linspace(-SIZE / 2, SIZE / 2, grid)
    return a * (nodes[None, :] + SIZE / 2) + b * (nodes[:, None] + SIZE / 2)


def blob_design(folder):
    """A tiny real design (the transport start only): a bright spot in the receiver's upper
    right (+x, +y; the target's row 0 is the +y edge)."""
    from core import caustic

    rows, cols = np.mgrid[0:16, 0:16]
    target = np.exp(-(((cols - 11.5) / 2.0) ** 2 + ((rows - 4.5) / 2.0) ** 2)) + 0.02
    design = caustic.design(target, size=SIZE, distance=DISTANCE, grid=8, rays=4096, steps=0, thickness=THICKNESS)
    return write_design(folder, design.heights.numpy(), (16, 16), 4096, design.wavelength)


def centroid(image, size=(SIZE, SIZE)):
    """Power centroid (x along +x, y along +y, mm) of an image with row 0 at +y, columns along +x."""
    image = np.asarray(image, dtype=np.float64)
    H, W = image.shape
    x = (np.arange(W) + 0.5 - W / 2) * (size[0] / W)
    y = (H / 2 - np.arange(H) - 0.5) * (size[1] / H)
    return np.array([(image.sum(0) * x).sum(), (image.sum(1) * y).sum()]) / image.sum()


def world_vertices(obj):
    mesh = obj.data
    local = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
    mesh.vertices.foreach_get("co", local)
    matrix = np.array(obj.matrix_world, dtype=np.float64)
    return local.reshape(-1, 3).astype(np.float64) @ matrix[:3, :3].T + matrix[:3, 3]


@pytest.fixture(autouse=True)
def clean_blender():
    yield
    blender.empty_scene()


def test_write_blend_holds_the_slab_the_receiver_with_the_cores_image_and_a_camera_that_sees_both(tmp_path):
    heights = ramp()
    toml = write_design(tmp_path, heights)
    scene = load_scene(toml)
    with torch.no_grad():
        result = trace(scene, dtype=torch.float64)
    image = result.image.numpy()
    path = tmp_path / "scene.blend"
    written = caustic_render.write_blend(toml, result, path)
    assert written["path"] == str(path) and path.stat().st_size > 0
    assert sorted(os.listdir(tmp_path)) == ["caustic.toml", "heights.npy", "scene.blend"]  # no temporary file left
    blender.open_blend(path)
    objects = {obj.name: obj for obj in bpy.data.objects}
    assert {"caustic lens", "bench", "detector", "rays", "camera", "sun"} <= set(objects)

    # The slab: x, y over the 50 mm square, the flat back 5 mm below the lowest height (0),
    # the top on the plane the heights describe (a B-spline reproduces a plane exactly).
    v = world_vertices(objects["caustic lens"])
    assert np.allclose(v[:, :2].min(0), -SIZE / 2, atol=1e-4) and np.allclose(v[:, :2].max(0), SIZE / 2, atol=1e-4)
    assert v[:, 2].min() == pytest.approx(-THICKNESS, abs=1e-5)
    assert v[:, 2].max() == pytest.approx(heights.max(), abs=1e-5)
    top = v[v[:, 2] > -THICKNESS + 1e-3]
    plane = 0.02 * (top[:, 0] + SIZE / 2) + 0.01 * (top[:, 1] + SIZE / 2)
    assert np.abs(top[:, 2] - plane).max() < 1e-4

    # The receiver: the 50 mm square at z = 300, its image the core's (one wavelength: each
    # channel the power times the wavelength's colour, the brightest channel of the brightest
    # pixel 1), row 0 at +y as the trace has it.
    receiver = objects["detector"]
    r = world_vertices(receiver)
    assert np.allclose(r[:, 2], DISTANCE, atol=1e-4)
    assert np.allclose(r[:, :2].min(0), -SIZE / 2, atol=1e-4) and np.allclose(r[:, :2].max(0), SIZE / 2, atol=1e-4)
    pixels = blender.image_pixels(bpy.data.images[receiver["odak_image"]]).astype(np.float64)
    assert pixels.shape == image.shape + (4,)
    assert pixels[..., :3].max() == pytest.approx(1.0, abs=1e-6)
    color = pixels[..., :3].reshape(-1, 3)[np.argmax(image)]  # the colour at the brightest pixel
    assert np.abs(pixels[..., :3] - (image / image.max())[..., None] * color).max() < 1e-5
    assert np.ptp(image) > 0  # a picture with structure, not a constant

    # The rays drawn: 24 beam rays, each from the source through the slab to the receiver
    # (source -> entry face -> exit face -> receiver: 3 segments); caustic.toml has Fresnel
    # on, so the few that Russian roulette reflects at a face take one more segment or so.
    rays = objects["rays"].data
    assert 3 * 24 <= len(rays.curves) <= 3 * 24 + 8

    # The camera sees the lens and the whole receiver, the receiver from its normal's side.
    camera = objects["camera"]
    view = bpy.context.scene
    assert view.camera == camera
    for point in [(0.0, 0.0, 0.0), (0.0, 0.0, -THICKNESS)] + [tuple(p) for p in r]:
        x, y, depth = world_to_camera_view(view, camera, mathutils.Vector(point))
        assert 0.0 < x < 1.0 and 0.0 < y < 1.0 and camera.data.clip_start < depth < camera.data.clip_end, point
    assert np.array(camera.matrix_world.translation)[2] > DISTANCE


def test_cycles_caustic_scene_flags_the_glass_the_receiver_and_the_light(tmp_path):
    scene = load_scene(write_design(tmp_path, ramp()))
    made = caustic_render.cycles_caustic_scene(scene, samples=4)
    casters, receiver, light, camera = made["casters"], made["receiver"], made["light"], made["camera"]
    assert [obj.name for obj in casters] == ["caustic lens"]
    assert sorted(obj.name for obj in bpy.data.objects) == ["beam", "caustic lens", "receiver", "receiver camera"]
    assert casters[0].cycles.is_caustics_caster and not casters[0].cycles.is_caustics_receiver
    assert receiver.cycles.is_caustics_receiver and not receiver.cycles.is_caustics_caster
    assert light.type == "LIGHT" and light.data.type == "SUN" and light.data.cycles.is_caustics_light
    assert light.data.angle == 0.0
    # The sun shines along the beam (+z): a light's local -Z is where it shines.
    shines = np.array(light.matrix_world.to_3x3() @ mathutils.Vector((0.0, 0.0, -1.0)))
    assert np.allclose(shines, [0.0, 0.0, 1.0], atol=1e-6)
    # The lens is a Glass BSDF of N-BK7's catalogue index, the receiver white diffuse.
    nodes = casters[0].data.materials[0].node_tree.nodes
    glass = [n for n in nodes if n.bl_idname == "ShaderNodeBsdfGlass"]
    assert len(glass) == 1 and glass[0].inputs["IOR"].default_value == pytest.approx(N_D_BK7, abs=1e-4)
    assert glass[0].inputs["Roughness"].default_value == 0.0
    diffuse = [n for n in receiver.data.materials[0].node_tree.nodes if n.bl_idname == "ShaderNodeBsdfDiffuse"]
    assert len(diffuse) == 1 and tuple(diffuse[0].inputs["Color"].default_value)[:3] == (1.0, 1.0, 1.0)
    # The caster is the exit face alone (the open sheet, smooth), on the plane of the heights,
    # at the scene's scale.
    scale = caustic_render.CYCLES_SCALE
    v = world_vertices(casters[0]) / scale
    assert all(p.use_smooth for p in casters[0].data.polygons)
    assert v[:, 2].min() == pytest.approx(0.0, abs=1e-3) and v[:, 2].max() == pytest.approx(ramp().max(), abs=1e-3)
    plane = 0.02 * (v[:, 0] + SIZE / 2) + 0.01 * (v[:, 1] + SIZE / 2)
    assert np.abs(v[:, 2] - plane).max() < 1e-3
    assert np.allclose(world_vertices(receiver)[:, 2] / scale, DISTANCE, atol=1e-3)
    # The camera: orthographic, the receiver's width across, the detector's pixels, on the
    # lit side (below the receiver, above the lens) looking along +z with +y up.
    view = made["scene"]
    assert view.camera == camera and camera.data.type == "ORTHO"
    assert camera.data.ortho_scale == pytest.approx(SIZE * scale)
    assert (view.render.resolution_x, view.render.resolution_y) == (16, 16)
    position = np.array(camera.matrix_world.translation) / scale
    assert 0.0 < position[2] < DISTANCE and np.allclose(position[:2], 0.0, atol=1e-6)
    forward = np.array(camera.matrix_world.to_3x3() @ mathutils.Vector((0.0, 0.0, -1.0)))
    up = np.array(camera.matrix_world.to_3x3() @ mathutils.Vector((0.0, 1.0, 0.0)))
    assert np.allclose(forward, [0.0, 0.0, 1.0], atol=1e-6) and np.allclose(up, [0.0, 1.0, 0.0], atol=1e-6)
    assert world_vertices(receiver)[:, 2].min() / scale - position[2] < camera.data.clip_end / scale


def test_cycles_caustic_lights_the_receiver_where_the_core_does(tmp_path):
    toml = blob_design(tmp_path)
    scene = load_scene(toml)
    for source in scene.sources:
        source.set_count(16384)
    with torch.no_grad():
        core = trace(scene, dtype=torch.float64).image.numpy()
    image, seconds = caustic_render.cycles_caustic(toml, samples=8)
    assert image.shape == core.shape == (16, 16) and seconds > 0
    assert np.isfinite(image).all() and image.min() >= 0 and image.sum() > 0
    # The core's light sits in the upper right (+x, +y), where the target put it; Cycles'
    # (in the detector's orientation) too: a mirrored or transposed picture would not.
    want, got = centroid(core), centroid(image)
    assert want[0] > 4.0 and want[1] > 4.0
    assert got[0] > 0.3 * want[0] and got[1] > 0.3 * want[1]
    # The two pictures agree pixel by pixel better than the core's agrees with its mirror images.
    a = image / image.sum()
    b = core / core.sum()
    same = np.corrcoef(a.ravel(), b.ravel())[0, 1]
    assert same > 0.5
    assert same > np.corrcoef(a[:, ::-1].ravel(), b.ravel())[0, 1] + 0.2
    assert same > np.corrcoef(a[::-1].ravel(), b.ravel())[0, 1] + 0.2


def test_the_camera_clips_beyond_a_far_receiver(tmp_path):
    """A receiver 2 m away: the camera's far clip reaches past every corner of the slab and the
    receiver (measured from the camera in Blender), where Blender's 1000-unit default would
    have cut the slab off."""
    np.save(tmp_path / "heights.npy", ramp())
    toml = tmp_path / "caustic.toml"
    toml.write_text(scene_text(SIZE, 2000.0, THICKNESS, "N-BK7", SIZE, (16, 16), 4096, 587.5618))
    caustic_render.write_blend(toml, trace(load_scene(toml), dtype=torch.float64), tmp_path / "scene.blend")
    camera = bpy.data.objects["camera"]
    eye = np.array(camera.matrix_world.translation)
    farthest = max(np.linalg.norm(world_vertices(bpy.data.objects[name]) - eye, axis=1).max()
                   for name in ("caustic lens", "detector"))
    assert farthest > 1000.0 and camera.data.clip_end > farthest
