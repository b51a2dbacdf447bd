"""The core's pinhole camera as a Blender camera showing the very same rays.

`core.camera.PinholeCamera` uses Blender's conventions (local -Z forward, +Y up,
`camera_to_world` as `matrix_world`, the field of view across the sensor-fit axis, pixel
(i, j) covering [j, j+1) x [i, i+1) with row 0 at the top), so its pose and focal length
go over as they are. Any other camera object with a resolution and `rays()` (one
unit ray per pixel centre, row-major, row 0 at the top) is copied from its rays: the
rays through the four corner pixels give the pinhole (their common origin), the frame
(right, up, forward) and the pixel pitch, and the Blender frame's edges are put half a
pixel beyond the outer pixel centres, as Cycles samples pixel (i, j) around its centre.
Either way the ray of pixel (i, j) is the same in the core and in Blender.
"""
import bpy
import mathutils
import numpy as np
import torch

from ._common import new_object, scene_of

SENSOR_MM = 36.0
FRAME_TOLERANCE = 1e-5


def resolution_of(camera):
    """(W, H) of a core camera (`resolution`, or `width` and `height`)."""
    if hasattr(camera, "resolution"):
        return tuple(int(v) for v in camera.resolution)
    return int(camera.width), int(camera.height)


def _corner_rays(camera):
    width, height = resolution_of(camera)
    with torch.no_grad():
        rays = camera.rays()
    origin = rays.origin.detach().double().cpu().reshape(height, width, 3).numpy()
    direction = rays.direction.detach().double().cpu().reshape(height, width, 3).numpy()
    corners = [(0, 0), (0, width - 1), (height - 1, 0), (height - 1, width - 1)]
    return width, height, origin, np.stack([direction[r, c] for r, c in corners])


def camera_frame(camera, from_rays=None):
    """The camera's frame: `(matrix_world [4, 4], half_width, half_height)` (float64 NumPy).

    matrix_world: columns right, up, back (= -forward) and the pinhole; half_width,
    half_height: the half extents of the image (to the outer pixel edges) at unit
    distance in front of the pinhole. from_rays: derive it from the corner pixel rays
    (default: only for a camera without `camera_to_world` and `focal_length`). Raises
    ValueError for a camera Blender cannot copy (rays from several points, a tilted or
    shifted image plane, non-square pixels, a mirrored image, under 2 pixels a side).
    """
    if from_rays is None:
        from_rays = not (hasattr(camera, "camera_to_world") and hasattr(camera, "focal_length"))
    if not from_rays:
        width, height = resolution_of(camera)
        matrix = camera.camera_to_world.detach().to("cpu", torch.float64).numpy()
        focal = float(camera.focal_length)  # pixels
        return matrix, width / (2 * focal), height / (2 * focal)
    width, height, origin, (tl, tr, bl, br) = _corner_rays(camera)
    if width < 2 or height < 2:
        raise ValueError(f"camera: expected at least 2 x 2 pixels to derive the frame, got {width} x {height}")
    pinhole = origin[0, 0]
    spread = np.abs(origin - pinhole).max()
    if spread > FRAME_TOLERANCE * max(1.0, np.abs(pinhole).max()):
        raise ValueError(f"camera: expected one pinhole, got ray origins {spread:.3g} apart")
    unit = lambda v: v / np.linalg.norm(v)
    forward = unit(tl + tr + bl + br)
    right = unit((tr - tl) + (br - bl))
    up = unit((tl - bl) + (tr - br))
    skew = max(abs(right @ forward), abs(up @ forward), abs(right @ up))
    if skew > FRAME_TOLERANCE:
        raise ValueError(f"camera: expected a centred image plane square to the view direction (skew {skew:.2e})")
    if np.cross(right, forward) @ up < 0:
        raise ValueError("camera: its image is mirrored (right x forward points down); Blender cannot show that")
    plane = lambda d, axis: (d @ axis) / (d @ forward)  # coordinate on the image plane at unit distance
    pitch_x = (plane(tr, right) - plane(tl, right)) / (width - 1)
    pitch_y = (plane(tl, up) - plane(bl, up)) / (height - 1)
    if abs(pitch_x - pitch_y) > FRAME_TOLERANCE * pitch_x:
        raise ValueError(f"camera: expected square pixels, got pitches {pitch_x:.6g} x {pitch_y:.6g}")
    matrix = np.eye(4)
    matrix[:3, 0], matrix[:3, 1], matrix[:3, 2], matrix[:3, 3] = right, up, -forward, pinhole
    return matrix, pitch_x * width / 2, pitch_y * height / 2


def add_camera(camera, name="camera", clip=(0.01, 1000.0), scene=None, collection=None):
    """A Blender camera with the core camera's intrinsics and pose, made the scene's camera.

    camera: a core `PinholeCamera` (or any camera with a resolution and `rays()` giving
    row-major pixel-centre rays, see the module notes). Sets the scene's resolution
    (W x H at 100 %, pixel aspect 1) so that Blender's pixel (i, j) (row i from the top)
    renders the core's ray of pixel (i, j); the sensor fit is the camera's `fov_axis`
    (else the longer side). clip: the near and far clipping distances.
    Returns the object (type 'CAMERA').
    """
    scene = scene_of(scene)
    width, height = resolution_of(camera)
    matrix, half_width, half_height = camera_frame(camera)
    data = bpy.data.cameras.new(name)
    data.type = "PERSP"
    data.sensor_width = data.sensor_height = SENSOR_MM
    data.shift_x = data.shift_y = 0.0
    fit = str(getattr(camera, "fov_axis", "horizontal" if width >= height else "vertical")).upper()
    if fit == "HORIZONTAL":
        data.sensor_fit = "HORIZONTAL"
        data.lens = SENSOR_MM / (2 * half_width)
    else:
        data.sensor_fit = "VERTICAL"
        data.lens = SENSOR_MM / (2 * half_height)
    data.clip_start, data.clip_end = (float(v) for v in clip)
    obj = new_object(name, data, collection, scene, kind="camera")
    obj.matrix_world = mathutils.Matrix(matrix.tolist())
    render = scene.render
    render.resolution_x, render.resolution_y = width, height
    render.resolution_percentage = 100
    render.pixel_aspect_x = render.pixel_aspect_y = 1.0
    scene.camera = obj
    return obj


def camera_matrix_world(camera):
    """The 4x4 camera-to-world matrix (float64 NumPy) that `add_camera` gives the core camera."""
    return camera_frame(camera)[0]
