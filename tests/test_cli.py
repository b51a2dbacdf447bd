"""The command line in a subprocess, as a user runs it."""
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def cli(*args, timeout=600):
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run([sys.executable, "-m", "odak_blender", *args], capture_output=True, text=True,
                          timeout=timeout, env=env, cwd=ROOT)


def read_png(path):
    from PIL import Image

    with Image.open(path) as image:
        return np.asarray(image)


def test_render_writes_every_output_with_finite_figures(tmp_path):
    out = tmp_path / "out"
    done = cli("render", "--out", str(out), "--samples", "2", "--resolution", "96x72", "--rays", "2000", "--draw-rays", "30")
    assert done.returncode == 0, done.stderr
    for name in ("render.png", "detector.png", "scene.blend", "summary.json"):
        assert (out / name).stat().st_size > 0, name
    render = read_png(out / "render.png")
    assert render.shape[:2] == (72, 96)
    assert render.std() > 0  # the scene is not a blank frame
    detector = read_png(out / "detector.png")
    assert detector.shape[:2] == (128, 128) and detector.max() == 255
    with open(out / "summary.json") as stream:
        summary = json.load(stream)
    stats = summary["stats"]
    assert stats["rays"] == 6000  # three sources, --rays each
    for key in ("emitted_power", "detected_power", "escaped_power", "max_surface_residual", "power_balance_error"):
        assert math.isfinite(stats[key]), key
    assert stats["power_balance_error"] < 1e-5
    assert stats["max_surface_residual"] < 1e-4
    assert {s["stage"] for s in summary["stages"]} >= {"load", "trace", "build", "render", "save"}
    # Each stage printed its time and error figure.
    assert "max |hit - surface|" in done.stdout and "balance error" in done.stdout
    # The .blend holds what the scene describes and nothing else.
    check = subprocess.run([sys.executable, "-c", (
        "import bpy, sys; bpy.ops.wm.open_mainfile(filepath=sys.argv[1]); "
        "print(sorted((o.name, o.type) for o in bpy.data.objects))"), str(out / "scene.blend")],
        capture_output=True, text=True, timeout=300)
    objects = eval(check.stdout.strip().splitlines()[-1])
    assert objects == sorted([("ball lens", "MESH"), ("prism", "MESH"), ("mirror", "MESH"), ("table", "MESH"),
                              ("detector", "MESH"), ("rays", "CURVES"), ("camera", "CAMERA"), ("sun", "LIGHT")])


def test_trace_needs_no_blender_and_scenes_lists_the_builtin(tmp_path):
    done = cli("trace", "--out", str(tmp_path), "--rays", "1000")
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "summary.json").exists() and not (tmp_path / "render.png").exists()
    with open(tmp_path / "summary.json") as stream:
        summary = json.load(stream)
    assert summary["lenses"] == {} and summary["spots"] == {} and "lenses" not in done.stdout
    listing = cli("scenes")
    assert listing.returncode == 0 and listing.stdout.startswith("default")
    assert [line.split()[0] for line in listing.stdout.splitlines()] == ["default", "achromat", "airy", "double-slit", "freeform"]
    helped = cli("render", "--help")
    for option in ("--out", "--samples", "--resolution", "--draw-rays", "--rays"):
        assert option in helped.stdout


BAD = [
    ('radius = 1.0', 'radius = 0.0', "element[0].radius"),
    ('rays = 20000', 'rays = -5', "source[0].rays"),
    ('glass = "N-BK7"', 'glass = "crown"', "element[0].glass"),
    ('resolution = [128, 128]', 'resolution = "big"', "detector.resolution"),
    ('fov = 55.0', 'fov = 200.0', "camera.fov"),
    ('[camera]', '[camra]', "did you mean [camera]"),
    ('material = "mirror"', 'material = "silver"', "element[2].material"),
    ('type = "sun"', 'type = "moon"', "light[0].type"),
    ('samples = 32', 'samples = 1.5', "render.samples"),
    ('half_angle = 3.0', 'half_angle = 0', "source[0].half_angle"),
    ('center = [4.0, 0.0, 0.0]', 'center = [4.0, "zero", 0.0]', "element[0].center"),
    ('max_bounces = 12', 'max_bounces = 12\nmax_bounce = 3', "did you mean 'max_bounces'"),
]


def test_bad_scene_files_fail_clearly_and_keep_earlier_outputs(tmp_path):
    from odak_blender import pipeline

    good = open(pipeline.builtin_scenes()["default"]).read()
    out = tmp_path / "out"
    assert cli("trace", "--out", str(out), "--rays", "500").returncode == 0
    before = {name: (out / name).read_bytes() for name in ("summary.json", "detector.png")}
    for old, new, fragment in BAD:
        assert old in good, old
        path = tmp_path / "bad.toml"
        path.write_text(good.replace(old, new, 1))
        done = cli("trace", str(path), "--out", str(out))
        assert done.returncode == 1, (new, done.stdout)
        assert fragment in done.stderr, done.stderr
        assert str(path) in done.stderr and "Traceback" not in done.stderr
    after = {name: (out / name).read_bytes() for name in before}
    assert after == before
    assert sorted(os.listdir(out)) == ["detector.png", "summary.json"]  # no temporary files left behind


def test_bad_command_line_values_are_refused():
    done = cli("render", "--resolution", "96by72")
    assert done.returncode == 2 and "WIDTHxHEIGHT" in done.stderr
    done = cli("trace", "--rays", "0")
    assert done.returncode == 2 and "argument --rays: expected an integer >= 1, got '0'" in done.stderr


@pytest.mark.parametrize("argv, message", [
    (["trace", "--rays", "0"], "argument --rays: expected an integer >= 1, got '0'"),
    (["trace", "--rays", "-1"], "argument --rays: expected an integer >= 1, got '-1'"),
    (["trace", "--rays", "many"], "argument --rays: expected an integer >= 1, got 'many'"),
    (["render", "--samples", "0"], "argument --samples: expected an integer >= 1, got '0'"),
    (["render", "--draw-rays", "-1"], "argument --draw-rays: expected an integer >= 0, got '-1'"),
    (["render", "--draw-rays", "2.5"], "argument --draw-rays: expected an integer >= 0, got '2.5'"),
    (["render", "--resolution", "96by72"], "argument --resolution: expected WIDTHxHEIGHT such as 640x480, got '96by72'"),
    (["render", "--resolution", "0x72"], "argument --resolution: expected WIDTHxHEIGHT with both sizes >= 1, got '0x72'"),
    (["trace", "--device", "gpu0"], "argument --device: expected 'cpu', 'cuda' or 'cuda:N', got 'gpu0'"),
] + ([] if torch.cuda.is_available() else [
    (["trace", "--device", "cuda"], "argument --device: 'cuda' asked for, but torch here has no CUDA device"),
]))
def test_command_line_messages_give_the_option_the_bound_and_the_value(argv, message, capsys):
    from odak_blender.__main__ import parser

    with pytest.raises(SystemExit) as stop:
        parser().parse_args(argv)
    assert stop.value.code == 2
    assert message in capsys.readouterr().err


def test_command_line_bounds_accept_their_edge_values():
    from odak_blender.__main__ import parser

    args = parser().parse_args(["render", "--rays", "1", "--samples", "1", "--draw-rays", "0", "--resolution", "1x1"])
    assert (args.rays, args.samples, args.draw_rays, args.resolution) == (1, 1, 0, (1, 1))
    assert parser().parse_args(["trace", "--device", "cpu"]).device == "cpu"


def test_trace_on_a_named_device_gives_the_same_image(tmp_path):
    """`trace --device cpu` (the device the trace runs on, named) against the default run,
    and the masked loop (the one a CUDA trace runs) from Python against both."""
    import numpy as np

    from core.scene_file import load_scene
    from core.tracer import trace
    from odak_blender import pipeline

    plain, named = tmp_path / "plain", tmp_path / "named"
    assert cli("trace", "achromat", "--rays", "2000", "--out", str(plain), "--image-npy").returncode == 0
    done = cli("trace", "achromat", "--rays", "2000", "--out", str(named), "--image-npy", "--device", "cpu")
    assert done.returncode == 0, done.stderr
    a, b = np.load(plain / "detector.npy"), np.load(named / "detector.npy")
    assert a.sum() > 0 and np.array_equal(a, b)
    scene = load_scene(pipeline.resolve_scene("achromat"), dtype=torch.float64)
    assert scene.elements[1].lens_surfaces[0].position.dtype == torch.float64
    for source in scene.sources:
        source.set_count(2000)
    masked = trace(scene, masked=True).image.double().numpy()
    assert np.abs(masked - a).max() <= 1e-4 * a.max()  # (float32: the lens traced surface by surface)


def test_achromat_prints_its_first_order_properties_and_renders(tmp_path):
    import tomllib

    from core.elements import Lens, paraxial
    from odak_blender import pipeline

    done = cli("trace", "achromat", "--out", str(tmp_path / "trace"))
    assert done.returncode == 0, done.stderr
    with open(tmp_path / "trace" / "summary.json") as stream:
        summary = json.load(stream)
    # The lens's first-order properties at 587.6 nm, printed and in the summary: the core's paraxial trace.
    with open(pipeline.builtin_scenes()["achromat"], "rb") as stream:
        scene = tomllib.load(stream)
    table = next(e for e in scene["element"] if e["shape"] == "lens")
    lens = Lens(table["name"], table["surfaces"], table["thickness"], table["glass"], table["diameter"])
    expected = {k: float(v) for k, v in paraxial(lens).items()}
    first = summary["lenses"]["achromat"]
    assert sorted(first) == ["bfl", "efl", "f_number", "ffl"]
    for key in first:
        assert first[key] == pytest.approx(expected[key], rel=1e-9), key
    assert 49.0 < first["efl"] < 51.0 and first["f_number"] == pytest.approx(first["efl"] / 25.4)
    assert f"achromat: EFL {first['efl']:.6g}, BFL {first['bfl']:.6g}, FFL {first['ffl']:.6g}, f/{first['f_number']:.4g}" in done.stdout
    # The detector sits at the paraxial focus (the last vertex plus the back focal distance) and catches every
    # ray the stop lets through: a spot of some 35 um RMS at each of the three wavelengths, centred.
    assert scene["detector"]["center"][2] == pytest.approx(sum(table["thickness"]) + first["bfl"], abs=1e-4)
    stats = summary["stats"]
    assert stats["escaped_rays"] == 0 and stats["lost_rays"] == 0 and stats["detected_rays"] > 0.75 * stats["rays"]
    spots = summary["spots"]
    assert sorted(spots, key=float) == ["486.1", "587.6", "656.3"]
    for wavelength, found in spots.items():
        assert 0.02 < found["rms_radius"] < 0.05, wavelength
        assert np.hypot(*found["centroid"]) < 1e-4
        assert found["power"] == pytest.approx(stats["detected_power"] / 3, rel=1e-4)
    assert "spots" in done.stdout and "RMS radius 486.1 nm" in done.stdout
    out = tmp_path / "render"
    done = cli("render", "achromat", "--out", str(out), "--samples", "2", "--resolution", "96x72", "--rays", "400",
               "--draw-rays", "30")
    assert done.returncode == 0, done.stderr
    assert read_png(out / "render.png").shape[:2] == (72, 96) and read_png(out / "render.png").std() > 0
    with open(out / "summary.json") as stream:
        assert json.load(stream)["lenses"]["achromat"] == pytest.approx(first)
    check = subprocess.run([sys.executable, "-c", (
        "import bpy, sys; bpy.ops.wm.open_mainfile(filepath=sys.argv[1]); "
        "print(sorted((o.name, o.type, [m.name for m in getattr(o.data, 'materials', [])]) for o in bpy.data.objects))"),
        str(out / "scene.blend")], capture_output=True, text=True, timeout=300)
    objects = eval(check.stdout.strip().splitlines()[-1])
    assert [(name, kind) for name, kind, _ in objects] == sorted([
        ("achromat 1", "MESH"), ("achromat 2", "MESH"), ("stop", "MESH"), ("bench", "MESH"), ("detector", "MESH"),
        ("rays", "CURVES"), ("camera", "CAMERA"), ("sun", "LIGHT"), ("area", "LIGHT")])
    materials = {name: m for name, _, m in objects}
    assert materials["achromat 1"] == ["achromat 1 material"] and materials["achromat 2"] == ["achromat 2 material"]


@pytest.mark.parametrize("scene, rays, figures", [
    ("double-slit", "102400", [("fringe_spacing", 0.005)]),
    ("airy", "10000", [("first_dark_ring", 0.01), ("encircled_energy_first_ring", 0.006)]),
])
def test_trace_of_the_wave_scenes_reports_the_measured_figure_beside_the_formula(tmp_path, scene, rays, figures):
    """`trace double-slit` and `trace airy` print, and write under stats, the measured
    fringe spacing / first dark ring / encircled energy beside the formula's; the formulas
    are computed here from the scene file's own numbers (lambda L / d, 1.22 lambda f / D,
    Rayleigh's 0.838)."""
    import tomllib

    out = tmp_path / scene
    done = cli("trace", scene, "--out", str(out), "--rays", rays)
    assert done.returncode == 0, done.stderr
    stats = json.loads((out / "summary.json").read_text())["stats"]
    assert stats["field"] == "huygens" and stats["huygens_samples"] > 0
    with open(os.path.join(ROOT, "odak_blender", "scenes", f"{scene}.toml"), "rb") as stream:
        data = tomllib.load(stream)
    lam = data["source"][0]["wavelength"] * 1e-6
    if scene == "double-slit":
        a, b = (o["center"][0] for o in data["element"][0]["openings"])
        expected = {"fringe_spacing": lam * (data["detector"]["center"][2] - data["element"][0]["center"][2]) / abs(a - b)}
        assert "fringe spacing" in done.stdout
    else:
        f, D = data["element"][1]["focal_length"], data["element"][0]["diameter"]
        expected = {"first_dark_ring": 3.8317059702 / math.pi * lam * f / D, "encircled_energy_first_ring": 0.8378}
        assert "first dark ring" in done.stdout
    for key, tolerance in figures:
        assert abs(stats[f"{key}_expected"] - expected[key]) < 1e-4 * expected[key], key
        assert abs(stats[key] / expected[key] - 1) < tolerance, (key, stats[key], expected[key])
