"""The elements of coherent tracing: stops with several openings (and their drawing with
exact holes), the ideal thin lens (`IdealLens`, `core.interactions.Focus`) and the scene
file's keys for them (`coherent`, `phase`, `amplitude`, `field`, `huygens_distance`,
`openings`, `shape = "ideal_lens"`). Float64 throughout; references are written here."""
import math

import numpy as np
import pytest
import torch

from core.elements import Element, IdealLens, Stop
from core.interactions import Absorb, Focus, Interaction, ideal_lens_bend
from core.ray import Rays
from core.scene import Scene
from core.scene_file import SceneFileError, load_scene
from core.surfaces import Circular, Openings, Plane, Rectangular
from core.tracer import trace

F64 = torch.float64


# ------------------------------------------------------------------ stops with openings
def local_rays(xy, z0=-1.0):
    """Rays along +z through the points (x, y) of the plane z = 0."""
    xy = torch.as_tensor(xy, dtype=F64).reshape(-1, 2)
    origin = torch.cat((xy, torch.full((xy.shape[0], 1), z0, dtype=F64)), 1)
    return Rays(origin, torch.tensor([[0.0, 0.0, 1.0]], dtype=F64).expand_as(origin).contiguous())


def test_a_stop_passes_the_rays_inside_any_opening_and_absorbs_the_rest():
    stop = Stop("slits", [0.0, 0.0, 0.0], [0.0, 0.0, 1.0], openings=[
        {"center": [-0.25, 0.0], "size": [0.05, 1.5]}, {"center": [0.25, 0.0], "size": [0.05, 1.5]},
        {"center": [0.0, 2.0], "diameter": 0.5}])
    points = [[-0.25, 0.0], [0.25, 0.7], [-0.27, -0.74], [0.0, 2.24], [0.2, 2.0],  # inside
              [0.0, 0.0], [-0.25, 0.76], [0.28, 0.0], [0.0, 2.26], [0.18, 2.18], [5.0, 5.0]]  # outside
    hit = stop.intersect(local_rays(points))
    assert hit.mask.tolist() == [False] * 5 + [True] * 6  # the stop's plane is what is outside its openings
    assert stop.kind == "absorb" and isinstance(stop.opening, Openings) and stop.opening.outside
    assert stop.bounds()[0].isinf().all()  # an infinite plane, as every stop


def test_the_openings_follow_the_stop_frame_right_is_up_cross_normal():
    # normal +x, up +z: right = z x x = +y; an opening at local (1, 0) is at world y = 1
    stop = Stop("s", [0.0, 0.0, 0.0], [1.0, 0.0, 0.0], up=[0.0, 0.0, 1.0], openings=[{"center": [1.0, 0.0], "diameter": 0.2}])
    rays = Rays(torch.tensor([[-1.0, 1.0, 0.0], [-1.0, 0.0, 1.0]], dtype=F64), torch.tensor([[1.0, 0.0, 0.0]] * 2, dtype=F64))
    assert stop.intersect(rays).mask.tolist() == [False, True]


@pytest.mark.parametrize("kwargs, message", [
    (dict(diameter=1.0, openings=[{"center": [0, 0], "diameter": 0.1}]), "'diameter' and 'openings'"),
    (dict(), "not none"),
    (dict(openings=[]), "openings: expected a non-empty list"),
    (dict(openings=[{"center": [0, 0], "size": [0.1, 0.1]}, {"center": [0.05, 0], "size": [0.1, 0.1]}]),
     "openings[0] and openings[1] overlap"),
    (dict(openings=[{"center": [0, 0], "diameter": 1.0}, {"center": [0.9, 0.0], "diameter": 1.0}]),
     "openings[0] and openings[1] overlap"),
    (dict(openings=[{"center": [0, 0], "diameter": 1.0}, {"center": [0.0, 0.7], "size": [0.2, 0.5]}]),
     "openings[0] and openings[1] overlap"),
    (dict(openings=[{"center": [0, 0], "diameter": 1.0}, {"center": [1, 0], "size": [-0.1, 0.1]}]),
     "openings[1].size: expected two numbers > 0"),
    (dict(openings=[{"center": [0, 0], "diameter": -1.0}]), "openings[0].diameter: expected a number > 0"),
    (dict(openings=[{"center": [0, 0], "radius": 1.0}]), "openings[0].radius: unknown key"),
    (dict(openings=[{"center": [0, 0], "size": [1, 1], "diameter": 1.0}]), "openings[0]: give an opening either"),
    (dict(openings=[{"size": [1, 1]}]), "openings[0].center: missing"),
    (dict(openings=[{"center": [0], "size": [1, 1]}]), "openings[0].center: expected two finite numbers"),
    (dict(openings=["a hexagon"]), "openings[0]: expected a dict"),
])
def test_wrong_openings_are_value_errors_naming_the_argument(kwargs, message):
    with pytest.raises(ValueError) as error:
        Stop("stop", [0.0, 0.0, 0.0], [0.0, 0.0, 1.0], **kwargs)
    assert str(error.value).startswith("stop: ") and message in str(error.value), str(error.value)


def test_openings_touching_are_not_overlapping_and_only_circles_and_rectangles_are_openings():
    Openings([(Rectangular(1.0, 1.0), (0.0, 0.0)), (Rectangular(1.0, 1.0), (1.0, 0.0)), (Circular(0.5), (0.0, 1.0))])
    with pytest.raises(ValueError, match=r"openings\[0\]: expected a Circular \(no inner radius\)"):
        Openings([(Circular(1.0, inner=0.5), (0.0, 0.0))])
    with pytest.raises(ValueError, match=r"openings\[1\]: expected a Circular"):
        Openings([(Circular(1.0), (0.0, 0.0)), (Rectangular(1.0, 1.0, outside=True), (5.0, 0.0))])


def polygon_area(points):
    x, y = np.asarray(points)[:, 0], np.asarray(points)[:, 1]
    return 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def check_plate(tessellation, point, right, up, normal, plate, rectangles, circles):
    """The drawn plate in the stop's (x, y): every triangle facing `normal`, the area that of
    the plate less the holes, no centroid inside a hole, every edge shared by two triangles
    (in opposite directions) except the plate's rim and the holes' rims."""
    v = tessellation.vertices.numpy() - np.asarray(point, dtype=float)
    xy = np.stack((v @ np.asarray(right, float), v @ np.asarray(up, float)), 1)
    assert np.abs(v @ np.asarray(normal, float)).max() < 1e-12
    f = tessellation.faces.numpy()
    a, b, c = xy[f[:, 0]], xy[f[:, 1]], xy[f[:, 2]]
    signed = 0.5 * ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))
    assert signed.min() > 0  # counter-clockwise in (right, up): the faces' normal is the stop's
    n3 = np.cross(tessellation.vertices.numpy()[f[:, 1]] - tessellation.vertices.numpy()[f[:, 0]],
                  tessellation.vertices.numpy()[f[:, 2]] - tessellation.vertices.numpy()[f[:, 0]])
    assert (n3 @ np.asarray(normal, float) > 0).all()
    # the circles' drawn polygons: the vertices on each circle, by angle
    polygons = []
    for cx, cy, r in circles:
        on = np.abs(np.hypot(xy[:, 0] - cx, xy[:, 1] - cy) - r) < 1e-12
        ring = xy[on]
        ring = ring[np.argsort(np.arctan2(ring[:, 1] - cy, ring[:, 0] - cx))]
        assert 64 <= len(ring) <= 128
        polygons.append(ring)
    W, H = plate
    exact = W * H - sum((x1 - x0) * (y1 - y0) for x0, x1, y0, y1 in rectangles) - sum(math.pi * r * r for _, _, r in circles)
    drawn = W * H - sum((x1 - x0) * (y1 - y0) for x0, x1, y0, y1 in rectangles) - sum(polygon_area(p) for p in polygons)
    assert abs(signed.sum() - drawn) < 1e-9 * W * H
    assert abs(signed.sum() - exact) < 1e-3 * exact
    centroid = (a + b + c) / 3
    for x0, x1, y0, y1 in rectangles:
        assert not ((centroid[:, 0] > x0) & (centroid[:, 0] < x1) & (centroid[:, 1] > y0) & (centroid[:, 1] < y1)).any()
    for cx, cy, r in circles:
        assert (np.hypot(centroid[:, 0] - cx, centroid[:, 1] - cy) > r * math.cos(math.pi / 64) - 1e-12).all()
    # watertight: inner edges twice in opposite directions; edges once only on a rim
    edges = {}
    for tri in f:
        for i in range(3):
            edges.setdefault((tri[i], tri[(i + 1) % 3]), 0)
            edges[(tri[i], tri[(i + 1) % 3])] += 1
    assert max(edges.values()) == 1  # no edge twice in one direction: no two triangles overlap along it
    for (i, j) in edges:
        if (j, i) in edges:
            continue
        p, q = xy[i], xy[j]
        m = 0.5 * (p + q)
        rim = abs(abs(m[0]) - W / 2) < 1e-12 or abs(abs(m[1]) - H / 2) < 1e-12
        rim = rim or any((abs(m[0] - x0) < 1e-12 or abs(m[0] - x1) < 1e-12 or abs(m[1] - y0) < 1e-12 or abs(m[1] - y1) < 1e-12)
                         and x0 - 1e-12 <= m[0] <= x1 + 1e-12 and y0 - 1e-12 <= m[1] <= y1 + 1e-12
                         for x0, x1, y0, y1 in rectangles)
        rim = rim or any(abs(math.hypot(p[0] - cx, p[1] - cy) - r) < 1e-12 and abs(math.hypot(q[0] - cx, q[1] - cy) - r) < 1e-12
                         for cx, cy, r in circles)
        assert rim, (p, q)


def test_the_plate_of_two_slits_has_exact_holes():
    stop = Stop("slits", [1.0, 2.0, 3.0], [0.0, 0.0, 1.0], openings=[
        {"center": [-0.25, 0.0], "size": [0.05, 1.5]}, {"center": [0.25, 0.0], "size": [0.05, 1.5]}])
    (name, material, t), = stop.drawables()
    assert name == "slits" and material is None
    s = stop.surface
    # by default a square twice the openings' largest extent (0.75) on either side: 3 x 3
    check_plate(t, [1.0, 2.0, 3.0], s.right.tolist(), s.up.tolist(), s.normal.tolist(), (3.0, 3.0),
                [(-0.275, -0.225, -0.75, 0.75), (0.225, 0.275, -0.75, 0.75)], [])


def test_the_plate_of_circles_and_rectangles_has_exact_holes_and_no_t_junctions():
    openings = [{"center": [0.0, 0.0], "diameter": 1.0}, {"center": [1.5, 0.3], "size": [0.6, 2.0]},
                {"center": [-1.6, -0.8], "diameter": 0.4}, {"center": [-0.3, 1.4], "size": [2.0, 0.2]}]
    normal = [0.3, -0.5, 0.8]
    stop = Stop("mixed", [0.5, -1.0, 2.0], normal, openings=openings, up=[0.0, 0.0, 1.0])
    s = stop.surface
    rectangles = [(1.2, 1.8, -0.7, 1.3), (-1.3, 0.7, 1.3, 1.5)]
    circles = [(0.0, 0.0, 0.5), (-1.6, -0.8, 0.2)]
    for detail, plate in ((None, 7.2), (10.0, 10.0)):
        t = stop.surface.tessellate(detail)
        check_plate(t, [0.5, -1.0, 2.0], s.right.tolist(), s.up.tolist(), s.normal.tolist(), (plate, plate), rectangles, circles)


@pytest.mark.parametrize("openings, rectangles, circles", [
    # circles of different radii whose squares share a side: one ring's points are on the other's too
    ([{"center": [0.0, 0.0], "diameter": 1.0}, {"center": [0.8, 0.1], "diameter": 0.6}], [], [(0.0, 0.0, 0.5), (0.8, 0.1, 0.3)]),
    # a slit touching a circle's square, and a pinhole array off the grid of the others
    ([{"center": [0.0, 0.0], "diameter": 1.0}, {"center": [0.6, 0.0], "size": [0.2, 2.0]}]
     + [{"center": [-2.0 + 0.7 * i, 1.5 + 0.13 * i], "diameter": 0.25} for i in range(4)],
     [(0.5, 0.7, -1.0, 1.0)], [(0.0, 0.0, 0.5)] + [(-2.0 + 0.7 * i, 1.5 + 0.13 * i, 0.125) for i in range(4)]),
], ids=["touching squares", "slit and array"])
def test_plates_of_touching_and_scattered_openings_are_watertight(openings, rectangles, circles):
    stop = Stop("plate", [0.0, 0.0, 0.0], [0.0, 0.0, 1.0], openings=openings)
    boxes = rectangles + [(cx - r, cx + r, cy - r, cy + r) for cx, cy, r in circles]
    plate = 4 * max(abs(v) for b in boxes for v in b)
    check_plate(stop.drawables()[0][2], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], (plate, plate),
                rectangles, circles)


def test_a_drawing_whose_circle_squares_overlap_another_hole_names_them():
    stop = Stop("grid", [0.0, 0.0, 0.0], [0.0, 0.0, 1.0], openings=[{"center": [0.0, 0.0], "diameter": 2.0},
                                                                     {"center": [1.5, 1.5], "diameter": 2.0}])
    with pytest.raises(ValueError, match=r"openings\[0\] and openings\[1\]: cannot be drawn"):
        stop.drawables()


# ------------------------------------------------------------------ the ideal lens
class Recorder(Interaction):
    """A test interaction: keeps the points (and optical paths, where tracked) where rays
    meet its surface, then absorbs them."""

    kind = "absorb"

    def __init__(self):
        self.points, self.opl = [], []

    def apply(self, bounce, rows, hit):
        self.points.append(hit.point)
        if bounce.tracer.opl is not None:
            self.opl.append(bounce.tracer.opl.index_select(0, rows))
        bounce.stop(rows, "absorbed")


def plane_wave(theta_deg, z0, n=11, half=5.0, backwards=False):
    """Rays of a plane wave tilted by theta in the x-z plane, starting on a plane
    perpendicular to their direction (one wavefront) that passes through (0, 0, z0)."""
    t = math.radians(theta_deg)
    d = torch.tensor([math.sin(t), 0.0, -math.cos(t) if backwards else math.cos(t)], dtype=F64)
    e1 = torch.tensor([math.cos(t), 0.0, math.sin(t) if backwards else -math.sin(t)], dtype=F64)
    e2 = torch.tensor([0.0, 1.0, 0.0], dtype=F64)
    u = torch.linspace(-half, half, n, dtype=F64)
    uu, vv = torch.meshgrid(u, u, indexing="ij")
    origin = torch.tensor([0.0, 0.0, z0], dtype=F64) + uu.reshape(-1, 1) * e1 + vv.reshape(-1, 1) * e2
    return origin, d.expand_as(origin).contiguous()


def traced(lens, screen_z, origin, direction, opl=True):
    recorder = Recorder()
    screen = Element("screen", Plane([0.0, 0.0, screen_z], [0.0, 0.0, 1.0]), recorder)
    rays = Rays(origin, direction, opl=torch.zeros(origin.shape[0], dtype=F64) if opl else None)
    result = trace(Scene([], [lens, screen]), rays=rays, dtype=F64)
    assert result.stats["absorbed_rays"] == origin.shape[0]
    return torch.cat(recorder.points), (torch.cat(recorder.opl) if recorder.opl else None)


@pytest.mark.parametrize("theta", [0.0, 2.0, 5.0])
def test_a_collimated_bundle_meets_on_the_back_focal_plane_at_f_tan_theta(theta):
    f = 50.0
    lens = IdealLens("ideal", [0.0, 0.0, 0.0], [0.0, 0.0, 1.0], f)
    origin, direction = plane_wave(theta, -10.0)
    points, opl = traced(lens, f, origin, direction)
    expected = np.array([f * math.tan(math.radians(theta)), 0.0, f])
    assert np.abs(points.numpy() - expected).max() < 1e-9
    if opl is None:
        pytest.skip("the trace does not carry optical paths to the screen")
    assert float(opl.max() - opl.min()) < 1e-9  # every ray arrives in phase: perfect imaging


@pytest.mark.parametrize("theta", [0.0, 5.0])
def test_rays_from_the_other_side_focus_on_the_other_side(theta):
    f = 50.0
    lens = IdealLens("ideal", [0.0, 0.0, 0.0], [0.0, 0.0, 1.0], f)  # the normal faces the rays' source side away
    origin, direction = plane_wave(theta, 10.0, backwards=True)
    points, opl = traced(lens, -f, origin, direction)
    expected = np.array([f * math.tan(math.radians(theta)), 0.0, -f])
    assert np.abs(points.numpy() - expected).max() < 1e-9
    if opl is not None:
        assert float(opl.max() - opl.min()) < 1e-9


def test_the_optical_paths_of_a_tilted_plane_wave_to_its_focus_are_equal():
    center = torch.tensor([1.0, -2.0, 3.0], dtype=F64)
    normal = torch.tensor([0.0, 0.6, 0.8], dtype=F64)
    f = 50.0
    for theta in (0.0, 2.0, 5.0):
        t = math.radians(theta)
        d = torch.tensor([math.sin(t), 0.6 * math.cos(t), 0.8 * math.cos(t)], dtype=F64)
        # points of the lens plane around the centre
        e1 = torch.tensor([1.0, 0.0, 0.0], dtype=F64)
        e2 = torch.tensor([0.0, 0.8, -0.6], dtype=F64)
        g = torch.linspace(-6.0, 6.0, 9, dtype=F64)
        a, b = torch.meshgrid(g, g, indexing="ij")
        P = center + a.reshape(-1, 1) * e1 + b.reshape(-1, 1) * e2
        D = d.expand_as(P)
        out, delta = ideal_lens_bend(P, D, center, normal, f)
        cos = float(d @ normal)
        F = center.numpy() + f * d.numpy() / cos  # the chief ray's crossing of the back focal plane
        to_focus = F - P.numpy()
        distance = np.linalg.norm(to_focus, axis=1)
        assert np.abs(out.numpy() - to_focus / distance[:, None]).max() < 1e-12
        total = (P.numpy() - center.numpy()) @ d.numpy() + delta.numpy() + distance  # from the wavefront through C
        assert total.max() - total.min() < 1e-9
        assert abs(total[40] - np.linalg.norm(F - center.numpy())) < 1e-9


def test_a_diverging_lens_sends_rays_from_its_virtual_focus_with_spherical_wavefronts():
    f = -40.0
    center = torch.zeros(3, dtype=F64)
    normal = torch.tensor([0.0, 0.0, 1.0], dtype=F64)
    for theta in (0.0, 2.0, 5.0):
        t = math.radians(theta)
        d = torch.tensor([math.sin(t), 0.0, math.cos(t)], dtype=F64)
        g = torch.linspace(-8.0, 8.0, 9, dtype=F64)
        a, b = torch.meshgrid(g, g, indexing="ij")
        P = torch.stack((a.reshape(-1), b.reshape(-1), torch.zeros(81, dtype=F64)), 1)
        out, delta = ideal_lens_bend(P, d.expand_as(P), center, normal, f)
        F = np.array([f * math.tan(t), 0.0, f])  # virtual: in front of the lens
        from_focus = P.numpy() - F
        distance = np.linalg.norm(from_focus, axis=1)
        # the rays extended backwards meet at F: each outgoing ray is along P - F
        assert np.abs(out.numpy() - from_focus / distance[:, None]).max() < 1e-12
        # the optical path is constant on a sphere of radius R about F
        R = 200.0
        path = P.numpy() @ d.numpy() + delta.numpy() + (R - distance)
        assert path.max() - path.min() < 1e-9


def test_the_focus_interaction_sets_directions_and_adds_the_path_through_the_bounce():
    class FakeBounce:
        def __init__(self, direction, n):
            self.direction, self.n, self.paths, self.sets = direction, n, [], []

        def index(self, rows):
            return torch.full((rows.numel(),), self.n, dtype=F64)

        def set(self, rows, **values):
            self.sets.append((rows, values))

        def add_path(self, rows, delta):
            self.paths.append((rows, delta))

    class FakeHit:
        def __init__(self, point):
            self.point, self.index = point, torch.zeros(point.shape[0], dtype=torch.long)

    lens = IdealLens("ideal", [0.0, 0.0, 0.0], [0.0, 0.0, -1.0], 50.0)  # either orientation of the normal
    origin, direction = plane_wave(2.0, -10.0, n=5)
    P = origin - (origin[:, 2:] / direction[:, 2:]) * direction  # on z = 0
    bounce = FakeBounce(direction, 1.33)
    rows = torch.arange(P.shape[0])
    lens.interact(bounce, rows, FakeHit(P))
    (_, values), = bounce.sets
    (_, delta), = bounce.paths
    assert set(values) == {"direction", "leaving"}  # no medium change
    F = np.array([50.0 * math.tan(math.radians(2.0)), 0.0, 50.0])
    to_focus = F - P.numpy()
    distance = np.linalg.norm(to_focus, axis=1)
    assert np.abs(values["direction"].numpy() - to_focus / distance[:, None]).max() < 1e-12
    total = 1.33 * ((P.numpy() @ direction[0].numpy()) + distance) + delta.numpy()
    assert total.max() - total.min() < 1e-9  # the path is scaled by the index around the lens


def test_the_focal_point_is_differentiable_in_the_focal_length():
    theta = math.radians(5.0)
    d = torch.tensor([math.sin(theta), 0.0, math.cos(theta)], dtype=F64)
    P = torch.tensor([[-3.0, 1.0, 0.0], [2.0, -4.0, 0.0]], dtype=F64)
    center, normal = torch.zeros(3, dtype=F64), torch.tensor([0.0, 0.0, 1.0], dtype=F64)

    def focal_point(f):
        out, _ = ideal_lens_bend(P, d.expand_as(P), center, normal, f)
        # the point nearest both bent rays (they meet there)
        w = P[0] - P[1]
        a, b, c = out[0] @ out[0], out[0] @ out[1], out[1] @ out[1]
        dd, e = out[0] @ w, out[1] @ w
        s = (b * e - c * dd) / (a * c - b * b)
        return P[0] + s * out[0]

    f = torch.tensor(50.0, dtype=F64, requires_grad=True)
    point = focal_point(f)
    assert np.abs(point.detach().numpy() - [50.0 * math.tan(theta), 0.0, 50.0]).max() < 1e-9
    grads = torch.stack([torch.autograd.grad(point[i], f, retain_graph=True)[0] for i in range(3)])
    h = 1e-5
    fd = (focal_point(torch.tensor(50.0 + h, dtype=F64)) - focal_point(torch.tensor(50.0 - h, dtype=F64))) / (2 * h)
    assert torch.allclose(grads, fd, atol=1e-7)
    assert np.abs(grads.numpy() - [math.tan(theta), 0.0, 1.0]).max() < 1e-7


def test_the_trace_is_differentiable_in_the_focal_length():
    origin, direction = plane_wave(2.0, -10.0, n=3, half=4.0)

    def landing(f):
        lens = IdealLens("ideal", [0.0, 0.0, 0.0], [0.0, 0.0, 1.0], f, diameter=20.0)
        points, _ = traced(lens, 60.0, origin, direction, opl=False)
        return points[:, 0].mean()

    f = torch.tensor(50.0, dtype=F64, requires_grad=True)
    value = landing(f)
    grad, = torch.autograd.grad(value, f)
    h = 1e-5
    fd = (landing(torch.tensor(50.0 + h, dtype=F64)) - landing(torch.tensor(50.0 - h, dtype=F64))) / (2 * h)
    assert abs(float(grad) - float(fd)) < 1e-7 * max(1.0, abs(float(fd)))
    assert abs(float(grad)) > 1e-3


def test_an_ideal_lens_is_a_plane_element_that_draws_as_clear_glass():
    lens = IdealLens("ideal", [0.0, 0.0, 5.0], [0.0, 0.0, 1.0], -25.0, diameter=10.0)
    assert lens.kind == "focus" and lens.materials() == [] and lens.focal_length == -25.0
    (name, material, t), = lens.drawables()
    assert name == "ideal" and material.index() == 1.0 and lens.color is not None
    r = np.linalg.norm(t.vertices.numpy() - [0.0, 0.0, 5.0], axis=1)
    assert abs(r.max() - 5.0) < 1e-12  # a disc of the diameter
    infinite = IdealLens("wide", [0.0, 0.0, 0.0], [0.0, 0.0, 1.0], 10.0)
    assert np.abs(infinite.drawables(detail=8.0)[0][2].vertices.numpy()).max() == 4.0  # a square of `detail`
    rays = local_rays([[0.0, 4.9], [0.0, 5.1]], z0=0.0)
    assert lens.intersect(rays).mask.tolist() == [True, False]
    for bad, message in ((0.0, "focal_length: expected a finite non-zero number"), ("50", "focal_length: expected a non-zero number"),
                         (math.inf, "focal_length")):
        with pytest.raises(ValueError, match=message):
            IdealLens("bad", [0.0, 0.0, 0.0], [0.0, 0.0, 1.0], bad)
    with pytest.raises(ValueError, match="bad: diameter: expected a number > 0"):
        IdealLens("bad", [0.0, 0.0, 0.0], [0.0, 0.0, 1.0], 5.0, diameter=-1.0)
    assert isinstance(Focus(5.0).on(lens.surface), Focus) and not isinstance(lens.interaction, Absorb)


# ------------------------------------------------------------------ the scene file's keys
SLITS = """\
[scene]
coherent = true
[[source]]
type = "collimated"
center = [0, 0, -10]
direction = [0, 0, 1]
size = [2.0, 2.0]
wavelength = 632.8
rays = 200000
[[element]]
name = "slits"
shape = "stop"
center = [0, 0, 0]
normal = [0, 0, 1]
openings = [ { center = [-0.25, 0.0], size = [0.05, 1.5] }, { center = [0.25, 0.0], size = [0.05, 1.5] } ]
[detector]
center = [0, 0, 1000]
normal = [0, 0, -1]
size = [20.0, 2.0]
resolution = [1024, 16]
# field = "huygens"
"""

LENS = """\
[[source]]
type = "point"
position = [0, 0, -100]
phase = 0.5
amplitude = 2.0
[[element]]
shape = "ideal_lens"
center = [0, 0, 0]
normal = [0, 0, 1]
focal_length = 50.0
diameter = 25.0
[detector]
center = [0, 0, 100]
normal = [0, 0, -1]
size = [2.0, 2.0]
field = "binning"
huygens_distance = 5.0
"""


def write(tmp_path, text):
    path = tmp_path / "scene.toml"
    path.write_text(text)
    return path


def test_the_double_slit_file_loads(tmp_path):
    scene = load_scene(write(tmp_path, SLITS))
    assert scene.coherent is True
    stop, = scene.elements
    assert isinstance(stop, Stop) and stop.name == "slits"
    assert [c for _, c in stop.opening.openings] == [(-0.25, 0.0), (0.25, 0.0)]
    assert [(s.width, s.height) for s, _ in stop.opening.openings] == [(0.05, 1.5), (0.05, 1.5)]
    assert scene.detector.field is None and scene.detector.huygens_distance is None
    assert scene.sources[0].phase == 0.0 and scene.sources[0].power == 1.0
    assert load_scene(write(tmp_path, SLITS.replace('# field = "huygens"', 'field = "huygens"'))).detector.field == "huygens"
    assert load_scene(write(tmp_path, SLITS.replace("coherent = true", ""))).coherent is False


def test_the_ideal_lens_phase_amplitude_and_detector_field_keys_load(tmp_path):
    scene = load_scene(write(tmp_path, LENS))
    lens, = scene.elements
    assert isinstance(lens, IdealLens) and lens.focal_length == 50.0 and lens.diameter == 25.0 and lens.kind == "focus"
    assert scene.sources[0].phase == 0.5 and scene.sources[0].power == 4.0  # the power is the amplitude squared
    assert scene.detector.field == "binning" and scene.detector.huygens_distance == 5.0
    openings = SLITS.replace("openings = [ { center = [-0.25, 0.0], size = [0.05, 1.5] }, { center = [0.25, 0.0], size = [0.05, 1.5] } ]",
                             "openings = [ { center = [0, 0], diameter = 0.5 }, { center = [1, 0], size = [0.2, 0.2] } ]")
    stop = load_scene(write(tmp_path, openings)).elements[0]
    assert [type(s).__name__ for s, _ in stop.opening.openings] == ["Circular", "Rectangular"]


OPENINGS = "openings = [ { center = [-0.25, 0.0], size = [0.05, 1.5] }, { center = [0.25, 0.0], size = [0.05, 1.5] } ]"
CASES = [
    # (text, (old, new), expected fragments of the message, expected line)
    (SLITS, ("coherent = true", "coherent = 1"), ["scene.coherent", "expected true or false"], 2),
    (LENS, ("phase = 0.5", 'phase = "half"'), ["source[0].phase", "expected a finite number"], 4),
    (LENS, ("amplitude = 2.0", "amplitude = -2.0"), ["source[0].amplitude", "expected a number >= 0"], 5),
    (LENS, ("amplitude = 2.0", "amplitude = 2.0\npower = 4.0"), ["source[0].amplitude", "'amplitude' and 'power'"], 5),
    (LENS, ('field = "binning"', 'field = "fresnel"'), ["detector.field", "'binning', 'huygens'", "'fresnel'"], 16),
    (LENS, ("huygens_distance = 5.0", "huygens_distance = 0.0"), ["detector.huygens_distance", "expected a number > 0"], 17),
    (LENS, ("focal_length = 50.0", "focal_length = 0.0"), ["element[0].focal_length", "non-zero"], 10),
    (LENS, ("focal_length = 50.0", 'focal_length = "long"'), ["element[0].focal_length", "expected a finite number"], 10),
    (LENS, ("focal_length = 50.0\n", ""), ["element[0].focal_length", "missing"], 6),
    (LENS, ("diameter = 25.0", "diameter = -25.0"), ["element[0].diameter", "expected a number > 0"], 11),
    (LENS, ("diameter = 25.0", "radius = 25.0"), ["element[0].radius", "unknown key"], 11),
    (SLITS, (OPENINGS, OPENINGS.replace("size = [0.05, 1.5] } ]", "size = [-0.05, 1.5] } ]")),
     ["element[0].openings[1].size", "expected a list of 2 numbers > 0"], 15),
    (SLITS, (OPENINGS, OPENINGS.replace("{ center = [0.25, 0.0], size", "{ center = [0.25], size")),
     ["element[0].openings[1].center", "expected a list of 2 numbers"], 15),
    (SLITS, (OPENINGS, OPENINGS.replace("size = [0.05, 1.5] } ]", "radius = 0.05 } ]")),
     ["element[0].openings[1].radius", "unknown key"], 15),
    (SLITS, (OPENINGS, OPENINGS.replace("size = [0.05, 1.5] } ]", "size = [0.05, 1.5], diameter = 0.1 } ]")),
     ["element[0].openings[1].size", "not both"], 15),
    (SLITS, (OPENINGS, OPENINGS.replace(", size = [0.05, 1.5] } ]", " } ]")), ["element[0].openings[1]", "not neither"], 15),
    (SLITS, (OPENINGS, OPENINGS.replace("{ center = [0.25, 0.0], size = [0.05, 1.5] }", "[0.25, 0.0]")),
     ["element[0].openings[1]", "expected an inline table"], 15),
    (SLITS, (OPENINGS, "openings = []"), ["element[0].openings", "expected a non-empty array"], 15),
    (SLITS, (OPENINGS, OPENINGS.replace("center = [0.25, 0.0]", "center = [-0.23, 0.0]")),
     ["element[0].openings", "openings[0] and openings[1] overlap"], 15),
    (SLITS, (OPENINGS, OPENINGS + "\ndiameter = 1.0"), ["element[0].openings", "not both 'diameter' and 'openings'"], 15),
]


@pytest.mark.parametrize("text, change, fragments, line", CASES, ids=[c[2][0] + ":" + c[2][1][:12] for c in CASES])
def test_each_bad_value_names_its_key_path_and_line(tmp_path, text, change, fragments, line):
    old, new = change
    assert old in text
    with pytest.raises(SceneFileError) as error:
        load_scene(write(tmp_path, text.replace(old, new, 1)))
    message = str(error.value)
    for fragment in fragments:
        assert fragment in message, message
    assert error.value.line == line, message


def test_blender_draws_the_slits_plate_and_the_ideal_lens_as_clear_glass():
    pytest.importorskip("bpy", reason="Blender as a Python module (pip install bpy==5.0.1)")
    from odak_blender import blender, build

    stop = Stop("slits", [0.0, 0.0, 0.0], [0.0, 0.0, 1.0], openings=[
        {"center": [-0.25, 0.0], "size": [0.05, 1.5]}, {"center": [0.25, 0.0], "diameter": 0.3}])
    lens = IdealLens("ideal", [0.0, 0.0, 5.0], [0.0, 0.0, 1.0], 50.0, diameter=4.0)
    counts = build.build_scene(Scene([], [stop, lens]))
    assert counts["elements"] == 2 and counts["objects"] == 2
    import bpy

    plate, disc = bpy.data.objects["slits"], bpy.data.objects["ideal"]
    assert plate.data.materials[0]["odak_kind"] == "diffuse"
    material = disc.data.materials[0]
    assert material["odak_kind"] == "glass" and blender.ior_of(material) == pytest.approx(1.0)
    n = len(plate.data.vertices)
    vertices = np.zeros(3 * n, dtype=np.float32)
    plate.data.vertices.foreach_get("co", vertices)
    xy = vertices.reshape(-1, 3)[:, :2].astype(np.float64)
    r = np.hypot(xy[:, 0] - 0.25, xy[:, 1])
    assert np.abs(r[np.abs(r - 0.15) < 1e-5] - 0.15).size >= 64  # the circle's ring is there
