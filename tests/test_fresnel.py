"""Fresnel coefficients (core.kernels.fresnel) against the textbook formulas in terms of the
angles (Born and Wolf, Principles of Optics, sec. 1.5.3; Hecht, Optics, sec. 4.6), written
here in float64 with math; and Fresnel reflection by Russian roulette in a trace
(Scene(fresnel=True) and `[scene] fresnel = true`), against R = ((n1 - n2) / (n1 + n2))^2.
"""
import math

import numpy as np
import pytest
import torch

import lens_reference as ref
from core import kernels
from core.elements import Element, Lens
from core.ray import Rays
from core.scene import Scene, trace
from core.scene_file import load_scene
from core.surfaces import Plane
from reference import EPS, to64

F64, F32 = torch.float64, torch.float32
PAIRS = [(1.0, 1.5), (1.5, 1.0), (1.0, 1.80518), (1.33, 1.0), (1.67003, 1.80518), (1.0, 4.0)]


def angles_below_critical(n1, n2, top=89.9):
    a = np.concatenate((np.linspace(0.0, 89.0, 179), [89.5, 89.9]))
    a = a[a <= top]
    if n1 > n2:
        critical = math.degrees(math.asin(n2 / n1))
        a = np.concatenate((a[a < critical - 0.05], [critical - 0.05]))
    return a


def textbook(theta_i, n1, n2):
    """(R, T, Rs, Rp, Ts, Tp) from the angles (Snell for theta_t), theta_i > 0."""
    ti = np.asarray(theta_i, np.float64)
    tt = np.arcsin(n1 / n2 * np.sin(ti))
    rs = -np.sin(ti - tt) / np.sin(ti + tt)
    rp = np.tan(ti - tt) / np.tan(ti + tt)
    Ts = np.sin(2 * ti) * np.sin(2 * tt) / np.sin(ti + tt) ** 2
    Tp = np.sin(2 * ti) * np.sin(2 * tt) / (np.sin(ti + tt) ** 2 * np.cos(ti - tt) ** 2)
    Rs, Rp = rs ** 2, rp ** 2
    return (Rs + Rp) / 2, (Ts + Tp) / 2, Rs, Rp, Ts, Tp


def core_fresnel(theta_deg, n1, n2, dtype):
    ti = np.radians(theta_deg)
    tt = np.arcsin(n1 / n2 * np.sin(ti))
    out = kernels.fresnel(torch.tensor(np.cos(ti), dtype=dtype), torch.tensor(np.cos(tt), dtype=dtype),
                          torch.tensor(n1, dtype=dtype), torch.tensor(n2, dtype=dtype))
    return [to64(x) for x in out]


@pytest.mark.parametrize("n1, n2", PAIRS)
@pytest.mark.parametrize("dtype", [F64, F32], ids=["float64", "float32"])
def test_reflectance_and_transmittance_sum_to_one(n1, n2, dtype):
    """R + T = 1 from 0 to 89.9 degrees (below the critical angle when n1 > n2): R and T
    are computed apart in the kernel, so this checks T's cross-section factor."""
    a = angles_below_critical(n1, n2)
    R, T, Rs, Rp = core_fresnel(a, n1, n2, dtype)
    assert np.all((R >= 0) & (R <= 1) & (T >= 0) & (T <= 1))
    err = np.abs(R + T - 1).max()
    assert err <= 16 * EPS[dtype], err


@pytest.mark.parametrize("n1, n2", PAIRS)
def test_normal_incidence(n1, n2):
    R, T, Rs, Rp = core_fresnel(np.array([0.0]), n1, n2, F64)
    expected = ((n1 - n2) / (n1 + n2)) ** 2
    assert R[0] == pytest.approx(expected, rel=1e-14)
    assert Rs[0] == pytest.approx(expected, rel=1e-14) and Rp[0] == pytest.approx(expected, rel=1e-14)
    assert T[0] == pytest.approx(4 * n1 * n2 / (n1 + n2) ** 2, rel=1e-14)


@pytest.mark.parametrize("n1, n2", PAIRS)
def test_rp_vanishes_at_brewsters_angle(n1, n2):
    brewster = math.degrees(math.atan(n2 / n1))
    R, T, Rs, Rp = core_fresnel(np.array([brewster, brewster - 1.0, brewster + 1.0]), n1, n2, F64)
    assert Rp[0] <= 1e-28
    assert Rp[1] > 1e-6 and Rp[2] > 1e-6
    # At Brewster's angle theta_i + theta_t = 90 degrees: Rs = sin^2(theta_i - theta_t) = cos^2(2 theta_B)
    assert Rs[0] == pytest.approx(math.cos(2 * math.atan(n2 / n1)) ** 2, rel=1e-12)


@pytest.mark.parametrize("n1, n2", PAIRS)
def test_rs_rp_t_match_the_angle_forms(n1, n2):
    a = angles_below_critical(n1, n2)
    a = a[a > 0]
    R, T, Rs, Rp = core_fresnel(a, n1, n2, F64)
    eR, eT, eRs, eRp, eTs, eTp = textbook(np.radians(a), n1, n2)
    # Near grazing (or the critical angle) theta_t -> 90 degrees: the angle forms lose digits themselves.
    np.testing.assert_allclose(Rs, eRs, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(Rp, eRp, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(R, eR, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(T, eT, rtol=1e-9, atol=1e-15)


# ----------------------------------------------------------------------------- in a trace
def plate_scene(fresnel, seed=0, n=1.5):
    glass = Element("window", Plane([0.0, 0.0, 0.0], [0.0, 0.0, -1.0]), "refract", n)
    return Scene([], [glass], fresnel=fresnel, seed=seed)


def normal_beam(m, dtype=F64):
    o = torch.zeros(m, 3, dtype=dtype)
    o[:, 0] = torch.linspace(-1, 1, m, dtype=dtype)
    o[:, 2] = -5.0
    d = torch.zeros(m, 3, dtype=dtype)
    d[:, 2] = 1.0
    return Rays(o, d, power=torch.full((m,), 1.0 / m, dtype=dtype))


def test_fresnel_reflects_four_percent_at_normal_incidence():
    """An air -> n = 1.5 surface at normal incidence reflects R = 0.04 of the rays (by
    Russian roulette): within 4 sigma of the binomial error; the power balance closes; the
    reflected rays go back along -z, the others on into the glass undeviated."""
    m = 100_000
    result = trace(plate_scene(True), rays=normal_beam(m), dtype=F64, keep_paths=200)
    stats = result.stats
    R = ((1.0 - 1.5) / 2.5) ** 2
    sigma = math.sqrt(R * (1 - R) / m)
    fraction = stats["fresnel_reflected_rays"] / m
    print(f"\nreflected fraction {fraction:.5f}, expected {R} +- {sigma:.2g}")
    assert abs(fraction - R) <= 4 * sigma
    assert stats["escaped_rays"] == m and stats["tir_rays"] == 0
    assert stats["power_balance_error"] < 1e-12
    start, end = to64(result.paths.start), to64(result.paths.end)
    second = np.abs(start[:, 2]) < 1e-12  # segments leaving the surface
    directions = (end[second] - start[second]) / np.linalg.norm(end[second] - start[second], axis=1, keepdims=True)
    assert np.all(np.abs(np.abs(directions[:, 2]) - 1) <= 1e-15)
    # Without Fresnel: nothing reflects.
    plain = trace(plate_scene(False), rays=normal_beam(1000), dtype=F64).stats
    assert plain["fresnel_reflected_rays"] == 0


def test_fresnel_reflection_differs_with_the_seed_but_stays_four_percent():
    m = 40_000
    counts = [trace(plate_scene(True, seed=s), rays=normal_beam(m), dtype=F64).stats["fresnel_reflected_rays"] for s in (1, 2)]
    assert counts[0] != counts[1]
    sigma = math.sqrt(0.04 * 0.96 / m)
    for c in counts:
        assert abs(c / m - 0.04) <= 4 * sigma


def test_fresnel_from_a_scene_file(tmp_path):
    path = tmp_path / "fresnel.toml"
    path.write_text("""\
[scene]
fresnel = true
seed = 3

[[source]]
type = "collimated"
center = [0.0, 0.0, -5.0]
direction = [0.0, 0.0, 1.0]
size = [2.0, 2.0]
rays = 90000

[[element]]
name = "window"
shape = "plane"
point = [0.0, 0.0, 0.0]
normal = [0.0, 0.0, -1.0]
material = "glass"
ior = 1.5
""")
    scene = load_scene(path)
    assert scene.fresnel is True
    result = trace(scene, dtype=F64)
    m = result.stats["rays"]
    assert m == 90000
    sigma = math.sqrt(0.04 * 0.96 / m)
    fraction = result.stats["fresnel_reflected_rays"] / m
    assert abs(fraction - 0.04) <= 4 * sigma
    assert result.stats["power_balance_error"] < 1e-12


def test_fresnel_in_the_achromat_closes_the_power_balance():
    """With Fresnel reflection at all three surfaces of the achromat, rays bounce back and
    forth inside; every emitted ray is accounted for and the power balance closes. The
    fraction of rays reflected at the first surface (a ray at h = 0 meets it at normal
    incidence) is near ((1 - n) / (1 + n))^2."""
    m = 20_000
    n_baf = float(ref.sellmeier_index("N-BAF10", ref.D_LINE))
    lens = Lens("ach", [{"radius": 33.3}, {"radius": -22.28}, {"radius": -291.07}], [9.0, 2.5], ["N-BAF10", "N-SF6HT"], 25.4)
    o = torch.zeros(m, 3, dtype=F64)
    o[:, 0] = torch.linspace(-0.05, 0.05, m, dtype=F64)
    o[:, 2] = -10.0
    d = torch.zeros(m, 3, dtype=F64)
    d[:, 2] = 1.0
    rays = Rays(o, d, wavelength=torch.full((m,), ref.D_LINE, dtype=F64), power=torch.full((m,), 1.0 / m, dtype=F64))
    result = trace(Scene([], [lens], fresnel=True, seed=5, max_bounces=64), rays=rays, dtype=F64, keep_paths=m)
    stats = result.stats
    assert stats["power_balance_error"] < 1e-12
    assert stats["escaped_rays"] + stats["absorbed_rays"] + stats["lost_rays"] + stats["detected_rays"] == m
    # First segment ends on surface 0; a ray reflected there leaves towards -z.
    ids = result.paths.ray.numpy()
    start, end = to64(result.paths.start), to64(result.paths.end)
    order = np.argsort(ids, kind="stable")
    ids_sorted, s_sorted, e_sorted = ids[order], start[order], end[order]
    heads = np.flatnonzero(np.r_[True, ids_sorted[1:] != ids_sorted[:-1]])
    second = heads + 1
    valid = second < len(ids_sorted)
    valid &= ids_sorted[np.minimum(second, len(ids_sorted) - 1)] == ids_sorted[heads]
    back = (e_sorted[second[valid], 2] - s_sorted[second[valid], 2]) < 0
    first_reflected = int(back.sum())
    R = ((1 - n_baf) / (1 + n_baf)) ** 2
    sigma = math.sqrt(R * (1 - R) / m)
    assert abs(first_reflected / m - R) <= 4 * sigma


def test_fresnel_weight_mode_transmits_the_expected_power_without_noise():
    """`fresnel_mode = "weight"`: through the achromat on axis (normal incidence at all three
    surfaces) every ray keeps the product of T = 1 - ((n1 - n2) / (n1 + n2))^2 over the three
    surfaces, exactly (rounding), none is reflected by the roulette, the reflected power is
    the rest (`reflected_power`) and the power balance closes; the same through one plane
    (the general refracting path); a mode that does not exist is refused."""
    m = 4000
    n_baf = float(ref.sellmeier_index("N-BAF10", ref.D_LINE))
    n_sf6 = float(ref.sellmeier_index("N-SF6HT", ref.D_LINE))
    lens = Lens("ach", [{"radius": 33.3}, {"radius": -22.28}, {"radius": -291.07}], [9.0, 2.5], ["N-BAF10", "N-SF6HT"], 25.4)

    def axial(count):
        o = torch.zeros(count, 3, dtype=F64)
        o[:, 2] = -10.0
        d = torch.zeros(count, 3, dtype=F64)
        d[:, 2] = 1.0
        return Rays(o, d, wavelength=torch.full((count,), ref.D_LINE, dtype=F64),
                    power=torch.full((count,), 1.0 / count, dtype=F64))

    T = 1.0
    for a, b in ((1.0, n_baf), (n_baf, n_sf6), (n_sf6, 1.0)):
        T *= 1.0 - ((a - b) / (a + b)) ** 2
    weighed = trace(Scene([], [lens], fresnel=True, fresnel_mode="weight"), rays=axial(m), dtype=F64).stats
    assert weighed["fresnel_reflected_rays"] == 0 and weighed["escaped_rays"] == m
    assert weighed["escaped_power"] == pytest.approx(T, rel=1e-13)
    assert weighed["reflected_power"] == pytest.approx(1.0 - T, rel=1e-12)
    assert weighed["power_balance_error"] < 1e-12
    # The plain refracting path (a plane into n = 1.5): the roulette reflects R of the rays
    # (test above); the weights give T = 0.96 exactly to every ray, all of them forward.
    plate = plate_scene(True)
    plate.fresnel_mode = "weight"
    result = trace(plate, rays=normal_beam(1000), dtype=F64, keep_paths=1000)
    assert result.stats["escaped_power"] == pytest.approx(0.96, rel=1e-14)
    assert result.stats["reflected_power"] == pytest.approx(0.04, rel=1e-12)
    assert np.all(to64(result.paths.end)[:, 2] > -1e-12)  # nothing goes back
    with pytest.raises(ValueError, match="fresnel_mode: expected 'roulette' or 'weight'"):
        trace(Scene([], [lens], fresnel=True, fresnel_mode="split"), rays=axial(4), dtype=F64)
