"""Sag-surface rows for `python -m odak_blender bench`: error against run time.

`rows(quick)` times `Sag.intersect` (hit distance, point and normal) on 1,000,000 rays
(100,000 with --quick) for a sphere cap, two conics (a paraboloid k = -1, a hyperboloid
k = -2) and a strong even asphere (a conic with A4, A6, A8), each behind a circular
aperture, in float32 and float64, and measures the worst error of the hit distance
against an extended-precision reference written here, independently of the kernels:

- sphere cap and conics: the conic's quadratic in t, solved in `np.longdouble` (a
  64-bit mantissa on x86) with the stable pair of roots, the nearest root in front that
  lies on the sheet through the vertex and inside the aperture;
- the asphere: the span of the ray inside the aperture's cylinder and the slab of z the
  surface fills, the first sign change of f(t) = z(t) - sag(r(t)) on a grid of that span,
  then a safeguarded Newton iteration (bisection when a step leaves the bracket) in
  `np.longdouble` until a step moves t by less than 4 of its ulps.

The asphere is also timed with `Sag.newton_ulps` set to 1e9, 1e6, 1e4, 1e2 and 4 ulps (the
iteration stops when no step moves t by more than that many units in its last place):
the iteration count (`Sag.last_iterations` after the call), the error and the time at
each. Rays start on a plane before the surface, aimed at points of the surface within
0.9 of the aperture radius at up to 15 degrees from the axis. Needs no Blender.
"""
import copy
import math

import numpy as np
import torch

from core import Rays
from core.surfaces import Circular
from core.surfaces.sag import Sag

from .bench import error_note, time_intersections

LD = np.longdouble
APERTURE = 10.0  # mm, the radius of every surface's circular aperture
START_Z = -10.0  # the rays start on this plane, before every surface
MAX_TILT = math.radians(15.0)

# name, radius, conic, aspheric (A4, A6, A8)
SURFACES = [
    ("sphere cap, R = 20", 20.0, 0.0, ()),
    ("paraboloid, R = 20, k = -1", 20.0, -1.0, ()),
    ("hyperboloid, R = 20, k = -2", 20.0, -2.0, ()),
    ("even asphere, R = 30, k = -0.8, A4..A8", 30.0, -0.8, (1e-4, -4e-7, 1e-9)),
]
TOLERANCES = (1e9, 1e6, 1e4, 1e2, 4.0)  # newton_ulps for the asphere


# ------------------------------------------------------------------ the reference
def _sag64(r2, c, k, coefficients):
    """The sag and dz/d(r^2) in NumPy (float64 or longdouble, the dtype of r2)."""
    one = r2.dtype.type(1)
    s = np.sqrt(np.maximum(one - (one + k) * c * c * r2, 0))
    z = c * r2 / (one + s)
    with np.errstate(divide="ignore", invalid="ignore"):
        slope = np.where(s > 0, c / (2 * s), np.inf)
    power = r2 * r2
    dpower = 2 * r2
    for i, a in enumerate(coefficients):  # A_(2i+4) r^(2i+4) = a u^(i+2), u = r^2
        a = r2.dtype.type(a)
        z = z + a * power
        slope = slope + a * dpower
        dpower = power * (i + 3)
        power = power * r2
    return z, slope


def _f(o, d, t, c, k, coefficients):
    """f(t) = z(t) - sag(r(t)^2) and df/dt for arrays of rays (o, d: [m, 3]; t: [m])."""
    p = o + t[:, None] * d
    r2 = p[:, 0] * p[:, 0] + p[:, 1] * p[:, 1]
    z, slope = _sag64(r2, c, k, coefficients)
    radial = p[:, 0] * d[:, 0] + p[:, 1] * d[:, 1]
    return p[:, 2] - z, d[:, 2] - 2 * slope * radial


def reference_conic(origin, direction, radius, conic, aperture):
    """Nearest hit of each ray with the conic c (x^2 + y^2 + (1 + k) z^2) = 2 z, vertex at
    the origin, on its vertex sheet (1 - c (1 + k) z >= 0) inside r <= aperture; inf for
    a miss. Everything in longdouble."""
    o = origin.detach().cpu().numpy().astype(LD)
    d = direction.detach().cpu().numpy().astype(LD)
    c, k1 = LD(1) / LD(radius), LD(1) + LD(conic)
    ox, oy, oz = o.T
    dx, dy, dz = d.T
    A = c * (dx * dx + dy * dy + k1 * dz * dz)
    B = 2 * (c * (ox * dx + oy * dy + k1 * oz * dz) - dz)
    C = c * (ox * ox + oy * oy + k1 * oz * oz) - 2 * oz
    disc = B * B - 4 * A * C
    real = disc >= 0
    root = np.sqrt(np.where(real, disc, 0))
    q = -(B + np.where(B >= 0, root, -root)) / 2
    with np.errstate(divide="ignore", invalid="ignore"):
        linear = A == 0
        t1 = np.where(linear, -C / np.where(B != 0, B, 1), C / q)
        t2 = np.where(linear, np.inf, q / np.where(linear, 1, A))
    best = np.full(t1.shape, np.inf, dtype=LD)
    for t in (t1, t2):
        p = o + np.where(np.isfinite(t), t, 0)[:, None] * d
        ok = real & np.isfinite(t) & (t > 0) & (1 - c * k1 * p[:, 2] >= 0)
        ok &= p[:, 0] * p[:, 0] + p[:, 1] * p[:, 1] <= LD(aperture) ** 2
        best = np.where(ok & (t < best), t, best)
    return best


def reference_asphere(origin, direction, radius, conic, coefficients, aperture, samples=24, chunk=100_000):
    """Nearest root of f(t) = z(t) - sag(r(t)^2) along each ray inside r <= aperture: the
    first sign change of f on a grid over the ray's span inside the cylinder and the slab
    of z the surface fills (float64), then safeguarded Newton in longdouble; inf for a miss."""
    c = 1.0 / radius
    r = np.linspace(0.0, aperture, 20001)
    zs, slope = _sag64(r * r, c, conic, coefficients)
    pad = 2 * aperture / 20000 * float(np.abs(2 * r * slope).max()) + 1e-9
    z_lo, z_hi = float(zs.min()) - pad, float(zs.max()) + pad
    o_all = origin.detach().cpu().double().numpy()
    d_all = direction.detach().cpu().double().numpy()
    o_ld_all = origin.detach().cpu().numpy().astype(LD)
    d_ld_all = direction.detach().cpu().numpy().astype(LD)
    out = np.full(o_all.shape[0], np.inf, dtype=LD)
    for start in range(0, o_all.shape[0], chunk):
        o, d = o_all[start:start + chunk], d_all[start:start + chunk]
        # The span inside the slab and inside the cylinder x^2 + y^2 <= aperture^2.
        with np.errstate(divide="ignore", invalid="ignore"):
            a, b = (z_lo - o[:, 2]) / d[:, 2], (z_hi - o[:, 2]) / d[:, 2]
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        qa = d[:, 0] ** 2 + d[:, 1] ** 2
        qb = o[:, 0] * d[:, 0] + o[:, 1] * d[:, 1]
        qc = o[:, 0] ** 2 + o[:, 1] ** 2 - aperture ** 2
        disc = qb * qb - qa * qc
        tilted = qa > 0
        with np.errstate(divide="ignore", invalid="ignore"):
            root = np.sqrt(np.maximum(disc, 0))
            c1, c2 = (-qb - root) / qa, (-qb + root) / qa
        lo = np.where(tilted, np.maximum(lo, c1), lo)
        hi = np.where(tilted, np.minimum(hi, c2), np.where(qc <= 0, hi, -1.0))
        hi = np.where(tilted & (disc < 0), -1.0, hi)
        lo = np.maximum(lo, 0.0)
        span = lo < hi
        grid = lo[:, None] + (hi - lo)[:, None] * np.linspace(0.0, 1.0, samples + 1)[None, :]
        values = np.stack([_f(o, d, grid[:, j], c, conic, coefficients)[0] for j in range(samples + 1)], 1)
        change = (values[:, :-1] * values[:, 1:] <= 0) & span[:, None]
        found = change.any(1)
        first = np.argmax(change, 1)
        rows = np.arange(o.shape[0])
        left, right = grid[rows, first], grid[rows, first + 1]
        # Newton in longdouble inside [left, right], bisection where a step leaves it.
        ol, dl = o_ld_all[start:start + chunk], d_ld_all[start:start + chunk]
        cl, kl = LD(1) / LD(radius), LD(conic)
        coef = [LD(x) for x in coefficients]
        a_, b_ = left.astype(LD), right.astype(LD)
        f_a = _f(ol, dl, a_, cl, kl, coef)[0]
        t = (a_ + b_) / 2
        eps = np.finfo(LD).eps
        for _ in range(200):
            f, df = _f(ol, dl, t, cl, kl, coef)
            same = np.sign(f) == np.sign(f_a)
            a_, b_ = np.where(same, t, a_), np.where(same, b_, t)
            f_a = np.where(same, f, f_a)
            with np.errstate(divide="ignore", invalid="ignore"):
                new = t - f / df
            outside = ~((new >= a_) & (new <= b_)) | ~np.isfinite(new)
            new = np.where(outside, (a_ + b_) / 2, new)
            moved = np.abs(new - t)
            t = np.where(found, new, t)
            if not bool((found & (moved > 4 * eps * np.abs(t)) & (f != 0)).any()):
                break
        out[start:start + chunk] = np.where(found, t, np.inf)
    return out


# ------------------------------------------------------------------ the rays
def rays_for(radius, conic, coefficients, count, seed=5):
    """float64 rays from the plane z = START_Z aimed at points of the surface within 0.9
    of the aperture radius, up to 15 degrees from the axis."""
    g = np.random.default_rng(seed)
    rho = 0.9 * APERTURE * np.sqrt(g.random(count))
    phi = 2 * np.pi * g.random(count)
    x, y = rho * np.cos(phi), rho * np.sin(phi)
    z, _ = _sag64(x * x + y * y, 1.0 / radius, conic, coefficients)
    tilt = np.arccos(1 - g.random(count) * (1 - np.cos(MAX_TILT)))  # uniform over the cap of directions
    az = 2 * np.pi * g.random(count)
    d = np.stack((np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)), 1)
    s = (z - START_Z) / d[:, 2]
    o = np.stack((x, y, z), 1) - s[:, None] * d
    return torch.from_numpy(o), torch.from_numpy(d)


def _error(t, reference):
    """(worst |t - t_ref| / max(|t_ref|, 1) over the rays both call hits, hit/miss disagreements)."""
    t = t.detach().cpu().numpy().astype(LD)
    both = np.isfinite(reference) & np.isfinite(t)
    differ = int((np.isfinite(reference) != np.isfinite(t)).sum())
    if not both.any():
        return 0.0, differ
    return float(np.max(np.abs(t[both] - reference[both]) / np.maximum(np.abs(reference[both]), 1))), differ


def rows(quick=False):
    """Rows `surface, method, tolerance, iterations, dtype, rays, time_s, ns_per_ray, worst_error, note`.

    Every case is timed once per round, the cases in turn (`best_times`), best of 5 rounds
    (2 with --quick), so that a slow spell of a shared machine falls on all of them alike."""
    count = 100_000 if quick else 1_000_000
    repeats = 2 if quick else 5
    cases = []
    for name, radius, conic, coefficients in SURFACES:
        o64, d64 = rays_for(radius, conic, coefficients, count)
        asphere = bool(coefficients)
        base = Sag(radius, conic, coefficients, aperture=Circular(APERTURE))
        for dtype in (torch.float32, torch.float64):
            o, d = o64.to(dtype), d64.to(dtype)
            rays = Rays(o, d)
            # The reference on the very inputs of this dtype (rounded to it).
            if asphere:
                reference = reference_asphere(o, d, radius, conic, coefficients, APERTURE)
            else:
                reference = reference_conic(o, d, radius, conic, APERTURE)
            for ulps in (TOLERANCES if asphere else (None,)):
                surface = copy.copy(base.to(dtype))
                if ulps is not None:
                    surface.newton_ulps = ulps
                cases.append((name, asphere, dtype, ulps, surface, rays, reference))
    times = time_intersections([(c[4], c[5]) for c in cases], repeats)
    out = []
    for (name, asphere, dtype, ulps, surface, rays, reference), elapsed in zip(cases, times):
        with torch.no_grad():
            hit = surface.intersect(rays)  # (its iteration counters describe this call)
        iterations = getattr(surface, "last_iterations", None) if asphere else 0
        error, differ = _error(hit.t, reference)
        out.append(dict(surface=name,
                        method=("safeguarded Newton from the conic" if asphere else "closed form (conic roots)"),
                        tolerance="-" if ulps is None else f"{ulps:g} ulps",
                        iterations="-" if iterations is None else str(iterations),
                        dtype=str(dtype).replace("torch.", ""), rays=count, time_s=elapsed,
                        ns_per_ray=elapsed / count * 1e9, worst_error=error, note=error_note(differ)))
    return out


if __name__ == "__main__":  # pragma: no cover
    for row in rows(quick=True):
        print(row)
