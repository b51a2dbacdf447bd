"""Surfaces drawn to an error bound, read back from Blender: what the mesh holds (vertex
positions, corner normals, `odak_drawn_error`) against the true surface's closed form, and
the run's summary (`drawn`) against the saved .blend."""
import json
import math

import numpy as np
import pytest
import torch

bpy = pytest.importorskip("bpy", reason="Blender as a Python module (pip install bpy==5.0.1)")
pytest.importorskip("skimage", reason="scikit-image (marching cubes)")

from core.surfaces.contour import contour  # noqa: E402
from odak_blender import blender  # noqa: E402

MAJOR, MINOR = 1.0, 0.3


@pytest.fixture(autouse=True)
def scene():
    return blender.empty_scene()


def read_back(obj):
    """`(vertices [V, 3], corner vertex indices [3 F], corner normals [3 F, 3])` float64 from the mesh."""
    mesh = obj.data
    vertices = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
    mesh.vertices.foreach_get("co", vertices)
    loops = np.empty(len(mesh.loops), dtype=np.int32)
    mesh.loops.foreach_get("vertex_index", loops)
    corners = np.empty(len(mesh.loops) * 3, dtype=np.float32)
    mesh.corner_normals.foreach_get("vector", corners)
    return vertices.reshape(-1, 3).astype(np.float64), loops, corners.reshape(-1, 3).astype(np.float64)


def angles(a, b):
    """Angles (rad) between the rows of `a` and `b` (both normalised here)."""
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    return 2 * np.arctan2(np.linalg.norm(a - b, axis=1), np.linalg.norm(a + b, axis=1))


def torus_field(p):
    rho = torch.sqrt(p[:, 0] ** 2 + p[:, 1] ** 2)
    return (rho - MAJOR) ** 2 + p[:, 2] ** 2 - MINOR ** 2


def torus_distance(p, center=np.zeros(3), frame=np.eye(3)):
    q = (p - center) @ frame
    rho = np.linalg.norm(q[:, :2], axis=1)
    return np.abs(np.sqrt((rho - MAJOR) ** 2 + q[:, 2] ** 2) - MINOR)


def torus_normal(p, center=np.zeros(3), frame=np.eye(3)):
    q = (p - center) @ frame
    rho = np.linalg.norm(q[:, :2], axis=1, keepdims=True)
    core = np.concatenate((MAJOR * q[:, :2] / rho, np.zeros_like(rho)), 1)
    return (q - core) @ frame.T


def check_drawn(obj, drawn, distance, normal, bound, normal_tolerance):
    """The object holds the drawing: its vertex and face counts, every vertex within `bound`
    of the surface (and of float32 rounding), each corner's normal along the exact normal at
    its vertex, and `odak_drawn_error` equal to the measured error (<= bound)."""
    vertices, loops, corners = read_back(obj)
    assert len(vertices) == drawn.vertices.shape[0] and len(obj.data.polygons) == drawn.faces.shape[0]
    assert float(distance(vertices).max()) <= bound
    assert float(angles(corners, normal(vertices[loops])).max()) < normal_tolerance
    assert "odak_drawn_error" in obj and obj["odak_drawn_error"] == pytest.approx(drawn.error, rel=1e-12)
    assert obj["odak_drawn_error"] <= bound
    return vertices


# ------------------------------------------------------------ a contour Tessellation as given

def test_contour_tessellation_in_blender():
    bound = 1e-3
    box = (torch.tensor([-1.35, -1.35, -0.35]), torch.tensor([1.35, 1.35, 0.35]))
    drawn = contour(torus_field, box, bound)
    obj = blender.add_tessellated(drawn, name="torus")
    vertices = check_drawn(obj, drawn, torus_distance, torus_normal, bound, 1e-5)
    # float32 positions: within float32 rounding of the float64 drawing, which is on the surface
    assert float(torus_distance(vertices).max()) < 1e-6
    assert obj["odak_kind"] == "tessellation"
    # without an error (an exact drawing) no property is set
    plain = blender.add_tessellated(drawn._replace(error=None), name="plain")
    assert "odak_drawn_error" not in plain


def test_pieces_keep_the_largest_error():
    box = (torch.tensor([-1.35, -1.35, -0.35]), torch.tensor([1.35, 1.35, 0.35]))
    coarse, fine = contour(torus_field, box, 1e-2), contour(torus_field, box, 1e-3)
    obj = blender.add_pieces([(None, coarse), (None, fine._replace(vertices=fine.vertices + 3.0))])
    assert obj["odak_drawn_error"] == pytest.approx(max(coarse.error, fine.error))


# ------------------------------------------------------------ core surfaces through add_surface

def test_implicit_torus_through_add_surface():
    implicit = pytest.importorskip("core.surfaces.implicit")
    center = np.array([0.2, -0.1, 0.3])
    axis = np.array([0.0, 0.6, 0.8])
    surface = implicit.torus(MAJOR, MINOR, center=center.tolist(), axis=axis.tolist())
    drawn = surface.tessellate()
    bound = surface.draw_error if hasattr(surface, "draw_error") else drawn.error
    assert drawn.error is not None and drawn.error <= bound
    # the torus' own frame: local z along the axis (any right / up about it: the torus is round)
    z = axis / np.linalg.norm(axis)
    x = np.cross(z, [1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    frame = np.stack((x, np.cross(z, x), z), 1)
    obj = blender.add_surface(surface, name="torus")
    check_drawn(obj, drawn, lambda p: torus_distance(p, center, frame), lambda p: torus_normal(p, center, frame),
                bound, 1e-5)
    assert obj["odak_kind"] == surface.kind


def test_parametric_sphere_through_add_surface():
    parametric = pytest.importorskip("core.surfaces.parametric")
    center, radius = np.array([0.1, 0.2, -0.3]), 0.8

    def sphere(u, v, r):  # u: polar angle (open), v: azimuth (periodic); S_u x S_v points outward
        c = torch.as_tensor(center, dtype=u.dtype)
        return torch.stack((c[0] + r * torch.sin(u) * torch.cos(v), c[1] + r * torch.sin(u) * torch.sin(v),
                            c[2] + r * torch.cos(u)), -1)

    surface = parametric.Parametric(sphere, (0.0, math.pi), (0.0, 2 * math.pi), {"r": radius}, (False, True),
                                    draw_error=1e-3)
    drawn = surface.tessellate()
    stated = drawn.error if drawn.error is not None else getattr(surface, "last_draw_error", None)
    assert stated is not None and stated <= 1e-3
    obj = blender.add_surface(surface, name="parametric sphere")
    vertices, loops, corners = read_back(obj)
    assert len(vertices) == drawn.vertices.shape[0] and len(obj.data.polygons) == drawn.faces.shape[0]
    distance = np.abs(np.linalg.norm(vertices - center, axis=1) - radius)
    assert distance.max() <= stated and distance.max() < 1e-6  # on the sphere, to float32 rounding
    assert float(angles(corners, vertices[loops] - center).max()) < 1e-5  # outward, the exact normal
    if drawn.error is not None:
        assert obj["odak_drawn_error"] == pytest.approx(drawn.error, rel=1e-12)
    else:
        assert "odak_drawn_error" not in obj
    # the stated error is the triangles' distance: their centroids (inside the sphere) are within it
    centroids = vertices[loops.reshape(-1, 3)].mean(1)
    assert np.abs(np.linalg.norm(centroids - center, axis=1) - radius).max() <= stated * 1.01 + 1e-6


def _heightfield_frame(surface):
    return (surface.center.detach().double().numpy(),
            torch.stack((surface.right, surface.up, surface.normal), 1).detach().double().numpy())  # columns


def test_planar_heightfield_through_add_surface():
    """A planar control grid: the uniform bicubic B-spline of heights linear in x and y is
    exactly that plane (with the linear extrapolation beyond the edge), a clean truth."""
    heightfield = pytest.importorskip("core.surfaces.heightfield")
    ny, nx, w, h = 7, 9, 2.0, 1.5
    a, b, c = 0.05, -0.03, 0.2
    x = torch.linspace(-w / 2, w / 2, nx, dtype=torch.float64)
    y = torch.linspace(-h / 2, h / 2, ny, dtype=torch.float64)
    heights = a * x[None, :] + b * y[:, None] + c  # [ny, nx]
    surface = heightfield.Heightfield(heights, size=(w, h), center=(0.3, -0.2, 0.5), normal=(0.0, 0.6, 0.8))
    drawn = surface.tessellate()
    assert drawn.error is not None and drawn.error <= surface.draw_error
    obj = blender.add_surface(surface, name="height field")
    vertices, loops, corners = read_back(obj)
    assert len(vertices) == drawn.vertices.shape[0] and len(obj.data.polygons) == drawn.faces.shape[0]
    center, frame = _heightfield_frame(surface)
    local = (vertices - center) @ frame
    # distance from the plane z = a x + b y + c (float32 positions: within their rounding)
    distance = np.abs(local[:, 2] - (a * local[:, 0] + b * local[:, 1] + c)) / math.sqrt(1 + a * a + b * b)
    assert distance.max() <= max(surface.draw_error, 0) and distance.max() < 1e-6
    assert np.abs(local[:, 0]).max() <= w / 2 + 1e-6 and np.abs(local[:, 1]).max() <= h / 2 + 1e-6
    exact = np.array([-a, -b, 1.0]) @ frame.T  # the plane's normal, in the world
    assert float(angles(corners, np.broadcast_to(exact, corners.shape)).max()) < 1e-6
    assert obj["odak_drawn_error"] == pytest.approx(drawn.error, abs=1e-12)


def test_curved_heightfield_error_is_the_triangles_distance():
    """A quadratic control grid: the drawn top is within its stated error of the spline (the
    spline evaluated under every drawn vertex and at points spread over the faces)."""
    heightfield = pytest.importorskip("core.surfaces.heightfield")
    n, size = 8, 2.0
    x = torch.linspace(-1, 1, n, dtype=torch.float64)
    heights = 0.15 * (x[None, :] ** 2 + 0.5 * x[:, None] ** 2)
    surface = heightfield.Heightfield(heights, size=size, draw_error=2e-4)
    drawn = surface.tessellate()
    assert drawn.error <= 2e-4
    obj = blender.add_surface(surface, name="bowl")
    vertices, loops, corners = read_back(obj)
    assert len(vertices) == drawn.vertices.shape[0]
    center, frame = _heightfield_frame(surface)
    local = torch.as_tensor((vertices - center) @ frame)
    true, hx, hy = surface.height(local[:, 0], local[:, 1])
    assert float((local[:, 2] - true).abs().max()) < 1e-6
    normal = torch.stack((-hx, -hy, torch.ones_like(hx)), 1).numpy() @ frame.T
    assert float(angles(corners, normal[loops]).max()) < 1e-5
    tri = torch.as_tensor(vertices)[torch.as_tensor(loops.reshape(-1, 3), dtype=torch.long)]
    weights = torch.tensor([[1 / 3, 1 / 3, 1 / 3], [0.5, 0.5, 0], [0, 0.5, 0.5], [0.5, 0, 0.5], [0.6, 0.2, 0.2]],
                           dtype=torch.float64)
    points = (torch.einsum("kj,fjc->fkc", weights, tri).reshape(-1, 3).numpy() - center) @ frame
    points = torch.as_tensor(points)
    spline = surface.height(points[:, 0], points[:, 1])[0]
    assert float((points[:, 2] - spline).abs().max()) <= drawn.error * 1.01 + 1e-6
    assert obj["odak_drawn_error"] == pytest.approx(drawn.error, rel=1e-12)


# ------------------------------------------------------------ the run's summary

SCENE = """
[scene]
name = "drawn surfaces"

[[source]]
type = "cone"
position = [-3.0, 0.0, 0.0]
direction = [1.0, 0.0, 0.0]
half_angle = 2.0
rays = 100

[[element]]
name = "ball"
shape = "sphere"
center = [0.0, 0.0, 0.0]
radius = 0.5
material = "glass"
glass = "N-BK7"
{implicit}
[camera]
position = [0.0, -6.0, 2.0]
look_at = [0.0, 0.0, 0.0]
resolution = [64, 48]

[render]
samples = 1
draw_rays = 20
"""

IMPLICIT = """
[[element]]
name = "blob"
shape = "implicit"
expression = "(x - 2)**2 / a**2 + y**2 + z**2 - 0.25"
parameters = { a = 1.5 }
bounds = [[1.0, -0.6, -0.6], [3.0, 0.6, 0.6]]
material = "mirror"
"""


def _implicit_shape_readable():
    try:
        from core.scene_file import SURFACE_SHAPES
    except ImportError:
        return False
    return "implicit" in SURFACE_SHAPES


def test_summary_reports_what_blender_holds(tmp_path):
    from core.scene_file import load_scene
    from odak_blender import pipeline

    with_implicit = _implicit_shape_readable()
    path = tmp_path / "drawn.toml"
    path.write_text(SCENE.format(implicit=IMPLICIT if with_implicit else ""))
    summary = pipeline.run(scene=str(path), out=str(tmp_path / "out"), samples=1, resolution=(64, 48), rays=100,
                           quiet=True)
    drawn = summary["drawn"]
    assert set(drawn) == {"ball"} | ({"blob"} if with_implicit else set())
    assert drawn["ball"]["max_distance"] is None  # drawn exactly (an icosphere on the sphere)
    with open(tmp_path / "out" / "summary.json") as stream:
        assert json.load(stream)["drawn"] == drawn
    build = next(s for s in summary["stages"] if s["stage"] == "build")
    blender.open_blend(tmp_path / "out" / "scene.blend")  # what the saved file holds
    for name, figures in drawn.items():
        objects = [bpy.data.objects[o] for o in figures["objects"]]
        assert figures["vertices"] == sum(len(o.data.vertices) for o in objects)
        assert figures["faces"] == sum(len(o.data.polygons) for o in objects)
    if with_implicit:
        bound = load_scene(str(path)).elements[1].surface.draw_error
        blob = drawn["blob"]
        assert blob["max_distance"] is not None and blob["max_distance"] <= bound
        assert bpy.data.objects[blob["objects"][0]]["odak_drawn_error"] == pytest.approx(blob["max_distance"])
        assert f"max drawn distance {blob['max_distance']:.1e}" in build["figure"]
        # every saved vertex within the bound of the ellipsoid (x-2)^2/a^2 + y^2 + z^2 = 0.25
        vertices, _, _ = read_back(bpy.data.objects[blob["objects"][0]])
        q = (vertices - [2.0, 0.0, 0.0]) / [1.5, 1.0, 1.0]
        level = np.linalg.norm(q, axis=1)
        # distance to an ellipsoid, first order: |F| / |grad F|
        grad = 2 * (vertices - [2.0, 0.0, 0.0]) / np.array([1.5, 1.0, 1.0]) ** 2
        assert (np.abs(level ** 2 - 0.25) / np.linalg.norm(grad, axis=1)).max() <= bound
    else:
        assert "max drawn distance" not in build["figure"]
