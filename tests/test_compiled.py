"""The compiled loops (`core.compiled`: a lens's first hit and sequential run, the
detector's hits and splat) against independent references (the NumPy sequential tracer of
tests/lens_reference.py through the lens tests themselves, the closed-form plane hit, the
first moment of a bilinear splat) and against the torch path they replace, on scenes that
reach every branch: misses, the edge, total internal reflection, a tilted lens, conics,
several wavelengths, absorption, optical paths and drawn rays."""
import math

import numpy as np
import pytest
import torch

import test_lens
from core import compiled
from core.detector import Detector
from core.elements import Lens
from core.ray import Rays
from core.scene import Scene, trace

pytestmark = pytest.mark.skipif(not compiled.available(), reason="the compiled loops need numba")
F64 = torch.float64
LOOPS = ("front", "onward", "plane_hits", "splat", "plane_surface")


@pytest.fixture
def calls(monkeypatch):
    """The compiled path for any number of rays; counts of the calls of each loop."""
    monkeypatch.setattr(compiled, "FROM_RAYS", 0)
    counts = dict.fromkeys(LOOPS, 0)
    for name in LOOPS:
        inner = getattr(compiled, name)

        def counted(*args, _inner=inner, _name=name, **kw):
            counts[_name] += 1
            return _inner(*args, **kw)
        monkeypatch.setattr(compiled, name, counted)
    return counts


def both(monkeypatch, run):
    """`run()` with the compiled loops off, then on (any number of rays)."""
    monkeypatch.setattr(compiled, "FROM_RAYS", 0)
    monkeypatch.setattr(compiled, "ENABLED", False)
    reference = run()
    monkeypatch.setattr(compiled, "ENABLED", True)
    return reference, run()


# ----------------------------------------------------------------------------- the lens tests, compiled
@pytest.mark.parametrize("spec", [test_lens.SINGLET, test_lens.ACHROMAT], ids=["singlet", "achromat"])
@pytest.mark.parametrize("wavelength", test_lens.WAVELENGTHS, ids=["F", "d", "C"])
def test_real_ray_intercepts_of_the_compiled_path_match_the_sequential_reference(calls, spec, wavelength):
    """test_lens's intercept test (every surface and the detector, to 1e-10 mm in float64)
    with the float64 trace in the compiled loops."""
    test_lens.test_real_ray_intercepts_match_a_sequential_trace(spec, wavelength)
    assert calls["front"] and calls["onward"] and calls["plane_hits"] and calls["splat"]


@pytest.mark.parametrize("name", ["test_rays_outside_the_diameter_miss_the_lens",
                                  "test_ray_entering_the_lens_edge_is_absorbed",
                                  "test_absorption_in_glass_follows_the_catalogue_transmittance",
                                  "test_a_chunked_trace_equals_the_trace_of_all_rays_at_once",
                                  "test_cemented_interface_obeys_snell"])
def test_lens_tests_hold_on_the_compiled_path(calls, name):
    test = getattr(test_lens, name)
    if name == "test_cemented_interface_obeys_snell":
        test(test_lens.ref.D_LINE)
    else:
        test()
    assert calls["plane_hits"] or calls["front"]


def test_the_compiled_path_stays_out_of_gradients_and_float32(calls):
    """A radius that requires grad, or a float32 trace, takes the torch path; the spot's
    gradient is that of test_lens's finite-difference check."""
    r1 = torch.tensor(50.0, dtype=F64, requires_grad=True)
    spot = test_lens.spot_core(r1, torch.tensor(0.0, dtype=F64), list(np.linspace(-10, 10, 21)), 51.0)
    spot.backward()
    assert calls["front"] == calls["onward"] == 0
    assert torch.isfinite(r1.grad)
    scene = Scene([], [test_lens.make_lens(test_lens.ACHROMAT)], test_lens.detector_at(60.0))
    o, d = test_lens.fan(test_lens.HEIGHTS)
    test_lens.run(scene, o, d, test_lens.ref.D_LINE, torch.float32)
    assert sum(calls.values()) == 0


# ----------------------------------------------------------------------------- against the torch path
def wide_rays(m, seed, z=-12.0, spread=16.0, angle=0.5):
    """Rays from a plane before the lens, beyond its rim too, at up to `angle` rad."""
    g = np.random.default_rng(seed)
    o = np.stack((g.uniform(-spread, spread, m), g.uniform(-spread, spread, m), np.full(m, z)), 1)
    theta, phi = angle * np.sqrt(g.uniform(0, 1, m)), g.uniform(0, 2 * np.pi, m)
    d = np.stack((np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)), 1)
    return o, d


def assert_same_trace(a, b, paths=True, atol=1e-11):
    """The same trace to rounding: every count, the powers, the residual (to 1e-13 scene
    units), the images and the drawn paths (to `atol` scene units)."""
    scale = float(a.image.abs().max())
    assert torch.allclose(a.image, b.image, rtol=0, atol=atol * scale)
    for key, value in a.stats.items():
        if key.endswith("_rays") or key == "bounces":
            assert b.stats[key] == value, key
        elif key.endswith("_power"):
            assert b.stats[key] == pytest.approx(value, rel=1e-11, abs=1e-15), key
    assert abs(b.stats["max_surface_residual"] - a.stats["max_surface_residual"]) <= 1e-13
    for w in a.spectral or {}:
        assert torch.allclose(a.spectral[w], b.spectral[w], rtol=0, atol=atol * scale)
    if paths:
        ka, kb = a.paths, b.paths
        assert torch.equal(ka.ray, kb.ray)
        assert torch.allclose(ka.start, kb.start, rtol=0, atol=atol)
        assert torch.allclose(ka.end, kb.end, rtol=0, atol=atol)


@pytest.mark.parametrize("case", ["achromat", "tilted conic doublet", "strong singlet (TIR)", "three wavelengths"])
def test_compiled_lens_traces_equal_the_torch_path(monkeypatch, calls, case):
    """Images, every ray count and power, the residual and 2,000 drawn paths agree to
    1e-11 with the torch path, on 40,000 rays of which some miss the lens, some enter its
    edge, and (the strong singlet) some are totally reflected inside it: there, rays
    that bounce a dozen times inside the ball amplify last-bit differences (1e-16) to
    about 1e-8, which is the tolerance of that case."""
    m = 40000
    o, d = wide_rays(m, seed=len(case))
    wavelength = np.full(m, 587.6)
    position, axis = [0.0, 0.0, 0.0], [0.0, 0.0, 1.0]
    if case == "achromat":
        lens = Lens("a", [{"radius": 33.3}, {"radius": -22.28}, {"radius": -291.07}], [9.0, 2.5],
                    ["N-BAF10", "N-SF6HT"], 25.4)
    elif case == "tilted conic doublet":
        position, axis = [0.4, -0.3, 0.2], [0.05, -0.08, 1.0]
        lens = Lens("c", [{"radius": 30.0, "conic": -1.0}, {"radius": -25.0, "conic": 0.4}, {"radius": -80.0, "conic": -2.5}],
                    [8.0, 2.0], ["N-BK7", "N-SF6HT"], 24.0, position=position, axis=axis)
    elif case == "strong singlet (TIR)":
        lens = Lens("s", [{"radius": 9.0}, {"radius": -9.0}], [10.0], ["N-SF6HT"], 16.0)
        o, d = wide_rays(m, seed=4, spread=9.0, angle=1.2)
    else:
        lens = Lens("a", [{"radius": 33.3}, {"radius": -22.28}, {"radius": -291.07}], [9.0, 2.5],
                    ["N-BAF10", "N-SF6HT"], 25.4)
        wavelength = np.repeat([486.1, 587.6, 656.3], m // 3 + 1)[:m]
    scene = Scene([], [lens], Detector([0.0, 0.0, 70.0], [0.0, 0.0, -1.0], [120.0, 120.0], (64, 64)))
    rays = Rays(torch.tensor(o), torch.tensor(d), wavelength=torch.tensor(wavelength))
    ref, got = both(monkeypatch, lambda: trace(scene, rays=rays, dtype=F64, keep_paths=2000))
    assert calls["front"] and calls["onward"]
    assert ref.stats["detected_rays"] > 0 and ref.stats["escaped_rays"] > 0
    if case == "strong singlet (TIR)":
        assert ref.stats["tir_rays"] > 100
    else:
        assert ref.stats["absorbed_rays"] > 0  # the edge
    assert_same_trace(ref, got, atol=1e-7 if case == "strong singlet (TIR)" else 1e-11)


ASPHERE_LENS = dict(surfaces=[{"radius": 28.0, "conic": -0.6, "aspheric": [2e-5, -3e-8, 1e-11]},
                              {"radius": -40.0, "aspheric": [-1e-5, 4e-8]}, {"radius": -120.0, "conic": 2.0}],
                    thickness=[8.0, 3.0], glass=["N-BK7", "N-SF6HT"], diameter=24.0)


def test_compiled_aspheres_hit_their_sag_and_equal_the_torch_path(monkeypatch, calls):
    """A doublet with an aspheric front (conic k = -0.6 and A4..A8) and an aspheric
    cemented face: in the compiled loops, every drawn hit on them satisfies z = sag(r)
    (tests/lens_reference.py's sag, NumPy) to 1e-12 mm, and the trace (40,000 rays,
    misses and edge hits among them) equals the torch path's to 1e-11."""
    lens = Lens("asph", **ASPHERE_LENS)
    scene = Scene([], [lens], Detector([0.0, 0.0, 70.0], [0.0, 0.0, -1.0], [120.0, 120.0], (64, 64)))
    o, d = wide_rays(40000, seed=11, spread=14.0, angle=0.3)
    rays = Rays(torch.tensor(o), torch.tensor(d), wavelength=torch.full((40000,), 587.6, dtype=F64))
    ref, got = both(monkeypatch, lambda: trace(scene, rays=rays, dtype=F64, keep_paths=3000))
    assert calls["front"] and calls["onward"]
    assert ref.stats["detected_rays"] > 10000 and ref.stats["absorbed_rays"] > 0  # (the edge)
    segments = torch.bincount(ref.paths.ray)
    assert int((segments[segments > 0] == 1).sum()) > 100  # drawn rays that miss the lens (straight to the detector)
    assert_same_trace(ref, got)
    end = got.paths.end.numpy()
    for vz, spec in zip((0.0, 8.0), ASPHERE_LENS["surfaces"][:2]):
        r2 = end[:, 0] ** 2 + end[:, 1] ** 2
        sag = test_lens.ref.sag(r2, spec["radius"], spec.get("conic", 0.0), spec["aspheric"])
        on = np.abs(end[:, 2] - vz - sag) < 1e-6
        assert on.sum() > 1000
        assert np.abs(end[on, 2] - vz - sag[on]).max() <= 1e-12


def test_compiled_lens_keeps_optical_paths_and_absorption(monkeypatch, calls):
    """With absorption in the glasses and optical paths tracked (a coherent trace's
    bookkeeping), the powers after the glass agree with the torch path."""
    lens = Lens("a", [{"radius": 33.3}, {"radius": -22.28}, {"radius": -291.07}], [9.0, 2.5], ["N-BAF10", "N-SF6HT"], 25.4)
    scene = Scene([], [lens], Detector([0.0, 0.0, 62.4], [0.0, 0.0, -1.0], [4.0, 4.0], (32, 32)), absorption=True)
    o, d = wide_rays(30000, seed=9, spread=11.0, angle=0.02)
    rays = Rays(torch.tensor(o), torch.tensor(d), wavelength=torch.full((30000,), 380.0, dtype=F64))
    ref, got = both(monkeypatch, lambda: trace(scene, rays=rays, dtype=F64))
    assert calls["onward"]
    assert 0 < ref.stats["absorbed_power"] < 0.5
    assert_same_trace(ref, got, paths=False)


# ----------------------------------------------------------------------------- the detector
def test_compiled_detector_hits_match_the_closed_form(monkeypatch, calls):
    """On a tilted detector: t = (c - o) . n / (d . n) in float64 for rays that land, a
    miss for rays parallel to the plane, starting on it, or landing outside; the record
    equals the torch path's."""
    det = Detector([1.0, -2.0, 30.0], [0.2, -0.1, -1.0], [40.0, 30.0], (50, 40))
    g = np.random.default_rng(2)
    m = 5000
    o = np.stack((g.uniform(-30, 30, m), g.uniform(-30, 30, m), g.uniform(-10, 5, m)), 1)
    d = g.normal(size=(m, 3)) * [0.4, 0.4, 1.0] + [0, 0, 1.0]
    n = det.normal.numpy()
    d[:100] -= (d[:100] @ n)[:, None] * n  # parallel to the plane
    o[100:200] = det.center.numpy() + np.cross(n, g.normal(size=(100, 3)))  # on it, leaving it
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    rays = Rays(torch.tensor(o), torch.tensor(d))
    ref, got = both(monkeypatch, lambda: det.intersect(rays))
    assert calls["plane_hits"] == 1
    for field in ("mask", "front", "index"):
        assert torch.equal(getattr(ref, field), getattr(got, field)), field
    assert torch.allclose(ref.point, got.point, rtol=0, atol=1e-12)
    assert torch.equal(torch.isinf(ref.t), torch.isinf(got.t))
    t = ((det.center.numpy() - o) @ n) / (d @ n)
    local = o + t[:, None] * d - det.center.numpy()
    inside = ((np.abs(local @ det.right.numpy()) <= 20.0) & (np.abs(local @ det.up.numpy()) <= 15.0) & (t > 1e-9))
    assert not got.mask[:100].any()  # parallel
    # (the starts on the plane are off it by their rounding: within it, either answer is
    # right, and the two paths give the same one, above)
    assert np.array_equal(got.mask.numpy()[200:], inside[200:]) and inside[200:].sum() > 500
    inside[:200] = False
    np.testing.assert_allclose(got.t.numpy()[inside], t[inside], rtol=1e-13)
    assert float(got.residual) <= 1e-13 * 50


@pytest.mark.parametrize("aperture", ["none", "circle", "stop", "annulus", "rectangle", "openings"])
def test_compiled_plane_hits_equal_the_torch_path_and_the_closed_form(monkeypatch, aperture):
    """A tilted plane with each kind of aperture: the compiled hits (the plane in one loop,
    the aperture's test in torch) equal `Plane.intersect`'s torch path, on rays parallel
    to it, starting on it (and leaving it), and landing in and out of the aperture; and t
    = n . (p - o) / (n . d) in float64 where they hit."""
    from core.surfaces import Circular, Openings, Plane, Rectangular
    shapes = {"none": None, "circle": Circular(6.0), "stop": Circular(6.0, outside=True),
              "annulus": Circular(6.0, inner=2.0), "rectangle": Rectangular(10.0, 4.0),
              "openings": Openings([(Circular(2.0), (-4.0, 0.0)), (Rectangular(3.0, 3.0), (4.0, 1.0))], outside=True)}
    plane = Plane([0.5, -1.0, 20.0], [0.1, 0.2, -1.0], shapes[aperture])
    g = np.random.default_rng(7)
    m = 6000
    o = np.stack((g.uniform(-12, 12, m), g.uniform(-12, 12, m), g.uniform(-5, 5, m)), 1)
    d = g.normal(size=(m, 3)) * [0.3, 0.3, 1.0] + [0, 0, 1.0]
    n = plane.normal.numpy()
    d[:100] -= (d[:100] @ n)[:, None] * n  # parallel
    o[100:300] = plane.point.numpy() + np.cross(n, g.normal(size=(200, 3)))  # on the plane
    d[100:200] *= -1  # (half of them away from it)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    rays = Rays(torch.tensor(o), torch.tensor(d))
    leaving = torch.full((m,), -1, dtype=torch.long)
    leaving[100:300] = 0  # the starts on it leave it
    for leave in (None, leaving):
        ref, got = both(monkeypatch, lambda: plane.intersect(rays, leave))
        for field in ("mask", "front", "index"):
            assert torch.equal(getattr(ref, field), getattr(got, field)), field
        assert torch.equal(torch.isinf(ref.t), torch.isinf(got.t))
        near = (ref.t < 1e6).unsqueeze(-1) | ~ref.mask.unsqueeze(-1)  # (a parallel ray off by rounding: t ~ 1e15)
        assert torch.allclose(torch.where(near, ref.point, 0.0), torch.where(near, got.point, 0.0), rtol=0, atol=1e-12)
        hit = got.mask.numpy() & (got.t.numpy() < 1e6)
        assert 100 < hit.sum() < m - 500 or aperture == "none"
        t = ((plane.point.numpy() - o) @ n) / (d @ n)
        np.testing.assert_allclose(got.t.numpy()[hit], t[hit], rtol=1e-12)
        assert not hit[:100].any()  # parallel: a miss, or a hit as far as rounding sends it
        if leave is not None:
            assert not hit[100:300].any()


def test_the_built_in_achromat_scene_traces_the_same_with_the_loops(monkeypatch, calls):
    """The `achromat` scene (a stop, the lens, a bench, the detector; three wavelengths)
    with 150,000 rays: the same trace with the loops as without."""
    from odak_blender.pipeline import _load, resolve_scene
    scene = _load(resolve_scene("achromat"), 50000)
    ref, got = both(monkeypatch, lambda: trace(scene, dtype=F64, keep_paths=500))
    assert calls["front"] and calls["onward"] and calls["plane_hits"] and calls["splat"] and calls["plane_surface"]
    assert ref.stats["absorbed_rays"] > 0 and ref.stats["detected_rays"] > 0
    assert_same_trace(ref, got)


def test_compiled_splat_keeps_power_and_first_moment(monkeypatch, calls):
    """The bilinear splat of points inside the outer pixel centres keeps each point's
    power and puts the image's power-weighted centroid exactly at the points' (pixel
    units); per wavelength group too; and equals the torch splat."""
    det = Detector([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [10.0, 8.0], (20, 16))
    g = np.random.default_rng(5)
    m = 20000
    x, y = g.uniform(-4.7, 4.7, m), g.uniform(-3.7, 3.7, m)
    points = torch.tensor(np.stack((x, y, np.zeros(m)), 1))
    power = torch.tensor(g.uniform(0.1, 1.0, m))
    group = torch.tensor(g.integers(0, 3, m))
    ref, got = both(monkeypatch, lambda: det.splat(points, power, group, 3))
    assert calls["splat"] == 1
    assert torch.allclose(ref, got, rtol=1e-12, atol=1e-14)
    column = (x / 10.0 + 0.5) * 20 - 0.5
    row = (0.5 - y / 8.0) * 16 - 0.5
    rows, columns = np.meshgrid(np.arange(16), np.arange(20), indexing="ij")
    for k in range(3):
        pick = group.numpy() == k
        p = power.numpy()[pick]
        image = got[k].numpy()
        assert image.sum() == pytest.approx(p.sum(), rel=1e-13)
        assert (image * columns).sum() / image.sum() == pytest.approx((p * column[pick]).sum() / p.sum(), rel=1e-12)
        assert (image * rows).sum() / image.sum() == pytest.approx((p * row[pick]).sum() / p.sum(), rel=1e-12)


def test_without_numba_everything_runs_in_torch(monkeypatch):
    """`available()` False (numba missing): the same trace, no compiled loop called."""
    scene = Scene([], [test_lens.make_lens(test_lens.ACHROMAT)], test_lens.detector_at(60.0))
    o, d = wide_rays(3000, seed=1, spread=10.0, angle=0.05)
    rays = Rays(torch.tensor(o), torch.tensor(d), wavelength=torch.full((3000,), 587.6, dtype=F64))
    monkeypatch.setattr(compiled, "FROM_RAYS", 0)
    fast = trace(scene, rays=rays, dtype=F64)
    monkeypatch.setattr(compiled, "_k", False)
    assert not compiled.available()
    monkeypatch.setattr(compiled, "front", None)  # (would raise if called)
    slow = trace(scene, rays=rays, dtype=F64)
    assert_same_trace(fast, slow, paths=False)


def test_small_traces_stay_in_torch(calls, monkeypatch):
    """Under FROM_RAYS rays the loops are not used (numba's first import costs more)."""
    monkeypatch.setattr(compiled, "FROM_RAYS", 1 << 14)
    scene = Scene([], [test_lens.make_lens(test_lens.ACHROMAT)], test_lens.detector_at(60.0))
    o, d = test_lens.fan(test_lens.HEIGHTS)
    test_lens.run(scene, o, d, test_lens.ref.D_LINE, F64)
    assert sum(calls.values()) == 0
    assert math.isfinite(compiled.FROM_RAYS)
