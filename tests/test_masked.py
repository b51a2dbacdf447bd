"""The masked trace loop (`core.tracer.Tracer.run_masked`, the loop of a CUDA trace): the
same images, statistics, kept paths and gradients as the compacting loop (`Tracer.run`,
an independent implementation: rays dropped as they finish, each element tested only
against the rays that may reach it, lenses traced surface after surface in one bounce),
and no host synchronisation inside a bounce, counted on the CPU by `core.syncs.CountSyncs`
(the operations that make the host wait for a CUDA device). Then the same on CUDA where
one is present."""
import os

import pytest
import torch

from core import tracer as tracer_module
from core.detector import Detector
from core.elements import Element, IdealLens, Lens, Stop
from core.scene import Scene, trace
from core.scene_file import load_scene
from core.sources import CollimatedSource, ConeSource, PointSource
from core.surfaces import Plane, Sphere
from core.syncs import CountSyncs, counting

SCENES = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "odak_blender", "scenes")
SAME = ("rays", "chunk", "emitted_power", "detected_power", "absorbed_power", "escaped_power", "lost_power",
        "detected_rays", "absorbed_rays", "escaped_rays", "lost_rays", "tir_rays", "image_power")


def bench(fresnel=False, mode="roulette", absorption=False, radius=None, tilt=0.17):
    """A collimated beam and a wide cone through a stop, a glass ball, a cemented doublet, a
    steep meniscus (total internal reflection inside it for the cone's outer rays, and
    its edge), an ideal lens and a tilted mirror that sends the light back through the
    ideal lens onto a detector beside the beam: every analytic surface and interaction
    of the core, with rays of many bounces."""
    beam = CollimatedSource([0, 0, -40], [0, 0, 1], size=(9.0, 9.0), rays=2500, wavelength=550.0)
    cone = ConeSource([0, 0.5, -45], [0, 0, 1], half_angle=12.0, rays=900, wavelength=486.1)
    stop = Stop("stop", [0, 0, -30], [0, 0, 1], diameter=8.0)
    ball = Element("ball", Sphere([0, 0, -20], 3.0), "refract", material=1.7)
    r0 = torch.tensor(40.0, dtype=torch.float64) if radius is None else radius
    doublet = Lens("doublet", surfaces=[{"radius": r0}, {"radius": -25.0}, {"radius": -120.0, "conic": -0.5}],
                   thickness=[5.0, 2.0], glass=["N-BK7", "N-SF5"], diameter=14.0, position=(0, 0, -5))
    meniscus = Lens("meniscus", surfaces=[{"radius": 9.0}, {"radius": 5.5}], thickness=[4.0], glass=["N-SF11"],
                    diameter=10.5, position=(0, 0, 4))
    ideal = IdealLens("ideal", [0, 0, 16], [0, 0, 1], focal_length=60.0, diameter=40.0)
    tilt = torch.as_tensor(tilt, dtype=torch.float64)
    normal = torch.stack((torch.zeros_like(tilt), torch.sin(tilt), -torch.cos(tilt)))  # faces the light, tilted about x
    mirror = Element("mirror", Plane(torch.tensor([0.0, 0.0, 40.0], dtype=torch.float64), normal), "reflect")
    detector = Detector([0, 14, 20], [0, 0, 1], [12.0, 12.0], (48, 48))
    return Scene([beam, cone], [stop, ball, doublet, meniscus, ideal, mirror], detector, fresnel=fresnel,
                 fresnel_mode=mode, absorption=absorption, max_bounces=24)


def both(scene, **kw):
    return trace(scene, masked=False, **kw), trace(scene, masked=True, **kw)


def assert_same(a, b, rel=1e-12):
    scale = a.image.abs().max()
    assert scale > 0
    assert float((a.image - b.image).abs().max() / scale) <= rel
    for key in SAME:
        if key in a.stats:
            assert b.stats[key] == pytest.approx(a.stats[key], rel=rel, abs=1e-15), key
    assert b.stats["power_balance_error"] < max(rel, 1e-12)
    if a.paths is not None:  # (the same segments; in the order of the bounces both ways)
        assert len(a.paths) == len(b.paths) > 0
        key_a = sorted(zip(a.paths.ray.tolist(), a.paths.end.tolist()))
        key_b = sorted(zip(b.paths.ray.tolist(), b.paths.end.tolist()))
        for (ra, ea), (rb, eb) in zip(key_a, key_b):
            assert ra == rb and eb == pytest.approx(ea, rel=max(1e-9, rel), abs=max(1e-9, 100 * rel))


def test_bench_scene_is_the_stiff_case_it_claims():
    """The bench scene exercises what it should: total internal reflection in the ball,
    rays stopped, absorbed on the lens edge or escaping, several bounces."""
    result = trace(bench(), dtype=torch.float64, masked=False)
    s = result.stats
    assert s["tir_rays"] > 0 and s["absorbed_rays"] > 0 and s["escaped_rays"] > 0 and s["detected_rays"] > 100
    assert s["bounces"] >= 6


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_masked_equals_compacting_loop(dtype):
    a, b = both(bench(), dtype=dtype, keep_paths=40)
    assert_same(a, b, rel=1e-12 if dtype == torch.float64 else 1e-4)  # (float32: the lens traced two ways, rounded apart)


def test_masked_fresnel_weight_and_absorption():
    a, b = both(bench(fresnel=True, mode="weight", absorption=True), dtype=torch.float64)
    assert a.stats["reflected_power"] > 0 and a.stats["absorbed_power"] > 0
    assert_same(a, b)
    assert b.stats["reflected_power"] == pytest.approx(a.stats["reflected_power"], rel=1e-12)


def test_masked_fresnel_roulette_keeps_the_balance():
    """The roulette draws one number per ray in both loops, over different sets of rays: the
    results differ by the noise, and each balances its power exactly."""
    a, b = both(bench(fresnel=True), dtype=torch.float64)
    for r in (a, b):
        assert r.stats["fresnel_reflected_rays"] > 0
        assert r.stats["power_balance_error"] < 1e-12
    assert b.stats["detected_power"] == pytest.approx(a.stats["detected_power"], rel=0.05)


@pytest.mark.parametrize("name", ["achromat", "default", "freeform", "double-slit"])
def test_masked_equals_compacting_loop_on_builtin_scenes(name):
    scene = load_scene(os.path.join(SCENES, f"{name}.toml"))
    for source in scene.sources:  # (fewer rays: the comparison is ray by ray)
        source.set_count(min(source.emitted(), 20000 if scene.coherent else 3000))
    a, b = both(scene, dtype=torch.float64, keep_paths=30)
    assert_same(a, b)
    if scene.coherent:
        (wa, fa), (wb, fb) = next(iter(a.fields.items())), next(iter(b.fields.items()))
        assert wa == wb and float((fa - fb).abs().max() / fa.abs().max()) < 1e-12


def test_masked_gradients_equal_compacting_loop():
    """d(spot second moment)/d(first radius, mirror tilt) through both loops, and against a
    central difference (float64)."""
    def loss(radius, tilt, masked):
        result = trace(bench(radius=radius, tilt=tilt), dtype=torch.float64, masked=masked)
        image = result.image
        h, w = image.shape
        y, x = torch.meshgrid(torch.arange(h, dtype=image.dtype), torch.arange(w, dtype=image.dtype), indexing="ij")
        return (image * ((x - w / 2) ** 2 + (y - h / 2) ** 2)).sum()

    grads = []
    for masked in (False, True):
        radius = torch.tensor(40.0, dtype=torch.float64, requires_grad=True)
        tilt = torch.tensor(0.01, dtype=torch.float64, requires_grad=True)
        value = loss(radius, tilt, masked)
        value.backward()
        assert torch.isfinite(radius.grad) and torch.isfinite(tilt.grad)
        grads.append((float(value.detach()), float(radius.grad), float(tilt.grad)))
    (va, ra, ta), (vb, rb, tb) = grads
    assert vb == pytest.approx(va, rel=1e-12)
    assert rb == pytest.approx(ra, rel=1e-9, abs=1e-12) and tb == pytest.approx(ta, rel=1e-9)
    h = 1e-5
    with torch.no_grad():
        r = torch.tensor(40.0, dtype=torch.float64)
        fd_tilt = (loss(r, torch.tensor(0.01 + h, dtype=torch.float64), True)
                   - loss(r, torch.tensor(0.01 - h, dtype=torch.float64), True)) / (2 * h)
        fd_radius = (loss(r + 1e-3, torch.tensor(0.01, dtype=torch.float64), True)
                     - loss(r - 1e-3, torch.tensor(0.01, dtype=torch.float64), True)) / 2e-3
    assert tb == pytest.approx(float(fd_tilt), rel=1e-3)
    assert rb == pytest.approx(float(fd_radius), rel=1e-2, abs=1e-6 * abs(float(fd_tilt)))


def count_bounce_syncs(scene, **kw):
    """The host synchronisations inside `Tracer.run_masked` over one trace."""
    with counting(tracer_module.Tracer, "run_masked", keep_stacks=True) as counted:
        result = trace(scene, masked=True, **kw)
    return result, counted


def test_masked_loop_reads_the_device_once_every_few_bounces():
    """Over every analytic surface and interaction (stop, glass ball, doublet, meniscus with
    total internal reflection and its edge, ideal lens, mirror, detector; Fresnel weights,
    absorption, kept paths): the only host reads inside the loop are its checks, once
    every SYNC_EVERY bounces, which rays are left."""
    every = tracer_module.SYNC_EVERY
    for scene in (bench(), bench(fresnel=True, mode="weight", absorption=True)):
        result, counted = count_bounce_syncs(scene, dtype=torch.float64, keep_paths=25)
        assert len(counted) == 1
        syncs = counted[0]
        bounces = result.stats["bounces"]
        assert bounces >= 6
        # the checks at bounce SYNC_EVERY, 2 SYNC_EVERY, ... up to the first after the last bounce with rays
        assert syncs.count == min((bounces + every) // every, (scene.max_bounces - 1) // every)
        assert dict(syncs.names) == {"nonzero": syncs.count}  # (which rays are left: the finished are dropped)
        assert all(frames[-1].endswith("run_masked") for _, frames in syncs.stacks)


def test_compacting_loop_reads_the_device_every_bounce():
    """The counter sees what the masked loop avoids: the compacting loop reads its masks
    in every bounce (the figure the masked loop is measured against)."""
    with counting(tracer_module.Tracer, "run") as counted:
        result = trace(bench(), dtype=torch.float64, masked=False)
    assert len(counted) == 1
    assert counted[0].count > 10 * result.stats["bounces"]


def test_count_syncs_sees_each_kind_of_read():
    x = torch.arange(6.0)
    with CountSyncs() as syncs:
        float(x.sum())
        bool((x > 2).any())
        x.nonzero()
        x[x > 2]
        torch.tensor([1.0, 2.0])
        x + 1  # not a read
        torch.where(x > 2, x, 0.0)  # nor this
    assert syncs.count == 5
    assert set(syncs.names) == {"_local_scalar_dense", "nonzero", "index", "lift_fresh"}


def test_point_source_into_a_sphere_from_inside_the_masked_loop():
    """Rays that start inside a glass ball and leave it (a start on no surface, then a
    self-hit guard on the way out), both loops."""
    source = PointSource([0, 0, 0], rays=500, wavelength=550.0)
    ball = Element("ball", Sphere([0, 0, 0], 5.0), "refract", material=1.5)
    detector = Detector([0, 0, 20], [0, 0, -1], [30.0, 30.0], (32, 32))
    scene = Scene([source], [ball], detector)
    a, b = both(scene, dtype=torch.float64)
    assert a.stats["detected_rays"] > 0
    assert_same(a, b)


cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine: the CUDA trace is "
                                                                 "checked where one is present")


@cuda
def test_cuda_trace_equals_cpu():
    scene = bench(fresnel=True, mode="weight", absorption=True)
    cpu = trace(scene, dtype=torch.float64, keep_paths=20)
    gpu = trace(scene, dtype=torch.float64, keep_paths=20, device="cuda")
    assert gpu.image.device.type == "cuda"
    assert float((gpu.image.cpu() - cpu.image).abs().max() / cpu.image.abs().max()) < 1e-10
    for key in SAME:
        if key in cpu.stats:
            assert gpu.stats[key] == pytest.approx(cpu.stats[key], rel=1e-10, abs=1e-14), key


@cuda
def test_cuda_masked_loop_never_waits_inside_a_bounce():
    """CUDA's own count: torch.cuda.set_sync_debug_mode("warn") warns at each synchronising
    call; inside the loop only its checks may."""
    import warnings

    scene = bench()
    trace(scene, dtype=torch.float64, device="cuda")  # (warm: the parameters' host copies are read once)
    torch.cuda.synchronize()
    seen, original = [], tracer_module.Tracer.run_masked

    def run(self, rays, max_bounces):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            torch.cuda.set_sync_debug_mode("warn")
            try:
                out = original(self, rays, max_bounces)
            finally:
                torch.cuda.set_sync_debug_mode(0)
        seen.extend(w for w in caught if "synchroniz" in str(w.message))
        return out

    tracer_module.Tracer.run_masked = run
    try:
        result = trace(scene, dtype=torch.float64, device="cuda")
    finally:
        tracer_module.Tracer.run_masked = original
    every = tracer_module.SYNC_EVERY
    assert len(seen) == min((result.stats["bounces"] + every) // every, (scene.max_bounces - 1) // every)


@cuda
def test_cuda_gradients_equal_cpu():
    grads = []
    for device in ("cpu", "cuda"):
        radius = torch.tensor(40.0, dtype=torch.float64, requires_grad=True)
        result = trace(bench(radius=radius), dtype=torch.float64, device=device)
        result.image.pow(2).sum().backward()
        grads.append(float(radius.grad))
    assert grads[1] == pytest.approx(grads[0], rel=1e-9)


def test_masked_loop_with_the_torch_bvh_equals_embree():
    """The mesh search a CUDA trace uses (the torch BVH) in the masked loop, against Embree
    in the compacting loop, on the built-in default scene (a glass prism, a mirror and a
    table as meshes, and a ball lens)."""
    from core.surfaces.mesh import Mesh

    scene = load_scene(os.path.join(SCENES, "default.toml"))
    a = trace(scene, dtype=torch.float64, masked=False)
    meshes = [e.surface for e in scene.elements if isinstance(e.surface, Mesh)]
    assert meshes
    for mesh in meshes:
        mesh.backend = "torch"
    b = trace(scene, dtype=torch.float64, masked=True)
    assert_same(a, b)


def test_masked_asphere_reads_its_convergence_once_a_bounce():
    """An aspheric singlet (Newton's iteration, `core.surfaces.sag`): the same trace in both
    loops; inside the masked loop the iteration reads its convergence once every
    CHECK_EVERY steps, so once per asphere and bounce where it converges within them."""
    from core.surfaces import sag

    beam = CollimatedSource([0, 0, -10], [0, 0, 1], size=(16.0, 16.0), rays=1600, wavelength=587.6)
    lens = Lens("asphere", surfaces=[{"radius": 30.0, "conic": -0.6, "aspheric": [2e-6, -1e-9]}, {"radius": -80.0}],
                thickness=[6.0], glass=["N-BK7"], diameter=20.0)
    detector = Detector([0, 0, 50], [0, 0, -1], [8.0, 8.0], (40, 40))
    scene = Scene([beam], [lens], detector)
    a, b = both(scene, dtype=torch.float64)
    assert_same(a, b)
    result, counted = count_bounce_syncs(scene, dtype=torch.float64)
    syncs, bounces = counted[0], result.stats["bounces"]
    every = tracer_module.SYNC_EVERY
    checks = min((bounces + every) // every, (scene.max_bounces - 1) // every)
    newton = syncs.names["_local_scalar_dense"]
    assert dict(syncs.names) == {"nonzero": checks, "_local_scalar_dense": newton}
    iterations = min(checks * every, scene.max_bounces)  # (the loop runs on to its next check)
    assert 1 <= newton <= iterations and all(f[-1].endswith(("run_masked", "_newton")) for _, f in syncs.stacks)
    assert sag.NEWTON_STEPS // sag.CHECK_EVERY >= 1


def test_masked_coherent_binning_with_a_mirror():
    """Lloyd's mirror binned (the direct and reflected waves on one detector, the mirror's pi,
    the tubes' growth): the complex field of both loops, float64."""
    from core.surfaces import Rectangular

    source = ConeSource([0.0, 0.5, 0.0], [0.0, -0.005, 1.0], half_angle=0.3, rays=20_000, wavelength=632.8)
    mirror = Element("mirror", Plane([0.0, 0.0, 75.0], [0.0, 1.0, 0.0], aperture=Rectangular(4.0, 50.0),
                                     up=[0.0, 0.0, 1.0]), "reflect")
    detector = Detector([0.0, 0.25, 100.0], [0.0, 0.0, -1.0], [0.04, 0.5], (4, 50), up=[0.0, 1.0, 0.0], field="binning")
    scene = Scene([source], [mirror], detector, coherent=True)
    a, b = both(scene)
    assert a.stats["field"] == "binning"
    assert_same(a, b)
    fa, fb = a.field, b.field
    assert float((fa - fb).abs().max() / fa.abs().max()) < 1e-12
