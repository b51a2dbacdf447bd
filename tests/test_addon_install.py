"""The add-on installed from the zip (the `built_zip` fixture in conftest.py) in child processes, with
BLENDER_USER_RESOURCES pointing at a temporary folder: a clean install without the source tree on the
path, and a Blender without torch.
"""
import inspect
import json
import os
import pathlib
import subprocess
import sys
import textwrap

import pytest

bpy = pytest.importorskip("bpy", reason="Blender as a Python module (pip install bpy==5.0.1)")

from addon_helpers import PANELS, ROOT, TORCH_MESSAGE, RecordingLayout, draw_panels  # noqa: E402


# ------------------------------------------------------------------ a clean Blender, and one without torch

PRELUDE = """\
import json, os, sys
{recorder}
{draw_panels}
PANELS = {panels!r}

def result(value):
    print("RESULT " + json.dumps(value))
"""


def run_blender(tmp_path, body, **values):
    """Run `body` in a fresh Python with bpy, Blender's user folders in `tmp_path`; returns its RESULT."""
    script = PRELUDE.format(recorder=inspect.getsource(RecordingLayout), draw_panels=inspect.getsource(draw_panels),
                            panels=PANELS) + textwrap.dedent(body).format(**values)
    path = tmp_path / "script.py"
    path.write_text(script)
    env = dict(os.environ, BLENDER_USER_RESOURCES=str(tmp_path / "blender"))
    for key in ("BLENDER_USER_CONFIG", "BLENDER_USER_SCRIPTS", "BLENDER_USER_EXTENSIONS", "PYTHONPATH"):
        env.pop(key, None)
    run = subprocess.run([sys.executable, str(path)], cwd=tmp_path, env=env, capture_output=True, text=True,
                         timeout=240)
    lines = [line for line in run.stdout.splitlines() if line.startswith("RESULT ")]
    assert run.returncode == 0 and lines, run.stdout[-4000:] + run.stderr[-4000:]
    return json.loads(lines[-1][len("RESULT "):])


def test_install_in_a_clean_blender_uses_the_zips_own_packages(built_zip, tmp_path):
    out = run_blender(tmp_path, """
        # No source tree: drop the editable install's finder, so only the zip's copies can be imported.
        sys.meta_path[:] = [f for f in sys.meta_path if not getattr(f, "__module__", "").startswith("__editable__")]
        sys.path[:] = [p for p in sys.path if p not in ("", {root!r})]
        for name in ("core", "odak_blender"):
            try:
                __import__(name)
                raise SystemExit(name + " is importable from outside the zip")
            except ModuleNotFoundError:
                pass
        import bpy
        import addon_utils
        name = "bl_ext.user_default.odak"
        installed = bpy.ops.extensions.package_install_files(filepath={zip!r}, repo="user_default", enable_on_install=True)
        module = sys.modules[name]
        bpy.ops.wm.read_homefile(use_empty=True)
        scene = bpy.context.scene
        scene.cursor.location = (0, 0, 2)
        bpy.ops.odak.add_source(kind="POINT", rays=4000)
        scene.cursor.location = (0, 0, 0)
        bpy.ops.odak.add_mirror_plane(size=1.0)
        bpy.context.object.odak.interaction = "ABSORB"
        scene.cursor.location = (0, 0, 3)
        bpy.ops.odak.add_detector(size=(2.0, 2.0), resolution=(16, 16))
        traced = bpy.ops.odak.trace()
        core = sys.modules[name + ".core.scene"]
        pipeline = __import__(name + ".odak_blender.pipeline", fromlist=["x"])
        first = dict(detected=scene.odak.last_detected_rays, power=scene.odak.last_image_power,
                     segments=scene.odak.last_segments)
        addon_utils.disable(name, default_set=True)
        gone = [not hasattr(bpy.types, n) for n in ("ODAK_OT_trace", "ODAK_PT_tracing", "OdakObjectSettings")]
        gone.append(not hasattr(bpy.types.Object, "odak"))
        addon_utils.enable(name, default_set=True)
        bpy.context.scene.odak.draw_rays = 10
        again = bpy.ops.odak.trace()
        detected_again = bpy.context.scene.odak.last_detected_rays
        # 100,000 rays through a glass sphere, an absorber and a tilted mirror to a detector, as from the panel
        import time
        bpy.ops.wm.read_homefile(use_empty=True)
        scene = bpy.context.scene
        for where, add in (((0, 0, 3), lambda: bpy.ops.odak.add_source(kind="CONE", rays=100000, cone_angle=0.21)),
                           ((0.1, 0, 0.2), lambda: bpy.ops.odak.add_glass_sphere(radius=0.5)),
                           ((0.45, 0.3, 1.2), lambda: bpy.ops.odak.add_mirror_plane(size=0.3)),
                           ((1.5, 0, -1.0), lambda: bpy.ops.odak.add_mirror_plane(size=1.0)),
                           ((0, 0, -1.5), lambda: bpy.ops.odak.add_detector(size=(2.0, 2.0), resolution=(128, 128)))):
            scene.cursor.location = where
            add()
        bpy.data.objects["Mirror"].odak.interaction = "ABSORB"
        bpy.data.objects["Mirror.001"].rotation_euler = (0.0, 1.05, 0.0)
        scene.odak.draw_rays = 1000
        big = []
        for run in range(2):
            clock = time.perf_counter()
            traced_big = bpy.ops.odak.trace()
            big.append(dict(wall=time.perf_counter() - clock, trace=scene.odak.last_seconds,
                            operator=scene.odak.last_total_seconds, rays=scene.odak.last_rays,
                            segments=scene.odak.last_segments, detected=scene.odak.last_detected_rays,
                            report=scene.odak.last_report))
        torch = sys.modules["torch"]
        mesh = sys.modules[name + ".core.accel.embree"]
        result(dict(installed=sorted(installed), traced=sorted(traced), again=sorted(again), first=first,
                    detected_again=detected_again, gone=gone, big=big, omp=os.environ.get("OMP_WAIT_POLICY"),
                    threads=torch.get_num_threads(), embree=mesh.embree_available(),
                    module_file=module.__file__, core_file=core.__file__,
                    top_level=[m for m in ("core", "odak_blender") if m in sys.modules],
                    scenes=sorted(pipeline.builtin_scenes()), extensions=bpy.utils.user_resource("EXTENSIONS")))
        """, zip=str(built_zip), root=str(ROOT))
    folder = pathlib.Path(out["extensions"]) / "user_default" / "odak"
    assert out["installed"] == out["traced"] == out["again"] == ["FINISHED"]
    assert pathlib.Path(out["extensions"]).is_relative_to(tmp_path)
    assert out["module_file"] == str(folder / "__init__.py") and out["core_file"] == str(folder / "core" / "scene.py")
    assert out["top_level"] == [] and out["scenes"] == ["achromat", "airy", "default", "double-slit", "freeform"] and all(out["gone"])
    # a point source 2 m under a 2 m detector 1 m above an absorber of 1 m: a quarter of the sphere's
    # directions reach the detector (the solid angle of a 2 x 2 square seen from 1 m: 2/3 pi sr, 1/6 of 4 pi)
    assert out["first"]["detected"] == out["detected_again"]
    assert out["first"]["power"] == pytest.approx(out["first"]["detected"] / 4000, rel=1e-5)
    assert out["first"]["detected"] / 4000 == pytest.approx(1 / 6, abs=0.01)
    assert out["omp"] == "PASSIVE"  # set by the add-on before it imported torch
    first, second = out["big"]
    print(f"\n100,000 rays from the operator in a fresh Blender ({out['threads']} torch threads, "
          f"Embree {out['embree']}): trace {first['trace']:.2f} s, operator {first['operator']:.2f} s, "
          f"again {second['trace']:.2f} s / {second['operator']:.2f} s; {first['segments']:,} segments drawn")
    for run in (first, second):
        assert run["rays"] == 100_000 and run["detected"] > 50_000 and 1000 <= run["segments"] < 20_000
        assert run["trace"] <= run["operator"] <= run["wall"] < 30.0
    assert first["detected"] == second["detected"] and first["segments"] == second["segments"]


def test_without_torch_the_panel_draws_and_the_operators_say_what_is_missing(built_zip, tmp_path):
    out = run_blender(tmp_path, """
        sys.modules["torch"] = None  # a Blender without torch: `import torch` raises ImportError
        import bpy
        name = "bl_ext.user_default.odak"
        bpy.ops.extensions.package_install_files(filepath={zip!r}, repo="user_default", enable_on_install=True)
        bpy.ops.wm.read_homefile(use_empty=True)
        drawn = draw_panels(bpy.context)
        errors = {{}}
        for call in ("trace", "add_glass_sphere", "add_detector", "check_torch"):
            try:
                getattr(bpy.ops.odak, call)()
                errors[call] = None
            except RuntimeError as error:
                errors[call] = str(error).strip()
        objects_after_errors = [o.name for o in bpy.data.objects]
        added = bpy.ops.odak.add_source()
        bpy.context.view_layer.objects.active = bpy.data.objects[0]
        drawn_with_source = draw_panels(bpy.context)
        try:
            bpy.ops.odak.trace()
        except RuntimeError as error:
            errors["trace with a source"] = str(error).strip()
        result(dict(drawn={{k: [list(map(str, c)) for c in v] for k, v in drawn.items()}}, errors=errors,
                    objects_after_errors=objects_after_errors, added=sorted(added),
                    objects=[o.name for o in bpy.data.objects], panels_with_source=sorted(drawn_with_source),
                    torch=repr(sys.modules.get("torch", "absent")),
                    core=[m for m in sys.modules if m.startswith(name + ".core")]))
        """, zip=str(built_zip))
    assert sorted(out["drawn"]) == sorted(set(PANELS) - {"ODAK_PT_object"})
    labels = " ".join(c[1] for c in out["drawn"]["ODAK_PT_tracing"] if c[0] == "label")
    assert "torch is not importable: set the path in the add-on preferences" in labels
    assert "no torch on Blender's Python path" in labels
    for call in ("trace", "add_glass_sphere", "add_detector", "check_torch"):
        assert out["errors"][call].startswith("Error: " + TORCH_MESSAGE + " (ModuleNotFoundError: import of torch halted"), out["errors"][call]
    assert out["errors"]["trace with a source"].startswith("Error: " + TORCH_MESSAGE)
    assert out["objects_after_errors"] == [] and out["added"] == ["FINISHED"] and out["objects"] == ["Cone source"]
    assert out["panels_with_source"] == sorted(PANELS)
    assert out["torch"] == "None" and out["core"] == []  # nothing imported the core, torch stayed blocked
