"""The add-on's Design Caustic (the `addon` fixture in conftest.py): on a moved, rotated and scaled plane
it makes the lens of the core's design in the plane's frame and the receiver beyond it showing the
design's image; a job cancelled after one step stops there and adds nothing; bad input (no plane, a
missing image, ...) is refused with the property named and nothing made; the panel's Caustic Lens box.

The reference design is the core's `Designer` run here directly with the same inputs (the add-on runs
its own copy from the zip); the lens's top is checked against a uniform cubic B-spline evaluated here
in NumPy from the design's control heights, and its frame against the plane's transform composed here.
"""
import math
import time

import numpy as np
import pytest
import torch

bpy = pytest.importorskip("bpy", reason="Blender as a Python module (pip install bpy==5.0.1)")

import bmesh  # noqa: E402
import mathutils  # noqa: E402

from addon_helpers import draw_panels  # noqa: E402
from core.caustic import Designer  # noqa: E402
from odak_blender import blender  # noqa: E402
from odak_blender.caustic_targets import load_target  # noqa: E402

TINY = dict(resolution=16, grid=8, rays=4096, steps=2)
N_BK7 = 1.51680  # n_d, SCHOTT's data sheet


def state():
    """Every object with its placement and visibility, and the datablock counts."""
    bpy.context.view_layer.update()
    objects = tuple(sorted((o.name, o.type, o.odak.role, o.hide_get(), o.hide_render,
                            tuple(round(v, 6) for v in o.matrix_world.translation)) for o in bpy.data.objects))
    counts = {kind: len(getattr(bpy.data, kind)) for kind in ("objects", "meshes", "materials", "images")}
    return objects, counts


def _plane(location=(0.0, 0.0, 0.0), rotation=(0.0, 0.0, 0.0), scale=(1.0, 1.0, 1.0), name="Plane", select=True):
    """A 2 x 2 plane (as Add > Plane makes it) with the transform, selected and active alone."""
    bm = bmesh.new()
    bmesh.ops.create_grid(bm, x_segments=1, y_segments=1, size=1.0)
    mesh = bpy.data.meshes.new(name)
    bm.to_mesh(mesh)
    bm.free()
    obj = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(obj)
    obj.location, obj.rotation_euler, obj.scale = location, rotation, scale
    for other in bpy.context.selected_objects:
        other.select_set(False)
    if select:
        obj.select_set(True)
        bpy.context.view_layer.objects.active = obj
    bpy.context.view_layer.update()
    return obj


def _target_file(path):
    """A 32 x 32 PNG: a bright square off centre on a dim background (8-bit grey)."""
    from PIL import Image

    pixels = np.full((32, 32), 40, dtype=np.uint8)
    pixels[6:18, 14:28] = 255
    Image.fromarray(pixels).save(path)
    return path


def _bspline(heights, size, x, y):
    """The uniform bicubic B-spline of control heights `[n, n]` (row j at y = -size/2 + j size/(n-1),
    column i alike along x; the net extended by one node of linear extrapolation) at points x, y."""
    n = heights.shape[0]
    P = np.vstack((2 * heights[:1] - heights[1:2], heights, 2 * heights[-1:] - heights[-2:-1]))
    P = np.hstack((2 * P[:, :1] - P[:, 1:2], P, 2 * P[:, -1:] - P[:, -2:-1]))
    spacing = size / (n - 1)

    def cell(t):
        s = (t + size / 2) / spacing
        i = np.clip(np.floor(s).astype(int), 0, n - 2)
        u = s - i
        basis = np.stack(((1 - u) ** 3, 3 * u ** 3 - 6 * u ** 2 + 4, -3 * u ** 3 + 3 * u ** 2 + 3 * u + 1, u ** 3), 1) / 6
        return i, basis

    i, bx = cell(x)
    j, by = cell(y)
    out = np.zeros_like(x)
    for l in range(4):
        for k in range(4):
            out += P[j + l, i + k] * by[:, l] * bx[:, k]
    return out


def _local_vertices(obj, location, rotation):
    """The object's mesh vertices in world space, then in the frame of `location` and the Euler `rotation`."""
    mesh = obj.data
    co = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
    mesh.vertices.foreach_get("co", co)
    world = np.array(obj.matrix_world, dtype=np.float64)
    points = co.reshape(-1, 3).astype(np.float64) @ world[:3, :3].T + world[:3, 3]
    R = np.array(mathutils.Euler(rotation).to_matrix(), dtype=np.float64)
    return (points - np.asarray(location)) @ R, R


def test_design_caustic_makes_the_lens_and_receiver_in_the_planes_frame(addon, scene, tmp_path):
    location, rotation = (0.5, -1.0, 2.0), (0.4, -0.3, 0.8)
    plane = _plane(location, rotation, scale=(0.25, 0.25, 1.0))  # a 0.5 x 0.5 square
    size, distance, thickness = 0.5, 3.0, 0.05
    path = _target_file(tmp_path / "square.png")
    others = _plane((5.0, 0.0, 0.0), name="Old detector", select=False)  # deselects the plane
    others.odak.role = "DETECTOR"
    plane.select_set(True)
    bpy.context.view_layer.objects.active = plane
    clock = time.perf_counter()
    assert bpy.ops.odak.design_caustic(target="FILE", filepath=str(path), distance=distance, thickness=thickness,
                                       glass="N-BK7", **TINY) == {"FINISHED"}
    seconds = time.perf_counter() - clock
    # The core's design, run here with the same inputs (its default, scale-free Adam step).
    expected_target = load_target(str(path), 16)
    designer = Designer(expected_target, size=size, distance=distance, grid=8, glass="N-BK7", thickness=thickness,
                        rays=4096, seed=0, steps=2)
    designer.step()
    designer.step()
    design = designer.finish(4096)
    heights = design.heights.numpy()
    assert np.ptp(heights) > 0  # the face is shaped
    lens = bpy.data.objects["Caustic lens"]
    receiver = bpy.data.objects["Caustic receiver"]
    assert bpy.context.object == lens and bpy.context.selected_objects == [lens]
    assert set(o.name for o in bpy.data.objects) == {"Plane", "Old detector", "Caustic lens", "Caustic receiver"}
    # The lens in the plane's frame: the slab over the size square, its back `thickness` below the
    # plane, its top the B-spline of the design's heights.
    local, R = _local_vertices(lens, location, rotation)
    assert local[:, 0].min() == pytest.approx(-size / 2, abs=1e-6) and local[:, 0].max() == pytest.approx(size / 2, abs=1e-6)
    assert local[:, 1].min() == pytest.approx(-size / 2, abs=1e-6) and local[:, 1].max() == pytest.approx(size / 2, abs=1e-6)
    assert local[:, 2].min() == pytest.approx(-thickness, abs=1e-6)
    top = local[:, 2] > -thickness / 2
    assert top.sum() >= 81  # at least a 9 x 9 grid of the top
    spline = _bspline(heights, size, local[top, 0], local[top, 1])
    assert local[top, 2] == pytest.approx(spline, abs=2e-6)
    assert local[:, 2].max() == pytest.approx(spline.max(), abs=2e-6) and spline.max() <= heights.max() + 1e-9
    assert (lens.odak.role, lens.odak.interaction, lens.odak.medium, lens.odak.glass) == ("ELEMENT", "REFRACT", "GLASS", "N-BK7")
    assert blender.ior_of(lens.data.materials[0]) == pytest.approx(N_BK7, abs=2e-5)
    assert lens["odak_caustic"]["steps"] == 2 and lens["odak_caustic"]["loss"] == pytest.approx(design.losses[-1], rel=1e-9)
    # The receiver: `distance` along the plane's normal, the lens's square, the design's image on it.
    receiver_world = np.array(receiver.matrix_world, dtype=np.float64)
    assert receiver_world[:3, 3] == pytest.approx(np.asarray(location) + distance * R[:, 2], abs=1e-5)
    assert receiver_world[:3, :3] == pytest.approx(R, abs=1e-6)
    assert tuple(receiver.dimensions) == pytest.approx((size, size, 0.0), abs=1e-6)
    image = blender.image_pixels(addon.drawing.detector_image(receiver))
    assert image.shape == (16, 16, 4)
    truth = design.image.numpy()
    assert truth.sum() > 0.5  # most of the beam lands on the receiver
    assert image[..., 0] == pytest.approx(truth, abs=1e-6 * truth.max())
    # Brighter where the target is bright: the square (rows 3..8, columns 7..13 at 16 px) gets most light.
    assert truth[3:9, 7:14].mean() > 2.0 * truth.mean()
    assert (receiver.odak.role, tuple(receiver.odak.resolution)) == ("DETECTOR", (16, 16))
    assert others.odak.role == "NONE"  # one detector per scene, as Add Detector
    # The plane is hidden (and out of the trace), not deleted.
    assert plane.hide_get() and plane.hide_render
    assert seconds < 20


def test_design_caustic_threaded_from_the_panels_settings_with_a_builtin_target(addon, scene):
    """What the modal operator does (it needs a window, which headless Blender has not): the job started
    from the scene's settings (the panel's) in its own thread, polled until it ends, then concluded."""
    _plane()
    settings = scene.odak_caustic
    settings.target, settings.distance, settings.thickness = "ring", 10.0, 0.2
    for name, value in TINY.items():
        setattr(settings, name, value)
    run = addon.operators.start_caustic(bpy.context, settings)
    run.job.start()
    lines = []
    deadline = time.monotonic() + 20.0
    while run.job.running and time.monotonic() < deadline:
        lines.append(run.job.progress())
        time.sleep(0.02)
    assert run.job.phase == "done" and run.job.steps_done == 2
    assert lines and lines[0] in ("optimal-transport start", "step 0/2")
    status, level, message = run.conclude(bpy.context)
    assert status == {"FINISHED"} and level == "INFO"
    assert message.startswith("designed 'Caustic lens' for the built-in 'ring': 2 steps of 4,096 rays in ")
    receiver = bpy.data.objects["Caustic receiver"]
    image = blender.image_pixels(addon.drawing.detector_image(receiver))[..., 0]
    assert image.shape == (16, 16) and np.array(receiver.matrix_world)[:3, 3] == pytest.approx((0.0, 0.0, 10.0))
    # The ring: dark at the centre, bright on the circle of radius 0.55 of the half-side.
    y, x = np.mgrid[0:16, 0:16] + 0.5
    r = np.hypot(x - 8, y - 8) / 8
    assert image[r < 0.2].mean() < 0.5 * image[(r > 0.4) & (r < 0.7)].mean()


def test_design_caustic_cancelled_after_one_step_stops_and_adds_nothing(addon, scene, tmp_path):
    plane = _plane(location=(0.0, 1.0, 0.0))
    settings = scene.odak_caustic
    settings.target, settings.filepath = "FILE", str(_target_file(tmp_path / "t.png"))
    for name, value in dict(TINY, steps=5).items():
        setattr(settings, name, value)
    before = state()
    run = addon.operators.start_caustic(bpy.context, settings, on_step=lambda job: job.cancel())
    job = run.job
    assert (job.phase, job.steps_done, job.progress()) == ("waiting", 0, "optimal-transport start")
    job.start()  # in its own thread, as the modal operator runs it
    assert job.wait(timeout=20.0) and job.phase == "cancelled"
    assert job.steps_done == 1 and job.design is None and job.loss > 0
    assert job.progress() == "cancelled after 1/5 steps"
    status, level, message = run.conclude(bpy.context)
    assert status == {"CANCELLED"} and level == "WARNING"
    assert message == "caustic design cancelled after 1 of 5 steps: nothing was added"
    assert state() == before and not plane.hide_get()
    with pytest.raises(RuntimeError, match="has run already"):
        job.start()


def test_caustic_job_steps_reports_progress_and_fails_cleanly(addon):
    """The job on a stand-in designer: the steps it runs, its progress line, a failure kept as its error."""
    Job = addon.operators.CausticJob
    calls = []

    class Stub:
        def step(self):
            calls.append("step")
            time.sleep(0.01)
            return 1.0 / len(calls)

        def finish(self, rays):
            calls.append(("finish", rays))
            return "design"

    seen = []
    job = Job(Stub, 3, final_rays=7, on_step=lambda j: seen.append((j.phase, j.steps_done, j.progress())))
    assert job.run() == "done" and job.design == "design" and calls == ["step"] * 3 + [("finish", 7)]
    assert [s[:2] for s in seen] == [("stepping", 1), ("stepping", 2), ("stepping", 3)]
    assert seen[0][2].startswith("step 1/3, loss 1, about ") and seen[2][2].startswith("step 3/3, loss 0.3333, about 0 s")
    left = float(seen[0][2].split("about ")[1].split(" s")[0])
    assert 0 <= left <= 1  # 2.5 steps of about 10 ms left
    assert job.seconds >= 0.03

    def broken():
        raise ValueError("no designer")

    job = Job(broken, 3)
    assert job.start().wait(10.0) and job.phase == "failed" and str(job.error) == "no designer"
    assert job.steps_done == 0


def _select(*objects):
    for obj in bpy.context.selected_objects:
        obj.select_set(False)
    for obj in objects:
        obj.select_set(True)


def _cube():
    bm = bmesh.new()
    bmesh.ops.create_cube(bm, size=1.0)
    mesh = bpy.data.meshes.new("Cube")
    bm.to_mesh(mesh)
    bm.free()
    obj = bpy.data.objects.new("Cube", mesh)
    bpy.context.scene.collection.objects.link(obj)
    return obj


BAD_INPUT = {
    "no plane selected": (lambda tmp: _plane(select=False), {}, "nothing selected: select the plane"),
    "two objects selected": (lambda tmp: _select(_plane(), _plane(name="Other")), {}, "2 objects selected"),
    "a cube": (lambda tmp: _select(_cube()), {}, "'Cube' is not a plane: its mesh spans 1 x 1 x 1"),
    "an empty": (lambda tmp: _select(_empty()), {}, "'Empty' is a empty object, not a plane"),
    "a rectangle": (lambda tmp: _plane(scale=(1.0, 0.5, 1.0)), {}, "'Plane' is 2 x 1: the caustic lens is square"),
    "missing image file": (lambda tmp: _plane(), {"filepath": "{tmp}/no-such.png"},
                           "filepath: no such file '.*no-such.png'"),
    "no image chosen": (lambda tmp: _plane(), {"filepath": ""}, "filepath: no target image chosen"),
    "not an image": (lambda tmp: (_plane(), (tmp / "notes.png").write_text("not a picture")),
                     {"filepath": "{tmp}/notes.png"}, "filepath: '.*notes.png' is not an image Pillow can read"),
    "unknown glass": (lambda tmp: _plane(), {"target": "ring", "glass": "N-BK77"}, "glass: .*close matches: N-BK7"),
    "zero distance": (lambda tmp: _plane(), {"target": "ring", "distance": 0.0}, r"distance: expected a positive length, got 0"),
    "zero thickness": (lambda tmp: _plane(), {"target": "ring", "thickness": 0.0}, "thickness: expected a positive length"),
}


def _empty():
    obj = bpy.data.objects.new("Empty", None)
    bpy.context.scene.collection.objects.link(obj)
    return obj


@pytest.mark.parametrize("case", list(BAD_INPUT))
def test_design_caustic_bad_input_reports_and_makes_nothing(addon, scene, tmp_path, case):
    setup, given, message = BAD_INPUT[case]
    setup(tmp_path)
    options = dict(TINY, target="FILE", filepath=str(_target_file(tmp_path / "ok.png")))
    options.update({k: v.format(tmp=tmp_path) if isinstance(v, str) else v for k, v in given.items()})
    before = state()
    with pytest.raises(RuntimeError, match="Error: " + message):
        bpy.ops.odak.design_caustic(**options)
    assert state() == before


def test_panel_shows_the_caustic_settings_and_button(addon, scene):
    calls = draw_panels(bpy.context)["ODAK_PT_elements"]
    props = [c[1] for c in calls if c[0] == "prop" and c[1].startswith("OdakCausticSettings.")]
    assert props == [f"OdakCausticSettings.{p}" for p in ("target", "filepath", "resolution", "steps", "rays", "grid",
                                                           "distance", "thickness", "glass")]
    assert ("operator", "odak.design_caustic") in calls
    scene.odak_caustic.target = "camera"  # a built-in target: no file field
    calls = draw_panels(bpy.context)["ODAK_PT_elements"]
    assert ("prop", "OdakCausticSettings.filepath") not in calls and ("prop", "OdakCausticSettings.target") in calls
    rna = bpy.ops.odak.design_caustic.get_rna_type().properties
    assert rna["filepath"].subtype == "FILE_PATH" and "UNDO" in bpy.types.ODAK_OT_design_caustic.bl_options
    assert {"ring", "camera", "FILE"} <= set(rna["target"].enum_items.keys())
    assert (rna["resolution"].default, rna["rays"].default) == (128, 50000)


# ------------------------------------------------------------------ the modal operator, driven by hand
# Headless Blender has no window and no event loop (bpy.ops with INVOKE_DEFAULT calls execute there), so
# the operator's own invoke / modal / cancel functions are called here on a stand-in operator, with a
# context that is bpy.context plus a window, a window manager that records its timers and handlers, and
# a workspace that records the status text; the events are the timer's ticks and Esc.

class _WindowManager:
    def __init__(self):
        self.timers, self.handlers, self.windows = [], [], []

    def event_timer_add(self, seconds, window=None):
        self.timers.append(("timer", seconds))
        return self.timers[-1]

    def event_timer_remove(self, timer):
        self.timers.remove(timer)

    def modal_handler_add(self, operator):
        self.handlers.append(operator)
        return True


class _Workspace:
    def __init__(self):
        self.texts = []

    def status_text_set(self, text):
        self.texts.append(text)


class _Context:
    def __init__(self):
        self.window, self.window_manager, self.workspace = object(), _WindowManager(), _Workspace()

    def __getattr__(self, name):
        return getattr(bpy.context, name)


def _operator(addon, **given):
    op_class = addon.operators.ODAK_OT_design_caustic

    class Operator:
        invoke, modal, cancel, execute = op_class.invoke, op_class.modal, op_class.cancel, op_class.execute
        _show, _stop, _prepare = op_class._show, op_class._stop, op_class._prepare

        def __init__(self):
            self.__dict__.update(addon.properties.CAUSTIC_DEFAULTS, **given)
            self.properties = type("Properties", (), {"is_property_set": staticmethod(lambda name: name in given)})()
            self.reports = []

        def report(self, level, message):
            self.reports.append((set(level), message))

    return Operator()


TICK = type("Event", (), {"type": "TIMER", "value": "NOTHING"})()
ESC = type("Event", (), {"type": "ESC", "value": "PRESS"})()
MOUSE = type("Event", (), {"type": "MOUSEMOVE", "value": "NOTHING"})()


def _tick_until(op, context, done, seconds=20.0):
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        status = op.modal(context, TICK)
        if status != {"PASS_THROUGH"} or done():
            return status
        time.sleep(0.02)
    raise AssertionError("the design did not end in time")


def test_modal_operator_runs_the_design_and_shows_its_progress(addon, scene):
    _plane(location=(0.0, 0.0, 1.0))
    settings = scene.odak_caustic
    settings.target, settings.distance = "square", 7.0
    for name, value in dict(TINY, steps=3).items():
        setattr(settings, name, value)
    context = _Context()
    op = _operator(addon, thickness=0.1)  # given: the rest from the scene's settings
    assert op.invoke(context, None) == {"RUNNING_MODAL"}
    assert (op.steps, op.target, op.distance, op.thickness) == (3, "square", 7.0, 0.1)
    assert context.window_manager.handlers == [op] and len(context.window_manager.timers) == 1
    assert addon.operators.caustic_progress() is not None
    second = _operator(addon)
    assert second.invoke(context, None) == {"CANCELLED"}
    assert second.reports == [({"ERROR"}, "a caustic design is running: wait for it or press Esc to cancel it")]
    assert op.modal(context, MOUSE) == {"PASS_THROUGH"}  # Blender stays usable
    status = _tick_until(op, context, lambda: False)
    assert status == {"FINISHED"} and op._run.job.steps_done == 3
    assert op.reports[-1][0] == {"INFO"} and op.reports[-1][1].startswith("designed 'Caustic lens' for the built-in 'square'")
    texts = context.workspace.texts
    assert texts[0].startswith("Design Caustic: ") and texts[0].endswith("Esc: cancel") and texts[-1] is None
    assert any(t and t.startswith("Design Caustic: step ") and ", loss " in t for t in texts)
    assert context.window_manager.timers == [] and addon.operators.caustic_progress() is None
    receiver = bpy.data.objects["Caustic receiver"]
    assert np.array(receiver.matrix_world)[:3, 3] == pytest.approx((0.0, 0.0, 8.0))
    lens = bpy.data.objects["Caustic lens"]
    assert min(v.co.z for v in lens.data.vertices) == pytest.approx(-0.1, abs=1e-6)


def test_modal_operator_cancelled_with_esc_adds_nothing(addon, scene):
    _plane()
    context = _Context()
    op = _operator(addon, target="ring", steps=50, **{k: v for k, v in TINY.items() if k != "steps"})
    before = state()
    assert op.invoke(context, None) == {"RUNNING_MODAL"}
    job = op._run.job
    assert _tick_until(op, context, lambda: job.steps_done >= 1) == {"PASS_THROUGH"}
    assert op.modal(context, ESC) == {"RUNNING_MODAL"} and job.cancelling
    assert context.workspace.texts[-1].endswith("(cancelling after this step)   Esc: cancel") or not job.running
    status = _tick_until(op, context, lambda: False)
    assert status == {"CANCELLED"} and job.phase == "cancelled" and 1 <= job.steps_done < 50
    assert op.reports == [({"WARNING"}, f"caustic design cancelled after {job.steps_done} of 50 steps: nothing was added")]
    assert state() == before and context.window_manager.timers == [] and context.workspace.texts[-1] is None
    # Blender ending the operator (a file loaded) stops the job too, keeping nothing.
    op = _operator(addon, target="ring", steps=50, **{k: v for k, v in TINY.items() if k != "steps"})
    assert op.invoke(context, None) == {"RUNNING_MODAL"}
    op.cancel(context)
    assert op._run.job.cancelling and op._run.job.wait(20.0) and op._run.job.phase == "cancelled"
    assert addon.operators.caustic_progress() is None and state() == before
