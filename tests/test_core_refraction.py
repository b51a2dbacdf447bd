"""Refraction and reflection: core.raytracing.refract / reflect, core.kernels.refract_direction
and refract_spencer_murty.

The truth for refraction is Snell's law in angle form, n1 sin(a) = n2 sin(b), solved
here with arcsin in float64 for the incidence angle of the very (dtype-rounded) inputs,
and the refracted direction rebuilt from b in the plane of incidence; the truth for the
plate is the textbook lateral shift d = t sin(a - b) / cos(b).
"""
import math
from fractions import Fraction

import numpy as np
import pytest
import torch

from core import kernels
from core import raytracing as rt
from reference import EPS, unit, to64, rotation_matrix


def snell_reference(d, n, n1, n2):
    """Refracted unit directions from Snell's law in angle form (float64).

    d, n `[m, 3]` (any length, the normal either way), n1, n2 numbers or `[m]`.
    Returns (direction [m, 3] with NaN under TIR, incidence angle a, refraction angle b).
    """
    d = unit(d)
    n = unit(n)
    cos_dn = np.einsum("ij,ij->i", d, n)
    toward = n * np.where(cos_dn > 0, -1.0, 1.0)[:, None]  # the normal facing the incoming ray
    sin_a = np.linalg.norm(np.cross(d, toward), axis=1)
    a = np.arctan2(sin_a, -np.einsum("ij,ij->i", d, toward))
    with np.errstate(invalid="ignore"):
        b = np.arcsin(np.asarray(n1, np.float64) / np.asarray(n2, np.float64) * np.sin(a))
    tangential = d - np.einsum("ij,ij->i", d, toward)[:, None] * toward
    length = np.linalg.norm(tangential, axis=1, keepdims=True)
    tangential = np.where(length > 0, tangential / np.where(length > 0, length, 1.0), 0.0)
    out = np.sin(b)[:, None] * tangential - np.cos(b)[:, None] * toward
    return out, a, b


def incident_rays(angles_deg, seed, normal_sign=1.0):
    """Rays at the given incidence angles onto a surface with a random unit normal N
    (random azimuth about it), travelling against N; the normal handed to core is
    normal_sign * N."""
    rng = np.random.default_rng(seed)
    a = np.deg2rad(np.asarray(angles_deg, np.float64))
    normal = unit(rng.normal(size=3))
    tangent = unit(np.cross(normal, rng.normal(size=(a.size, 3))))
    d = np.sin(a)[:, None] * tangent - np.cos(a)[:, None] * normal
    return d, np.broadcast_to(normal_sign * normal, d.shape).copy()


def snell_tolerance(dtype, mu, a, b):
    # The conditioning of Snell's law: db/da = mu cos a / cos b (large only near the
    # critical angle), on top of a few ulps of rounding.
    return 32 * EPS[dtype] * (1 + mu * np.cos(a) / np.maximum(np.cos(b), 1e-300))


INDEX_PAIRS = [(1.0, 1.51), (1.51, 1.0), (1.0, 4.0), (4.0, 1.0), (1.33, 1.33)]


@pytest.mark.parametrize("n1, n2", INDEX_PAIRS)
@pytest.mark.parametrize("normal_sign", [1.0, -1.0], ids=["normal-toward-ray", "normal-away"])
def test_snell_law_over_incidence_angles(n1, n2, normal_sign, dtype):
    angles = np.concatenate([np.linspace(0.0, 89.0, 90), [89.5, 89.9, 89.99]])
    critical = math.degrees(math.asin(n2 / n1)) if n1 > n2 else 90.0
    angles = angles[angles < critical - 0.5]
    d, n = incident_rays(angles, seed=1, normal_sign=normal_sign)
    origin = np.zeros_like(d)
    vector = torch.tensor(np.stack((origin, d), 1), dtype=dtype)
    point = np.random.default_rng(2).normal(size=d.shape)
    normvector = torch.tensor(np.stack((point, n), 1), dtype=dtype)
    out = rt.refract(vector, normvector, n1, n2)
    assert out.shape == vector.shape and out.dtype == dtype
    assert torch.equal(out[:, 0], normvector[:, 0])  # starts at the normal's point

    expected, a, b = snell_reference(to64(vector[:, 1]), to64(normvector[:, 1]), n1, n2)
    got = to64(out[:, 1])
    tol = snell_tolerance(dtype, n1 / n2, a, b)
    assert np.all(np.abs(got - expected).max(axis=1) <= tol)
    np.testing.assert_allclose(np.linalg.norm(got, axis=1), 1.0, atol=8 * EPS[dtype])
    # In the plane of incidence, Snell in sine form, on the far side of the surface.
    nn = unit(to64(normvector[:, 1]))
    dd = unit(to64(vector[:, 1]))
    coplanar = np.einsum("ij,ij->i", np.cross(dd, nn), got)
    assert np.all(np.abs(coplanar) <= tol)
    sin_in = np.linalg.norm(np.cross(dd, nn), axis=1)
    sin_out = np.linalg.norm(np.cross(got, nn), axis=1)
    assert np.all(np.abs(n1 * sin_in - n2 * sin_out) <= n2 * tol)
    assert np.all(np.sign(np.einsum("ij,ij->i", got, nn)) == np.sign(np.einsum("ij,ij->i", dd, nn)))

    # The kernel: same direction, no TIR flagged.
    direction, tir = kernels.refract_direction(vector[:, 1], normvector[:, 1], n1, n2)
    assert not bool(tir.any())
    assert np.all(np.abs(to64(direction) - expected).max(axis=1) <= tol)


def test_equal_indices_do_not_deviate(dtype):
    rng = np.random.default_rng(3)
    d = unit(rng.normal(size=(100, 3)))
    n = unit(rng.normal(size=(100, 3)))
    vector = torch.tensor(np.stack((np.zeros_like(d), d), 1), dtype=dtype)
    normvector = torch.tensor(np.stack((np.zeros_like(d), n), 1), dtype=dtype)
    out = rt.refract(vector, normvector, 1.5, 1.5)
    # Identity is perfectly conditioned: a few ulps, whatever the angle (grazing included).
    assert np.abs(to64(out[:, 1]) - to64(vector[:, 1])).max() <= 16 * EPS[dtype]


def test_both_normal_orientations_and_any_length_agree(dtype):
    d, n = incident_rays(np.linspace(0, 89.9, 40), seed=4)
    dt = torch.tensor(d, dtype=dtype)
    for scale in (1.0, -1.0, 1e-3, -1e3, 2.5):
        nt = torch.tensor(scale * n, dtype=dtype)
        expected, a, b = snell_reference(to64(dt), to64(nt), 1.0, 1.7)
        got, tir = kernels.refract_direction(dt, nt, 1.0, 1.7)
        assert not bool(tir.any())
        assert np.all(np.abs(to64(got) - expected).max(axis=1) <= snell_tolerance(dtype, 1 / 1.7, a, b))


def test_per_ray_indices(dtype):
    rng = np.random.default_rng(5)
    m = 64
    d, n = incident_rays(rng.uniform(0, 60, m), seed=6)
    n1 = rng.uniform(1.0, 1.8, m)
    n2 = rng.uniform(1.0, 1.8, m)
    # Keep clear of the critical angle: mu sin a <= 0.95.
    a = np.arccos(np.abs(np.einsum("ij,ij->i", d, n)))
    ok = n1 / n2 * np.sin(a) < 0.95
    vector = torch.tensor(np.stack((np.zeros_like(d), d), 1), dtype=dtype)
    normvector = torch.tensor(np.stack((np.zeros_like(d), n), 1), dtype=dtype)
    n1_t, n2_t = torch.tensor(n1, dtype=dtype), torch.tensor(n2, dtype=dtype)
    expected, a, b = snell_reference(to64(vector[:, 1]), to64(normvector[:, 1]), to64(n1_t), to64(n2_t))
    tol = snell_tolerance(dtype, n1 / n2, a, b)
    for a1, a2 in ((n1_t, n2_t), (n1_t[:, None], n2_t[:, None])):
        out = rt.refract(vector, normvector, a1, a2)
        err = np.abs(to64(out[:, 1]) - expected).max(axis=1)
        assert np.all(err[ok] <= tol[ok])
        assert np.all(np.isnan(to64(out[:, 1])[~ok]) == np.isnan(expected[~ok]))
    direction, tir = kernels.refract_direction(vector[:, 1], normvector[:, 1], n1_t, n2_t)
    np.testing.assert_array_equal(tir.numpy(), np.isnan(expected[:, 0]))


# ----------------------------------------------------------------------------- TIR
def _just_beyond_critical_z(dtype):
    """The float z nearest sqrt(3)/2 with z^2 < 3/4 exactly: the ray (1/2, 0, -z) then has
    sin(a) = (1/2) / sqrt(1/4 + z^2) > 1/2 exactly, i.e. it lies at the critical angle of
    n1 = 2 -> n2 = 1 to within an ulp, on the TIR side."""
    npdt = np.float32 if dtype == torch.float32 else np.float64
    z = npdt(math.sqrt(0.75))
    while Fraction(float(z)) ** 2 >= Fraction(3, 4):
        z = np.nextafter(z, npdt(0))
    return float(z)


@pytest.mark.parametrize("normal_sign", [1.0, -1.0])
def test_tir_at_the_critical_angle_is_flagged(normal_sign, dtype):
    z = _just_beyond_critical_z(dtype)
    d = torch.tensor([[0.5, 0.0, -z]], dtype=dtype)
    n = torch.tensor([[0.0, 0.0, normal_sign]], dtype=dtype)
    # The truth, exactly: (n1/n2)^2 sin^2 a = 4 * (1/4) / (1/4 + z^2) > 1.
    assert Fraction(4) * Fraction(1, 4) / (Fraction(1, 4) + Fraction(float(d[0, 2])) ** 2) > 1
    direction, tir = kernels.refract_direction(d, n, 2.0, 1.0)
    assert bool(tir.all()) and bool(torch.isnan(direction).all())
    out = rt.refract(torch.stack((torch.zeros_like(d), d), 1), torch.stack((torch.zeros_like(n), n), 1), 2.0, 1.0)
    assert bool(torch.isnan(out[:, 1]).all())


@pytest.mark.parametrize("n1, n2", [(1.51, 1.0), (4.0, 1.0), (2.0, 1.0)])
def test_tir_beyond_critical_flagged_and_not_below(n1, n2, dtype):
    critical = math.degrees(math.asin(n2 / n1))
    beyond = np.concatenate([critical + np.array([1e-3, 0.01, 0.1, 1.0]), np.linspace(critical + 2, 89.99, 30)])
    below = critical - np.array([2.0, 3.0, 5.0, 10.0])
    d, n = incident_rays(np.concatenate([beyond, below]), seed=7)
    vector = torch.tensor(np.stack((np.zeros_like(d), d), 1), dtype=dtype)
    normvector = torch.tensor(np.stack((np.ones_like(d), n), 1), dtype=dtype)
    expected, a, b = snell_reference(to64(vector[:, 1]), to64(normvector[:, 1]), n1, n2)
    k = beyond.size
    assert np.all(np.isnan(expected[:k])) and not np.any(np.isnan(expected[k:]))

    direction, tir = kernels.refract_direction(vector[:, 1], normvector[:, 1], n1, n2)
    assert bool(tir[:k].all()) and not bool(tir[k:].any())
    assert bool(torch.isnan(direction[:k]).all())
    tol = snell_tolerance(dtype, n1 / n2, a[k:], b[k:])
    assert np.all(np.abs(to64(direction[k:]) - expected[k:]).max(axis=1) <= tol)

    out = rt.refract(vector, normvector, n1, n2)
    assert bool(torch.isnan(out[:k, 1]).all()) and not bool(torch.isnan(out[k:]).any())
    assert torch.equal(out[:, 0], normvector[:, 0])

    # Spencer-Murty flags the same rays and stops (at most max_iterations).
    sm, iterations, converged = kernels.refract_spencer_murty(vector[:, 1], normvector[:, 1], n1, n2,
                                                              tolerance=1e-6, max_iterations=60)
    assert iterations <= 60
    assert not bool(converged[:k].any()) and bool(converged[k:].all())
    assert bool(torch.isnan(sm[:k]).all())


def test_spencer_murty_converges_to_closed_form():
    rng = np.random.default_rng(8)
    d, n = incident_rays(rng.uniform(0, 85, 200), seed=9)
    for n1, n2, scale in ((1.0, 1.5, 1.0), (1.5, 1.0, 1.0), (1.0, 4.0, 2.5), (1.2, 1.0, -0.5)):
        expected, a, b = snell_reference(d, n, n1, n2)
        ok = ~np.isnan(expected[:, 0]) & (np.cos(b) > 0.05)
        out, iterations, converged = kernels.refract_spencer_murty(torch.tensor(d), torch.tensor(scale * n), n1, n2,
                                                                   tolerance=1e-14, max_iterations=100)
        # Under TIR the Newton step never settles, so batches with TIR rays run to max_iterations.
        assert iterations < 100 or np.isnan(expected[:, 0]).any()
        np.testing.assert_array_equal(converged.numpy(), ~np.isnan(expected[:, 0]))
        err = np.abs(out.numpy() - expected).max(axis=1)
        assert np.all(err[ok] <= 1e-12)
        np.testing.assert_allclose(np.linalg.norm(out.numpy()[ok], axis=1), 1.0, atol=1e-12)


def test_spencer_murty_under_tir_only_returns():
    d, n = incident_rays(np.linspace(20, 89, 20), seed=10)  # all beyond 14.48 deg for 4 -> 1
    out, iterations, converged = kernels.refract_spencer_murty(torch.tensor(d), torch.tensor(n), 4.0, 1.0)
    assert iterations <= 100
    assert not bool(converged.any()) and bool(torch.isnan(out).all())


# ----------------------------------------------------------------------------- plate
@pytest.mark.parametrize("tilt", [(0.0, 0.0, 0.0), (20.0, -35.0, 50.0)])
def test_plane_parallel_plate_lateral_shift(tilt, dtype):
    """Trace through two parallel planes (core.define_plane, intersect_w_surface, refract):
    the ray leaves parallel to itself, shifted sideways by t sin(a - b) / cos(b)."""
    thickness, n_glass = 2.0, 1.5
    rotation = rotation_matrix(tilt)
    axis = rotation @ np.array([0.0, 0.0, 1.0])
    front = rt.define_plane(torch.zeros(3, dtype=dtype), angles=list(tilt))
    back = rt.define_plane(torch.tensor(-thickness * axis, dtype=dtype), angles=list(tilt))
    angles = np.array([0.0, 5.0, 15.0, 30.0, 45.0, 60.0, 75.0, 85.0])
    a = np.deg2rad(angles)
    local_d = np.stack((np.sin(a), np.zeros_like(a), -np.cos(a)), -1)
    local_o = np.array([0.3, -0.4, 5.0])  # 5 above the plate, in the plate frame
    d = local_d @ rotation.T
    o = np.broadcast_to(local_o, d.shape) @ rotation.T
    ray = torch.tensor(np.stack((o, d), 1), dtype=dtype)

    normal1, _ = rt.intersect_w_surface(ray, front)
    inside = rt.refract(ray, normal1, 1.0, n_glass)
    normal2, _ = rt.intersect_w_surface(inside, back)
    out = rt.refract(inside, normal2, n_glass, 1.0)

    scale = 64 * EPS[dtype] * 10
    d_in = to64(ray[:, 1])
    np.testing.assert_allclose(to64(out[:, 1]), d_in, rtol=0, atol=scale)
    b = np.arcsin(np.sin(a) / n_glass)
    shift_expected = thickness * np.sin(a - b) / np.cos(b)
    delta = to64(out[:, 0]) - to64(ray[:, 0])
    shift = np.linalg.norm(np.cross(delta, unit(d_in)), axis=1)
    assert np.abs(shift - shift_expected).max() <= scale
    # The exit point lies on the back plane.
    np.testing.assert_allclose(to64(out[:, 0]) @ axis, -thickness, rtol=0, atol=scale)


# ----------------------------------------------------------------------------- reflection
def test_reflect_mirror_law(dtype):
    rng = np.random.default_rng(11)
    m = 200
    d = unit(rng.normal(size=(m, 3)))
    n = unit(rng.normal(size=(m, 3)))
    point = rng.normal(size=(m, 3))
    input_ray = torch.tensor(np.stack((rng.normal(size=(m, 3)), d), 1), dtype=dtype)
    normal = torch.tensor(np.stack((point, n), 1), dtype=dtype)
    out = rt.reflect(input_ray, normal)
    assert out.shape == (m, 2, 3) and out.dtype == dtype
    assert torch.equal(out[:, 0], normal[:, 0])
    got = to64(out[:, 1])
    dd, nn = to64(input_ray[:, 1]), unit(to64(normal[:, 1]))
    tol = 16 * EPS[dtype]
    np.testing.assert_allclose(np.linalg.norm(got, axis=1), 1.0, atol=tol)
    # Angle in equals angle out: the normal component flips, the tangential one is kept.
    np.testing.assert_allclose(np.einsum("ij,ij->i", got, nn), -np.einsum("ij,ij->i", dd, nn), atol=tol)
    tangential_in = dd - np.einsum("ij,ij->i", dd, nn)[:, None] * nn
    tangential_out = got - np.einsum("ij,ij->i", got, nn)[:, None] * nn
    np.testing.assert_allclose(tangential_out, tangential_in, atol=tol)
    angle_in = np.arccos(np.clip(np.abs(np.einsum("ij,ij->i", dd, nn)), 0, 1))
    angle_out = np.arccos(np.clip(np.abs(np.einsum("ij,ij->i", got, nn)), 0, 1))
    np.testing.assert_allclose(angle_out, angle_in, atol=math.sqrt(tol))
    # In the plane of incidence.
    np.testing.assert_allclose(np.einsum("ij,ij->i", np.cross(dd, nn), got), 0.0, atol=tol)


def test_reflect_normal_any_length_or_sign(dtype):
    rng = np.random.default_rng(12)
    m = 100
    d = unit(rng.normal(size=(m, 3)))
    n = unit(rng.normal(size=(m, 3)))
    input_ray = torch.tensor(np.stack((np.zeros_like(d), d), 1), dtype=dtype)
    expected = d - 2 * np.einsum("ij,ij->i", d, n)[:, None] * n
    for scale in (1.0, -1.0, 1e-3, -1e-3, 1e3, -1e3):
        normal = torch.tensor(np.stack((np.ones_like(n), scale * n), 1), dtype=dtype)
        out = rt.reflect(input_ray, normal)
        np.testing.assert_allclose(to64(out[:, 1]), expected, rtol=0, atol=32 * EPS[dtype])
        assert torch.equal(out[:, 0], normal[:, 0])
        got = kernels.reflect_direction(input_ray[:, 1], normal[:, 1])
        np.testing.assert_allclose(to64(got), expected, rtol=0, atol=32 * EPS[dtype])


# ----------------------------------------------------------------------------- bad input
def test_refract_and_reflect_bad_input():
    v = torch.zeros(4, 2, 3)
    v[:, 1, 2] = -1
    nv = torch.zeros(4, 2, 3)
    nv[:, 1, 2] = 1
    with pytest.raises(ValueError, match="vector"):
        rt.refract(torch.zeros(4, 3), nv, 1.0, 1.5)
    with pytest.raises(ValueError, match="normvector"):
        rt.refract(v, torch.zeros(4, 2, 2), 1.0, 1.5)
    with pytest.raises(ValueError, match="normvector"):
        rt.refract(v, torch.zeros(3, 2, 3), 1.0, 1.5)
    with pytest.raises(ValueError, match="n1"):
        rt.refract(v, nv, torch.ones(3), 1.5)
    with pytest.raises(ValueError, match="n2"):
        rt.refract(v, nv, 1.0, torch.ones(2, 2))
    with pytest.raises(ValueError, match="input_ray"):
        rt.reflect(torch.zeros(4, 3, 3), nv)
    with pytest.raises(ValueError, match="normal"):
        rt.reflect(v, torch.zeros(5, 2, 3))
    with pytest.raises(TypeError, match="n1"):
        rt.refract(v, nv, "glass", 1.5)
