"""core.PinholeCamera: primary rays and projection, in Blender's conventions.

Truths: closed-form pinhole geometry written here, and Blender itself
(world_to_camera_view and the camera's view frame) where bpy is installed.
"""
import math

import numpy as np
import pytest
import torch

from core import Mesh, PinholeCamera
from core.camera import look_at_matrix
from core.geometry import icosphere


def test_rays_are_row_major_through_pixel_centres(dtype):
    W, H, fov = 8, 5, 60.0
    cam = PinholeCamera((W, H), fov=fov, fov_axis="horizontal", dtype=dtype)
    rays = cam.rays()
    assert len(rays) == W * H and rays.dtype == dtype
    f = (W / 2) / math.tan(math.radians(fov) / 2)
    i, j = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    expected = np.stack(((j.ravel() + 0.5 - W / 2) / f, (H / 2 - i.ravel() - 0.5) / f, -np.ones(W * H)), 1)
    expected /= np.linalg.norm(expected, axis=1, keepdims=True)
    np.testing.assert_allclose(rays.direction.double().numpy(), expected, atol=1e-6 if dtype == torch.float32 else 1e-14)
    assert torch.all(rays.origin == 0)
    # The first ray looks up and to the left, the last down and to the right.
    assert rays.direction[0, 0] < 0 < rays.direction[0, 1] and rays.direction[-1, 1] < 0 < rays.direction[-1, 0]


@pytest.mark.parametrize("axis", ["horizontal", "vertical"])
def test_field_of_view_spans_the_fitted_axis(axis):
    cam = PinholeCamera((640, 360), fov=70.0, fov_axis=axis, dtype=torch.float64)
    half = math.tan(math.radians(35.0))
    edge = torch.tensor([[half, 0.0, -1.0], [0.0, half, -1.0]], dtype=torch.float64)
    pixels = cam.project(edge)
    if axis == "horizontal":
        assert abs(float(pixels[0, 0]) - 640) < 1e-9 and abs(cam.fov_x - 70.0) < 1e-9
        assert abs(math.tan(math.radians(cam.fov_y / 2)) - half * 360 / 640) < 1e-12
    else:
        assert abs(float(pixels[1, 1]) - 0) < 1e-9 and abs(cam.fov_y - 70.0) < 1e-9
        assert abs(math.tan(math.radians(cam.fov_x / 2)) - half * 640 / 360) < 1e-12


def test_project_inverts_rays_and_pixel_index():
    cam = PinholeCamera((37, 23), fov=45.0, fov_axis="vertical", position=[1.0, -2.0, 0.5], look_at=[0.0, 3.0, 1.0],
                        up=[0.0, 0.0, 1.0], dtype=torch.float64)
    rays = cam.rays()
    points = rays.at(torch.linspace(0.5, 20.0, len(rays), dtype=torch.float64))
    pixels, depth = cam.project(points, return_depth=True)
    j, i = np.meshgrid(np.arange(37) + 0.5, np.arange(23) + 0.5)
    np.testing.assert_allclose(pixels.numpy(), np.stack((j.ravel(), i.ravel()), 1), atol=1e-9)
    assert bool((depth > 0).all())
    assert torch.equal(cam.pixel_index(points), torch.arange(37 * 23))
    behind = cam.project(cam.position - (points - cam.position))
    assert bool(torch.isnan(behind).all())


def test_look_at_pose_and_matrix_agree():
    position, target = torch.tensor([4.0, -3.0, 2.0], dtype=torch.float64), torch.tensor([0.5, 0.2, 0.1], dtype=torch.float64)
    a = PinholeCamera((64, 48), fov=50.0, position=position, look_at=target, up=[0.0, 0.0, 1.0])
    m = look_at_matrix(position, target, [0.0, 0.0, 1.0])
    assert torch.allclose(m[:3, :3].T @ m[:3, :3], torch.eye(3, dtype=torch.float64))
    assert torch.allclose(torch.linalg.det(m[:3, :3]), torch.tensor(1.0, dtype=torch.float64))
    b = PinholeCamera((64, 48), fov=50.0, camera_to_world=m)
    assert torch.allclose(a.rays().direction, b.rays().direction)
    # The target is at the image centre, the world up is up in the image, -Z is the view axis.
    assert torch.allclose(a.project(target), torch.tensor([[32.0, 24.0]], dtype=torch.float64))
    assert float(a.project(target + torch.tensor([0.0, 0.0, 0.3], dtype=torch.float64))[0, 1]) < 24.0
    assert torch.allclose(-m[:3, 2], (target - position) / (target - position).norm())
    assert torch.allclose(a.world_to_camera @ a.camera_to_world, torch.eye(4, dtype=torch.float64))
    with pytest.raises(ValueError, match="up"):
        PinholeCamera(position=[0.0, 0.0, 5.0], look_at=[0.0, 0.0, 0.0], up=[0.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="camera_to_world"):
        PinholeCamera(camera_to_world=2 * torch.eye(4))
    with pytest.raises(ValueError, match="resolution"):
        PinholeCamera((0, 10))
    with pytest.raises(ValueError, match="fov_axis"):
        PinholeCamera(fov_axis="diagonal")


def test_projection_is_differentiable_in_the_pose():
    position = torch.tensor([0.0, -5.0, 1.0], dtype=torch.float64, requires_grad=True)
    cam = PinholeCamera((100, 80), fov=40.0, position=position, look_at=[0.0, 0.0, 0.0])
    pixels = cam.project(torch.tensor([[0.3, 0.2, 0.1]], dtype=torch.float64))
    (grad,) = torch.autograd.grad(pixels.sum(), position, retain_graph=True)
    assert torch.isfinite(grad).all() and float(grad.abs().sum()) > 0
    (grad,) = torch.autograd.grad(cam.rays().direction.sum(), position)
    assert torch.isfinite(grad).all()


def test_camera_renders_a_sphere_of_the_right_size():
    """An icosphere seen from distance D covers the disc of angular radius asin(R / D)."""
    D, R = 6.0, 1.0
    cam = PinholeCamera((200, 150), fov=30.0, fov_axis="vertical", position=[0.0, -D, 0.0], look_at=[0.0, 0.0, 0.0],
                        dtype=torch.float64)
    v, f = icosphere(6, radius=R, dtype=torch.float64)
    hit = Mesh(v, f).intersect(cam.rays())
    radius_pixels = cam.focal_length * math.tan(math.asin(R / D))
    assert abs(int(hit.mask.sum()) / (math.pi * radius_pixels ** 2) - 1.0) < 0.01
    assert bool(hit.front[hit.mask].all())
    image = hit.mask.reshape(150, 200)
    assert bool(image[75, 100]) and not bool(image[0, 0])


# ----------------------------------------------------------------- Blender

def _blender_camera(cam):
    bpy = pytest.importorskip("bpy")
    from mathutils import Matrix

    s = cam.blender_settings()
    scene = bpy.data.scenes.new("camera-test")
    data = bpy.data.cameras.new("camera-test")
    data.sensor_fit = s["sensor_fit"]
    data.angle = s["angle"]
    obj = bpy.data.objects.new("camera-test", data)
    scene.collection.objects.link(obj)
    obj.matrix_world = Matrix(s["matrix_world"])
    scene.render.resolution_x, scene.render.resolution_y = s["resolution_x"], s["resolution_y"]
    scene.render.resolution_percentage = 100
    scene.camera = obj
    return bpy, scene, obj, data


@pytest.mark.parametrize("axis,resolution", [("horizontal", (320, 200)), ("vertical", (320, 200)),
                                             ("horizontal", (150, 400)), ("vertical", (150, 400))])
def test_projection_matches_blender(axis, resolution):
    cam = PinholeCamera(resolution, fov=55.0, fov_axis=axis, position=[2.0, -3.0, 1.5], look_at=[0.1, 0.4, -0.2],
                        dtype=torch.float64)
    bpy, scene, obj, data = _blender_camera(cam)
    from bpy_extras.object_utils import world_to_camera_view
    from mathutils import Vector

    try:
        g = torch.Generator().manual_seed(0)
        points = torch.randn(200, 3, generator=g, dtype=torch.float64) * 0.6 + torch.tensor([0.1, 0.4, -0.2], dtype=torch.float64)
        pixels, depth = cam.project(points, return_depth=True)
        theirs = np.array([list(world_to_camera_view(scene, obj, Vector(p))) for p in points.tolist()])
        W, H = resolution
        np.testing.assert_allclose(pixels[:, 0].numpy() / W, theirs[:, 0], atol=2e-6)
        np.testing.assert_allclose(1 - pixels[:, 1].numpy() / H, theirs[:, 1], atol=2e-6)
        np.testing.assert_allclose(depth.numpy(), theirs[:, 2], rtol=1e-6)
        # Blender's view frame corners are the image corners.
        corners = [obj.matrix_world @ c for c in data.view_frame(scene=scene)]
        ours = cam.project(torch.tensor([list(c) for c in corners], dtype=torch.float64)).numpy()
        expected = {(W, 0), (W, H), (0, H), (0, 0)}
        assert {(round(float(x)), round(float(y))) for x, y in ours} == expected
        np.testing.assert_allclose(np.sort(np.abs(ours - np.round(ours)).ravel())[-1], 0, atol=1e-3)
    finally:
        bpy.data.objects.remove(obj)
        bpy.data.cameras.remove(data)
        bpy.data.scenes.remove(scene)
