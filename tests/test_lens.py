"""Real lenses (core.elements.Lens, Stop, paraxial) against an independent float64 NumPy
sequential ray tracer (tests/lens_reference.py: closed-form sphere intersections, Snell's
law in vector form, Sellmeier indices typed in from the SCHOTT datasheets), the thick-lens
formula, a y-nu paraxial trace written here, and Snell's law in angle form.
"""
import math

import numpy as np
import pytest
import torch

import lens_reference as ref
from core import materials
from core import raytracing as rt
from core.detector import Detector
from core.elements import Lens, Stop, paraxial
from core.ray import Rays
from core.scene import Scene, trace
from core.scene_file import SceneFileError, load_scene
from core.surfaces import Sphere
from reference import EPS, to64

F64 = torch.float64
WAVELENGTHS = [ref.F_LINE, ref.D_LINE, ref.C_LINE]
HEIGHTS = [0.0, 1.0, 3.0, 6.0, 9.0, 12.0]

SINGLET = dict(radii=[50.0, -50.0], thickness=[5.0], glass=["N-BK7"], diameter=25.0)
ACHROMAT = dict(radii=[33.3, -22.28, -291.07], thickness=[9.0, 2.5], glass=["N-BAF10", "N-SF6HT"], diameter=25.4)


def make_lens(spec, radii=None, conics=None):
    radii = spec["radii"] if radii is None else radii
    surfaces = [{"radius": r} if conics is None else {"radius": r, "conic": k} for r, k in
                zip(radii, conics or [0.0] * len(radii))]
    return Lens("lens", surfaces, spec["thickness"], spec["glass"], spec["diameter"], position=[0.0, 0.0, 0.0],
                axis=[0.0, 0.0, 1.0])


def indices(spec, wavelength):
    return [1.0] + [ref.sellmeier_index(g, wavelength) for g in spec["glass"]] + [1.0]


def fan(heights, z=-10.0, skew=0.0):
    """Rays parallel to the axis at the given heights along y (and a skew x offset)."""
    h = np.asarray(heights, np.float64)
    o = np.stack((np.full_like(h, skew), h, np.full_like(h, z)), 1)
    d = np.tile([0.0, 0.0, 1.0], (len(h), 1))
    return o, d


def oblique(heights, angle_deg, z=-10.0):
    """Skew rays: offsets along x and y, tilted in the x-z and y-z planes."""
    h = np.asarray(heights, np.float64)
    a = math.radians(angle_deg)
    o = np.stack((0.37 * h, 0.8 * h, np.full_like(h, z)), 1)
    d = np.tile([math.sin(a) * 0.6, -math.sin(a) * 0.8, math.cos(a)], (len(h), 1))
    return o, d


def run(scene, o, d, wavelength, dtype, **kw):
    m = len(o)
    wl = torch.full((m,), float(wavelength), dtype=dtype) if wavelength is not None else None
    rays = Rays(torch.tensor(o, dtype=dtype), torch.tensor(d, dtype=dtype), wavelength=wl,
                power=torch.full((m,), 1.0, dtype=dtype))
    return trace(scene, rays=rays, dtype=dtype, keep_paths=m, **kw)


def path_points(result, m):
    """Per emitted ray, the end points of its segments in order `[k, 3]` (float64)."""
    ends, ids = to64(result.paths.end), result.paths.ray.numpy()
    return [ends[ids == i] for i in range(m)]


def detector_at(z, size=200.0):
    return Detector([0.0, 0.0, z], [0.0, 0.0, -1.0], [size, size], (8, 8))


# ----------------------------------------------------------------------------- real-ray intercepts
@pytest.mark.parametrize("spec", [SINGLET, ACHROMAT], ids=["singlet", "achromat"])
@pytest.mark.parametrize("wavelength", WAVELENGTHS, ids=["F", "d", "C"])
def test_real_ray_intercepts_match_a_sequential_trace(spec, wavelength):
    """Every surface intercept and the landing point on a detector at z = 60, for rays at
    heights 0..12 mm parallel to the axis and for skew rays at 4 degrees: float64 to 1e-10
    mm, float32 (the same scene traced in float32) to 1e-4 mm."""
    n = indices(spec, wavelength)
    surfaces = ref.lens_surfaces(spec["radii"], spec["thickness"], spec["diameter"])
    worst = {}
    for rays in (fan(HEIGHTS), oblique(HEIGHTS[:-1], 4.0)):
        o, d = rays
        expected, _, ok = ref.sequential(surfaces, n, o, d, z_image=60.0)
        assert ok.all()
        expected = np.stack(expected, 1)  # [m, surfaces + 1, 3]
        for dtype in (torch.float64, torch.float32):
            scene = Scene([], [make_lens(spec)], detector_at(60.0))
            result = run(scene, o, d, wavelength, dtype)
            assert result.paths.end.dtype == dtype
            assert result.stats["detected_rays"] == len(o)
            got = path_points(result, len(o))
            for i in range(len(o)):
                # segment ends: the surfaces in order, then the detector
                assert got[i].shape == (len(surfaces) + 1, 3), (i, got[i])
            err = np.abs(np.stack(got) - expected).max()
            worst[dtype] = max(worst.get(dtype, 0.0), err)
    print(f"\n{len(spec['radii']) - 1}-glass lens at {wavelength} nm: max intercept error float64 {worst[F64]:.3g} mm, "
          f"float32 {worst[torch.float32]:.3g} mm")
    assert worst[F64] <= 1e-10
    assert worst[torch.float32] <= 1e-4


def test_rays_outside_the_diameter_miss_the_lens():
    """Parallel rays just inside the clear radius refract; just outside they pass straight."""
    spec = ACHROMAT
    R = spec["diameter"] / 2
    o, d = fan([R - 1e-6, R + 1e-6, 13.5])
    result = run(Scene([], [make_lens(spec)], detector_at(60.0)), o, d, ref.D_LINE, F64)
    got = path_points(result, 3)
    assert len(got[0]) == 4  # three surfaces and the detector
    expected, _, ok = ref.sequential(ref.lens_surfaces(spec["radii"], spec["thickness"], spec["diameter"]),
                                     indices(spec, ref.D_LINE), o[:1], d[:1], z_image=60.0)
    assert ok.all() and np.abs(got[0] - np.stack(expected, 1)[0]).max() <= 1e-9
    for i in (1, 2):
        assert len(got[i]) == 1  # straight to the detector
        np.testing.assert_allclose(got[i][0], [0.0, o[i, 1], 60.0], rtol=0, atol=1e-12)


# ----------------------------------------------------------------------------- first order
def test_thick_singlet_efl_bfl_f_number_match_the_thick_lens_formula():
    for spec, glass in ((SINGLET, "N-BK7"), (dict(radii=[40.0, 120.0], thickness=[8.0], glass=["N-BAF10"], diameter=30.0), "N-BAF10"),
                        (dict(radii=[-60.0, 35.0], thickness=[3.0], glass=["N-SF6HT"], diameter=20.0), "N-SF6HT")):
        for wavelength in WAVELENGTHS:
            n = float(ref.sellmeier_index(glass, wavelength))
            R1, R2 = spec["radii"]
            t = spec["thickness"][0]
            power = (n - 1) * (1 / R1 - 1 / R2 + (n - 1) * t / (n * R1 * R2))
            f = 1 / power
            bfl = f * (1 - (n - 1) * t / (n * R1))
            got = paraxial(make_lens(spec), wavelength)
            assert float(got["efl"]) == pytest.approx(f, rel=1e-12)
            assert float(got["bfl"]) == pytest.approx(bfl, rel=1e-12)
            assert float(got["f_number"]) == pytest.approx(f / spec["diameter"], rel=1e-12)


@pytest.mark.parametrize("wavelength", WAVELENGTHS, ids=["F", "d", "C"])
def test_achromat_efl_matches_a_paraxial_trace(wavelength):
    n = indices(ACHROMAT, wavelength)
    efl, bfl = ref.paraxial_trace(ACHROMAT["radii"], ACHROMAT["thickness"], n)
    got = paraxial(make_lens(ACHROMAT), wavelength)
    assert float(got["efl"]) == pytest.approx(efl, rel=1e-12)
    assert float(got["bfl"]) == pytest.approx(bfl, rel=1e-12)
    assert float(got["f_number"]) == pytest.approx(efl / ACHROMAT["diameter"], rel=1e-12)


@pytest.mark.parametrize("spec", [SINGLET, ACHROMAT], ids=["singlet", "achromat"])
@pytest.mark.parametrize("wavelength", WAVELENGTHS, ids=["F", "d", "C"])
def test_small_height_real_rays_cross_the_axis_at_the_paraxial_focus(spec, wavelength):
    """A real ray at h = 1e-3 mm leaves the last surface towards the paraxial focus: its axis
    crossing lies at BFL (from the y-nu trace here) behind the last vertex, to 1e-6."""
    n = indices(spec, wavelength)
    _, bfl = ref.paraxial_trace(spec["radii"], spec["thickness"], n)
    o, d = fan([1e-3, -1e-3])
    result = run(Scene([], [make_lens(spec)], detector_at(bfl + sum(spec["thickness"]) + 20.0)), o, d, wavelength, F64)
    ends = path_points(result, 2)
    last_vertex = sum(spec["thickness"])
    for i in range(2):
        p0, p1 = ends[i][-2], ends[i][-1]  # on the last surface, on the detector
        z_cross = p0[2] - p0[1] * (p1[2] - p0[2]) / (p1[1] - p0[1])
        assert z_cross - last_vertex == pytest.approx(bfl, rel=1e-6)


# ----------------------------------------------------------------------------- interfaces
@pytest.mark.parametrize("wavelength", WAVELENGTHS, ids=["F", "d", "C"])
def test_cemented_interface_obeys_snell(wavelength):
    """At the N-BAF10 -> N-SF6HT interface (radius -22.28 at z = 9) of the achromat:
    n1 sin(i) = n2 sin(t) with both indices from the Sellmeier coefficients typed in, the
    refracted ray in the plane of incidence, on the far side of the surface."""
    n1, n2 = ref.sellmeier_index("N-BAF10", wavelength), ref.sellmeier_index("N-SF6HT", wavelength)
    o, d = oblique([2.0, 5.0, 8.0, 10.0, 11.0], 6.0)
    o2, d2 = fan([2.0, 5.0, 8.0, 10.0, 11.0, 12.0])
    o, d = np.concatenate((o, o2)), np.concatenate((d, d2))
    result = run(Scene([], [make_lens(ACHROMAT)], detector_at(60.0)), o, d, wavelength, F64)
    pts = path_points(result, len(o))
    centre = np.array([0.0, 0.0, 9.0 - 22.28])
    for p in pts:
        a, b, c = p[0], p[1], p[2]  # on surface 0, on the interface, on surface 2
        assert abs(np.linalg.norm(b - centre) - 22.28) <= 1e-12
        d_in, d_out = (b - a) / np.linalg.norm(b - a), (c - b) / np.linalg.norm(c - b)
        normal = (b - centre) / np.linalg.norm(b - centre)
        sin_i, sin_t = np.linalg.norm(np.cross(d_in, normal)), np.linalg.norm(np.cross(d_out, normal))
        assert abs(n1 * sin_i - n2 * sin_t) <= 1e-12
        assert abs(np.dot(np.cross(d_in, normal), d_out)) <= 1e-12  # coplanar
        assert np.sign(np.dot(d_in, normal)) == np.sign(np.dot(d_out, normal))
        assert sin_t < sin_i or sin_i < 1e-15  # into the denser glass: towards the normal


# ----------------------------------------------------------------------------- stops and edges
def test_stop_absorbs_outside_its_opening_and_passes_inside():
    """A stop of diameter 10 at z = -5 before the achromat: rays with |h| > 5 are absorbed
    at the stop (counted), the others go on through the lens as the sequential trace says."""
    heights = [0.0, 1.0, 3.0, 4.9, 5.1, 6.0, 9.0, 12.0, -4.0, -7.0]
    o, d = fan(heights)
    stop = Stop("stop", [0.0, 0.0, -5.0], [0.0, 0.0, 1.0], diameter=10.0)
    result = run(Scene([], [stop, make_lens(ACHROMAT)], detector_at(60.0)), o, d, ref.D_LINE, F64)
    outside = np.abs(heights) > 5.0
    assert result.stats["absorbed_rays"] == int(outside.sum())
    assert result.stats["absorbed_power"] == pytest.approx(float(outside.sum()), rel=1e-15)
    assert result.stats["detected_rays"] == int((~outside).sum())
    assert result.stats["power_balance_error"] < 1e-12
    pts = path_points(result, len(o))
    expected, _, ok = ref.sequential(ref.lens_surfaces(ACHROMAT["radii"], ACHROMAT["thickness"], ACHROMAT["diameter"]),
                                     indices(ACHROMAT, ref.D_LINE), o, d, z_image=60.0)
    expected = np.stack(expected, 1)
    for i, out in enumerate(outside):
        if out:
            assert len(pts[i]) == 1
            np.testing.assert_allclose(pts[i][0], [0.0, heights[i], -5.0], atol=1e-12)
        else:
            assert len(pts[i]) == 4  # the stop's opening is not a hit: 3 surfaces + detector
            assert np.abs(pts[i] - expected[i]).max() <= 1e-10


def test_ray_entering_the_lens_edge_is_absorbed():
    """A ray along -x at z = 4 from x = 30 meets the edge cylinder of the achromat (radius
    12.7, spanning the rims z = 2.52 .. 11.22) at x = 12.7 and is absorbed there."""
    o = np.array([[30.0, 0.0, 4.0], [30.0, 3.0, 7.0]])
    d = np.array([[-1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    result = run(Scene([], [make_lens(ACHROMAT)], detector_at(60.0)), o, d, ref.D_LINE, F64)
    assert result.stats["absorbed_rays"] == 2
    assert result.stats["absorbed_power"] == pytest.approx(2.0, rel=1e-15)
    assert result.stats["detected_rays"] == 0 and result.stats["escaped_rays"] == 0
    pts = path_points(result, 2)
    for i in range(2):
        assert len(pts[i]) == 1
        x = math.sqrt(12.7 ** 2 - o[i, 1] ** 2)
        np.testing.assert_allclose(pts[i][0], [x, o[i, 1], o[i, 2]], atol=1e-12)


# ----------------------------------------------------------------------------- gradients
def spot_reference(r1, k1, heights, z_det, wavelength=ref.D_LINE):
    """Mean squared landing radius on the plane z_det (NumPy), rays outside the
    diameter passing straight."""
    n = [1.0, ref.sellmeier_index("N-BK7", wavelength), 1.0]
    surfaces = [ref.Surface(0.0, r1, k1, semi_diameter=12.5), ref.Surface(5.0, -50.0, semi_diameter=12.5)]
    o, d = fan(heights)
    inside = np.abs(np.asarray(heights)) <= 12.5
    pts, _, ok = ref.sequential(surfaces, n, o[inside], d[inside], z_image=z_det)
    assert ok.all()
    land = np.concatenate((pts[-1][:, :2], o[~inside, :2]))
    return float((land ** 2).sum(1).mean())


def spot_core(r1, k1, heights, z_det, wavelength=ref.D_LINE):
    lens = Lens("s", [{"radius": r1, "conic": k1}, {"radius": -50.0}], 5.0, "N-BK7", 25.0)
    o, d = fan(heights)
    result = run(Scene([], [lens], detector_at(z_det)), o, d, wavelength, F64)
    p = result.paths
    on = p.end[:, 2] == z_det
    assert int(on.sum()) == len(heights)
    land = p.end[on][:, :2]
    return (land * land).sum(1).mean()


def test_spot_size_gradients_match_finite_differences_with_rays_missing_the_aperture():
    """d(spot)/d(R1) and d(spot)/d(k1) of a singlet focusing a collimated beam wider than
    its diameter (4 of the rays miss it): autograd through Lens(surfaces=[{"radius": tensor,
    "conic": tensor}, ...]) against central differences of the NumPy trace, NaN-free."""
    heights = list(np.linspace(-14.0, 14.0, 29)) + [0.3, 7.7]
    z_det = 51.0
    r1 = torch.tensor(50.0, dtype=F64, requires_grad=True)
    k1 = torch.tensor(-0.3, dtype=F64, requires_grad=True)
    spot = spot_core(r1, k1, heights, z_det)
    assert float(spot.detach()) == pytest.approx(spot_reference(50.0, -0.3, heights, z_det), rel=1e-12)
    g_r, g_k = torch.autograd.grad(spot, [r1, k1])
    assert torch.isfinite(g_r) and torch.isfinite(g_k)
    h = 1e-3
    fd_r = (spot_reference(50.0 + h, -0.3, heights, z_det) - spot_reference(50.0 - h, -0.3, heights, z_det)) / (2 * h)
    fd_k = (spot_reference(50.0, -0.3 + h, heights, z_det) - spot_reference(50.0, -0.3 - h, heights, z_det)) / (2 * h)
    print(f"\nd spot/d R1: autograd {float(g_r):.12g}, finite differences {fd_r:.12g}; "
          f"d spot/d k1: autograd {float(g_k):.12g}, finite differences {fd_k:.12g}")
    assert float(g_r) == pytest.approx(fd_r, rel=1e-6)
    assert float(g_k) == pytest.approx(fd_k, rel=1e-6)


def test_gradients_are_nan_free_when_all_but_one_ray_misses():
    r1 = torch.tensor(50.0, dtype=F64, requires_grad=True)
    k1 = torch.tensor(0.0, dtype=F64, requires_grad=True)
    heights = [5.0, 13.0, 20.0, -30.0, 12.5 + 1e-9]
    spot = spot_core(r1, k1, heights, 51.0)
    g = torch.autograd.grad(spot, [r1, k1])
    assert all(bool(torch.isfinite(x)) for x in g)
    fd = (spot_reference(50.0 + 1e-3, 0.0, heights, 51.0) - spot_reference(50.0 - 1e-3, 0.0, heights, 51.0)) / 2e-3
    assert float(g[0]) == pytest.approx(fd, rel=1e-6)


# ----------------------------------------------------------------------------- scene files
LENS_FILE = """\
[[source]]
type = "collimated"
center = [0.0, 0.0, -20.0]
direction = [0.0, 0.0, 1.0]
size = [2.0, 2.0]
rays = 16
wavelength = 587.5618

[[element]]
name = "lens"
shape = "lens"
surfaces = {surfaces}
thickness = {thickness}
glass = {glass}
diameter = {diameter}
position = [0.0, 0.0, 0.0]
axis = {axis}
"""


def lens_file(tmp_path, surfaces="[{ radius = 50.0 }, { radius = -50.0 }]", thickness="5.0", glass='"N-BK7"',
              diameter="25.0", axis="[0.0, 0.0, 1.0]", extra=""):
    path = tmp_path / "lens.toml"
    path.write_text(extra + LENS_FILE.format(surfaces=surfaces, thickness=thickness, glass=glass, diameter=diameter, axis=axis))
    return path


def test_a_good_lens_file_loads(tmp_path):
    scene = load_scene(lens_file(tmp_path))
    lens = scene.elements[0]
    assert isinstance(lens, Lens) and [g.name for g in lens.glasses] == ["N-BK7"]
    n = float(ref.sellmeier_index("N-BK7", ref.D_LINE))
    f = 1 / ((n - 1) * (1 / 50 + 1 / 50 - (n - 1) * 5 / (n * 2500)))
    assert float(paraxial(lens)["efl"]) == pytest.approx(f, rel=1e-12)


@pytest.mark.parametrize("change, key, fragment", [
    # surfaces 50 / -50 over a diameter of 25 have sags 1.6 and -1.6 at the rim: a 2 mm
    # centre thickness leaves them crossing inside the diameter
    (dict(thickness="2.0"), "element[0].thickness", "cross"),
    # k = 5 on R = -10: 1 - (1 + k) c^2 r^2 < 0 beyond r = 4.08, inside the 12.5 aperture
    (dict(surfaces="[{ radius = 50.0 }, { radius = -10.0, conic = 5.0 }]", thickness="10.0"), "element[0].surfaces[1]", "aperture"),
    (dict(thickness="[5.0, 2.0]"), "element[0].thickness", "1 centre thickness"),
    (dict(surfaces="[{ radius = 33.3 }, { radius = -22.28 }, { radius = -291.07 }]", thickness="[9.0]"), "element[0].thickness", "2 centre"),
    (dict(surfaces="[{ radius = 33.3 }, { radius = -22.28 }, { radius = -291.07 }]", thickness="[9.0, 2.5]", glass='["N-BAF10"]',
          diameter="25.4"), "element[0].glass", "2 glass"),
    (dict(surfaces="[{ radius = 33.3 }, { radius = -22.28 }, { radius = -291.07 }]", thickness="[9.0, 2.5]",
          glass='["N-BAF10", "N-SF6HTX"]', diameter="25.4"), "element[0].glass[1]", "N-SF6HTX"),
    (dict(glass='"NBK-7-NOPE"'), "element[0].glass", "NBK-7-NOPE"),
    (dict(surfaces="[{ radius = 50.0, conik = 1.0 }, { radius = -50.0 }]"), "element[0].surfaces[0].conik", "unknown key"),
])
def test_lens_file_errors_name_the_key(tmp_path, change, key, fragment):
    with pytest.raises(SceneFileError) as info:
        load_scene(lens_file(tmp_path, **change))
    message = str(info.value)
    assert key in message, message
    assert fragment in message, message


def test_stop_file_counts_absorbed_rays(tmp_path):
    path = tmp_path / "stop.toml"
    path.write_text("""\
[[source]]
type = "collimated"
center = [0.0, 0.0, -20.0]
direction = [0.0, 0.0, 1.0]
size = [20.0, 0.0]
rays = 20

[[element]]
name = "stop"
shape = "stop"
center = [0.0, 0.0, 0.0]
normal = [0.0, 0.0, 1.0]
diameter = 8.0

[detector]
center = [0.0, 0.0, 10.0]
normal = [0.0, 0.0, -1.0]
size = [40.0, 40.0]
""")
    scene = load_scene(path)
    result = trace(scene, dtype=F64)
    x = (np.arange(20) + 0.5) / 20 * 20.0 - 10.0  # the source's grid across its width
    outside = int((np.abs(x) > 4.0).sum())
    assert result.stats["absorbed_rays"] == outside and result.stats["detected_rays"] == 20 - outside


# ----------------------------------------------------------------------------- numbers that hold
@pytest.mark.parametrize("glass", ['"N-BK7"', "1.7"])
def test_tilted_plate_lateral_shift_from_a_scene_file(tmp_path, glass):
    """A plate of thickness 10 tilted by 30 degrees (a lens with two flat surfaces and a
    tilted axis), loaded from TOML: the lateral shift of a collimated beam is
    t sin(a - b) / cos(b), to 1e-12 relative in float64; float32 stays float32."""
    a = math.radians(30.0)
    axis = [math.sin(a), 0.0, math.cos(a)]
    path = lens_file(tmp_path, surfaces="[{ radius = inf }, {}]", thickness="10.0", glass=glass, diameter="40.0",
                     axis=f"[{axis[0]!r}, {axis[1]!r}, {axis[2]!r}]")
    scene = load_scene(path)
    unit_axis = np.array(axis) / np.linalg.norm(axis)
    a = math.acos(unit_axis[2])
    n = float(ref.sellmeier_index("N-BK7", ref.D_LINE)) if "BK7" in glass else 1.7
    b = math.asin(math.sin(a) / n)
    shift = 10.0 * math.sin(a - b) / math.cos(b)
    for dtype, tolerance in ((torch.float64, 1e-12), (torch.float32, 4e-6)):
        result = trace(scene, dtype=dtype, keep_paths=16)
        assert result.paths.end.dtype == dtype and result.paths.start.dtype == dtype
        assert result.stats["escaped_rays"] == 16
        rays = scene.emit(dtype)
        assert rays.origin.dtype == dtype
        start, end, ids = to64(result.paths.start), to64(result.paths.end), result.paths.ray.numpy()
        errors = []
        for i in range(16):
            s, e = start[ids == i], end[ids == i]
            assert len(s) == 3  # to the plate, through it, out
            out_dir = (e[-1] - s[-1]) / np.linalg.norm(e[-1] - s[-1])
            assert np.abs(out_dir - [0.0, 0.0, 1.0]).max() <= 64 * EPS[dtype]
            rel = s[-1] - to64(rays.origin[i])
            lateral = math.hypot(rel[0], rel[1])
            errors.append(abs(lateral - shift) / shift)
        print(f"\n{dtype}: plate shift {shift:.15g}, worst relative error {max(errors):.3g}")
        assert max(errors) <= tolerance


def test_glass_index_is_a_float64_tensor():
    n = materials.glass("N-BK7").index(587.5618)
    assert isinstance(n, torch.Tensor) and n.dtype == torch.float64
    assert float(n) == pytest.approx(float(ref.sellmeier_index("N-BK7", 587.5618)), rel=1e-15)
    assert float(n) == pytest.approx(1.5168, abs=5e-5)  # the catalogue's n_d
    for name in ("N-BAF10", "N-SF6HT"):
        got = materials.glass(name).index(torch.tensor(WAVELENGTHS, dtype=F64))
        np.testing.assert_allclose(to64(got), ref.sellmeier_index(name, WAVELENGTHS), rtol=1e-15)
    assert float(materials.glass("N-BAF10").index(587.5618)) == pytest.approx(1.67003, abs=5e-5)
    assert float(materials.glass("N-SF6HT").index(587.5618)) == pytest.approx(1.80518, abs=5e-5)


def test_trace_without_wavelengths_through_a_dispersive_glass_says_what_is_missing():
    o, d = fan([1.0, 2.0])
    with pytest.raises(ValueError) as info:
        run(Scene([], [make_lens(ACHROMAT)], detector_at(60.0)), o, d, None, F64)
    message = str(info.value)
    assert "wavelength" in message and "N-BAF10" in message


def test_sphere_constructor_refuses_a_negative_radius():
    for radius in (-1.0, 0.0):
        with pytest.raises(ValueError, match="radius"):
            Sphere([0.0, 0.0, 0.0], radius)


@pytest.mark.parametrize("n1, n2", [(1.0, 0.0), (1.0, -1.5), (0.0, 1.5), (-1.0, 1.5)])
def test_refract_refuses_an_index_that_is_not_positive(n1, n2):
    vector = torch.tensor([[[0.0, 0.0, 0.0], [0.0, 0.6, 0.8]]], dtype=F64)
    normal = torch.tensor([[[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]], dtype=F64)
    with pytest.raises(ValueError, match="n1|n2|index"):
        rt.refract(vector, normal, n1, n2)


def test_absorption_in_glass_follows_the_catalogue_transmittance():
    """A 10 mm N-BK7 plate at normal incidence with `absorption = true` keeps tau10 of the
    power: the catalogue's 10 mm internal transmittance at that wavelength (interpolated
    linearly between its listed wavelengths, here read from core/data/glasses.json)."""
    import json
    import pathlib

    from core.detector import Detector
    from core.elements import Lens
    from core.ray import Rays
    from core.scene import Scene, trace

    data = json.loads((pathlib.Path(__file__).parents[1] / "core" / "data" / "glasses.json").read_text())
    entry = next(g for g in data["catalogues"]["SCHOTT"]["glasses"] if g["name"] == "N-BK7")
    table = entry["transmittance"][0]
    assert table["thickness_mm"] == 10
    wavelengths, taus = zip(*sorted(zip(table["wavelength_nm"], table["tau"])))
    for wavelength in (365.0, 400.0, 450.0):
        tau = float(np.interp(wavelength, wavelengths, taus))
        plate = Lens("plate", [{"radius": math.inf}, {"radius": math.inf}], [10.0], ["N-BK7"], 20.0)
        n = 50
        o = torch.stack((torch.linspace(-5, 5, n, dtype=torch.float64), torch.zeros(n, dtype=torch.float64),
                         torch.full((n,), -5.0, dtype=torch.float64)), -1)
        d = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand(n, 3).contiguous()
        rays = Rays(o, d, wavelength=torch.full((n,), wavelength, dtype=torch.float64),
                    power=torch.full((n,), 1.0 / n, dtype=torch.float64))
        scene = Scene([], [plate], Detector([0, 0, 20.0], [0, 0, -1], [20, 20], (4, 4)), absorption=True)
        stats = trace(scene, rays=rays, dtype=torch.float64).stats
        assert stats["detected_power"] == pytest.approx(tau, rel=1e-12)
        assert stats["absorbed_power"] == pytest.approx(1 - tau, rel=1e-9)
        assert stats["power_balance_error"] < 1e-12


def test_front_focal_distance_of_a_thick_singlet():
    """The front focus lies efl (1 - (n - 1) d / (n R2)) in front of the first vertex
    (the thick-lens formula for FFL, R2 signed), so a symmetric lens has FFL = -BFL."""
    from core.elements import Lens, paraxial
    from core.materials import glass

    n = float(glass("N-BK7").index(587.5618))
    for r1, r2, d in ((50.0, -50.0, 5.0), (40.0, -120.0, 6.0), (30.0, math.inf, 4.0)):
        p = paraxial(Lens("s", [{"radius": r1}, {"radius": r2}], [d], ["N-BK7"], 20.0))
        inv_r2 = 0.0 if math.isinf(r2) else 1.0 / r2
        f = 1.0 / ((n - 1) * (1.0 / r1 - inv_r2 + (n - 1) * d * inv_r2 / (n * r1)))
        assert float(p["ffl"]) == pytest.approx(-f * (1 + (n - 1) * d * inv_r2 / n), rel=1e-12)
        assert float(p["front_principal"]) == pytest.approx(float(p["ffl"]) + f, rel=1e-12, abs=1e-12)


# ----------------------------------------------------------------------------- chunks and certificates
def test_a_chunked_trace_equals_the_trace_of_all_rays_at_once():
    """Images (per wavelength too), statistics and kept paths do not depend on how many
    rays are traced at a time: 3 wavelengths, rays that miss, a chunk that does not divide
    the ray count."""
    lens = make_lens(ACHROMAT)
    scene = Scene(sources=[], elements=[lens], detector=Detector([0.0, 0.0, 60.0], [0.0, 0.0, -1.0], [4.0, 4.0], (16, 16)))
    o, d = oblique(np.linspace(0.0, 16.0, 101), 1.0)
    wl = np.repeat(WAVELENGTHS, 34)[:101]
    rays = Rays(torch.tensor(o), torch.tensor(d), wavelength=torch.tensor(wl))
    whole = trace(scene, rays=rays, dtype=F64, keep_paths=101, chunk=1000)
    parts = trace(scene, rays=rays, dtype=F64, keep_paths=101, chunk=7)
    assert whole.stats["detected_rays"] > 0 and whole.stats["absorbed_rays"] + whole.stats["escaped_rays"] > 0
    assert torch.allclose(parts.image, whole.image, rtol=1e-12, atol=1e-15)
    for w in whole.spectral:
        assert torch.allclose(parts.spectral[w], whole.spectral[w], rtol=1e-12, atol=1e-15)
    for key in ("detected_rays", "absorbed_rays", "escaped_rays", "bounces"):
        assert parts.stats[key] == whole.stats[key], key
    assert parts.stats["detected_power"] == pytest.approx(whole.stats["detected_power"], rel=1e-12)
    order = lambda p: np.lexsort(to64(p.end).T)  # noqa: E731
    assert np.array_equal(to64(parts.paths.end)[order(parts.paths)], to64(whole.paths.end)[order(whole.paths)])
    with pytest.raises(ValueError, match="chunk"):
        trace(scene, rays=rays, dtype=F64, chunk=0)


@pytest.mark.parametrize("radius, diameter", [(33.3, 25.4), (6.0, 11.0), (5.0, 9.99)])
def test_chords_certified_to_leave_the_cap_do_leave_it(radius, diameter):
    """The lens skips the search for a second hit on a convex surface when every ray just
    refracted into it makes cos(theta) > sin(alpha) with the normal (alpha the cap's half
    angle). Checked against the closed-form second intersection with the sphere in
    float64, for rays at every point of the cap and at every allowed angle."""
    lens = Lens("l", [{"radius": radius}, {"radius": -radius}], [diameter], ["N-BK7"], diameter)
    c, R = 1.0 / radius, diameter / 2
    g = np.random.default_rng(3)
    m = 20000
    r = R * np.sqrt(g.uniform(0, 1, m))
    phi = g.uniform(0, 2 * np.pi, m)
    x, y = r * np.cos(phi), r * np.sin(phi)
    z = radius - np.sqrt(radius ** 2 - r ** 2)
    p = np.stack((x, y, z), 1)
    inward = (np.array([0.0, 0.0, radius]) - p) / radius
    # Directions at angles up to the bound (and some beyond it) to the inward normal.
    sin_alpha = R * c
    cos_t = g.uniform(0.0, 1.0, m)
    helper = np.cross(inward, g.normal(size=(m, 3)))
    helper /= np.linalg.norm(helper, axis=1, keepdims=True)
    d = cos_t[:, None] * inward + np.sqrt(1 - cos_t ** 2)[:, None] * helper
    # The other end of the chord: p + t d with t = 2 (d . inward) radius.
    q = p + (2 * cos_t * radius)[:, None] * d
    on_cap = (q[:, 0] ** 2 + q[:, 1] ** 2 <= R * R) & (q[:, 2] <= radius)
    certified = cos_t > sin_alpha + 1e-6
    assert not np.any(on_cap & certified)
    if sin_alpha > 0.9:
        assert np.any(on_cap)  # the bound is not idle: steep chords inside a deep cap do come back
    # The lens's own check agrees with the bound, chunk by chunk.
    assert lens._chords_leave_cap(torch.tensor(cos_t[certified]), c)
    assert not lens._chords_leave_cap(torch.tensor(cos_t), c) or not np.any(on_cap)
