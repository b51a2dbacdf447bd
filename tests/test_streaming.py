"""Traces streamed in chunks: the sources emit any range of their rays, a trace in chunks
gives the trace of all rays at once, the memory budget sets the chunk, the peak memory
does not grow with the ray count, the thread choice, and the limits stated up front."""
import json
import os
import subprocess
import sys

import pytest
import torch

from core import tracer as tracer_module
from core.detector import MAX_PIXELS, Detector
from core.scene_file import SceneFileError, load_scene
from core.sources import MAX_RAYS, CollimatedSource, ConeSource, PointSource
from core.scene import Scene
from core.tracer import BYTES_PER_RAY, chunk_size, trace
from odak_blender.pipeline import resolve_scene

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def sources():
    return [PointSource([0.1, -0.2, 0.3], rays=97, wavelength=500.0, power=2.0),
            ConeSource([0.0, 0.0, -1.0], [0.2, 0.1, 1.0], half_angle=7.0, rays=101, wavelength=600.0),
            CollimatedSource([0.0, 0.5, -2.0], [0.0, 0.0, 1.0], size=(3.0, 1.0), rays=203, wavelength=700.0)]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_any_range_of_a_scenes_rays_is_the_same_rays_as_in_the_whole_batch(dtype):
    scene = Scene(sources=sources(), elements=[], absorption=True)  # (absorption: the rays carry wavelengths)
    whole = scene.emit(dtype)
    assert len(whole) == scene.ray_count() == 97 + 101 + sum([s.emitted() for s in scene.sources[2:]])
    for cut in ([0, 50, 97, 150, 198, 300, len(whole)], [0, 1, len(whole)], [0, 401, len(whole)]):
        parts = [scene.emit(dtype, start=a, stop=b) for a, b in zip(cut, cut[1:]) if b > a]
        for name in ("origin", "direction", "wavelength", "power"):
            joined = torch.cat([getattr(p, name) for p in parts])
            assert torch.equal(joined, getattr(whole, name)), name
    # Each source's power is shared by the rays it emits (a grid rounds its count).
    for s, power in zip(scene.sources, (2.0, 1.0, 1.0)):
        assert float(s.emit(torch.float64).power.sum()) == pytest.approx(power, rel=1e-12)
    # The farthest origin of a collimated grid is one of its corners.
    grid = scene.sources[2].emit(torch.float64).origin
    corners = torch.cat([scene.sources[2].emit(torch.float64, start=i, stop=i + 1).origin
                         for i in scene.sources[2].extreme_indices()])
    assert float(corners.abs().max()) == float(grid.abs().max())
    with pytest.raises(ValueError, match="start, stop"):
        scene.sources[0].emit(start=5, stop=200)


def test_a_streamed_trace_equals_the_trace_of_all_rays_at_once():
    scene = load_scene(resolve_scene("achromat"))  # 3 wavelengths, a stop, a cemented doublet
    for s in scene.sources:
        s.set_count(900)
    with torch.no_grad():
        whole = trace(scene, dtype=torch.float64, keep_paths=40, chunk=10 ** 6, threads=None)
        parts = trace(scene, dtype=torch.float64, keep_paths=40, chunk=337, threads=None)
    assert whole.stats["chunk"] == 10 ** 6 and parts.stats["chunk"] == 337
    assert whole.stats["detected_rays"] > 1000 and whole.stats["absorbed_rays"] > 100  # the stop takes the corners
    assert torch.allclose(parts.image, whole.image, rtol=1e-12, atol=1e-18)
    assert set(parts.spectral) == set(whole.spectral) == {486.1, 587.6, 656.3}
    for key in ("rays", "detected_rays", "absorbed_rays", "escaped_rays", "bounces"):
        assert parts.stats[key] == whole.stats[key], key
    for key in ("emitted_power", "detected_power", "absorbed_power", "max_surface_residual"):
        assert parts.stats[key] == pytest.approx(whole.stats[key], rel=1e-12, abs=1e-300), key
    # The same 40 rays keep their paths, with their ids in the whole trace.
    assert torch.equal(torch.unique(parts.paths.ray), torch.unique(whole.paths.ray))
    assert torch.unique(whole.paths.ray).numel() == 40
    key = lambda p: torch.tensor(sorted(zip(p.ray.tolist(), p.end[:, 2].tolist())))  # noqa: E731
    assert torch.allclose(key(parts.paths), key(whole.paths), rtol=1e-12, atol=0)


def test_one_thread_traces_in_cache_sized_pieces_with_the_same_result(monkeypatch):
    """On one thread without gradients each chunk is traced in pieces of PIECE_BYTES columns
    (`core.tracer`): the image, statistics and kept paths are those of the whole chunk."""
    scene = load_scene(resolve_scene("achromat"))
    for s in scene.sources:
        s.set_count(12000)  # about 36,000 rays: two pieces in float64
    piece = tracer_module.PIECE_BYTES // 8
    with torch.no_grad():
        pieces = trace(scene, dtype=torch.float64, keep_paths=30, threads=1)
        monkeypatch.setattr(tracer_module, "PIECE_BYTES", 10 ** 12)
        whole = trace(scene, dtype=torch.float64, keep_paths=30, threads=1)
    assert pieces.stats["rays"] > piece  # (more than one piece)
    assert torch.allclose(pieces.image, whole.image, rtol=1e-12, atol=1e-18)
    for key in ("detected_rays", "absorbed_rays", "escaped_rays", "bounces"):
        assert pieces.stats[key] == whole.stats[key], key
    for key in ("detected_power", "absorbed_power"):
        assert pieces.stats[key] == pytest.approx(whole.stats[key], rel=1e-12), key
    assert torch.equal(torch.sort(pieces.paths.ray).values, torch.sort(whole.paths.ray).values)


def test_the_memory_budget_sets_the_chunk():
    per_ray = BYTES_PER_RAY[8]
    assert chunk_size(131072, None, torch.float64) == 131072
    assert chunk_size(131072, 2e9, torch.float64) == 131072
    assert chunk_size(131072, 10_000 * per_ray, torch.float64) == 10_000
    with pytest.raises(ValueError, match=r"memory: a budget of 1,000 bytes holds fewer than 1,024 rays"):
        chunk_size(131072, 1000, torch.float64)
    for bad in (0, -1, "2GB", True):
        with pytest.raises(ValueError, match="memory"):
            chunk_size(131072, bad, torch.float64)
    with pytest.raises(ValueError, match="chunk"):
        chunk_size(0, None, torch.float64)
    scene = Scene(sources=[PointSource([0.0, 0.0, 0.0], rays=5000)], elements=[],
                  detector=Detector([0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [4.0, 4.0], (8, 8)))
    with torch.no_grad():
        result = trace(scene, dtype=torch.float64, memory=2000 * per_ray)
    assert result.stats["chunk"] == 2000 and result.stats["rays"] == 5000


PEAK = r'''
import json, resource, sys
sys.path.insert(0, {root!r})
import torch
from core.scene_file import load_scene
from core.tracer import trace
from odak_blender.pipeline import resolve_scene
scene = load_scene(resolve_scene("achromat"))
for s in scene.sources:
    s.set_count({count} // 3)
with torch.no_grad():
    trace(scene, dtype=torch.float64, chunk=8192)  # the first call's one-time costs
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    result = trace(scene, dtype=torch.float64, chunk=8192)
print(json.dumps([before, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, result.stats["rays"]]))
'''


def test_peak_memory_does_not_grow_with_the_ray_count():
    """The process's peak memory over a trace of 30,000 rays and one of 1,500,000 (float64,
    chunks of 8,192): the rays alone would take 1.5e6 x 8 x 8 bytes = 96 MB at once."""
    growth = {}
    for count in (30_000, 1_500_000):
        out = subprocess.run([sys.executable, "-c", PEAK.format(root=ROOT, count=count)], capture_output=True, text=True,
                             cwd=ROOT, timeout=300)
        assert out.returncode == 0, out.stderr
        before, peak, rays = json.loads(out.stdout.strip().splitlines()[-1])
        growth[count] = (peak - before) * 1024
        assert abs(rays - count) < 0.01 * count  # (a grid rounds its count to columns x rows)
    assert growth[1_500_000] - growth[30_000] < 20e6, growth


@pytest.fixture
def two_threads():
    """torch with two threads for the test (the suite may run on one: see conftest's add-on fixture)."""
    saved = torch.get_num_threads()
    torch.set_num_threads(2)
    yield 2
    torch.set_num_threads(saved)


def test_auto_threads_keep_torchs_count_unless_one_is_clearly_faster(two_threads):
    n = torch.get_num_threads()
    assert n == two_threads
    busy = {"now": False}
    asked = []

    def probe(threads):  # one thread: 1.0; n threads: 0.95 on a quiet machine, 3.0 on a busy one
        asked.append(threads)
        return 1.0 if threads == 1 else 3.0 if busy["now"] else 0.95

    pool = tracer_module._Threads("auto", 131072, torch.float32, probe)
    plan = []
    for k in range(40):
        busy["now"] = k >= 10
        pool.before(k)
        plan.append(torch.get_num_threads())
    assert asked == [n, n, 1, 1] * 3  # timed before chunks 0, 16 and 32
    assert set(plan[:16]) == {n}  # 5 % faster with n threads: n kept (one only where clearly faster)
    assert set(plan[16:]) == {1}  # busy from chunk 10 on: one thread from the next timing
    pool.close()
    assert torch.get_num_threads() == n
    # Chunks too small for torch to split: nothing timed.
    assert not tracer_module._Threads("auto", 4096, torch.float32, probe).auto


def test_auto_threads_are_chosen_on_the_chunks_themselves(two_threads):
    """With trials (a trace's chunks), every 16 chunks: the chunk's first piece on a single
    thread and its second on torch's threads are timed per ray, and the faster goes on
    until the next trial; the probe (which sees a 5 % gain for n threads) is not asked,
    and would have kept n threads on a machine where the chunks run twice as fast on one."""
    n = torch.get_num_threads()
    now = {"t": 0.0}
    cost = {"busy": True}
    asked = []

    def probe(threads):
        asked.append(threads)
        return 0.95 if threads == n else 1.0

    def clock():
        return now["t"]

    pool = tracer_module._Threads("auto", 131072, torch.float32, probe, trials=True, clock=clock)
    ran = []  # per chunk, per piece: (threads, in a trial)
    for k in range(40):
        cost["busy"] = k < 20  # busy for the first 20 chunks, quiet after
        pool.before(k)
        ran.append([])
        for piece in (250, 250, 500):
            threads = torch.get_num_threads()
            ran[k].append((threads, pool.trial))
            pool.start()
            per_ray = (2.0 if threads == n else 1.0) if cost["busy"] else (0.6 if threads == n else 1.0)
            now["t"] += per_ray * piece
            pool.done(k, piece)
    assert not asked
    trial = [(1, True), (n, True)]
    assert ran[0] == trial + [(1, False)]  # busy: one thread was twice as fast
    assert all(r == [(1, False)] * 3 for r in ran[1:16])
    assert ran[16] == trial + [(1, False)] and all(r == [(1, False)] * 3 for r in ran[17:32])  # still busy
    assert ran[32] == trial + [(n, False)] and all(r == [(n, False)] * 3 for r in ran[33:])  # quiet: n won
    pool.close()
    assert torch.get_num_threads() == n


def test_threads_are_restored_and_checked(two_threads):
    """`auto` (a chunk of 70,000 rays: long enough to be timed), one thread and torch's
    setting give the same image, and torch's thread count is as it was after each."""
    n = torch.get_num_threads()
    scene = Scene(sources=[PointSource([0.0, 0.0, 0.0], rays=70000)], elements=[],
                  detector=Detector([0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [4.0, 4.0], (8, 8)))
    with torch.no_grad():
        ref = trace(scene, dtype=torch.float64, threads=None)
        for threads in ("auto", 1):
            result = trace(scene, dtype=torch.float64, threads=threads)
            assert torch.get_num_threads() == n
            assert torch.allclose(result.image, ref.image, rtol=1e-12, atol=1e-18)
            assert result.stats["threads"] in ((1, n) if threads == "auto" else (1,))
    with pytest.raises(ValueError, match="threads"):
        trace(scene, threads=0)


def test_requests_beyond_the_limits_are_refused_up_front_naming_the_key(tmp_path):
    base = '[[source]]\ntype = "point"\nposition = [0.0, 0.0, 0.0]\nrays = {rays}\n' \
           '[detector]\ncenter = [0.0, 0.0, 5.0]\nnormal = [0.0, 0.0, -1.0]\nsize = [1.0, 1.0]\nresolution = {res}\n'
    path = tmp_path / "big.toml"
    path.write_text(base.format(rays=MAX_RAYS + 1, res="[64, 64]"))
    with pytest.raises(SceneFileError, match=r"source\[0\]\.rays: expected an integer >= 1 and <= 1000000000"):
        load_scene(str(path))
    path.write_text(base.format(rays=1000, res="[99999, 99999]"))
    with pytest.raises(SceneFileError, match=rf"detector\.resolution: 99999x99999 is 9,999,800,001 pixels; the limit is {MAX_PIXELS:,}"):
        load_scene(str(path))
    with pytest.raises(ValueError, match="rays: expected an integer from 1 to 1,000,000,000, got 1000000000000"):
        PointSource([0.0, 0.0, 0.0]).set_count(10 ** 12)


@pytest.mark.parametrize("args, message", [
    (["trace", "--rays", "1000000000000"], "error: --rays: expected an integer from 1 to 1,000,000,000, got 1000000000000"),
    (["render", "--resolution", "99999x99999"], "error: --resolution: 99999x99999 is 9,999,800,001 pixels; the limit is 67,108,864 (8192x8192)"),
    (["trace", "--memory", "1kB"], "error: memory: a budget of 1,000 bytes holds fewer than 1,024 rays"),
    (["trace", "--memory", "lots"], "argument --memory: expected a size such as 2GB, 500MB or 2e9 (bytes), got 'lots'"),
    (["trace", "--threads", "0"], "argument --threads: expected 'auto', 'torch' or an integer >= 1, got '0'"),
])
def test_the_command_line_refuses_requests_beyond_its_limits_before_tracing(tmp_path, args, message):
    done = subprocess.run([sys.executable, "-m", "odak_blender", *args, "--out", str(tmp_path / "out")], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode in (1, 2) and message in done.stderr, done.stderr
    assert "trace " not in done.stdout and "Traceback" not in done.stderr
    assert not (tmp_path / "out" / "summary.json").exists()


def test_the_command_line_traces_in_chunks_of_its_memory_budget(tmp_path):
    out = tmp_path / "out"
    done = subprocess.run([sys.executable, "-m", "odak_blender", "trace", "achromat", "--rays", "20000", "--memory", "20MB",
                           "--threads", "1", "--out", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    stats = json.loads((out / "summary.json").read_text())["stats"]
    assert stats["chunk"] == int(20e6 // BYTES_PER_RAY[4]) and stats["threads"] == 1
    assert stats["rays"] > 2 * stats["chunk"] and stats["power_balance_error"] < 1e-6


def test_a_jittered_beam_streams_the_same_rays_and_keeps_one_in_each_cell():
    """`jitter = true`: one ray at a random point of each grid cell. Streamed in uneven chunks
    the rays are those of one batch, bit for bit; every ray lies inside its own cell (so the
    beam stays stratified); the offsets in the cell are spread as uniform numbers are (mean
    1/2 and variance 1/12 within 4 standard errors); another seed moves them."""
    beam = CollimatedSource([0.0, 0.0, -1.0], [0.0, 0.0, 1.0], size=(4.0, 2.0), rays=20000, jitter=True, seed=7)
    nx, ny = beam.grid()
    whole = beam.emit(torch.float64).origin
    parts = torch.cat([beam.emit(torch.float64, start=a, stop=b).origin
                       for a, b in ((0, 1), (1, 4999), (4999, 12345), (12345, beam.emitted()))])
    assert torch.equal(whole, parts)
    k = torch.arange(beam.emitted())
    u = (whole[:, 0] / 4.0 + 0.5) * nx - (k % nx)  # the offset inside the cell, in cells
    v = (whole[:, 1] / 2.0 + 0.5) * ny - (k // nx)
    n = float(k.numel())
    for w in (u, v):
        assert float(w.min()) >= 0.0 and float(w.max()) < 1.0
        assert abs(float(w.mean()) - 0.5) < 4 * (1 / 12) ** 0.5 / n ** 0.5
        assert abs(float(w.var()) - 1 / 12) < 4 * (1 / 180) ** 0.5 / n ** 0.5
    assert float(torch.corrcoef(torch.stack((u, v)))[0, 1]) ** 2 < 16 / n  # the two streams independent
    other = CollimatedSource([0.0, 0.0, -1.0], [0.0, 0.0, 1.0], size=(4.0, 2.0), rays=20000, jitter=True, seed=8)
    assert float((other.emit(torch.float64).origin - whole).abs().max()) > 0.5 * 4.0 / nx
    with pytest.raises(ValueError, match="jitter: expected true or false"):
        CollimatedSource([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], jitter=1)


def test_the_fresnel_roulette_gives_the_same_rays_on_one_thread_and_on_several():
    """A seeded roulette's draws follow the chunk, so a trace of a seed is the same whatever
    the thread count (one thread traces in pieces only where nothing is drawn)."""
    scene = load_scene(resolve_scene("achromat"))
    scene.fresnel = True
    for s in scene.sources:
        s.set_count(12000)
    with torch.no_grad():
        one = trace(scene, dtype=torch.float64, threads=1)
        two = trace(scene, dtype=torch.float64, threads=2)
    assert one.stats["fresnel_reflected_rays"] > 0
    assert one.stats["fresnel_reflected_rays"] == two.stats["fresnel_reflected_rays"]
    assert torch.allclose(one.image, two.image, rtol=1e-12, atol=1e-18)
