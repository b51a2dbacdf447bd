"""A pinhole camera that gives primary rays and projects points, in Blender's conventions.

Conventions (the same as a Blender camera object, so that a bridge can build one with
the same intrinsics and pose):

- Camera space: the camera looks along its local -Z axis, +Y is up in the image and
  +X to the right. `camera_to_world` is the 4x4 matrix that takes camera-space points
  to world space (Blender's `Object.matrix_world` of a camera without scale).
- Pixels: `resolution = (W, H)`; row 0 is the top of the image, column 0 its left.
  Pixel coordinates are continuous: `(x, y)` = (column, row) with pixel `(i, j)`
  (row i, column j) covering `[j, j+1) x [i, i+1)`, its centre at `(j + 0.5, i + 0.5)`.
  This is Blender's render: normalized view coordinates `(u, v)` of
  `bpy_extras.object_utils.world_to_camera_view` (origin bottom left) are
  `(x / W, 1 - y / H)`.
- Field of view: `fov` in degrees across the `fov_axis` ('horizontal': the image
  width, Blender's sensor fit HORIZONTAL and `angle_x`; 'vertical': the height,
  sensor fit VERTICAL and `angle_y`). Pixels are square; no lens shift.
- Primary rays (`rays()`) start at the camera's position and pass through the pixel
  centres, in row-major pixel order (index `i * W + j`), with unit directions.
"""
import math

import torch

from . import _checks, kernels
from .ray import Rays

BLENDER_DEFAULT_FOV = 2.0 * math.degrees(math.atan(18.0 / 50.0))  # a 50 mm lens on a 36 mm sensor


def look_at_matrix(position, look_at, up=(0.0, 0.0, 1.0)):
    """Camera-to-world 4x4 matrix of a camera at `position` looking at `look_at` with
    `up` as the image's up direction (projected; Blender's world up is +Z by default).
    Differentiable with respect to the three points."""
    position = _checks.points(position, "position")[0]
    target = _checks.points(look_at, "look_at", like=position)[0]
    up = _checks.points(up, "up", like=position)[0]
    forward = kernels.normalize(target - position)
    if not bool(forward.abs().max() > 0):
        raise ValueError("look_at: expected a point other than the position, got the same point")
    right = torch.linalg.cross(forward, up)
    if not bool(kernels.safe_norm(right) > 1e3 * torch.finfo(position.dtype).eps):
        raise ValueError(f"up: expected a direction not parallel to the view direction {forward.tolist()}, got {up.tolist()}")
    right = kernels.normalize(right)
    true_up = torch.linalg.cross(right, forward)
    matrix = torch.eye(4, dtype=position.dtype, device=position.device)
    rotation = torch.stack((right, true_up, -forward), dim=1)  # columns: camera X, Y, Z in world space
    return torch.cat((torch.cat((rotation, position[:, None]), 1), matrix[3:]), 0)


class PinholeCamera:
    """A pinhole camera (see the module notes for every convention).

    resolution `(W, H)` pixels; `fov` degrees across `fov_axis` ('horizontal' or
    'vertical'); the pose either as `position` + `look_at` + `up`, or as a 4x4
    `camera_to_world` matrix (rotation and translation; no scale), or, with neither
    `look_at` nor a matrix, the camera at `position` looking down world -Z with +Y up.
    Tensors keep their dtype and device (lists take `dtype`/`device`, default the torch
    defaults); rays and projections are differentiable with respect to the pose.
    """

    def __init__(self, resolution=(640, 480), fov=BLENDER_DEFAULT_FOV, fov_axis="horizontal", position=(0.0, 0.0, 0.0),
                 look_at=None, up=(0.0, 0.0, 1.0), camera_to_world=None, dtype=None, device=None):
        try:
            width, height = (int(v) for v in resolution)
            ok = width >= 1 and height >= 1 and all(float(v) == int(v) for v in resolution)
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise ValueError(f"resolution: expected two positive integers (W, H), got {resolution!r}")
        self.width, self.height = width, height
        if fov_axis not in ("horizontal", "vertical"):
            raise ValueError(f"fov_axis: expected 'horizontal' or 'vertical', got {fov_axis!r}")
        self.fov_axis = fov_axis
        fov = float(fov)
        if not 0.0 < fov < 180.0:
            raise ValueError(f"fov: expected degrees strictly between 0 and 180, got {fov}")
        self.fov = fov
        like = torch.empty(0, dtype=dtype or torch.get_default_dtype(), device=device)
        if isinstance(camera_to_world, torch.Tensor):
            like = camera_to_world if camera_to_world.is_floating_point() else like
        elif isinstance(position, torch.Tensor) and position.is_floating_point():
            like = position
        if camera_to_world is not None:
            if look_at is not None:
                raise ValueError("camera_to_world and look_at: give one of them, not both")
            matrix = _checks.as_tensor(camera_to_world, "camera_to_world", like=like)
            if tuple(matrix.shape) != (4, 4):
                raise _checks.shape_error("camera_to_world", "[4, 4]", matrix)
            rotation = matrix[:3, :3]
            gram = rotation.T @ rotation
            if not torch.allclose(gram.detach(), torch.eye(3, dtype=gram.dtype, device=gram.device), atol=1e-4):
                raise ValueError("camera_to_world: expected a rotation and a translation (orthonormal 3x3 block, no scale)")
            self.camera_to_world = matrix
        elif look_at is not None:
            self.camera_to_world = look_at_matrix(_checks.as_tensor(position, "position", like=like), look_at, up)
        else:
            position = _checks.points(_checks.as_tensor(position, "position", like=like), "position")[0]
            eye = torch.eye(4, dtype=position.dtype, device=position.device)
            self.camera_to_world = torch.cat((torch.cat((eye[:3, :3], position[:, None]), 1), eye[3:]), 0)

    # ------------------------------------------------------------------ intrinsics
    @property
    def dtype(self):
        return self.camera_to_world.dtype

    @property
    def device(self):
        return self.camera_to_world.device

    @property
    def focal_length(self):
        """Focal length in pixels (square pixels)."""
        across = self.width if self.fov_axis == "horizontal" else self.height
        return 0.5 * across / math.tan(math.radians(self.fov) / 2.0)

    @property
    def fov_x(self):
        """Horizontal field of view in degrees."""
        return math.degrees(2.0 * math.atan(0.5 * self.width / self.focal_length))

    @property
    def fov_y(self):
        """Vertical field of view in degrees."""
        return math.degrees(2.0 * math.atan(0.5 * self.height / self.focal_length))

    @property
    def intrinsics(self):
        """3x3 matrix K taking camera-space `(x, y, -z)` (z < 0 in front) to homogeneous
        pixel coordinates with rows counted downward: `x_pix = f x / -z + W/2`,
        `y_pix = -f y / -z + H/2`."""
        f = self.focal_length
        return torch.tensor([[f, 0.0, self.width / 2.0], [0.0, -f, self.height / 2.0], [0.0, 0.0, 1.0]],
                            dtype=self.dtype, device=self.device)

    @property
    def position(self):
        return self.camera_to_world[:3, 3]

    @property
    def rotation(self):
        """Camera-to-world rotation `[3, 3]`: its columns are the camera's X, Y, Z axes."""
        return self.camera_to_world[:3, :3]

    @property
    def world_to_camera(self):
        r = self.rotation
        top = torch.cat((r.T, -(r.T @ self.position)[:, None]), 1)
        return torch.cat((top, self.camera_to_world[3:]), 0)

    # ------------------------------------------------------------------ rays
    def pixel_directions(self):
        """Camera-space unit directions `[H * W, 3]` through the pixel centres, row-major."""
        f = self.focal_length
        j = torch.arange(self.width, dtype=self.dtype, device=self.device) + 0.5
        i = torch.arange(self.height, dtype=self.dtype, device=self.device) + 0.5
        x = ((j - self.width / 2.0) / f)[None, :].expand(self.height, self.width)
        y = ((self.height / 2.0 - i) / f)[:, None].expand(self.height, self.width)
        d = torch.stack((x, y, -torch.ones_like(x)), -1).reshape(-1, 3)
        return kernels.normalize(d)

    def rays(self):
        """The `W * H` primary rays (`core.Rays`), row-major pixel order, pixel centres."""
        direction = self.pixel_directions() @ self.rotation.T
        origin = self.position.expand_as(direction)
        return Rays(origin, kernels.normalize(direction))

    # ------------------------------------------------------------------ projection
    def project(self, points, return_depth=False):
        """Pixel coordinates `[N, 2]` (column, row; continuous, see the module notes) of
        world points `[3]` or `[N, 3]`. Points not in front of the camera give NaN.
        With `return_depth`, also their depth `[N]` along the view axis (positive in
        front). Differentiable."""
        p = _checks.points(points, "points", like=self.camera_to_world)
        local = (p - self.position) @ self.rotation
        depth = -local[:, 2]
        front = depth > 0
        safe = torch.where(front, depth, torch.ones_like(depth))
        f = self.focal_length
        x = f * local[:, 0] / safe + self.width / 2.0
        y = self.height / 2.0 - f * local[:, 1] / safe
        pixels = torch.stack((x, y), -1)
        pixels = torch.where(front[:, None], pixels, torch.full_like(pixels, float("nan")))
        return (pixels, depth) if return_depth else pixels

    def pixel_index(self, points):
        """Row-major index `i * W + j` of the pixel each point projects into (-1 outside)."""
        pixels = self.project(points)
        j = torch.floor(pixels[:, 0])
        i = torch.floor(pixels[:, 1])
        inside = (j >= 0) & (j < self.width) & (i >= 0) & (i < self.height)
        index = torch.where(inside, i * self.width + j, torch.full_like(i, -1.0))
        return torch.nan_to_num(index, nan=-1.0).long()

    # ------------------------------------------------------------------ Blender
    def blender_settings(self):
        """What a Blender camera needs to match this one (plain Python values, no bpy):
        `resolution_x`, `resolution_y` (scene render, at 100 %), `sensor_fit`
        ('HORIZONTAL' or 'VERTICAL'), `angle` (radians: set the camera data's
        `sensor_fit` first, then its `angle`, which Blender applies across the fitted
        axis) and `matrix_world` (4x4 nested lists, camera to world, for the object)."""
        return {
            "resolution_x": self.width,
            "resolution_y": self.height,
            "sensor_fit": self.fov_axis.upper(),
            "angle": math.radians(self.fov),
            "matrix_world": self.camera_to_world.detach().to("cpu", torch.float64).tolist(),
        }

    def __repr__(self):
        return (f"PinholeCamera(resolution=({self.width}, {self.height}), fov={self.fov:.4g}, fov_axis={self.fov_axis!r}, "
                f"position={[round(v, 6) for v in self.position.detach().cpu().tolist()]})")
