"""The bpy bridge, headless and in-process: what goes into Blender is read back from
Blender itself (foreach_get, node trees, the evaluated depsgraph, rendered pixels) and
compared with the tensors that went in, or with Blender's own ray casts."""
import math
import os
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

bpy = pytest.importorskip("bpy", reason="Blender as a Python module (pip install bpy==5.0.1)")
import mathutils  # noqa: E402

import core  # noqa: E402
from core.detector import Detector  # noqa: E402
from odak_blender import blender  # noqa: E402
from reference import erode  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

try:
    from core.camera import PinholeCamera
except ImportError:  # the camera is another issue's work; its tests wait for it
    PinholeCamera = None


@pytest.fixture(autouse=True)
def scene():
    return blender.empty_scene()


def read(collection, name, count, width, dtype=np.float32):
    """`collection.foreach_get(name)` as a `[count, width]` array."""
    out = np.empty(count * width, dtype=dtype)
    collection.foreach_get(name, out)
    return out.reshape(count, width) if width > 1 else out


def attribute(data, name, count, width=1, key="value"):
    out = np.empty(count * width, dtype=np.float32)
    data.attributes[name].data.foreach_get(key, out)
    return out.reshape(count, width) if width > 1 else out


def mesh_arrays(obj):
    mesh = obj.data
    vertices = read(mesh.vertices, "co", len(mesh.vertices), 3)
    loops = read(mesh.loops, "vertex_index", len(mesh.loops), 1, np.int32)
    starts = read(mesh.polygons, "loop_start", len(mesh.polygons), 1, np.int32)
    totals = read(mesh.polygons, "loop_total", len(mesh.polygons), 1, np.int32)
    return vertices, loops, starts, totals


def unique_edges(faces):
    edges = np.concatenate((faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]))
    return np.unique(np.sort(edges, axis=1), axis=0)


# ------------------------------------------------------------------ imports and the empty file

def test_core_and_package_do_not_import_bpy():
    code = "import sys, core, odak_blender, core.surfaces, core.scene; assert 'bpy' not in sys.modules, 'bpy imported'"
    result = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr


def test_empty_scene_holds_nothing(scene):
    for kind in ("objects", "meshes", "cameras", "lights", "materials", "curves", "hair_curves", "images"):
        assert len(getattr(bpy.data, kind)) == 0, kind
    assert len(bpy.data.scenes) == 1 and len(bpy.data.worlds) == 1
    assert scene.render.engine == "CYCLES" and scene.cycles.device == "CPU"
    assert not scene.cycles.use_denoising
    world = blender.set_background((0.1, 0.2, 0.3), 2.5)
    background = world.node_tree.nodes["Background"]
    assert tuple(background.inputs["Color"].default_value)[:3] == pytest.approx((0.1, 0.2, 0.3))
    assert background.inputs["Strength"].default_value == pytest.approx(2.5)


# ------------------------------------------------------------------ rays

def test_segments_positions_radii_and_colours(scene):
    generator = torch.Generator().manual_seed(1)
    count = 1000
    starts = torch.randn(count, 3, generator=generator)
    ends = starts + torch.randn(count, 3, generator=generator)
    wavelength = 380 + 400 * torch.rand(count, generator=generator)
    wavelength[:3] = torch.tensor([450.0, 550.0, 650.0])
    obj = blender.add_segments(starts, ends, name="beam", radius=0.01, values=wavelength, color_by="wavelength")
    assert obj.name == "beam" and obj.type == "CURVES"
    assert list(scene.collection.objects) == [obj]
    curves = obj.data
    assert len(curves.curves) == count and len(curves.points) == 2 * count
    sizes = read(curves.curves, "points_length", count, 1, np.int32)
    assert (sizes == 2).all()
    position = attribute(curves, "position", 2 * count, 3, "vector").reshape(count, 2, 3)
    assert np.array_equal(position[:, 0], starts.numpy()) and np.array_equal(position[:, 1], ends.numpy())
    assert np.array_equal(attribute(curves, "radius", 2 * count), np.full(2 * count, 0.01, dtype=np.float32))
    color = attribute(curves, blender.COLOR_ATTRIBUTE, count, 4, "color")
    assert curves.attributes[blender.COLOR_ATTRIBUTE].domain == "CURVE"
    np.testing.assert_allclose(color[:, :3], blender.wavelength_to_rgb(wavelength.numpy()), atol=2e-3)
    blue, green, red = color[:3, :3]
    assert blue.argmax() == 2 and green.argmax() == 1 and red.argmax() == 0
    assert np.array_equal(attribute(curves, blender.VALUE_ATTRIBUTE, count), wavelength.numpy())
    nodes = curves.materials[0].node_tree.nodes
    assert nodes["Attribute"].attribute_name == blender.COLOR_ATTRIBUTE
    assert nodes["Attribute"].outputs["Color"].links[0].to_node.bl_idname == "ShaderNodeEmission"


def test_wavelength_colours_follow_the_spectrum():
    rgb = blender.wavelength_to_rgb(np.array([370.0, 445.0, 520.0, 580.0, 630.0, 800.0]))
    assert (rgb[0] == 0).all() and (rgb[-1] == 0).all()
    assert [c.argmax() for c in rgb[1:5]] == [2, 1, 0, 0]
    assert rgb[3, 1] > rgb[4, 1]  # yellow has more green than red-orange
    assert rgb.max() <= 1.0 and rgb.min() >= 0.0


def test_segments_coloured_by_power_and_per_ray_radius(scene):
    power = torch.tensor([0.0, 1.0, 2.0, 4.0])
    starts, ends = torch.zeros(4, 3), torch.ones(4, 3)
    obj = blender.add_segments(starts, ends, radius=torch.tensor([1.0, 2.0, 3.0, 4.0]) * 1e-3, values=power,
                               color_by="power", color=(1.0, 0.5, 0.0))
    color = attribute(obj.data, blender.COLOR_ATTRIBUTE, 4, 4, "color")
    np.testing.assert_allclose(color[:, :3], np.outer(power.numpy() / 4, [1.0, 0.5, 0.0]), rtol=1e-6)
    np.testing.assert_allclose(attribute(obj.data, "radius", 8), np.repeat([1e-3, 2e-3, 3e-3, 4e-3], 2), rtol=1e-6)


def test_segments_reject_bad_input(scene):
    with pytest.raises(ValueError, match="ends: expected shape"):
        blender.add_segments(torch.zeros(3, 3), torch.zeros(4, 3))
    with pytest.raises(ValueError, match="starts: expected finite"):
        blender.add_segments(torch.full((2, 3), float("nan")), torch.zeros(2, 3))
    with pytest.raises(ValueError, match="values"):
        blender.add_segments(torch.zeros(2, 3), torch.ones(2, 3), color_by="wavelength")
    with pytest.raises(ValueError, match="color_by"):
        blender.add_segments(torch.zeros(2, 3), torch.ones(2, 3), values=[1.0, 2.0], color_by="phase")
    with pytest.raises(ValueError, match="radius"):
        blender.add_segments(torch.zeros(2, 3), torch.ones(2, 3), radius=[0.1, -0.1])
    assert len(bpy.data.hair_curves) == 0 and len(bpy.data.objects) == 0  # nothing half-made left behind


def test_a_million_segments_in_well_under_half_a_second(scene):
    count = 1_000_000
    generator = torch.Generator().manual_seed(2)
    starts = torch.rand(count, 3, generator=generator)
    ends = torch.rand(count, 3, generator=generator)
    wavelength = 380 + 400 * torch.rand(count, generator=generator)
    times = []
    for _ in range(2):
        blender.empty_scene()
        start = time.perf_counter()
        obj = blender.add_segments(starts, ends, values=wavelength, color_by="wavelength")
        times.append(time.perf_counter() - start)
    assert len(obj.data.curves) == count and len(bpy.data.objects) == 1
    last = attribute(obj.data, "position", 2 * count, 3, "vector")[-1]
    assert np.array_equal(last, ends[-1].numpy())
    assert min(times) < 0.5, f"1,000,000 segments took {min(times):.3f} s"


def test_paths_uniform_and_ragged(scene):
    points = torch.rand(5, 4, 3)
    obj = blender.add_paths(points, name="paths", values=torch.arange(5.0), color_by="power")
    assert len(obj.data.curves) == 5 and len(obj.data.points) == 20
    assert np.array_equal(attribute(obj.data, "position", 20, 3, "vector"), points.reshape(-1, 3).numpy())
    flat = torch.rand(9, 3)
    ragged = blender.add_paths(flat, counts=[2, 3, 4], name="ragged")
    assert list(read(ragged.data.curves, "points_length", 3, 1, np.int32)) == [2, 3, 4]
    assert np.array_equal(attribute(ragged.data, "position", 9, 3, "vector"), flat.numpy())
    with pytest.raises(ValueError, match="counts"):
        blender.add_paths(flat, counts=[2, 3, 3])


def test_rays_and_trace_paths(scene):
    from core.scene import Paths

    rays = core.Rays(torch.zeros(3, 3), torch.eye(3), power=torch.tensor([1.0, 0.5, 0.25]))
    obj = blender.add_rays(rays, length=torch.tensor([1.0, 2.0, 3.0]), color_by="power")
    position = attribute(obj.data, "position", 6, 3, "vector").reshape(3, 2, 3)
    assert np.array_equal(position[:, 1], np.diag([1.0, 2.0, 3.0]).astype(np.float32))
    paths = Paths(start=torch.zeros(2, 3), end=torch.ones(2, 3), power=torch.tensor([2.0, 1.0]), ray=torch.tensor([0, 1]),
                  wavelength=torch.tensor([450.0, 650.0]))
    drawn = blender.add_ray_paths(paths, color_by="wavelength")
    color = attribute(drawn.data, blender.COLOR_ATTRIBUTE, 2, 4, "color")
    assert color[0, :3].argmax() == 2 and color[1, :3].argmax() == 0


# ------------------------------------------------------------------ meshes and surfaces

def test_mesh_counts_coordinates_normals_material(scene):
    vertices = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.2], [0.5, 0.5, 1.0]])
    faces = torch.tensor([[0, 1, 2], [0, 2, 3], [1, 4, 2], [2, 4, 3]])
    material = blender.diffuse_material((0.2, 0.4, 0.6))
    obj = blender.add_mesh(vertices, faces, name="tent", material=material)
    assert obj.name == "tent" and obj.type == "MESH"
    got_vertices, loops, starts, totals = mesh_arrays(obj)
    assert len(obj.data.vertices) == 5 and len(obj.data.polygons) == 4
    assert len(obj.data.edges) == len(unique_edges(faces.numpy()))
    assert np.array_equal(got_vertices, vertices.numpy())
    assert (totals == 3).all() and np.array_equal(loops.reshape(-1, 3), faces.numpy().astype(np.int32))
    normals = read(obj.data.polygons, "normal", 4, 3)
    tri = vertices[faces]
    expected = core.kernels.triangle_normal(tri[:, 0], tri[:, 1], tri[:, 2])
    np.testing.assert_allclose(normals, expected.numpy(), atol=1e-6)
    assert obj.data.materials[0] == material
    diffuse = material.node_tree.nodes["Diffuse BSDF"]
    assert tuple(diffuse.inputs["Color"].default_value) == pytest.approx((0.2, 0.4, 0.6, 1.0))
    with pytest.raises(ValueError, match="faces: expected vertex indices"):
        blender.add_mesh(vertices, torch.tensor([[0, 1, 5]]))


def test_triangle_soup_welded_or_not(scene):
    soup = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [0, 1, 0]], [[1.0, 0, 0], [1, 1, 0], [0, 1, 0]]])
    loose = blender.add_mesh(soup, name="loose")
    welded = blender.add_mesh(soup, name="welded", weld=True)
    assert len(loose.data.vertices) == 6 and len(welded.data.vertices) == 4
    for obj in (loose, welded):
        vertices, loops, _, _ = mesh_arrays(obj)
        assert len(obj.data.polygons) == 2
        assert np.array_equal(vertices[loops.reshape(-1, 3)], soup.numpy())


@pytest.mark.parametrize("subdivisions", [1, 3])
def test_sphere_from_the_core_sphere(scene, subdivisions):
    sphere = core.Sphere(torch.tensor([0.5, -1.0, 2.0]), 0.75)
    obj = blender.add_sphere(sphere, name="ball", subdivisions=subdivisions)
    vertices, loops, _, _ = mesh_arrays(obj)
    assert obj.type == "MESH" and obj["odak_kind"] == "sphere"
    assert len(vertices) == 10 * 4 ** subdivisions + 2 and len(obj.data.polygons) == 20 * 4 ** subdivisions
    assert len(obj.data.edges) == 30 * 4 ** subdivisions
    radius = np.linalg.norm(vertices.astype(np.float64) - [0.5, -1.0, 2.0], axis=1)
    np.testing.assert_allclose(radius, 0.75, rtol=1e-6)
    centres = read(obj.data.polygons, "center", len(obj.data.polygons), 3) - np.array([0.5, -1.0, 2.0])
    normals = read(obj.data.polygons, "normal", len(obj.data.polygons), 3)
    assert ((normals * centres).sum(1) > 0).all()  # outward
    # Shading normals: the sphere's own, (v - c) / r, at every corner (Blender stores custom
    # normals as 16-bit angles in a per-corner frame, good to a few 1e-4).
    corner = read(obj.data.corner_normals, "vector", len(loops), 3)
    np.testing.assert_allclose(corner, (vertices[loops] - [0.5, -1.0, 2.0]) / 0.75, atol=1e-3)
    flat = np.repeat(normals, 3, axis=0)  # each face's normal at its three corners
    assert np.abs(corner - flat).max() > 1e-2  # smooth shading, not the faces' flat normals
    several = blender.add_sphere(torch.tensor([[0.0, 0, 0, 1], [3.0, 0, 0, 2]]), name="two", subdivisions=1)
    assert len(several.data.vertices) == 2 * 42


def test_plane_from_the_core_plane(scene):
    plane = core.Plane([0.0, 1.0, 2.0], [0.0, 0.6, 0.8])
    obj = blender.add_plane(plane, size=(2.0, 1.0), name="wall")
    vertices, _, _, _ = mesh_arrays(obj)
    assert len(vertices) == 4 and len(obj.data.polygons) == 1 and len(obj.data.edges) == 4
    offset = vertices.astype(np.float64) - [0.0, 1.0, 2.0]
    np.testing.assert_allclose(offset @ [0.0, 0.6, 0.8], 0.0, atol=1e-6)
    np.testing.assert_allclose(vertices.mean(0), [0.0, 1.0, 2.0], atol=1e-6)
    np.testing.assert_allclose(read(obj.data.polygons, "normal", 1, 3)[0], [0.0, 0.6, 0.8], atol=1e-6)
    edges = np.linalg.norm(np.roll(vertices, -1, axis=0) - vertices, axis=1)
    np.testing.assert_allclose(sorted(edges), [1.0, 1.0, 2.0, 2.0], rtol=1e-6)
    explicit = blender.add_plane([0.0, 0, 0], [0.0, 0, 1], size=1.0)
    np.testing.assert_allclose(read(explicit.data.polygons, "normal", 1, 3)[0], [0.0, 0.0, 1.0])


def test_planar_mesh_from_its_own_triangles(scene):
    from core.raytracing import planar_mesh

    heights = torch.rand(5, 4, 1, generator=torch.Generator().manual_seed(3)) * 0.1
    mirror = planar_mesh(size=[2.0, 1.5], number_of_meshes=[4, 3], angles=[10.0, -20.0, 5.0], offset=[0.1, 0.2, 3.0],
                         heights=heights)
    obj = blender.add_surface(mirror, name="mirror", material=blender.mirror_material())
    vertices, loops, _, _ = mesh_arrays(obj)
    assert obj["odak_kind"] == "planar mesh"
    assert len(vertices) == 5 * 4 and len(obj.data.polygons) == 2 * 4 * 3
    triangles = mirror.get_triangles().detach().float().numpy()
    assert np.array_equal(vertices[loops.reshape(-1, 3)], triangles)
    assert obj.data.materials[0].node_tree.nodes["Principled BSDF"].inputs["Metallic"].default_value == 1.0


def test_points_become_a_point_cloud(scene):
    points = torch.rand(50, 3)
    radius = torch.linspace(0.01, 0.05, 50)
    obj = blender.add_points(points, name="dots", radius=radius)
    assert obj.type == "MESH" and len(obj.data.vertices) == 50 and len(obj.data.polygons) == 0
    assert np.array_equal(read(obj.data.vertices, "co", 50, 3), points.numpy())
    evaluated = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    geometry = evaluated.evaluated_geometry()  # keep it alive while its point cloud is read
    cloud = geometry.pointcloud
    assert cloud is not None and len(cloud.points) == 50
    np.testing.assert_array_equal(attribute(cloud, "position", 50, 3, "vector"), points.numpy())
    np.testing.assert_array_equal(attribute(cloud, "radius", 50), radius.numpy())


def test_detector_texture_layout(scene):
    detector = Detector(center=[0.0, 0.0, 5.0], normal=[0.3, 0.0, -1.0], size=(2.0, 1.0), resolution=(6, 4))
    image = torch.arange(24, dtype=torch.float32).reshape(4, 6)
    obj = blender.add_detector(detector, image, name="screen")
    assert obj.type == "MESH" and len(obj.data.vertices) == 4 and len(obj.data.polygons) == 1
    vertices, loops, _, _ = mesh_arrays(obj)
    np.testing.assert_allclose(vertices, detector.corners().numpy(), atol=1e-6)
    normal = read(obj.data.polygons, "normal", 1, 3)[0]
    np.testing.assert_allclose(normal, detector.normal.numpy(), atol=1e-6)
    texture = bpy.data.images[obj["odak_image"]]
    assert tuple(texture.size) == (6, 4) and texture.packed_file is not None
    # The texture read back as Blender stores it, rows flipped to top-first, equals the image.
    np.testing.assert_array_equal(blender.image_pixels(texture)[..., 0], image.numpy())
    # Each corner's UV, turned into pixel coordinates, is where the core puts that corner.
    uv = read(obj.data.uv_layers["UVMap"].data, "uv", 4, 2)[np.argsort(loops)]
    column, row = detector.pixel_coordinates(torch.as_tensor(vertices, dtype=torch.float32))
    np.testing.assert_allclose(uv[:, 0] * 6 - 0.5, column.numpy(), atol=1e-5)
    np.testing.assert_allclose((1 - uv[:, 1]) * 4 - 0.5, row.numpy(), atol=1e-5)
    emission = obj.data.materials[0].node_tree.nodes["Emission"]
    assert emission.inputs["Strength"].default_value == pytest.approx(1 / 23)
    with pytest.raises(ValueError, match=r"image: expected shape \[4, 6\]"):
        blender.add_detector(detector, torch.zeros(6, 4))


# ------------------------------------------------------------------ materials and lights

def test_materials_carry_their_parameters(scene):
    from core.materials import Constant, glass

    assert blender.ior_of(blender.glass_material(1.62)) == pytest.approx(1.62)
    assert blender.ior_of(blender.glass_material(Constant(1.33))) == pytest.approx(1.33)
    bk7 = blender.glass_material(glass("N-BK7"), name="bk7")
    assert blender.ior_of(bk7) == pytest.approx(1.5168, abs=1e-4)  # n_d of the SCHOTT data sheet
    principled = bk7.node_tree.nodes["Principled BSDF"]
    assert principled.inputs["Transmission Weight"].default_value == 1.0
    assert principled.outputs["BSDF"].links[0].to_node.bl_idname == "ShaderNodeOutputMaterial"
    emission = blender.emission_material((1.0, 0.0, 0.0), 3.0).node_tree.nodes["Emission"]
    assert emission.inputs["Strength"].default_value == 3.0
    assert tuple(emission.inputs["Color"].default_value) == (1.0, 0.0, 0.0, 1.0)
    with pytest.raises(ValueError, match="ior"):
        blender.glass_material(-1.0)


@pytest.mark.parametrize("kind", ["POINT", "SUN", "AREA", "SPOT"])
def test_lights(scene, kind):
    obj = blender.add_light(kind, position=(1.0, 2.0, 3.0), direction=(0.0, -1.0, -1.0), power=5.0,
                            color=(1.0, 0.5, 0.25), size=0.3)
    assert obj.type == "LIGHT" and obj.data.type == kind
    assert obj.data.energy == 5.0 and tuple(obj.data.color) == pytest.approx((1.0, 0.5, 0.25))
    np.testing.assert_allclose(np.array(obj.matrix_world.translation), [1.0, 2.0, 3.0], atol=1e-6)
    shines = obj.matrix_world.to_3x3() @ mathutils.Vector((0.0, 0.0, -1.0))
    np.testing.assert_allclose(np.array(shines), np.array([0.0, -1.0, -1.0]) / math.sqrt(2), atol=1e-6)
    with pytest.raises(ValueError, match="kind"):
        blender.add_light("LASER")


# ------------------------------------------------------------------ the way back

def _transformed_icosphere(mirror=False):
    import bmesh

    mesh = bpy.data.meshes.new("ico")
    geometry = bmesh.new()
    bmesh.ops.create_icosphere(geometry, subdivisions=2, radius=1.0)
    geometry.to_mesh(mesh)
    geometry.free()
    obj = bpy.data.objects.new("ico", mesh)
    bpy.context.scene.collection.objects.link(obj)
    obj.location = (0.3, -0.2, 0.5)
    obj.rotation_euler = (0.4, -0.7, 1.1)
    obj.scale = (-1.3 if mirror else 1.3, 0.8, 1.1)
    modifier = obj.modifiers.new("bend", "SIMPLE_DEFORM")
    modifier.deform_method, modifier.angle = "TWIST", 0.6
    return obj


@pytest.mark.parametrize("mirror", [False, True], ids=["rotated", "mirrored"])
def test_mesh_from_object_agrees_with_blender_ray_casts(scene, mirror):
    obj = _transformed_icosphere(mirror)
    depsgraph = bpy.context.evaluated_depsgraph_get()
    vertices, faces = blender.mesh_from_object(obj, dtype=torch.float64)
    evaluated = obj.evaluated_get(depsgraph).data
    evaluated.calc_loop_triangles()
    assert vertices.shape == (len(evaluated.vertices), 3) and faces.shape == (len(evaluated.loop_triangles), 3)
    assert faces.dtype == torch.long
    # The twist moved the vertices: what came back is the evaluated mesh, not the original.
    base = read(obj.data.vertices, "co", len(obj.data.vertices), 3)
    local = read(evaluated.vertices, "co", len(evaluated.vertices), 3)
    assert np.abs(base - local).max() > 0.05
    # Outward normals by the right-hand rule, as Blender's own (world space) normals.
    tri = vertices[faces]
    normals = core.kernels.triangle_normal(tri[:, 0], tri[:, 1], tri[:, 2]).numpy()
    blender_normals = read(evaluated.loop_triangles, "normal", len(evaluated.loop_triangles), 3).astype(np.float64)
    world = np.array(obj.matrix_world)
    blender_normals = blender_normals @ np.linalg.inv(world[:3, :3])
    blender_normals /= np.linalg.norm(blender_normals, axis=1, keepdims=True)
    np.testing.assert_allclose(normals, blender_normals, atol=1e-4)
    # Random rays from a shell around it, aimed near it: the core's hits against Blender's.
    generator = np.random.default_rng(4)
    count = 300
    origin = generator.normal(size=(count, 3))
    origin = 4 * origin / np.linalg.norm(origin, axis=1, keepdims=True)
    target = generator.uniform(-1.6, 1.6, size=(count, 3))
    direction = (target - origin) / np.linalg.norm(target - origin, axis=1, keepdims=True)
    rays = core.Rays(torch.as_tensor(origin), torch.as_tensor(direction))
    hit = core.Triangles(tri).intersect(rays)
    hits = 0
    for k in range(count):
        found, location, _, _, _, _ = scene.ray_cast(depsgraph, mathutils.Vector(origin[k]), mathutils.Vector(direction[k]))
        assert found == bool(hit.mask[k]), f"ray {k}: Blender {'hit' if found else 'missed'}, core disagrees"
        if found:
            hits += 1
            distance = (np.array(location) - origin[k]) @ direction[k]
            assert float(hit.t[k]) == pytest.approx(distance, rel=1e-5)
    assert 50 < hits < count - 50
    surface = blender.core_mesh_from_object(obj, dtype=torch.float64)
    np.testing.assert_array_equal(surface.intersect(rays).mask.numpy(), hit.mask.numpy())


def test_mesh_from_object_round_trips_add_mesh(scene):
    vertices = torch.rand(30, 3, dtype=torch.float64)
    faces = torch.randint(0, 30, (40, 3))
    obj = blender.add_mesh(vertices, faces)
    obj.matrix_world = mathutils.Matrix.Translation((1.0, 2.0, 3.0))
    back, back_faces = blender.mesh_from_object(obj, dtype=torch.float64)
    assert torch.equal(back_faces, faces)
    np.testing.assert_allclose(back.numpy(), vertices.float().double().numpy() + [1.0, 2.0, 3.0], atol=1e-12)
    assert blender.triangles_from_object(obj).shape == (40, 3, 3)


# ------------------------------------------------------------------ cameras

class ReferenceCamera:
    """A pinhole camera written here from first principles, standing in for (and checked
    alongside) `core.camera.PinholeCamera`: horizontal field of view `fov` degrees across
    the image's outer pixel edges, square pixels, rays through pixel centres, row-major,
    row 0 at the top."""

    def __init__(self, position, look_at, up, fov, resolution):
        self.position = np.asarray(position, dtype=np.float64)
        forward = np.asarray(look_at, dtype=np.float64) - self.position
        self.forward = forward / np.linalg.norm(forward)
        right = np.cross(self.forward, up)
        self.right = right / np.linalg.norm(right)
        self.up = np.cross(self.right, self.forward)
        self.resolution = tuple(resolution)
        self.pitch = 2 * math.tan(math.radians(fov) / 2) / resolution[0]

    def rays(self):
        width, height = self.resolution
        x = (np.arange(width) + 0.5 - width / 2) * self.pitch
        y = (height / 2 - np.arange(height) - 0.5) * self.pitch
        d = self.forward + x[None, :, None] * self.right + y[:, None, None] * self.up
        d = (d / np.linalg.norm(d, axis=-1, keepdims=True)).reshape(-1, 3)
        return core.Rays(torch.as_tensor(np.broadcast_to(self.position, d.shape).copy()), torch.as_tensor(d))

    def project(self, points):
        """Continuous pixel coordinates (column, row), pixel (i, j) covering [j, j+1) x [i, i+1)."""
        local = np.asarray(points, dtype=np.float64) - self.position
        depth = local @ self.forward
        width, height = self.resolution
        column = (local @ self.right) / depth / self.pitch + width / 2
        row = height / 2 - (local @ self.up) / depth / self.pitch
        return torch.as_tensor(np.stack((column, row), axis=-1))


CAMERA_KINDS = ["reference", pytest.param("core", marks=pytest.mark.skipif(
    PinholeCamera is None, reason="core/camera.py (PinholeCamera) does not exist yet"))]


def make_camera(kind, resolution=(96, 72)):
    arguments = dict(up=(0.0, 0.0, 1.0), fov=40.0, resolution=resolution)
    if kind == "reference":
        return ReferenceCamera((1.5, -4.0, 1.0), (0.2, 0.1, 0.0), **arguments)
    return PinholeCamera(position=(1.5, -4.0, 1.0), look_at=(0.2, 0.1, 0.0), **arguments)


def blender_pixel_rays(obj, scene, rows, columns):
    """Rays through pixel centres from Blender's own camera frame (view_frame) and matrix_world."""
    top_right, bottom_right, bottom_left, top_left = (np.array(v) for v in obj.data.view_frame(scene=scene))
    width, height = scene.render.resolution_x, scene.render.resolution_y
    u = (np.asarray(columns) + 0.5) / width
    v = (np.asarray(rows) + 0.5) / height
    top = top_left + u[:, None] * (top_right - top_left)
    bottom = bottom_left + u[:, None] * (bottom_right - bottom_left)
    local = top + v[:, None] * (bottom - top)
    world = np.array(obj.matrix_world)
    direction = local @ world[:3, :3].T
    return world[:3, 3], direction / np.linalg.norm(direction, axis=1, keepdims=True)


@pytest.mark.parametrize("kind", CAMERA_KINDS)
@pytest.mark.parametrize("resolution", [(96, 72), (40, 64)], ids=["landscape", "portrait"])
def test_camera_rays_match_blender_camera(scene, kind, resolution):
    camera = make_camera(kind, resolution)
    obj = blender.add_camera(camera, name="eye")
    assert obj.name == "eye" and obj.type == "CAMERA" and scene.camera == obj
    width, height = resolution
    assert (scene.render.resolution_x, scene.render.resolution_y) == resolution
    assert scene.render.resolution_percentage == 100
    assert scene.render.pixel_aspect_x == scene.render.pixel_aspect_y == 1
    rays = camera.rays()
    rows = np.array([0, 0, height - 1, height - 1, height // 2, 10])
    columns = np.array([0, width - 1, 0, width - 1, width // 2, 30])
    origin, direction = blender_pixel_rays(obj, scene, rows, columns)
    index = torch.as_tensor(rows * width + columns)
    np.testing.assert_allclose(rays.origin[index].double().numpy(), np.broadcast_to(origin, (6, 3)), atol=1e-5)
    np.testing.assert_allclose(rays.direction[index].double().numpy(), direction, atol=1e-5)
    # Blender looks along its local -Z with +Y up: the middle ray, and the top row above the bottom.
    world = np.array(obj.matrix_world)
    assert np.linalg.det(world[:3, :3]) == pytest.approx(1.0, abs=1e-5)
    centre = rays.direction.double().numpy().reshape(height, width, 3)[height // 2 - 1: height // 2 + 1,
                                                                        width // 2 - 1: width // 2 + 1].mean((0, 1))
    np.testing.assert_allclose(-world[:3, 2], centre / np.linalg.norm(centre), atol=1e-5)
    assert np.allclose(blender.camera_matrix_world(camera), world, atol=1e-6)


@pytest.mark.parametrize("kind", CAMERA_KINDS)
def test_camera_projection_matches_blender(scene, kind):
    from bpy_extras.object_utils import world_to_camera_view

    camera = make_camera(kind)
    obj = blender.add_camera(camera)
    points = torch.tensor([[0.2, 0.1, 0.0], [0.5, 0.5, 0.3], [-0.4, 0.2, -0.2], [1.0, -1.0, 0.5]], dtype=torch.float64)
    projected = camera.project(points.to(getattr(camera, "dtype", torch.float64))).double().numpy()
    for point, pixel in zip(points, projected):
        ndc = world_to_camera_view(scene, obj, mathutils.Vector(point.tolist()))  # from the bottom-left, 0..1
        # (0, 0) the top-left corner of the image, pixel centres at half-integers.
        np.testing.assert_allclose(pixel, [ndc.x * 96, (1 - ndc.y) * 72], atol=1e-3)


@pytest.mark.skipif(PinholeCamera is None, reason="core/camera.py (PinholeCamera) does not exist yet")
@pytest.mark.parametrize("fov_axis", ["horizontal", "vertical"])
def test_core_camera_parameters_agree_with_its_rays(scene, fov_axis):
    camera = PinholeCamera(resolution=(50, 30), fov=55.0, fov_axis=fov_axis, position=(0.5, 2.0, -1.0),
                           look_at=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0), dtype=torch.float64)
    explicit = blender.camera_frame(camera)
    derived = blender.camera_frame(camera, from_rays=True)
    np.testing.assert_allclose(explicit[0], derived[0], atol=1e-9)
    np.testing.assert_allclose(explicit[1:], derived[1:], rtol=1e-9)
    obj = blender.add_camera(camera)
    assert obj.data.sensor_fit == fov_axis.upper()
    assert (obj.data.angle_x if fov_axis == "horizontal" else obj.data.angle_y) == pytest.approx(math.radians(55.0), rel=1e-6)


def test_camera_that_blender_cannot_copy(scene):
    camera = ReferenceCamera((0.0, 0.0, 0.0), (0.0, 0.0, -1.0), (0.0, 1.0, 0.0), 40.0, (8, 6))
    rays = camera.rays()
    camera.rays = lambda: core.Rays(rays.origin, rays.direction * torch.tensor([-1.0, 1.0, 1.0]))  # mirrored in x
    with pytest.raises(ValueError, match="mirrored"):
        blender.add_camera(camera)
    camera.rays = lambda: core.Rays(rays.origin + torch.rand(48, 3), rays.direction)
    with pytest.raises(ValueError, match="one pinhole"):
        blender.add_camera(camera)


# ------------------------------------------------------------------ files

def test_save_reset_reopen(tmp_path, scene):
    starts, ends = torch.rand(100, 3), torch.rand(100, 3)
    blender.add_segments(starts, ends, name="beam", values=500 + torch.rand(100) * 100, color_by="wavelength")
    blender.add_sphere(core.Sphere([0.0, 0.0, 3.0], 1.0), name="lens", material=blender.glass_material(1.52))
    detector = Detector([0.0, 0.0, 6.0], [0.0, 0.0, -1.0], (1.0, 1.0), (8, 5))
    image = torch.rand(5, 8, generator=torch.Generator().manual_seed(5)) * 3
    blender.add_detector(detector, image, name="screen")
    blender.add_light("SUN", position=(0.0, 0.0, 10.0), power=2.0, name="sun")
    before = {o.name: (o.type, len(o.data.vertices) if o.type == "MESH" else None) for o in bpy.data.objects}
    path = tmp_path / "scene.blend"
    assert blender.save_blend(path) == str(path)
    blender.save_blend(path)  # over an existing file: still no backup left behind
    assert sorted(os.listdir(tmp_path)) == ["scene.blend"]
    blender.empty_scene()
    assert len(bpy.data.objects) == 0
    scene = blender.open_blend(path)
    after = {o.name: (o.type, len(o.data.vertices) if o.type == "MESH" else None) for o in bpy.data.objects}
    assert after == before
    beam = bpy.data.objects["beam"].data
    position = attribute(beam, "position", 200, 3, "vector").reshape(100, 2, 3)
    assert np.array_equal(position[:, 0], starts.numpy()) and np.array_equal(position[:, 1], ends.numpy())
    assert blender.ior_of(bpy.data.objects["lens"].data.materials[0]) == pytest.approx(1.52)
    texture = bpy.data.images[bpy.data.objects["screen"]["odak_image"]]
    np.testing.assert_array_equal(blender.image_pixels(texture)[..., 0], image.numpy())
    assert bpy.data.objects["sun"].data.energy == 2.0
    assert scene.render.engine == "CYCLES"


@pytest.mark.parametrize("kind", CAMERA_KINDS)
def test_render_puts_the_sphere_where_the_core_camera_sees_it(tmp_path, scene, kind):
    camera = make_camera(kind)
    center = torch.tensor([0.6, 0.4, 0.2])
    blender.add_sphere(core.Sphere(center, 0.35), material=blender.emission_material((1.0, 1.0, 1.0), 1.0))
    blender.add_camera(camera)
    path = blender.render(tmp_path / "sphere.png", samples=4, resolution=(96, 72))
    pixels = blender.read_image(path)
    assert pixels.shape == (72, 96, 4)
    # The core's own answer, pixel by pixel: which primary rays hit the sphere.
    hit = core.Sphere(center, 0.35).intersect(camera.rays()).mask.reshape(72, 96).numpy()
    lit = pixels[..., :3].mean(-1) > 0.5
    assert 100 < hit.sum() < 72 * 96 / 2
    # Away from the silhouette (anti-aliased edge pixels), every pixel agrees.
    inside, outside = erode(hit), erode(~hit)
    assert lit[inside].all(), f"{(~lit[inside]).sum()} pixels inside the core's silhouette are dark"
    assert not lit[outside].any(), f"{lit[outside].sum()} pixels outside the core's silhouette are lit"
    assert (pixels[outside][:, :3] == 0).all()  # the black background


def test_render_writes_over_an_existing_file(tmp_path, scene):
    # A camera made in Blender, looking down -z at an emissive plane that fills half its view.
    cam = bpy.data.objects.new("camera", bpy.data.cameras.new("camera"))
    scene.collection.objects.link(cam)
    cam.location = (0.0, 0.0, 5.0)
    scene.camera = cam
    blender.add_plane([1.0, 0.0, 0.0], [0.0, 0.0, 1.0], size=(2.0, 10.0), material=blender.emission_material((1.0, 0.5, 0.0)))
    path = tmp_path / "frame.png"
    path.write_bytes(b"old")
    assert blender.render(path, samples=2, seed=3, resolution=(32, 24)) == str(path)
    assert os.listdir(tmp_path) == ["frame.png"]
    pixels = blender.read_image(path)
    assert pixels.shape == (24, 32, 4)
    assert scene.cycles.samples == 2 and scene.cycles.seed == 3 and not scene.cycles.use_denoising
    # 'Standard' view transform: linear (1, 0.5, 0) shows as sRGB (1, 0.735, 0); the left half is background.
    np.testing.assert_allclose(pixels[:, 17:31, :3], np.broadcast_to([1.0, 0.7353, 0.0], (24, 14, 3)), atol=2 / 255)
    assert (pixels[:, :15, :3] == 0).all()
    with pytest.raises(ValueError, match="path: expected an image extension"):
        blender.render(tmp_path / "frame.gif")


def test_atomic_render_keeps_the_good_file(tmp_path, scene, monkeypatch):
    from odak_blender.blender import _io

    good = tmp_path / "frame.png"
    good.write_bytes(b"a good image")
    cam = bpy.data.objects.new("camera", bpy.data.cameras.new("camera"))
    scene.collection.objects.link(cam)
    scene.camera = cam
    scene.render.filepath = "//frames/"

    def broken(scene, filepath):
        with open(filepath, "wb") as stream:
            stream.write(b"half an ima")
        raise RuntimeError("renderer died")

    monkeypatch.setattr(_io, "_write_render", broken)
    with pytest.raises(RuntimeError, match="renderer died"):
        blender.render(good, samples=1, resolution=(8, 8))
    assert good.read_bytes() == b"a good image"
    assert os.listdir(tmp_path) == ["frame.png"]
    assert scene.render.filepath == "//frames/"  # the scene's own output path is restored


def test_atomic_save_keeps_the_good_file(tmp_path, scene, monkeypatch):
    from odak_blender.blender import _io

    good = tmp_path / "scene.blend"
    blender.add_sphere(torch.tensor([0.0, 0.0, 0.0, 1.0]), name="first")
    blender.save_blend(good)
    saved = good.read_bytes()

    def broken(filepath, compress):
        with open(filepath, "wb") as stream:
            stream.write(saved[:100])
        raise OSError("disk full")

    monkeypatch.setattr(_io, "_write_blend", broken)
    with pytest.raises(OSError, match="disk full"):
        blender.save_blend(good)
    assert good.read_bytes() == saved
    assert os.listdir(tmp_path) == ["scene.blend"]
    with pytest.raises(ValueError, match=".blend"):
        blender.save_blend(tmp_path / "scene.txt")


# ------------------------------------------------------------------ lenses and stops (element.drawables)

ACHROMAT = dict(radii=(33.3, -22.28, -291.07), thickness=(9.0, 2.5), glass=("N-BAF10", "N-SF6HT"), diameter=25.4)
N_D = {"N-BAF10": 1.67003, "N-SF6HT": 1.80518}  # n_d of the SCHOTT data sheets


def achromat(**changes):
    from core.elements import Lens

    p = dict(ACHROMAT, **changes)
    return Lens("achromat", [{"radius": r} for r in p["radii"]], list(p["thickness"]), list(p["glass"]), p["diameter"],
                position=p.get("position", (0.0, 0.0, 0.0)), axis=p.get("axis", (0.0, 0.0, 1.0)))


def sphere_sag(radius, r):
    """z(r) of a spherical cap with signed radius (float64 NumPy) and dz/dr."""
    c = 1.0 / radius
    root = np.sqrt(1.0 - (c * r) ** 2)
    return c * r * r / (1.0 + root), c * r / root


def lens_frame(position, axis, vertices):
    """(r, z) of world points about a lens axis through `position` (float64)."""
    axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    rel = np.asarray(vertices, np.float64) - position
    z = rel @ axis
    r = np.linalg.norm(rel - z[:, None] * axis, axis=1)
    return r, z, rel, axis


def closed_manifold(obj):
    """Vertices `[V, 3]` and triangles `[F, 3]` of a mesh object, checked to be one closed,
    consistently oriented manifold: every edge in exactly two faces, once each way."""
    vertices, loops, _, totals = mesh_arrays(obj)
    assert (totals == 3).all()
    faces = loops.reshape(-1, 3).astype(np.int64)
    directed = np.concatenate((faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]))
    keys, counts = np.unique(directed[:, 0] * len(vertices) + directed[:, 1], return_counts=True)
    assert (counts == 1).all(), "an edge is used twice the same way (faces flipped or doubled)"
    reverse = directed[:, 1] * len(vertices) + directed[:, 0]
    assert np.isin(reverse, keys).all(), "an open edge: the solid is not closed"
    edges = unique_edges(faces)
    assert len(obj.data.edges) == len(edges)
    assert np.array_equal(np.unique(faces), np.arange(len(vertices))), "a loose vertex"
    assert len(vertices) - len(edges) + len(faces) == 2  # Euler: a sphere's topology
    return vertices.astype(np.float64), faces


def test_weld_merges_coincident_vertices_only(scene):
    # Two squares sharing an edge, the shared corners given twice: once bit-identical, once one
    # float64 ulp apart (as a transform can leave them); a third point 1e-6 away stays apart.
    one = np.nextafter(1.0, 2.0)
    vertices = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0],
                         [1, 0, 0], [2, 0, 0], [2, 1, 0], [one, 1, 0], [1 + 1e-6, 0.5, 0]], dtype=np.float64)
    faces = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7], [1, 4, 2]])
    welded, new_faces, inverse, kept = blender.weld(vertices, faces)
    assert welded.shape == (7, 3) and np.array_equal(inverse, [0, 1, 2, 3, 1, 4, 5, 2, 6])
    assert np.array_equal(welded, vertices[[0, 1, 2, 3, 5, 6, 8]])  # first of each group, in order
    assert kept.tolist() == [True, True, True, True, False]  # [1, 4, 2] collapsed onto an edge
    assert np.array_equal(new_faces, inverse[faces[:4]])
    same, same_faces, _, _ = blender.weld(vertices[:4], faces[:2])  # nothing to merge: unchanged
    assert np.array_equal(same, vertices[:4]) and np.array_equal(same_faces, faces[:2])
    # In Blender: a crease given as two rings with two normals becomes one sharp edge.
    normals = np.array([[0, 0, 1]] * 4 + [[0, 0.6, 0.8]] * 4 + [[0, 0, 1]], dtype=np.float64)
    obj = blender.add_mesh(vertices, faces[:4], normals=normals, weld=True)
    assert len(obj.data.vertices) == 7 and len(obj.data.polygons) == 4  # the unused point stays, loose
    sharp = attribute(obj.data, "sharp_edge", len(obj.data.edges)).astype(bool)
    edge_vertices = read(obj.data.edges, "vertices", len(obj.data.edges), 2, np.int32)
    assert sorted(map(sorted, edge_vertices[sharp].tolist())) == [[1, 2]]
    corner = read(obj.data.corner_normals, "vector", 12, 3)
    np.testing.assert_allclose(corner, normals[faces[:4]].reshape(-1, 3) / np.linalg.norm(
        normals[faces[:4]].reshape(-1, 3), axis=1, keepdims=True), atol=1e-6)


def test_lens_is_one_closed_solid_per_glass_on_its_sag_surfaces(scene):
    from core.elements import Stop
    from core.scene import Scene
    from odak_blender import build

    lens = achromat()
    stop = Stop("stop", [0.0, 0.0, -5.0], [0.0, 0.0, 1.0], diameter=20.0)
    counts = build.build_scene(Scene([], [lens, stop]))
    assert counts["elements"] == 2 and counts["objects"] == 3
    assert sorted(o.name for o in bpy.data.objects) == ["achromat 1", "achromat 2", "stop"]
    R, segments = 12.7, 256
    vertex_z = (0.0, 9.0, 11.5)
    scale = np.finfo(np.float32).eps * 16.0  # four float32 ulps of the largest coordinates (~13)
    for j, obj in enumerate((bpy.data.objects["achromat 1"], bpy.data.objects["achromat 2"])):
        assert obj["odak_element"] == "achromat"
        # Its own glass, at the d line.
        material = obj.data.materials[0]
        assert len(obj.data.materials) == 1 and material["odak_kind"] == "glass"
        assert blender.ior_of(material) == pytest.approx(N_D[ACHROMAT["glass"][j]], abs=2e-5)
        vertices, faces = closed_manifold(obj)
        r, z, _, _ = lens_frame((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), vertices)
        front, front_slope = sphere_sag(ACHROMAT["radii"][j], r)
        back, back_slope = sphere_sag(ACHROMAT["radii"][j + 1], r)
        front, back = front + vertex_z[j], back + vertex_z[j + 1]
        # Every vertex on one of its two sag surfaces (or on the edge between their rims), to float32 precision.
        on_front, on_back = np.abs(z - front) <= scale, np.abs(z - back) <= scale
        rim = np.abs(r - R) <= scale
        assert (on_front | on_back | (rim & (z >= front - scale) & (z <= back + scale))).all()
        assert on_front.sum() == on_back.sum() == 255 * segments + 1  # 255 rings and the vertex each
        assert rim.sum() == 2 * segments and (rim & on_front).sum() == (rim & on_back).sum() == segments
        # The silhouette seen along the axis: the rim polygon, inside the true circle by R (1 - cos(pi / 256)).
        assert r.max() == pytest.approx(R, abs=scale)
        angle = np.sort(np.arctan2(vertices[rim & on_front, 1], vertices[rim & on_front, 0]))
        np.testing.assert_allclose(np.diff(angle), 2 * np.pi / segments, atol=1e-5)
        deviation = R - R * np.cos(np.pi / segments)
        assert deviation < 1e-3 * 2 * R and deviation == pytest.approx(R * (1 - np.cos(np.pi / 256)))
        # Outward and the right size: the volume (divergence theorem) against the revolved profile's.
        tri = vertices[faces]
        volume = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0
        radius = np.linspace(0.0, R, 200001)
        exact = 2 * np.pi * np.trapz(radius * (sphere_sag(ACHROMAT["radii"][j + 1], radius)[0] + vertex_z[j + 1]
                                               - sphere_sag(ACHROMAT["radii"][j], radius)[0] - vertex_z[j]), radius)
        assert volume == pytest.approx(exact, rel=3e-4)
        # Shading: at each face corner the surface's own outward normal; at the rim the crease stays
        # sharp (the edge band's corners face outward radially, the caps' corners along their surface).
        corner = read(obj.data.corner_normals, "vector", 3 * len(faces), 3).astype(np.float64)
        band = rim[faces].all(axis=1)
        cap_front = ~band & on_front[faces].all(axis=1)
        cap_back = ~band & ~cap_front
        assert band.sum() == 2 * segments and cap_front.sum() + cap_back.sum() == len(faces) - 2 * segments
        corner_r = r[faces].reshape(-1)
        radial = vertices[faces].reshape(-1, 3) * [1.0, 1.0, 0.0] / np.maximum(corner_r, 1e-12)[:, None]
        slope_f, slope_b = front_slope[faces].reshape(-1), back_slope[faces].reshape(-1)
        n_front = np.concatenate((slope_f[:, None] * radial[:, :2], -np.ones((len(slope_f), 1))), 1)
        n_back = np.concatenate((-slope_b[:, None] * radial[:, :2], np.ones((len(slope_b), 1))), 1)
        expected = np.where(np.repeat(band, 3)[:, None], radial,
                            np.where(np.repeat(cap_front, 3)[:, None], n_front, n_back))
        expected /= np.linalg.norm(expected, axis=1, keepdims=True)
        np.testing.assert_allclose(corner, expected, atol=1e-5)
        assert obj.data.polygons[0].use_smooth
        sharp = attribute(obj.data, "sharp_edge", len(obj.data.edges)).astype(bool)
        edge_vertices = read(obj.data.edges, "vertices", len(obj.data.edges), 2, np.int32)
        assert sharp.sum() == 2 * segments and rim[edge_vertices[sharp]].all()
    stop_obj = bpy.data.objects["stop"]
    material = stop_obj.data.materials[0]
    assert material["odak_kind"] == "diffuse" and blender.ior_of(material) is None
    assert tuple(material.node_tree.nodes["Diffuse BSDF"].inputs["Color"].default_value)[:3] == pytest.approx((0.05,) * 3)
    vertices, _, _, _ = mesh_arrays(stop_obj)
    np.testing.assert_allclose(vertices[:, 2], -5.0)
    ring = np.sort(np.unique(np.round(np.hypot(vertices[:, 0], vertices[:, 1]), 4)))
    np.testing.assert_allclose(ring, [10.0, 20.0], atol=1e-4)  # the opening, and the ring out to twice it


def test_lens_mesh_agrees_with_the_core_lens_under_blender_ray_casts(scene):
    from mathutils.bvhtree import BVHTree

    position, axis = np.array([3.0, -2.0, 1.0]), np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0])
    lens = achromat(position=tuple(position), axis=tuple(axis)).to(torch.float64)
    segments = 96
    pieces = blender.add_element(lens, detail=segments)
    assert [o.name for o in pieces] == ["achromat 1", "achromat 2"]
    depsgraph = bpy.context.evaluated_depsgraph_get()
    trees = [BVHTree.FromObject(o, depsgraph) for o in pieces]
    vertices = [mesh_arrays(o)[0].astype(np.float64) for o in pieces]
    for j, v in enumerate(vertices):  # on the sag surfaces in the tilted frame too
        r, z, _, _ = lens_frame(position, axis, v)
        inner = r < 12.7 - 1e-4
        front = sphere_sag(ACHROMAT["radii"][j], r)[0] + (0.0, 9.0)[j]
        back = sphere_sag(ACHROMAT["radii"][j + 1], r)[0] + (9.0, 11.5)[j]
        assert (np.minimum(np.abs(z - front), np.abs(z - back))[inner] < 1e-5).all()
    # Rays from in front, from behind, and from the side onto each piece's edge, in lens coordinates.
    generator = np.random.default_rng(7)
    u = np.cross(axis, [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    w = np.cross(axis, u)
    count = 40
    radius, phi = 9.0 * np.sqrt(generator.uniform(size=count)), generator.uniform(0, 2 * np.pi, count)
    tilt = np.clip(generator.normal(scale=0.03, size=(count, 2)), -0.06, 0.06)
    cases = []
    for side, start, piece, surface in ((1.0, -20.0, 0, 0), (-1.0, 40.0, 1, 2)):
        origin = position + start * axis + (radius * np.cos(phi))[:, None] * u + (radius * np.sin(phi))[:, None] * w
        direction = side * axis + tilt[:, :1] * u + tilt[:, 1:] * w
        cases.append((origin, direction / np.linalg.norm(direction, axis=1, keepdims=True), piece, surface))
    for piece, height in ((0, 3.8), (1, 10.0)):
        outward = np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * w
        cases.append((position + height * axis + 30.0 * outward, -outward, piece, 3))
    for origin, direction, piece, surface in cases:
        hit = lens.intersect(core.Rays(torch.as_tensor(origin), torch.as_tensor(direction)))
        assert hit.mask.all() and (hit.index == surface).all()
        for k in range(count):
            location, normal, _, distance = trees[piece].ray_cast(mathutils.Vector(origin[k]), mathutils.Vector(direction[k]))
            assert location is not None, (surface, k)
            # The polygons lie inside the smooth surface by at most its chord error (~ R (1 - cos(pi / 96)) at the rim).
            assert distance == pytest.approx(float(hit.t[k]), abs=8e-3), (surface, k)
            # Blender's face normal faces the ray (outward); the core's sag normals face -axis.
            assert np.dot(normal, direction[k]) < 0 and abs(float(np.dot(normal, hit.normal[k].numpy()))) > 0.99


def test_flat_surfaces_are_drawn_flat_and_curved_ones_smooth():
    """A prism (a mesh: no normals) is welded into a closed solid but keeps flat faces, so
    Cycles does not round its edges; a sphere and a lens are smooth."""
    import numpy as np

    from core.elements import Lens
    from core.geometry import prism_triangles
    from core.surfaces import Mesh

    blender.empty_scene()
    prism = blender.add_surface(Mesh.from_triangles(prism_triangles([0.0, 0.0, 0.0], 2.0, 1.0)), name="prism")
    smooth = np.zeros(len(prism.data.polygons), dtype=bool)
    prism.data.polygons.foreach_get("use_smooth", smooth)
    assert len(prism.data.vertices) == 6 and not smooth.any()
    ball = blender.add_surface(core.Sphere([0.0, 0.0, 0.0], 1.0), name="ball")
    smooth = np.zeros(len(ball.data.polygons), dtype=bool)
    ball.data.polygons.foreach_get("use_smooth", smooth)
    assert smooth.all()
    lens = Lens("l", [{"radius": 30.0}, {"radius": -30.0}], [4.0], ["N-BK7"], 20.0)
    objects = blender.add_element(lens)
    smooth = np.zeros(len(objects[0].data.polygons), dtype=bool)
    objects[0].data.polygons.foreach_get("use_smooth", smooth)
    assert smooth.mean() > 0.99
