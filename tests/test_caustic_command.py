"""`python -m odak_blender caustic`: the outputs as a user gets them, the designed system
re-traced from its own scene file by the general tracer, the slab's mesh, bad targets."""
import json
import os
import subprocess
import sys
from collections import Counter

import numpy as np
import pytest
import torch
from PIL import Image

from core.scene_file import load_scene
from core.tracer import trace

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def cli(*args):
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run([sys.executable, "-m", "odak_blender", *args], capture_output=True, text=True, env=env,
                          cwd=ROOT, timeout=600)


def test_caustic_command_writes_a_design_that_the_general_tracer_reproduces(tmp_path):
    out = tmp_path / "design"
    done = cli("caustic", "square", "--out", str(out), "--size", "32", "--steps", "6", "--rays", "20000", "--grid", "16")
    assert done.returncode == 0, done.stderr[-3000:]
    assert sorted(os.listdir(out)) == sorted(["heights.npy", "lens.obj", "caustic.png", "target.png", "convergence.png",
                                              "caustic.toml", "scene.blend", "summary.json"])
    summary = json.loads((out / "summary.json").read_text())
    for key in ("ssim", "psnr_db", "steps", "seconds", "rays_per_step", "thickness_mm", "steepest_slope_deg"):
        assert key in summary
    assert summary["steps"] == 6 and summary["rays_per_step"] == 20000 and summary["thickness_mm"]["min"] == 5.0
    assert summary["check"]["rays"] == 80000 and summary["check"]["fresnel"] == "weight"
    assert 0 < summary["check"]["roulette"]["ssim"] <= 1
    assert len(summary["ssim_per_step"]) == 6 and summary["ssim_start"] is not None
    with Image.open(out / "convergence.png") as plot:
        assert plot.format == "PNG" and plot.size[0] > 300
    # The scene file alone, traced by the general tracer with 4x the rays on a fresh grid:
    scene = load_scene(out / "caustic.toml")
    assert scene.fresnel and scene.fresnel_mode == "weight" and scene.sources[0].jitter  # Fresnel on, random positions
    lens = scene.elements[0].surface
    np.testing.assert_array_equal(lens.heights.detach().numpy(), np.load(out / "heights.npy"))
    for source in scene.sources:
        source.set_count(80_000)
    result = trace(scene, dtype=torch.float64)
    assert result.stats["power_balance_error"] < 1e-12
    # The summary's figures are those of this re-trace (the caustic normalised to the target's power):
    from skimage.metrics import structural_similarity
    target = np.asarray(Image.open(out / "target.png"), dtype=np.float64) / 255.0
    a = result.image.numpy() * target.sum() / result.image.numpy().sum()
    assert structural_similarity(a, target, data_range=1.0) == pytest.approx(summary["ssim"], abs=0.02)
    image = result.image.numpy()
    designed = np.asarray(Image.open(out / "caustic.png"), dtype=np.float64)
    assert np.corrcoef(image.ravel(), designed.ravel())[0, 1] > 0.99
    target = np.asarray(Image.open(out / "target.png"), dtype=np.float64)
    assert np.corrcoef(image.ravel(), target.ravel())[0, 1] > 0.8  # the light draws the square
    # The slab as a mesh file: closed (every edge in exactly two faces), in mm, around the design.
    text = (out / "lens.obj").read_text().splitlines()
    vertices = np.array([[float(v) for v in line.split()[1:]] for line in text if line.startswith("v ")])
    faces = [[int(c.split("/")[0]) - 1 for c in line.split()[1:]] for line in text if line.startswith("f ")]
    edges = Counter(tuple(sorted((f[i], f[(i + 1) % 3]))) for f in faces for i in range(3))
    assert set(edges.values()) == {2}
    assert np.allclose(vertices[:, :2].min(0), -25.0) and np.allclose(vertices[:, :2].max(0), 25.0)
    assert vertices[:, 2].min() == -5.0


def test_bad_targets_fail_clearly_and_write_nothing(tmp_path):
    (tmp_path / "notes.txt").write_text("not an image")
    for target, message in ((str(tmp_path / "missing.png"), "TARGET: no such file"),
                            (str(tmp_path / "notes.txt"), "is not an image Pillow can read")):
        out = tmp_path / "out"
        done = cli("caustic", target, "--out", str(out), "--steps", "1")
        assert done.returncode == 1 and message in done.stderr, done.stderr
        assert not out.exists()
    listed = cli("caustic", "--targets")
    assert listed.returncode == 0 and "camera" in listed.stdout and "square" in listed.stdout
