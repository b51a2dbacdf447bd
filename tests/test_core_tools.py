"""core.tools (grid_sample, rotate_points, save_image) and bad-input errors.

Truths: the rotation matrices built here with numpy from their formulas, the grid laid
out here with numpy, and the PNG files read back with Pillow (and, for 16-bit colour,
which Pillow reduces to 8 bits, with Blender's own image loader).
"""
import itertools

import numpy as np
import pytest
import torch
from PIL import Image

from core import raytracing as rt
from core import tools
from reference import EPS, to64


def rx(a):
    a = np.deg2rad(a)
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


def ry(a):
    a = np.deg2rad(a)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def rz(a):
    a = np.deg2rad(a)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


def rotation(angles, mode="XYZ"):
    """The matrix applying the axes in the order of `mode` (the first letter first)."""
    mats = {"X": rx(angles[0]), "Y": ry(angles[1]), "Z": rz(angles[2])}
    r = np.eye(3)
    for axis in mode:
        r = mats[axis] @ r
    return r


# ----------------------------------------------------------------------------- grid_sample
@pytest.mark.parametrize("no", [(2, 2), (3, 4), (5, 2), (7, 7)])
def test_grid_sample_layout(no, dtype):
    size = [3.0, 5.0]
    center = torch.tensor([0.5, -1.0, 2.0], dtype=dtype)
    samples, rot_x, rot_y, rot_z = tools.grid_sample(no=list(no), size=size, center=center)
    assert samples.shape == (no[0] * no[1], 3) and samples.dtype == dtype
    x = np.linspace(-size[0] / 2, size[0] / 2, no[0]) if no[0] > 1 else np.zeros(1)
    y = np.linspace(-size[1] / 2, size[1] / 2, no[1]) if no[1] > 1 else np.zeros(1)
    expected = np.array([(xi, yj, 0.0) for xi in x for yj in y]) + [0.5, -1.0, 2.0]  # x-major
    np.testing.assert_allclose(to64(samples), expected, rtol=0, atol=8 * EPS[dtype] * 5)
    if no[0] > 1 and no[1] > 1:  # edges included
        got = to64(samples)
        assert got[:, 0].min() == pytest.approx(0.5 - 1.5) and got[:, 0].max() == pytest.approx(0.5 + 1.5)
        assert got[:, 1].min() == pytest.approx(-1.0 - 2.5) and got[:, 1].max() == pytest.approx(-1.0 + 2.5)
    np.testing.assert_allclose(to64(rot_x), np.eye(3), atol=0)
    np.testing.assert_allclose(to64(rot_y), np.eye(3), atol=0)
    np.testing.assert_allclose(to64(rot_z), np.eye(3), atol=0)


def test_grid_sample_rotation_and_centre(dtype):
    angles = [30.0, -20.0, 65.0]
    center = [1.0, 2.0, -3.0]
    samples, rot_x, rot_y, rot_z = tools.grid_sample(no=[4, 3], size=[2.0, 6.0], center=torch.tensor(center, dtype=dtype),
                                                     angles=torch.tensor(angles, dtype=dtype))
    x = np.linspace(-1, 1, 4)
    y = np.linspace(-3, 3, 3)
    flat = np.array([(xi, yj, 0.0) for xi in x for yj in y])
    expected = flat @ rotation(angles).T + center
    assert np.abs(to64(samples) - expected).max() <= 64 * EPS[dtype] * 5
    np.testing.assert_allclose(to64(rot_x), rx(30.0), atol=8 * EPS[dtype])
    np.testing.assert_allclose(to64(rot_y), ry(-20.0), atol=8 * EPS[dtype])
    np.testing.assert_allclose(to64(rot_z), rz(65.0), atol=8 * EPS[dtype])
    # The grid stays centred on `center` and flat in its rotated plane.
    np.testing.assert_allclose(to64(samples).mean(axis=0), center, atol=64 * EPS[dtype] * 5)
    normal = rotation(angles) @ [0.0, 0.0, 1.0]
    np.testing.assert_allclose((to64(samples) - center) @ normal, 0.0, atol=64 * EPS[dtype] * 5)


def test_grid_sample_accepts_tensors():
    samples, _, _, _ = tools.grid_sample(no=torch.tensor([3, 2]), size=torch.tensor([2.0, 4.0], dtype=torch.float64),
                                         center=torch.zeros(3, dtype=torch.float64))
    assert samples.dtype == torch.float64
    expected = np.array([(x, y, 0.0) for x in (-1.0, 0.0, 1.0) for y in (-2.0, 2.0)])
    np.testing.assert_array_equal(samples.numpy(), expected)


# ----------------------------------------------------------------------------- rotate_points
@pytest.mark.parametrize("mode", ["".join(p) for p in itertools.permutations("XYZ")])
def test_rotate_points_against_matrices(mode, dtype):
    rng = np.random.default_rng(1)
    points = rng.normal(size=(30, 3))
    angles = rng.uniform(-180, 180, 3)
    origin = rng.normal(size=3)
    offset = rng.normal(size=3)
    got, rot_x, rot_y, rot_z = tools.rotate_points(torch.tensor(points, dtype=dtype), angles=torch.tensor(angles[None], dtype=dtype),
                                                   mode=mode, origin=torch.tensor(origin[None], dtype=dtype),
                                                   offset=torch.tensor(offset[None], dtype=dtype))
    assert got.shape == (30, 3) and got.dtype == dtype
    expected = (points - origin) @ rotation(angles, mode).T + origin + offset
    np.testing.assert_allclose(to64(got), expected, rtol=0, atol=64 * EPS[dtype] * 5)
    np.testing.assert_allclose(to64(rot_x), rx(angles[0]), atol=16 * EPS[dtype])
    np.testing.assert_allclose(to64(rot_y), ry(angles[1]), atol=16 * EPS[dtype])
    np.testing.assert_allclose(to64(rot_z), rz(angles[2]), atol=16 * EPS[dtype])


def test_rotate_points_default_order_is_rz_ry_rx():
    # Quarter turns about X and Y, by hand: X first takes e_y to e_z, then Y takes e_z to e_x;
    # Y first leaves e_y alone, then X takes it to e_z.
    point = torch.tensor([[0.0, 1.0, 0.0]], dtype=torch.float64)
    angles = torch.tensor([[90.0, 90.0, 0.0]], dtype=torch.float64)
    default, _, _, _ = tools.rotate_points(point, angles=angles)
    assert np.abs(default.numpy() - [[1.0, 0.0, 0.0]]).max() <= 1e-15
    y_first, _, _, _ = tools.rotate_points(point, angles=angles, mode="YXZ")
    assert np.abs(y_first.numpy() - [[0.0, 0.0, 1.0]]).max() <= 1e-15


def test_rotate_points_per_point_angles_and_single_point(dtype):
    rng = np.random.default_rng(2)
    points = rng.normal(size=(6, 3))
    angles = rng.uniform(-90, 90, (6, 3))
    got, rot_x, _, _ = tools.rotate_points(torch.tensor(points, dtype=dtype), angles=torch.tensor(angles, dtype=dtype))
    expected = np.array([rotation(a) @ p for p, a in zip(points, angles)])
    np.testing.assert_allclose(to64(got), expected, rtol=0, atol=64 * EPS[dtype])
    assert rot_x.shape == (6, 3, 3)
    single, _, _, _ = tools.rotate_points(torch.tensor(points[0], dtype=dtype), angles=[0.0, 0.0, 90.0])
    np.testing.assert_allclose(to64(single), [rz(90) @ points[0]], atol=64 * EPS[dtype])


# ----------------------------------------------------------------------------- save_image
def _read(path):
    return np.array(Image.open(path))


def test_save_image_8_bit_layouts(tmp_path):
    rng = np.random.default_rng(3)
    gray = rng.integers(0, 256, (5, 7)).astype(np.float64)
    assert tools.save_image(tmp_path / "gray.png", torch.tensor(gray)) is True
    np.testing.assert_array_equal(_read(tmp_path / "gray.png"), gray.astype(np.uint8))
    rgb = rng.integers(0, 256, (5, 7, 3)).astype(np.float64)
    tools.save_image(str(tmp_path / "rgb.png"), torch.tensor(rgb))
    np.testing.assert_array_equal(_read(tmp_path / "rgb.png"), rgb.astype(np.uint8))
    tools.save_image(tmp_path / "chw.png", torch.tensor(rgb).permute(2, 0, 1))
    np.testing.assert_array_equal(_read(tmp_path / "chw.png"), rgb.astype(np.uint8))
    rgba = rng.integers(0, 256, (4, 6, 4)).astype(np.float64)
    tools.save_image(tmp_path / "rgba.png", torch.tensor(rgba, dtype=torch.float32))
    assert Image.open(tmp_path / "rgba.png").mode == "RGBA"
    np.testing.assert_array_equal(_read(tmp_path / "rgba.png"), rgba.astype(np.uint8))


def test_save_image_maps_cmin_cmax(tmp_path):
    values = torch.linspace(-2.0, 2.0, 33, dtype=torch.float64).reshape(3, 11)
    tools.save_image(tmp_path / "range.png", values, cmin=-1.0, cmax=1.0)
    expected = np.rint(np.clip((values.numpy() + 1.0) / 2.0, 0, 1) * 255).astype(np.uint8)
    np.testing.assert_array_equal(_read(tmp_path / "range.png"), expected)
    assert _read(tmp_path / "range.png").min() == 0 and _read(tmp_path / "range.png").max() == 255


def test_save_image_16_bit_gray(tmp_path):
    rng = np.random.default_rng(4)
    values = rng.uniform(0, 1, (6, 9))
    tools.save_image(tmp_path / "g16.png", torch.tensor(values), cmin=0.0, cmax=1.0, color_depth=16)
    back = _read(tmp_path / "g16.png")
    assert back.dtype == np.uint16 or Image.open(tmp_path / "g16.png").mode.startswith("I")
    np.testing.assert_array_equal(back.astype(np.int64), np.rint(values * 65535).astype(np.int64))


def test_save_image_16_bit_colour_reads_back_in_blender(tmp_path):
    bpy = pytest.importorskip("bpy")
    rng = np.random.default_rng(5)
    values = rng.integers(0, 65536, (4, 5, 3)).astype(np.float64)
    path = tmp_path / "c16.png"
    tools.save_image(path, torch.tensor(values).permute(2, 0, 1), cmin=0.0, cmax=65535.0, color_depth=16)
    # Pillow keeps the high byte of 16-bit colour.
    np.testing.assert_array_equal(_read(path), (values.astype(np.uint16) >> 8).astype(np.uint8))
    image = bpy.data.images.load(str(path))
    try:
        image.colorspace_settings.name = "Non-Color"  # raw values, no transform to linear
        width, height = image.size
        assert (width, height) == (5, 4)
        pixels = np.empty(width * height * image.channels, np.float32)
        image.pixels.foreach_get(pixels)
        pixels = pixels.reshape(height, width, image.channels)[::-1]  # Blender's rows run bottom-up
        np.testing.assert_array_equal(np.rint(pixels[..., :3].astype(np.float64) * 65535), values)
    finally:
        bpy.data.images.remove(image)


def test_save_image_replaces_atomically(tmp_path):
    path = tmp_path / "image.png"
    tools.save_image(path, torch.zeros(2, 2))
    tools.save_image(path, torch.full((3, 4), 255.0))
    np.testing.assert_array_equal(_read(path), np.full((3, 4), 255, np.uint8))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["image.png"]


# ----------------------------------------------------------------------------- bad input
def test_tools_bad_input_names_the_argument(tmp_path):
    with pytest.raises(ValueError, match="no"):
        tools.grid_sample(no=[0, 3])
    with pytest.raises(ValueError, match="size"):
        tools.grid_sample(size=[1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="center"):
        tools.grid_sample(center=[0.0, 0.0])
    with pytest.raises(ValueError, match="mode"):
        tools.rotate_points(torch.zeros(2, 3), mode="XXZ")
    with pytest.raises(ValueError, match="angles"):
        tools.rotate_points(torch.zeros(2, 3), angles=torch.zeros(3, 3))
    with pytest.raises(ValueError, match="point"):
        tools.rotate_points(torch.zeros(4))
    with pytest.raises(ValueError, match="origin"):
        tools.rotate_points(torch.zeros(2, 3), origin=torch.zeros(1, 2))
    with pytest.raises(ValueError, match="filename"):
        tools.save_image(tmp_path / "image.jpg", torch.zeros(2, 2))
    with pytest.raises(ValueError, match="color_depth"):
        tools.save_image(tmp_path / "image.png", torch.zeros(2, 2), color_depth=12)
    with pytest.raises(ValueError, match="image"):
        tools.save_image(tmp_path / "image.png", torch.zeros(2, 2, 2, 2))
    with pytest.raises(ValueError, match="cmin"):
        tools.save_image(tmp_path / "image.png", torch.zeros(2, 2), cmin=1.0, cmax=1.0)
    assert not (tmp_path / "image.png").exists()


def test_raytracing_bad_input_names_the_argument():
    with pytest.raises(ValueError, match="xyz"):
        rt.create_ray(torch.zeros(2), torch.zeros(3))
    with pytest.raises(ValueError, match="abg"):
        rt.create_ray(torch.zeros(3), torch.zeros(2, 2))
    with pytest.raises(ValueError, match="xyz.*abg|abg.*xyz"):
        rt.create_ray(torch.zeros(3, 3), torch.zeros(2, 3))
    with pytest.raises(TypeError, match="xyz"):
        rt.create_ray("origin", torch.zeros(3))
    with pytest.raises(ValueError, match="x1y1z1"):
        rt.create_ray_from_two_points(torch.zeros(3), torch.zeros(4, 2))
    with pytest.raises(ValueError, match="distance"):
        rt.propagate_ray(torch.zeros(4, 2, 3), torch.ones(3))
    with pytest.raises(ValueError, match="ray"):
        rt.propagate_ray(torch.zeros(4, 3), 1.0)


def test_create_ray_from_coincident_points_is_nan():
    rays = rt.create_ray_from_two_points(torch.tensor([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]]), torch.tensor([1.0, 2.0, 3.0]))
    assert bool(torch.isnan(rays[0, 1]).all())
    np.testing.assert_allclose(rays[1, 1].numpy(), np.array([1.0, 2.0, 3.0]) / np.sqrt(14), atol=1e-7)


def test_outputs_keep_the_callers_dtype_and_device(dtype, device):
    """Every float output of the Odak functions is in the dtype and on the device of the inputs."""
    kw = dict(dtype=dtype, device=device)
    starts, _, _, _ = tools.grid_sample(no=[3, 3], size=[1.0, 1.0], center=torch.zeros(3, **kw))
    ends, _, _, _ = tools.grid_sample(no=[3, 3], size=[0.5, 0.5], center=torch.tensor([0.0, 0.0, 10.0], **kw))
    rays = rt.create_ray_from_two_points(starts, ends)
    triangle = torch.tensor([[-5.0, -5.0, 10.0], [5.0, -5.0, 10.0], [0.0, 5.0, 10.0]], **kw)
    sphere = rt.define_sphere(torch.tensor([0.0, 0.0, 5.0], **kw), torch.tensor([2.0], **kw))
    normal, distance, intersecting_ray, intersecting_normal, check = rt.intersect_w_triangle(rays, triangle)
    assert bool(check.all())
    outputs = [
        starts, rays, rt.create_ray(starts, torch.tensor([[90.0, 90.0, 0.0]], **kw)), rt.propagate_ray(rays, 2.0),
        sphere, *rt.intersect_w_sphere(rays, sphere)[:3], rt.define_plane(torch.zeros(3, **kw)),
        *rt.intersect_w_surface(rays, triangle), normal, distance, intersecting_ray, intersecting_normal,
        rt.refract(intersecting_ray, intersecting_normal, 1.0, 1.5), rt.reflect(intersecting_ray, intersecting_normal),
        rt.get_triangle_normal(triangle), rt.center_of_triangle(triangle),
        *tools.rotate_points(starts, angles=torch.tensor([[10.0, 20.0, 30.0]], **kw)),
    ]
    for value in outputs:
        assert value.dtype == dtype and value.device.type == device.type
    # And the numbers are right in either: every ray reaches the triangle's plane at its end point.
    assert float((normal[:, 0] - ends).abs().max()) <= 64 * EPS[dtype] * 10
