"""`python -m odak_blender bench`: error against run time for the core's methods.

Every error is measured against a reference computed with NumPy's extended precision
(`np.longdouble`, a 64-bit mantissa on x86) by a formula written independently of the
kernel under test, on the very same input values. Times are the best of several runs
in this process, so ratios between rows are meaningful on a shared, noisy machine.
Needs no Blender.
"""
import math
import time

import numpy as np
import torch

from core import kernels, raytracing, tools

LD = np.longdouble


def best_time(fn, repeats=5, min_seconds=0.05):
    """Best wall time of one call of `fn` (repeated until `min_seconds` per sample)."""
    fn()
    calls = 1
    while True:
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        if time.perf_counter() - start >= min_seconds or calls >= 1 << 16:
            break
        calls *= 2
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        samples.append((time.perf_counter() - start) / calls)
    return min(samples)


def best_times(fns, repeats=20):
    """Best wall time of one call of each function of `fns` (a dict), the calls taken in
    turn, so that a slow spell of a shared machine falls on all of them alike: the ratio
    of two entries is the figure to read."""
    for fn in fns.values():
        fn()
    best = {name: math.inf for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            best[name] = min(best[name], time.perf_counter() - start)
    return best


def time_intersections(pairs, repeats):
    """The best time of `surface.intersect(rays)` for each `(surface, rays)` pair, the pairs
    timed in turn (`best_times`), without gradients."""
    fns = {k: (lambda surface, rays: lambda: surface.intersect(rays))(surface, rays) for k, (surface, rays) in enumerate(pairs)}
    with torch.no_grad():
        best = best_times(fns, repeats=repeats)
    return [best[k] for k in range(len(pairs))]


def error_note(differ):
    """The error measure of the iterative surfaces' rows, with the hit/miss disagreements."""
    return "distance error / max(distance, 1) vs longdouble" + (f"; {differ} hit/miss differ" if differ else "")


def _ld(tensor):
    return tensor.detach().cpu().numpy().astype(LD)


def _ld_dot(a, b):
    return (a * b).sum(-1)


def reference_sphere(origin, direction, center, radius):
    """Nearest root in front, with the discriminant from the cross product |f x u|."""
    o, d, c, r = _ld(origin), _ld(direction), _ld(center), _ld(radius)
    length = np.sqrt(_ld_dot(d, d))
    u = d / length[:, None]
    f = o - c
    h2 = _ld_dot(np.cross(f, u), np.cross(f, u))
    disc = r * r - h2
    b = _ld_dot(f, u)
    root = np.sqrt(np.where(disc >= 0, disc, 0))
    t1, t2 = -b - root, -b + root
    t = np.where(t1 > 0, t1, np.where(t2 > 0, t2, np.inf))
    t = np.where(disc >= 0, t, np.inf)
    return t / length


def reference_triangle(origin, direction, v0, v1, v2):
    """Moller-Trumbore (JGT 2(1), 1997) in extended precision; inf for a miss."""
    o, d, a, b, c = (_ld(x) for x in (origin, direction, v0, v1, v2))
    e1, e2 = b - a, c - a
    p = np.cross(d, e2)
    det = _ld_dot(e1, p)
    s = o - a
    u = _ld_dot(s, p) / det
    q = np.cross(s, e1)
    v = _ld_dot(d, q) / det
    t = _ld_dot(e2, q) / det
    inside = (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
    return np.where(inside, t, np.inf)


def reference_refract(direction, normal, n1, n2):
    d, n = _ld(direction), _ld(normal)
    d = d / np.sqrt(_ld_dot(d, d))[:, None]
    n = n / np.sqrt(_ld_dot(n, n))[:, None]
    cos_i = -_ld_dot(d, n)
    n = np.where(cos_i[:, None] < 0, -n, n)
    cos_i = np.abs(cos_i)
    mu = LD(n1) / LD(n2)
    k = 1 - mu * mu * (1 - cos_i * cos_i)
    return mu * d + (mu * cos_i - np.sqrt(np.where(k > 0, k, np.nan)))[:, None] * n


def reference_reflect(direction, normal):
    d, n = _ld(direction), _ld(normal)
    return d - (2 * _ld_dot(d, n) / _ld_dot(n, n))[:, None] * n


def relative_error(value, reference):
    value = value.detach().cpu().numpy().astype(LD)
    both = np.isfinite(reference) & np.isfinite(value)
    disagree = np.isfinite(reference) != np.isfinite(value)
    if disagree.any():
        return float("inf")
    if not both.any():
        return 0.0
    # Relative to max(|t|, 1): a distance near zero (a ray starting near the surface) is
    # judged by its absolute error in scene units, the others by their relative error.
    return float(np.max(np.abs(value[both] - reference[both]) / np.maximum(np.abs(reference[both]), 1)))


def vector_error(value, reference):
    value = value.detach().cpu().numpy().astype(LD)
    return float(np.nanmax(np.abs(value - reference)))


def seed_sphere_rays(dtype):
    start, _, _, _ = tools.grid_sample(no=[5, 5], size=[3.0, 3.0], center=[0.0, 0.0, 0.0])
    end, _, _, _ = tools.grid_sample(no=[5, 5], size=[0.1, 0.1], center=[0.0, 0.0, 5.0])
    rays = raytracing.create_ray_from_two_points(start, end).to(dtype)
    sphere = raytracing.define_sphere(center=torch.tensor([[0.0, 0.0, 5.0]]), radius=torch.tensor([[3.0]])).to(dtype)
    return rays, sphere


def optimizer_sphere(rays, sphere, steps=5000, lr=2e-1):
    """The seed's approach: AdamW on the distance until the point lies on the sphere."""
    distance = torch.zeros(rays.shape[0], dtype=rays.dtype, requires_grad=True)
    optimizer = torch.optim.AdamW([distance], lr=lr)
    center, radius = sphere[:, :3], sphere[:, 3]
    for _ in range(steps):
        optimizer.zero_grad()
        point = rays[:, 0] + distance.unsqueeze(-1) * rays[:, 1]
        loss = ((point - center).norm(dim=-1) - radius).pow(2).sum()
        loss.backward()
        optimizer.step()
    return distance.detach()


def sphere_section(quick):
    rows = []
    steps = 500 if quick else 5000
    rays64, sphere64 = seed_sphere_rays(torch.float64)
    reference = reference_sphere(rays64[:, 0], rays64[:, 1], sphere64[0, :3], sphere64[0, 3])
    start = time.perf_counter()
    solved = optimizer_sphere(rays64.float(), sphere64.float(), steps=steps)
    optimizer_time = time.perf_counter() - start
    optimizer_error = relative_error(solved, reference)
    rows.append(dict(method=f"AdamW on the distance, {steps} steps (seed)", dtype="float32",
                     time_s=optimizer_time, worst_error=optimizer_error, speedup=1.0, error_ratio=1.0))
    for dtype in (torch.float32, torch.float64):
        rays, sphere = rays64.to(dtype), sphere64.to(dtype)
        with torch.inference_mode():
            elapsed = best_time(lambda: raytracing.intersect_w_sphere(rays, sphere))
            _, _, distance, _ = raytracing.intersect_w_sphere(rays, sphere)
        error = relative_error(distance, reference)
        rows.append(dict(method="closed form (intersect_w_sphere)", dtype=str(dtype).replace("torch.", ""),
                         time_s=elapsed, worst_error=error, speedup=optimizer_time / elapsed,
                         error_ratio=optimizer_error / max(error, np.finfo(np.float64).tiny)))
    return rows


def refraction_rays(count, dtype, n1=1.0, n2=1.5, seed=1):
    generator = torch.Generator().manual_seed(seed)
    # Incidence angles uniform in 0..89 degrees, azimuth random, normal +z.
    angle = torch.rand(count, generator=generator, dtype=torch.float64) * math.radians(89.0)
    phi = torch.rand(count, generator=generator, dtype=torch.float64) * 2 * math.pi
    d = torch.stack((torch.sin(angle) * torch.cos(phi), torch.sin(angle) * torch.sin(phi), -torch.cos(angle)), -1)
    n = torch.zeros_like(d)
    n[:, 2] = 1.0
    return d.to(dtype), n.to(dtype)


def refraction_section(quick):
    count = 10_000 if quick else 100_000
    rows = []
    d64, n64 = refraction_rays(count, torch.float64)
    reference = reference_refract(d64, n64, 1.0, 1.5)
    with torch.inference_mode():
        closed = best_time(lambda: kernels.refract_direction(d64, n64, 1.0, 1.5))
        out, _ = kernels.refract_direction(d64, n64, 1.0, 1.5)
        rows.append(dict(method="closed-form vector Snell", tolerance="-", iterations=0, dtype="float64",
                         time_s=closed, worst_error=vector_error(out, reference), ratio=1.0))
        d32, n32 = d64.float(), n64.float()
        elapsed = best_time(lambda: kernels.refract_direction(d32, n32, 1.0, 1.5))
        out, _ = kernels.refract_direction(d32, n32, 1.0, 1.5)
        rows.append(dict(method="closed-form vector Snell", tolerance="-", iterations=0, dtype="float32",
                         time_s=elapsed, worst_error=vector_error(out, reference_refract(d32, n32, 1.0, 1.5)),
                         ratio=elapsed / closed))
        for tolerance in (1e-2, 1e-4, 1e-6, 1e-8, 1e-10):
            elapsed = best_time(lambda: kernels.refract_spencer_murty(d64, n64, 1.0, 1.5, tolerance=tolerance))
            out, iterations, _ = kernels.refract_spencer_murty(d64, n64, 1.0, 1.5, tolerance=tolerance)
            rows.append(dict(method="Spencer-Murty Newton", tolerance=f"{tolerance:.0e}", iterations=iterations,
                             dtype="float64", time_s=elapsed, worst_error=vector_error(out, reference),
                             ratio=elapsed / closed))
    return rows


def _random_unit(count, generator, dtype):
    v = torch.randn(count, 3, generator=generator, dtype=torch.float64)
    return (v / v.norm(dim=-1, keepdim=True)).to(dtype)


def kernel_cases(count):
    """(name, inputs in float64, function of inputs, reference, error kind)."""
    g = torch.Generator().manual_seed(7)
    cases = []
    # Rays from a shell of radius 5 aimed at points inside a unit sphere.
    origin = _random_unit(count, g, torch.float64) * 5
    target = _random_unit(count, g, torch.float64) * torch.rand(count, 1, generator=g, dtype=torch.float64) ** (1 / 3)
    direction = (target - origin) / (target - origin).norm(dim=-1, keepdim=True)
    center, radius = torch.zeros(3, dtype=torch.float64), torch.tensor(1.0, dtype=torch.float64)
    cases.append(("sphere, r = 1 from 5 away", (origin, direction, center, radius),
                  lambda o, d, c, r: kernels.sphere_intersect(o, d, c, r)[0], reference_sphere, "distance"))
    # The stiff case: r = 1e-3 seen from 1e6 away, impact parameters within 2 r.
    far_origin = torch.zeros(count, 3, dtype=torch.float64)
    far_origin[:, :2] = (torch.rand(count, 2, generator=g, dtype=torch.float64) - 0.5) * 2e-3
    far_origin[:, 2] = -1e6
    far_direction = torch.zeros_like(far_origin)
    far_direction[:, 2] = 1.0
    cases.append(("sphere, r = 1e-3 from 1e6 away", (far_origin, far_direction, center, radius * 1e-3),
                  lambda o, d, c, r: kernels.sphere_intersect(o, d, c, r)[0], reference_sphere, "distance"))
    point = torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64)
    normal = torch.tensor([0.3, 0.4, 0.866], dtype=torch.float64)
    # Rays within 1 degree of the plane are left out: there the distance's own condition
    # number, 1 / cos(incidence), not the kernel, sets the error (4e-2 in float32 at 0.001 deg).
    steep = (direction @ (normal / normal.norm())).abs() > math.sin(math.radians(1.0))
    cases.append(("plane (rays > 1 deg from it)", (origin[steep], direction[steep], point, normal),
                  lambda o, d, p, n: kernels.plane_intersect(o, d, p, n)[0],
                  lambda o, d, p, n: _ld_dot(_ld(n), _ld(p) - _ld(o)) / _ld_dot(_ld(n), _ld(d)), "distance"))
    v0 = torch.tensor([-2.0, -2.0, 0.1], dtype=torch.float64)
    v1 = torch.tensor([2.0, -1.5, -0.2], dtype=torch.float64)
    v2 = torch.tensor([0.2, 2.5, 0.3], dtype=torch.float64)
    cases.append(("triangle (watertight)", (origin, direction, v0, v1, v2),
                  lambda o, d, a, b, c: kernels.triangle_intersect(o, d, a, b, c)[0], reference_triangle, "distance"))
    d_in, n_in = refraction_rays(count, torch.float64, seed=3)
    cases.append(("refraction 1.0 -> 1.5", (d_in, n_in),
                  lambda d, n: kernels.refract_direction(d, n, 1.0, 1.5)[0],
                  lambda d, n: reference_refract(d, n, 1.0, 1.5), "direction"))
    cases.append(("reflection", (d_in, n_in * 3.7), kernels.reflect_direction, reference_reflect, "direction"))
    return cases


def kernel_section(quick):
    count = 100_000 if quick else 1_000_000
    rows = []
    for name, inputs, fn, reference_fn, kind in kernel_cases(count):
        for dtype in (torch.float32, torch.float64):
            args = tuple(x.to(dtype) for x in inputs)
            with torch.inference_mode():
                elapsed = best_time(lambda: fn(*args), repeats=3)
                out = fn(*args)
            reference = reference_fn(*args)
            error = relative_error(out, reference) if kind == "distance" else vector_error(out, reference)
            rows.append(dict(kernel=name, dtype=str(dtype).replace("torch.", ""), rays=count, time_s=elapsed,
                             ns_per_ray=elapsed / count * 1e9, worst_error=error,
                             note="distance error / max(distance, 1)" if kind == "distance" else "abs. error of unit direction"))
    return rows


def _table(headers, rows, keys, formats):
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    for row in rows:
        lines.append("| " + " | ".join("-" if key not in row else fmt(row[key]) for key, fmt in zip(keys, formats)) + " |")
    return "\n".join(lines)


def _g(x):
    return f"{x:.3g}"


def _e(x):
    return "-" if x != x else ("inf" if x == float("inf") else f"{x:.2e}")


def _ms(x):
    return f"{x * 1e3:.4g} ms" if x >= 1e-3 else f"{x * 1e6:.4g} us"


def surface_table(rows):
    """The Markdown table of the iterative surfaces' rows (bench_sag, bench_surfaces)."""
    keys = ["surface", "method", "tolerance", "iterations", "dtype", "rays", "time_s", "ns_per_ray", "worst_error", "note"]
    return _table(["surface", "method", "tolerance", "iterations", "dtype", "rays", "time", "ns / ray", "worst error",
                   "error measure"], rows, keys, [str, str, str, str, str, lambda x: f"{x:,}", _ms, lambda x: f"{x:.1f}", _e, str])


def report(quick=False, mesh=True, sag=True, surfaces=True, waves=True):
    """Run every section and return the Markdown text."""
    torch.manual_seed(0)
    parts = [f"## Error against run time ({'quick' if quick else 'full'} run, torch {torch.__version__}, "
             f"{torch.get_num_threads()} threads)"]
    parts.append("### Sphere intersection, the seed's 25 rays\n")
    parts.append(_table(["method", "dtype", "time", "worst rel. error", "speed-up vs optimizer", "error ratio (optimizer / this)"],
                        sphere_section(quick), ["method", "dtype", "time_s", "worst_error", "speedup", "error_ratio"],
                        [str, str, _ms, _e, lambda x: f"{x:,.0f}x", lambda x: f"{x:.3g}x"]))
    parts.append("\n### Refraction, closed form against the Spencer-Murty iteration (rays at 0-89 deg, n 1.0 -> 1.5)\n")
    parts.append(_table(["method", "tolerance", "iterations", "dtype", "time", "worst error", "time / closed form"],
                        refraction_section(quick), ["method", "tolerance", "iterations", "dtype", "time_s", "worst_error", "ratio"],
                        [str, str, str, str, _ms, _e, _g]))
    parts.append("\n### Kernels, float32 against float64\n")
    rows = kernel_section(quick)
    if mesh:
        try:
            from . import bench_mesh
        except ImportError:
            bench_mesh = None
        if bench_mesh is not None:
            rows += bench_mesh.rows(quick=quick)
    parts.append(_table(["kernel", "method", "dtype", "rays", "time", "ns / ray", "worst error", "error measure"],
                        rows, ["kernel", "method", "dtype", "rays", "time_s", "ns_per_ray", "worst_error", "note"],
                        [str, str, str, lambda x: f"{x:,}", _ms, lambda x: f"{x:.1f}", _e, str])
                 if any("method" in r for r in rows) else
                 _table(["kernel", "dtype", "rays", "time", "ns / ray", "worst error", "error measure"],
                        rows, ["kernel", "dtype", "rays", "time_s", "ns_per_ray", "worst_error", "note"],
                        [str, str, lambda x: f"{x:,}", _ms, lambda x: f"{x:.1f}", _e, str]))
    if sag:
        from . import bench_sag

        parts.append(f"\n### Sag surfaces: `Sag.intersect` behind a circular aperture of radius {bench_sag.APERTURE:g} "
                     "(rays within 15 deg of the axis)\n")
        parts.append(surface_table(bench_sag.rows(quick=quick)))
    if surfaces:
        from . import bench_surfaces

        parts.append("\n### Implicit, parametric and height-field surfaces: `intersect` (rays within 30 deg of each "
                     "surface's axis; iterations: search steps + Newton steps)\n")
        parts.append(surface_table(bench_surfaces.rows(quick=quick)))
    if waves:
        from . import bench_wave

        parts.append("\n### Rays with phase: the Huygens sum, the angular-spectrum propagator, phase after long paths\n")
        parts.append(_table(["method", "dtype", "size", "time", "rate", "worst error", "error measure"], bench_wave.rows(quick=quick),
                            ["method", "dtype", "size", "time_s", "rate", "worst_error", "note"],
                            [str, str, str, _ms, str, _e, str]))
    parts.append("\nErrors are against an independent extended-precision (np.longdouble) reference on the same inputs.")
    return "\n".join(parts) + "\n"
