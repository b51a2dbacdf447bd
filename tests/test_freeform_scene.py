"""The built-in scene `freeform` (a glass torus written as an expression and a freeform
mirror on 12 x 12 control heights), run as a user runs it: traced, rendered headless,
read back from the .blend it saves."""
import json
import math
import os
import subprocess
import sys

import numpy as np
import torch

from core.scene_file import load_scene
from core.tracer import trace
from odak_blender.pipeline import builtin_scenes

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_freeform_scene_traces_with_its_power_balanced_and_every_hit_on_its_surface():
    scene = load_scene(builtin_scenes()["freeform"])
    kinds = {e.name: e.surface.kind for e in scene.elements}
    assert kinds["glass torus"] == "implicit" and kinds["freeform mirror"] == "heightfield"
    for source in scene.sources:
        source.set_count(4000)
    result = trace(scene, dtype=torch.float64, keep_paths=4000)
    s = result.stats
    assert s["power_balance_error"] < 1e-12 and s["lost_rays"] == 0
    assert s["max_surface_residual"] < 1e-9
    assert s["detected_power"] > 0.5 * s["emitted_power"]
    # Rays through the torus' hole (rho < R - r) fall straight onto the mirror: their first
    # segment ends on the mirror, not on the torus.
    torus = scene.elements[0].surface
    mirror = scene.elements[1].surface
    p = result.paths
    first = torch.zeros(len(p), dtype=torch.bool)
    ids = p.ray.numpy()
    _, where = np.unique(ids, return_index=True)
    first[torch.from_numpy(where)] = True
    start, end = p.start[first], p.end[first]
    hole = start[:, :2].norm(dim=-1) < 1.6 - 0.55 - 1e-6
    assert int(hole.sum()) > 10
    assert float(mirror.residual(end[hole]).max()) < 1e-9
    tube = (start[:, :2].norm(dim=-1) - 1.6).abs() < 0.55 - 1e-6
    assert float(torus.residual(end[tube]).max()) < 1e-9


def test_freeform_scene_renders_and_reports_its_drawn_surfaces(tmp_path):
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    done = subprocess.run([sys.executable, "-m", "odak_blender", "render", "freeform", "--out", str(tmp_path), "--rays", "3000",
                           "--samples", "2", "--resolution", "160x120"], capture_output=True, text=True, env=env,
                          cwd=ROOT, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    with open(tmp_path / "summary.json") as stream:
        summary = json.load(stream)
    drawn = summary["drawn"]
    scene = load_scene(builtin_scenes()["freeform"])
    torus = scene.elements[0].surface
    bound = 1e-3 * float((torus.hi - torus.lo).norm())  # the implicit surface's default draw_error
    assert 0 < drawn["glass torus"]["max_distance"] <= bound
    assert drawn["glass torus"]["bound"] == bound
    mirror = drawn["freeform mirror"]
    assert mirror["bound"] is not None and 0 < mirror["max_distance"] <= mirror["bound"]
    assert drawn["table"]["max_distance"] is None and drawn["table"]["bound"] is None
    # Blender's own data, read back from the saved file
    code = ("import bpy, json; bpy.ops.wm.open_mainfile(filepath=%r); "
            "print('COUNTS ' + json.dumps({o.name: [len(o.data.vertices), o.get('odak_drawn_error')] "
            "for o in bpy.data.objects if o.type == 'MESH'}))" % str(tmp_path / "scene.blend"))
    read = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)
    assert read.returncode == 0, read.stderr[-3000:]
    counts = json.loads(read.stdout.split("COUNTS ")[-1])
    for name in ("glass torus", "freeform mirror"):
        (obj,) = drawn[name]["objects"]
        assert counts[obj][0] == drawn[name]["vertices"]
        assert math.isclose(counts[obj][1], drawn[name]["max_distance"], rel_tol=1e-6)
