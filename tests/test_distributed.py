"""Sharded traces (core.distributed): spans of a trace that add up to the whole, two processes
under torchrun (gloo) against one, gradients through a sharded trace, traced scenes that
pickle, and .blend files for a render farm (`render --blend-only`, `blend`)."""
import json
import os
import pickle
import subprocess
import sys

import numpy as np
import pytest
import torch

from core import distributed
from core.scene_file import load_scene
from core.tracer import trace
from odak_blender import pipeline

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
F64 = torch.float64


def _env():
    return dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""), OMP_NUM_THREADS="1")


def torchrun(*args, timeout=120):
    """Two processes on this machine (gloo), on a port the rendezvous picks free."""
    command = [sys.executable, "-m", "torch.distributed.run", "--nnodes", "1", "--nproc-per-node", "2",
               "--rdzv-backend", "c10d", "--rdzv-endpoint", "localhost:0", *args]
    return subprocess.run(command, capture_output=True, text=True, timeout=timeout, env=_env(), cwd=ROOT)


def scene(name, rays):
    loaded = load_scene(pipeline.builtin_scenes()[name])
    for source in loaded.sources:
        source.set_count(rays)
    return loaded


def relative(a, b):
    return float((a - b).abs().max() / b.abs().max())


# ------------------------------------------------------------------ one process: spans and shards

def test_shards_cover_every_ray_once():
    for count in (0, 1, 5, 1000, 10 ** 9 + 7):
        for world in (1, 2, 3, 7):
            spans = [distributed.shard(count, r, world) for r in range(world)]
            assert spans[0][0] == 0 and spans[-1][1] == count
            assert all(a[1] == b[0] for a, b in zip(spans, spans[1:]))
            assert max(b - a for a, b in spans) - min(b - a for a, b in spans) <= 1
    with pytest.raises(ValueError, match="rank: expected 0 <= rank < 2, got 2"):
        distributed.shard(10, 2, 2)


def test_spans_of_a_trace_add_up_to_the_whole():
    lens = scene("achromat", 1000)  # 3 wavelengths, a stop, absorption: spectral images and every account
    keep = lens.drawn_rays(30)
    whole = trace(lens, keep_paths=keep, dtype=F64, chunk=700)
    cuts = [0, 1234, 1235, lens.ray_count()]
    parts = [trace(lens, keep_paths=keep, dtype=F64, chunk=700, span=(a, b)) for a, b in zip(cuts, cuts[1:])]
    assert lens.ray_count() == 2976 and [p.stats["rays"] for p in parts] == [1234, 1, 1741]
    assert relative(sum(p.image for p in parts), whole.image) < 1e-12
    for w in whole.spectral:
        assert relative(sum(p.spectral[w] for p in parts), whole.spectral[w]) < 1e-12
    for key in ("detected_rays", "absorbed_rays", "escaped_rays", "lost_rays"):
        assert sum(p.stats[key] for p in parts) == whole.stats[key]
    for key in ("emitted_power", "detected_power", "absorbed_power"):
        assert abs(sum(p.stats[key] for p in parts) - whole.stats[key]) <= 1e-12 * whole.stats["emitted_power"]
    rays = sorted(int(r) for p in parts for r in p.paths.ray)
    assert rays == sorted(int(r) for r in whole.paths.ray) and len(rays) > 30
    empty = trace(lens, dtype=F64, span=(5, 5))
    assert empty.stats["rays"] == 0 and float(empty.image.abs().max()) == 0.0


def test_a_span_outside_the_rays_is_refused():
    lens = scene("achromat", 10)
    with pytest.raises(ValueError, match=r"span: expected 0 <= start <= stop <= 27 \(the rays in all\), got \(4, 28\)"):
        trace(lens, span=(4, 28))
    with pytest.raises(ValueError, match="span: expected \\(start, stop\\), two ray ids, got 3"):
        trace(lens, span=3)
    with pytest.raises(ValueError, match="span: given by the sharding"):
        distributed.trace(lens, span=(0, 3))


def test_without_a_process_group_a_sharded_trace_is_the_plain_trace():
    assert not distributed.active() and distributed.rank() == 0
    lens = scene("achromat", 300)
    a, b = trace(lens, dtype=F64), distributed.trace(lens, dtype=F64)
    assert torch.equal(a.image, b.image) and "processes" not in b.stats
    x = torch.ones(2, requires_grad=True)
    assert distributed.all_reduce_sum(x) is x and distributed.all_reduce_grads([x]) == [x]


# ------------------------------------------------------------------ pickling

def test_a_traced_mesh_scene_pickles_and_traces_again_alike():
    from core.surfaces import Mesh

    default = scene("default", 400)  # its prism is a triangle mesh (Embree where installed)
    before = trace(default, dtype=F64)
    meshes = [e.surface for e in default.elements if isinstance(getattr(e, "surface", None), Mesh)]
    assert meshes and any(m._accel for m in meshes)  # the trace built its acceleration structures
    copy = pickle.loads(pickle.dumps(default))
    assert all(not e.surface._accel for e in copy.elements if isinstance(getattr(e, "surface", None), Mesh))
    after = trace(copy, dtype=F64)
    assert torch.equal(after.image, before.image)
    assert after.stats["detected_rays"] == before.stats["detected_rays"]


# ------------------------------------------------------------------ two processes

def test_torchrun_trace_gives_the_one_process_image_and_statistics(tmp_path):
    one, two = tmp_path / "one", tmp_path / "two"
    args = ["default", "--rays", "3000", "--dtype", "float64", "--image-npy", "--threads", "1"]
    pipeline.run(args[0], out=one, render=False, rays=3000, dtype=F64, image_npy=True, quiet=True, threads=1)
    done = torchrun("-m", "odak_blender", "trace", *args, "--out", str(two))
    assert done.returncode == 0, done.stdout + done.stderr
    assert "9,000 rays over 2 processes" in done.stdout
    assert done.stdout.count("summary.json") == 1  # rank 0 alone reports (and writes)
    assert sorted(os.listdir(two)) == ["detector.npy", "detector.png", "summary.json"]  # the set, no run folder
    a, b = np.load(one / "detector.npy"), np.load(two / "detector.npy")
    assert a.dtype == np.float64 and a.max() > 0
    assert np.abs(b - a).max() <= 1e-12 * np.abs(a).max()
    sa = json.loads((one / "summary.json").read_text())["stats"]
    sb = json.loads((two / "summary.json").read_text())["stats"]
    assert sb["processes"] == 2 and sb["rays"] == sa["rays"] == 9000
    for key, value in sa.items():
        if key.endswith("_rays") or key in ("bounces", "chunk"):
            assert sb[key] == value, key
        elif key.endswith("_power"):
            assert abs(sb[key] - value) <= 1e-12 * sa["emitted_power"], key
    assert sb["power_balance_error"] < 1e-12


def test_torchrun_with_outputs_rank_0_cannot_write_stops_every_rank_with_one_error(tmp_path):
    (tmp_path / "a file").write_text("not a folder")
    done = torchrun("-m", "odak_blender", "trace", "achromat", "--rays", "100", "--out", str(tmp_path / "a file"))
    assert done.returncode != 0
    assert done.stderr.count("error: --out") == 1 and "expected a folder to write the outputs into" in done.stderr
    assert "[rank1]" not in done.stderr and "pipeline.py" not in done.stderr  # (torchrun's own report follows)


def test_torchrun_library_sums_fields_paths_and_gradients(tmp_path):
    path = tmp_path / "job.json"
    done = torchrun(os.path.join(ROOT, "tests", "distributed_job.py"), str(path))
    assert done.returncode == 0, done.stdout + done.stderr
    out = json.loads(path.read_text())
    other = json.loads((tmp_path / "job.json.1").read_text())
    assert out["world"] == 2 and other["rank"] == 1
    # coherent: the Huygens field over both ranks' secondary sources, and the binned field
    assert out["coherent_method"] == "huygens" and out["coherent_samples"][0] == out["coherent_samples"][1] > 0
    assert out["coherent_field"] < 1e-12 and out["coherent_image"] < 1e-12 and out["binning_field"] < 1e-12
    assert out["spectral_keys"][0] == out["spectral_keys"][1] and out["spectral"] < 1e-12
    # kept paths: on rank 0 only, the same segments
    assert out["paths_on_this_rank"] and not other["paths_on_this_rank"]
    assert out["paths"][0] == out["paths"][1] > 0 and out["paths_same"] and out["paths_power"] < 1e-12
    # gradients of a loss of the summed image, added up over the ranks: the one-process ones
    (gx, gr, loss), (sx, sr, sloss) = out["gradients"]
    assert abs(sloss - loss) <= 1e-12 * abs(loss)
    assert abs(sx - gx) <= 1e-10 * abs(gx) and abs(sr - gr) <= 1e-10 * abs(gr) and gx != 0 and gr != 0
    assert other["gradients"] == out["gradients"] and other["stepped"] == out["stepped"] != 0.05
    # the roulette: its own draws per rank, the balance closed; the weight mode agrees
    assert out["roulette_rays"] == out["roulette_emitted"] > 5000 and out["roulette_balance"] < 1e-12
    assert out["weight_image"] < 1e-12 and out["weight_counts"][0] == out["weight_counts"][1]


# ------------------------------------------------------------------ render farm jobs

_READ_BLEND = """
import bpy, json, sys
bpy.ops.wm.open_mainfile(filepath=sys.argv[1])
s = bpy.context.scene
print("BLEND " + json.dumps({"engine": s.render.engine, "device": s.cycles.device, "samples": s.cycles.samples,
                             "size": [s.render.resolution_x, s.render.resolution_y, s.render.resolution_percentage],
                             "camera": s.camera.name if s.camera else None, "output": s.render.filepath,
                             "objects": sorted(o.name for o in s.objects)}))
"""


def read_blend(path):
    done = subprocess.run([sys.executable, "-c", _READ_BLEND, str(path)], capture_output=True, text=True, timeout=120,
                          env=_env(), cwd=ROOT)
    assert done.returncode == 0, done.stdout + done.stderr
    return json.loads(next(line for line in done.stdout.splitlines() if line.startswith("BLEND "))[6:])


def test_blend_only_writes_the_scene_with_its_cycles_settings_and_no_render(tmp_path):
    pytest.importorskip("bpy")
    (tmp_path / "render.png").write_bytes(b"an earlier render")
    done = subprocess.run([sys.executable, "-m", "odak_blender", "render", "default", "--blend-only", "--rays", "100",
                           "--samples", "3", "--resolution", "64x48", "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=120, env=_env(), cwd=ROOT)
    assert done.returncode == 0, done.stdout + done.stderr
    assert sorted(os.listdir(tmp_path)) == ["detector.png", "scene.blend", "summary.json"]  # the earlier render gone
    found = read_blend(tmp_path / "scene.blend")
    assert found["engine"] == "CYCLES" and found["device"] == "CPU" and found["samples"] == 3
    assert found["size"] == [64, 48, 100] and found["camera"] == "camera" and found["output"] == "//render_####"
    assert {"ball lens", "prism", "mirror", "detector", "rays", "camera"} <= set(found["objects"])


def test_blend_writes_a_folder_per_scene(tmp_path):
    pytest.importorskip("bpy")
    done = subprocess.run([sys.executable, "-m", "odak_blender", "blend", "default", "achromat", "--rays", "50",
                           "--samples", "2", "--out", str(tmp_path)], capture_output=True, text=True, timeout=180,
                          env=_env(), cwd=ROOT)
    assert done.returncode == 0, done.stdout + done.stderr
    assert sorted(os.listdir(tmp_path)) == ["achromat", "default"]
    lens = read_blend(tmp_path / "achromat" / "scene.blend")
    assert lens["samples"] == 2 and lens["camera"] and "achromat" in " ".join(lens["objects"])
    same = subprocess.run([sys.executable, "-m", "odak_blender", "blend", "default", "default", "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=60, env=_env(), cwd=ROOT)
    assert same.returncode == 1 and "two scenes would write the same folder" in same.stderr
