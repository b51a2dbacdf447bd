"""Implicit surfaces (core/surfaces/implicit.py): the nearest root of F along each ray and
its exact gradients, against independent truths: the closed-form sphere, the torus'
quartic solved in float64 and polished in np.longdouble, the ellipsoid's quadratic,
float64 finite differences (gradcheck)."""
import math

import numpy as np
import pytest
import torch
from torch.autograd import gradcheck

from core.detector import Detector
from core.elements import Element
from core.ray import Rays
from core.scene import Scene, trace
from core.surfaces import Sphere
from core.surfaces.implicit import Implicit, gyroid, superellipsoid, torus

F64 = torch.float64
LD = np.longdouble


def unit(v):
    return torch.nn.functional.normalize(v, dim=-1)


def sphere_field(p, c, r):
    return ((p - c) ** 2).sum(-1) - r * r


# ----------------------------------------------------------------------------- sphere, three ways
def random_rays(m, seed=0):
    g = torch.Generator().manual_seed(seed)
    o = torch.randn(m, 3, generator=g, dtype=F64) * 0.6 + torch.tensor([0.0, 0.0, -5.0], dtype=F64)
    d = unit(torch.randn(m, 3, generator=g, dtype=F64) * 0.3 + torch.tensor([0.0, 0.0, 1.0], dtype=F64))
    return o, d


def test_sphere_as_implicit_matches_the_closed_form_on_100000_rays():
    """t, points, normals and hit masks of F = |p - c|^2 - r^2 against `Sphere`, to 1e-12,
    on 100,000 rays of which about a third miss. Rays within 1e-6 of tangency (the line's
    distance from the centre within 1e-6 of r) are left out: there the root is double and
    either answer is right to the precision of the input."""
    c, r = torch.tensor([0.1, -0.2, 0.3], dtype=F64), 1.3
    o, d = random_rays(100_000)
    rays = Rays(o, d)
    implicit = Implicit(sphere_field, [[-1.3, -1.6, -1.1], [1.5, 1.2, 1.7]], {"c": c, "r": r})
    a, b = implicit.intersect(rays), Sphere(c, r).intersect(rays)
    # the line's distance from the centre (float64, independent of both)
    f = o - c
    h = (f - (f * d).sum(-1, keepdim=True) * d).norm(dim=-1)
    clear = (h - r).abs() > 1e-6
    assert 0.2 < float(a.mask.double().mean()) < 0.8
    assert torch.equal(a.mask[clear], b.mask[clear])
    both = a.mask & b.mask & clear
    assert float((a.t[both] - b.t[both]).abs().max()) < 1e-12
    assert float((a.point[both] - b.point[both]).abs().max()) < 1e-12
    assert float((a.normal[both] - b.normal[both]).abs().max()) < 1e-12
    assert torch.equal(a.front[both], b.front[both])
    assert implicit.last_info["unresolved"] == 0 and implicit.last_info["violations"] == 0


def test_sphere_as_implicit_gradients_match_the_closed_form():
    """d(sum of hit points and normals)/d(centre, radius, origins, directions) through the
    implicit function theorem against autograd through the closed-form sphere, NaN-free
    although a third of the rays miss."""
    o, d = random_rays(2000, seed=3)

    def loss(surface_of, c, r, o, d):
        hit = surface_of(c, r).intersect(Rays(o, d))
        w = torch.linspace(0.5, 1.5, 3, dtype=F64)
        return ((hit.point * w).sum(-1) * hit.mask).sum() + ((hit.normal * w.flip(0)).sum(-1) * hit.mask).sum()

    grads = []
    for make in (lambda c, r: Implicit(sphere_field, [[-1.3, -1.6, -1.1], [1.5, 1.2, 1.7]], {"c": c, "r": r}),
                 lambda c, r: Sphere(c, r)):
        c = torch.tensor([0.1, -0.2, 0.3], dtype=F64, requires_grad=True)
        r = torch.tensor(1.3, dtype=F64, requires_grad=True)
        oo, dd = o.clone().requires_grad_(True), d.clone().requires_grad_(True)
        grads.append(torch.autograd.grad(loss(make, c, r, oo, dd), (c, r, oo, dd)))
    for mine, truth in zip(*grads):
        assert bool(torch.isfinite(mine).all())
        assert float((mine - truth).abs().max()) < 1e-9 * max(1.0, float(truth.abs().max()))


# ----------------------------------------------------------------------------- torus and its quartic
R_MAJOR, R_MINOR = 2.0, 0.5


def torus_roots(o, d, R=R_MAJOR, r=R_MINOR):
    """Every real root of the torus' quartic along each ray (unit d), in np.longdouble.

    |p|^2 = t^2 + 2 b t + c with b = o.d, c = o.o; (|p|^2 + R^2 - r^2)^2 = 4 R^2 (x^2 + y^2)
    expands into a quartic in t whose roots np.roots finds in float64; each is polished
    by Newton's method in long double."""
    out = []
    for oi, di in zip(o.astype(LD), d.astype(LD)):
        b, c = (oi * di).sum(), (oi * oi).sum()
        k = c + R * R - r * r
        dxy2 = di[0] ** 2 + di[1] ** 2
        oxy_dxy = oi[0] * di[0] + oi[1] * di[1]
        oxy2 = oi[0] ** 2 + oi[1] ** 2
        # (t^2 + 2 b t + k)^2 - 4 R^2 (dxy2 t^2 + 2 oxy_dxy t + oxy2)
        coeffs = [1.0, 4 * b, 4 * b * b + 2 * k - 4 * R * R * dxy2, 4 * b * k - 8 * R * R * oxy_dxy, k * k - 4 * R * R * oxy2]
        roots = np.roots(np.array(coeffs, dtype=np.float64))
        real = [LD(z.real) for z in roots if abs(z.imag) < 1e-6 * max(1.0, abs(z))]
        polished = []
        for t in real:
            for _ in range(8):
                f = (((t + 4 * b) * t + LD(coeffs[2])) * t + LD(coeffs[3])) * t + LD(coeffs[4])
                df = ((4 * t + 12 * b) * t + 2 * LD(coeffs[2])) * t + LD(coeffs[3])
                if df == 0:
                    break
                t = t - f / df
            polished.append(t)
        out.append(sorted(polished))
    return out


def torus_cases():
    """Rays of the stiff kinds: along the axis (none hit: through the hole), through the
    hole obliquely, straight down onto the tube, grazing the tube's top (tangent, z = r
    plane, moving along x at y = R) just inside and just outside, from inside the tube,
    and random rays. (o, d) float64."""
    o, d = [], []
    for x in (0.0, 0.3, -1.2):
        o.append([x, 0.0, 3.0]), d.append([0.0, 0.0, -1.0])          # along the axis / through the hole
    o.append([0.0, 0.0, 3.0]), d.append([0.3, 0.1, -1.0])            # obliquely through the hole
    o.append([2.0, 0.0, 3.0]), d.append([0.0, 0.0, -1.0])            # down onto the tube's top
    o.append([-6.0, 2.0, 0.5 - 1e-4]), d.append([1.0, 0.0, 0.0])     # skimming just under the top
    o.append([-6.0, 2.0, 0.5 + 1e-4]), d.append([1.0, 0.0, 0.0])     # passing just over it
    o.append([2.1, 0.0, 0.1]), d.append([0.2, 0.7, 0.3])             # from inside the tube
    o.append([-2.0, 0.0, 0.0]), d.append([1.0, 0.0, 0.0])            # from the tube's centre circle, across the hole
    o.append([-6.0, 0.0, 0.0]), d.append([1.0, 0.0, 0.0])            # four roots in the torus' plane
    g = torch.Generator().manual_seed(7)
    ro = torch.randn(400, 3, generator=g, dtype=F64) * torch.tensor([1.5, 1.5, 0.5], dtype=F64) + torch.tensor([0.0, 0.0, 4.0], dtype=F64)
    rd = unit(torch.randn(400, 3, generator=g, dtype=F64) * 0.5 + torch.tensor([0.0, 0.0, -1.0], dtype=F64))
    o = torch.cat((torch.tensor(o, dtype=F64), ro))
    d = torch.cat((unit(torch.tensor(d, dtype=F64)), rd))
    return o, d


@pytest.mark.parametrize("source", ["named", "expression"])
def test_torus_nearest_root_against_the_quartic(source):
    o, d = torus_cases()
    if source == "named":
        surface = torus(R_MAJOR, R_MINOR)
    else:
        surface = Implicit(lambda p, R, r: (torch.sqrt(p[:, 0] ** 2 + p[:, 1] ** 2) - R) ** 2 + p[:, 2] ** 2 - r ** 2,
                           [[-2.6, -2.6, -0.6], [2.6, 2.6, 0.6]], {"R": R_MAJOR, "r": R_MINOR})
    hit = surface.intersect(Rays(o, d))
    roots = torus_roots(o.numpy(), d.numpy())
    tol = 1e-12
    for i, rs in enumerate(roots):
        ahead = [t for t in rs if t > 1e-9]
        if i < 3:
            assert not ahead and not bool(hit.mask[i]), f"ray {i} along the axis must pass through the hole"
        if ahead:
            assert bool(hit.mask[i]), f"ray {i}: missed the root at t = {float(ahead[0])}"
            assert abs(float(hit.t[i]) - float(ahead[0])) <= tol * max(1.0, float(ahead[0])), \
                f"ray {i}: t = {float(hit.t[i])!r}, nearest root {float(ahead[0])!r} of {[float(t) for t in rs]}"
        else:
            assert not bool(hit.mask[i]), f"ray {i}: hit at t = {float(hit.t[i])} where the quartic has no root ahead"
    assert len([t for t in roots[9] if t > 0]) == 4  # the ray in the torus' plane has four roots
    assert bool(hit.mask[5]) and not bool(hit.mask[6])  # skims under the top / passes over it
    assert surface.last_info["violations"] == 0 and surface.last_info["unresolved"] == 0


def test_torus_normals_are_the_gradient_of_f():
    o, d = torus_cases()
    hit = torus(R_MAJOR, R_MINOR).intersect(Rays(o, d))
    p = hit.point[hit.mask]
    rho = p[:, :2].norm(dim=-1, keepdim=True)
    # the closed-form outward normal: from the tube's centre circle to the point
    centre = torch.cat((p[:, :2] / rho * R_MAJOR, torch.zeros_like(rho)), -1)
    n = unit(p - centre)
    assert float((hit.normal[hit.mask] - n).abs().max()) < 1e-12


def test_rays_leaving_the_surface_find_the_far_side_not_their_start():
    """A ray that starts on the tube (as after a refraction) going inward meets the tube's
    far side: the chord of the circle, 2 r cos(angle), not t ~ 0."""
    angles = torch.linspace(0.1, 1.3, 7, dtype=F64)
    start = torch.stack((R_MAJOR + R_MINOR * torch.cos(angles), torch.zeros_like(angles), R_MINOR * torch.sin(angles)), -1)
    inward = -unit(start - torch.tensor([R_MAJOR, 0.0, 0.0], dtype=F64))
    tilt = unit(inward + torch.tensor([0.0, 0.0, 0.2], dtype=F64))
    surface = torus(R_MAJOR, R_MINOR)
    for d in (inward, tilt):
        hit = surface.intersect(Rays(start, d), leaving=torch.zeros(7, dtype=torch.long))
        assert bool(hit.mask.all())
        if d is inward:  # through the centre circle: the diameter
            assert float((hit.t - 2 * R_MINOR).abs().max()) < 1e-12
        assert bool((hit.t > 0.1).all())
    # outward from the surface: nothing more (the ray leaves the torus for good)
    out = surface.intersect(Rays(start + 0.0, -inward), leaving=torch.zeros(7, dtype=torch.long))
    assert not bool(out.mask.any())


# ----------------------------------------------------------------------------- gradients
def test_gradcheck_t_with_respect_to_f_parameters_and_rays():
    o, d = torus_cases()
    o, d = o[3:12].clone(), d[3:12].clone()

    def t_of(R, r, o, d):
        hit = torus(R, r).intersect(Rays(o, unit(d)))
        return torch.where(hit.mask, hit.t, torch.zeros_like(hit.t))

    R = torch.tensor(R_MAJOR, dtype=F64, requires_grad=True)
    r = torch.tensor(R_MINOR, dtype=F64, requires_grad=True)
    assert gradcheck(t_of, (R, r, o.requires_grad_(True), d.requires_grad_(True)), eps=1e-7, atol=1e-6)


def test_gradcheck_detector_image_through_a_glass_torus():
    """A detector image of rays refracted through a glass torus, differentiated with
    respect to R and r (float64 finite differences are the truth), some rays missing."""
    def image_of(R, r):
        xs = torch.linspace(1.55, 2.45, 7, dtype=F64)
        o = torch.stack((xs, torch.full_like(xs, 0.05), torch.full_like(xs, 3.0)), -1)
        d = unit(torch.tensor([[0.02, 0.01, -1.0]], dtype=F64).expand(7, 3))
        rays = Rays(o, d, power=torch.ones(7, dtype=F64), wavelength=torch.full((7,), 550.0, dtype=F64))
        scene = Scene([], [Element("torus", torus(R, r), "refract", 1.5)],
                      Detector([2.0, 0.0, -3.0], [0.0, 0.0, 1.0], [4.0, 4.0], (16, 16)))
        return trace(scene, rays=rays, dtype=F64).image

    R = torch.tensor(R_MAJOR, dtype=F64, requires_grad=True)
    r = torch.tensor(R_MINOR, dtype=F64, requires_grad=True)
    image = image_of(R, r)
    assert float(image.detach().sum()) > 0
    assert gradcheck(image_of, (R, r), eps=1e-7, atol=1e-5)


def test_gradients_are_nan_free_when_most_rays_miss():
    o, d = torus_cases()
    R = torch.tensor(R_MAJOR, dtype=F64, requires_grad=True)
    oo = o.clone().requires_grad_(True)
    hit = torus(R, R_MINOR).intersect(Rays(oo, d))
    assert 0 < int(hit.mask.sum()) < len(o)
    loss = (hit.point.sum(-1) * hit.mask).sum() + (hit.normal.sum(-1)).sum()
    gR, go = torch.autograd.grad(loss, (R, oo))
    assert bool(torch.isfinite(gR)) and bool(torch.isfinite(go).all())
    assert bool((go[~hit.mask] == 0).all())


# ----------------------------------------------------------------------------- named surfaces, float32
def test_ellipsoid_superellipsoid_against_its_quadratic():
    a = torch.tensor([1.0, 0.6, 0.4], dtype=F64)
    surface = superellipsoid(a, (1.0, 1.0), center=(0.2, 0.0, 0.0))
    o, d = random_rays(5000, seed=11)
    o = o * torch.tensor([1.0, 1.0, 1.0], dtype=F64)
    hit = surface.intersect(Rays(o, d))
    # (o + t d - c) / a on the unit sphere: a quadratic in t
    q, w = (o - torch.tensor([0.2, 0.0, 0.0], dtype=F64)) / a, d / a
    A, B, C = (w * w).sum(-1), 2 * (q * w).sum(-1), (q * q).sum(-1) - 1
    disc = B * B - 4 * A * C
    real = disc > 1e-9
    t_ref = (-B - torch.sqrt(disc.clamp(min=0))) / (2 * A)
    assert torch.equal(hit.mask[real | (disc < -1e-9)], real[real | (disc < -1e-9)])
    assert float((hit.t[real] - t_ref[real]).abs().max()) < 1e-11


def test_gyroid_hits_lie_on_the_sheet_or_the_box():
    box = [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]
    surface = gyroid(1.0, 0.3, box)
    o, d = random_rays(3000, seed=5)
    hit = surface.intersect(Rays(o * 0.5, d))
    p = hit.point[hit.mask]
    k = 2 * math.pi
    x, y, z = (k * p[:, i] for i in range(3))
    g = torch.sin(x) * torch.cos(y) + torch.sin(y) * torch.cos(z) + torch.sin(z) * torch.cos(x)
    on_sheet = (g.abs() - 0.3).abs() < 1e-10
    on_box = ((p.abs() - 1.0).abs() < 1e-12).any(-1) & (g.abs() <= 0.3 + 1e-10)
    assert bool((on_sheet | on_box).all())
    assert int(on_sheet.sum()) > 0 and int(on_box.sum()) > 0
    assert surface.last_info["violations"] == 0


def test_float32_torus_agrees_with_float64():
    o, d = torus_cases()
    t64 = torus(R_MAJOR, R_MINOR).intersect(Rays(o, d))
    s32 = torus(R_MAJOR, R_MINOR).to(torch.float32)
    t32 = s32.intersect(Rays(o.float(), d.float()))
    clear = torch.ones(len(o), dtype=torch.bool)
    clear[5:7] = False  # the two rays 1e-4 from tangency: below float32's search tolerance
    assert torch.equal(t32.mask[clear], t64.mask[clear])
    both = t32.mask & t64.mask & clear
    assert float((t32.t[both].double() - t64.t[both]).abs().max()) < 2e-5


# ----------------------------------------------------------------------------- bad input, safeguard
def test_bounds_that_cut_the_surface_are_refused():
    with pytest.raises(ValueError, match=r"bounds: F is .* on the box's boundary; the box must hold the whole surface"):
        Implicit(sphere_field, [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]], {"c": torch.zeros(3, dtype=F64), "r": 1.2})
    with pytest.raises(ValueError, match=r"bounds: expected finite lo < hi"):
        Implicit(sphere_field, [[1.0, -1.0, -1.0], [-1.0, 1.0, 1.0]], {"c": torch.zeros(3, dtype=F64), "r": 0.5})
    with pytest.raises(ValueError, match=r"lipschitz: expected a number > 0"):
        Implicit(sphere_field, [[-1, -1, -1], [1, 1, 1]], {"c": torch.zeros(3, dtype=F64), "r": 0.5}, lipschitz=-1.0)
    with pytest.raises(ValueError, match=r"minor_radius: expected a number below major_radius"):
        torus(1.0, 2.0)


def test_an_estimate_that_is_no_bound_is_caught_and_raised():
    """A Lipschitz 'bound' 100 times too small: safe steps cross roots; each crossing is
    counted and still brackets a root of F."""
    c = torch.zeros(3, dtype=F64)
    surface = Implicit(sphere_field, [[-1.2, -1.2, -1.2], [1.2, 1.2, 1.2]], {"c": c, "r": 1.0}, lipschitz=0.04)
    o, d = random_rays(500, seed=2)
    hit = surface.intersect(Rays(o, d))
    assert surface.last_info["violations"] > 0
    assert float((hit.point[hit.mask].norm(dim=-1) - 1.0).abs().max()) < 1e-12
    estimated = Implicit(sphere_field, [[-1.2, -1.2, -1.2], [1.2, 1.2, 1.2]], {"c": c, "r": 1.0})
    assert estimated.lipschitz_bound() >= 2 * 1.2 * math.sqrt(3) * 0.99  # |grad F| = 2|p| <= 2 sqrt(3) 1.2 on the box


def test_named_surfaces_pickle_with_their_fields():
    """A scene is sharded over processes by pickling it: the named surfaces' fields go with them."""
    import pickle

    o, d = torus_cases()
    for surface in (torus(R_MAJOR, R_MINOR, axis=(0.1, 0.0, 1.0)), superellipsoid((2.0, 2.0, 0.5), (0.5, 1.0)),
                    gyroid(2.0, 0.3, [[-2.0, -2.0, -0.5], [2.0, 2.0, 0.5]])):
        copy = pickle.loads(pickle.dumps(surface))
        a, b = surface.intersect(Rays(o, d)), copy.intersect(Rays(o, d))
        assert torch.equal(a.mask, b.mask) and torch.equal(a.t, b.t)
        assert int(a.mask.sum()) > 0
