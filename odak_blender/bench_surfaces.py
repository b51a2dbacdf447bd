"""Rows of `python -m odak_blender bench` for the iterative surfaces: implicit, parametric
and height field, error against run time.

Each surface is timed on 200,000 rays (20,000 with --quick) in float32 and float64, with
its Newton iteration stopped at 1e9, 1e6, 1e4, 1e2 and 4 units in the last place of t
(`newton_ulps`): the iterations taken (search steps + Newton steps), the time per ray and
the worst error of the hit distance against a reference in `np.longdouble` (a 64-bit
mantissa on x86) written here, independently of the surface code:

- implicit, the torus (R = 2, r = 0.5): the roots of its quartic along the ray, from the
  eigenvalues of the companion matrix in float64, polished by Newton's method in long
  double; the nearest one in front;
- parametric, the saddle z = a (x^2 - y^2) over [-1, 1]^2 (a = 0.3): the quadratic in t,
  the nearest root in front inside the domain, in long double;
- height field, a 64 x 64 control grid sampled from q(x, y) = a x^2 + b y^2: a uniform
  cubic B-spline of samples of a quadratic is the quadratic plus a constant
  (a + b) h^2 / 3 away from the edge (h the spacing), so the intersection is a quadratic
  in t solved in long double (the rays land at least three cells inside the edge).

Rays start on a plane before each surface, aimed at points over it at up to 30 degrees.
"""
import copy

import numpy as np
import torch

from core import Rays

from .bench import error_note, time_intersections
from .bench_sag import _error

LD = np.longdouble
TOLERANCES = (1e9, 1e6, 1e4, 1e2, 4.0)
R_MAJOR, R_MINOR = 2.0, 0.5
SADDLE = 0.3
HF_SIZE, HF_GRID, HF_A, HF_B = 20.0, 64, 0.01, -0.006


def _directions(count, g, max_tilt=np.radians(30.0)):
    tilt = np.arccos(1 - g.random(count) * (1 - np.cos(max_tilt)))
    az = 2 * np.pi * g.random(count)
    return np.stack((np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), -np.cos(tilt)), 1)


def _aimed(targets, d, height):
    """Start points on the plane z = height for rays along d through targets."""
    s = (targets[:, 2] - height) / d[:, 2]
    return targets - s[:, None] * d


# ------------------------------------------------------------------ references
def _real_roots_ld(coefficients, o, d, f, df):
    """Real roots of quartics (rows of `coefficients` [m, 5], float64) polished in long double
    with f(o, d, t), df(o, d, t); complex ones become inf."""
    c = coefficients / coefficients[:, :1]
    m = c.shape[0]
    companion = np.zeros((m, 4, 4))
    companion[:, 0, :] = -c[:, 1:]
    companion[:, 1, 0] = companion[:, 2, 1] = companion[:, 3, 2] = 1.0
    roots = np.linalg.eigvals(companion)
    real = np.abs(roots.imag) <= 1e-6 * np.maximum(1.0, np.abs(roots))
    t = np.where(real, roots.real, np.inf).astype(LD)
    for _ in range(8):
        ok = np.isfinite(t)
        tt = np.where(ok, t, 0)
        step = f(o, d, tt) / df(o, d, tt)
        t = np.where(ok & np.isfinite(step), tt - step, t)
    return t


def reference_torus(origin, direction):
    o = origin.detach().cpu().numpy().astype(LD)
    d = direction.detach().cpu().numpy().astype(LD)
    R, r = LD(R_MAJOR), LD(R_MINOR)

    def parts(o, d):
        b, c = (o * d).sum(-1), (o * o).sum(-1)
        k = c + R * R - r * r
        dxy = d[:, 0] ** 2 + d[:, 1] ** 2
        od = o[:, 0] * d[:, 0] + o[:, 1] * d[:, 1]
        oxy = o[:, 0] ** 2 + o[:, 1] ** 2
        return np.stack([np.ones_like(b), 4 * b, 4 * b * b + 2 * k - 4 * R * R * dxy, 4 * b * k - 8 * R * R * od,
                         k * k - 4 * R * R * oxy], -1)

    def f(o, d, t):
        q = parts(o, d)
        return (((q[:, 0] * t + q[:, 1]) * t + q[:, 2]) * t + q[:, 3]) * t + q[:, 4]

    def df(o, d, t):
        q = parts(o, d)
        return ((4 * q[:, 0] * t + 3 * q[:, 1]) * t + 2 * q[:, 2]) * t + q[:, 3]

    roots = _real_roots_ld(parts(o, d).astype(np.float64), o, d,
                           lambda o_, d_, t: np.stack([f(o_, d_, t[:, j]) for j in range(4)], 1),
                           lambda o_, d_, t: np.stack([df(o_, d_, t[:, j]) for j in range(4)], 1))
    roots = np.where(roots > 1e-9, roots, np.inf)
    return roots.min(1)


def _nearest_quadratic(A, B, C, valid):
    """The smallest root t > 0 of A t^2 + B t + C (long double) for which valid(t) holds; inf if none."""
    disc = B * B - 4 * A * C
    real = disc >= 0
    root = np.sqrt(np.where(real, disc, 0))
    q = -(B + np.where(B >= 0, root, -root)) / 2
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = np.where(A != 0, q / A, -C / B)
        t2 = np.where(q != 0, C / q, np.inf)
    best = np.full(A.shape, np.inf, dtype=LD)
    for t in (t1, t2):
        ok = real & np.isfinite(t) & (t > 0)
        ok &= valid(np.where(ok, t, 0))
        best = np.where(ok & (t < best), t, best)
    return best


def reference_saddle(origin, direction):
    o = origin.detach().cpu().numpy().astype(LD)
    d = direction.detach().cpu().numpy().astype(LD)
    a = LD(SADDLE)
    # z = a (x^2 - y^2) with p = o + t d
    A = a * (d[:, 0] ** 2 - d[:, 1] ** 2)
    B = 2 * a * (o[:, 0] * d[:, 0] - o[:, 1] * d[:, 1]) - d[:, 2]
    C = a * (o[:, 0] ** 2 - o[:, 1] ** 2) - o[:, 2]

    def inside(t):
        x, y = o[:, 0] + t * d[:, 0], o[:, 1] + t * d[:, 1]
        return (np.abs(x) <= 1) & (np.abs(y) <= 1)

    return _nearest_quadratic(A, B, C, inside)


def reference_heightfield(origin, direction):
    o = origin.detach().cpu().numpy().astype(LD)
    d = direction.detach().cpu().numpy().astype(LD)
    h = LD(HF_SIZE) / (HF_GRID - 1)
    a, b = LD(HF_A), LD(HF_B)
    shift = (a + b) * h * h / 3
    # z = a x^2 + b y^2 + shift
    A = a * d[:, 0] ** 2 + b * d[:, 1] ** 2
    B = 2 * (a * o[:, 0] * d[:, 0] + b * o[:, 1] * d[:, 1]) - d[:, 2]
    C = a * o[:, 0] ** 2 + b * o[:, 1] ** 2 + shift - o[:, 2]
    return _nearest_quadratic(A, B, C, lambda t: np.ones(t.shape, dtype=bool))


# ------------------------------------------------------------------ the cases
def torus_case(count, g):
    from core.surfaces.implicit import torus

    phi = 2 * np.pi * g.random(count)
    theta = np.pi * (g.random(count) - 0.5) * 0.9  # on the upper half of the tube
    rho = R_MAJOR + R_MINOR * np.cos(theta)
    targets = np.stack((rho * np.cos(phi), rho * np.sin(phi), R_MINOR * np.abs(np.sin(theta)) + 0.1 * R_MINOR), 1)
    d = _directions(count, g)
    return torus(R_MAJOR, R_MINOR), _aimed(targets, d, 3.0), d, reference_torus


def saddle_case(count, g):
    from core.surfaces.parametric import Parametric

    u, v = 1.8 * g.random(count) - 0.9, 1.8 * g.random(count) - 0.9
    targets = np.stack((u, v, SADDLE * (u * u - v * v)), 1)
    d = _directions(count, g)
    surface = Parametric(lambda u, v, a: torch.stack((u, v, a * (u * u - v * v)), -1), (-1.0, 1.0), (-1.0, 1.0), {"a": SADDLE})
    return surface, _aimed(targets, d, 2.0), d, reference_saddle


def heightfield_case(count, g):
    from core.surfaces.heightfield import Heightfield

    nodes = np.linspace(-HF_SIZE / 2, HF_SIZE / 2, HF_GRID)
    x, y = np.meshgrid(nodes, nodes, indexing="xy")
    heights = HF_A * x * x + HF_B * y * y
    spacing = HF_SIZE / (HF_GRID - 1)
    reach = HF_SIZE / 2 - 4 * spacing
    d = _directions(count, g, np.radians(20.0))
    # aim at the quadratic's points at least four cells inside the edge; the rays' entry
    # into the slab of heights stays more than three cells inside for these tilts
    xs, ys = (2 * g.random(count) - 1) * (reach - 2.0), (2 * g.random(count) - 1) * (reach - 2.0)
    shift = (HF_A + HF_B) * spacing ** 2 / 3
    targets = np.stack((xs, ys, HF_A * xs * xs + HF_B * ys * ys + shift), 1)
    return Heightfield(torch.from_numpy(heights), (HF_SIZE, HF_SIZE)), _aimed(targets, d, 3.0), d, reference_heightfield


CASES = (("implicit torus R = 2, r = 0.5", "sphere tracing + Newton", torus_case),
         ("parametric saddle z = 0.3 (u^2 - v^2)", "tessellation search + Newton on (t, u, v)", saddle_case),
         ("height field 64 x 64, B-spline", "slab and exact slope bound (a ray steeper than every slope is bracketed at once), "
          "else the curvature-bound march; + Newton", heightfield_case))


def _iterations(surface):
    info = getattr(surface, "last_info", None)
    if info:
        return f"{info.get('steps', 0)} + {info.get('newton', 0)}"
    steps = getattr(surface, "last_iterations", None)
    return "-" if steps is None else str(steps)


def rows(quick=False):
    """Rows `surface, method, tolerance, iterations, dtype, rays, time_s, ns_per_ray, worst_error, note`
    (the cases timed in turn, best of 5 rounds, 2 with --quick)."""
    count = 20_000 if quick else 200_000
    repeats = 2 if quick else 5
    cases = []
    for name, method, make in CASES:
        try:
            base, o, d, reference_of = make(count, np.random.default_rng(11))
        except ImportError:  # pragma: no cover - a surface module missing from an install
            continue
        for dtype in (torch.float32, torch.float64):
            rays = Rays(torch.from_numpy(o).to(dtype), torch.from_numpy(d).to(dtype))
            reference = reference_of(rays.origin, rays.direction)
            for ulps in TOLERANCES:
                surface = copy.copy(base.to(dtype))
                surface.newton_ulps = ulps
                cases.append((name, method, dtype, ulps, surface, rays, reference))
    times = time_intersections([(c[4], c[5]) for c in cases], repeats)
    out = []
    for (name, method, dtype, ulps, surface, rays, reference), elapsed in zip(cases, times):
        with torch.no_grad():
            hit = surface.intersect(rays)  # (its iteration counters describe this call)
        error, differ = _error(torch.where(hit.mask, hit.t, torch.full_like(hit.t, float("inf"))), reference)
        out.append(dict(surface=name, method=method, tolerance=f"{ulps:g} ulps", iterations=_iterations(surface),
                        dtype=str(dtype).replace("torch.", ""), rays=count, time_s=elapsed,
                        ns_per_ray=elapsed / count * 1e9, worst_error=error, note=error_note(differ)))
    return out


if __name__ == "__main__":  # pragma: no cover
    for row in rows(quick=True):
        print(row)
