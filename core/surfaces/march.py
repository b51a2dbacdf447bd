"""The nearest root of F(o + t d) along each ray: a search that cannot step over a root
and brackets it, then one refine of the bracket. Shared by the implicit surfaces and the
height field.

Searches (no gradients), two of them, for what is known of F:

`nearest_root`, for any F: sphere tracing (Hart 1996, "Sphere tracing: a geometric method
for the antialiased ray tracing of implicit surfaces", The Visual Computer 12) with a
bound L on |dF/dt| along the ray. A step of |F| / L cannot cross a root: within that
distance F cannot reach 0. Steps are over-relaxed (Keinert et al. 2014, "Enhanced sphere
tracing"): a step of OMEGA |F| / L is kept only where the root-free intervals around
its two ends overlap, so the whole step is covered; otherwise the safe step is taken.
Near the surface the safe step |F| / L falls below the search `tolerance`; steps there
are at least tolerance / ZONE, a length that grows by GROWTH per step up to `tolerance`
while the ray stays near, until F changes sign, which brackets the root. Only two roots closer together than
`tolerance` can be passed: a ray that dips into the surface along a chord shorter than
that (by a depth of about chord^2 x curvature / 8) is taken to graze past.
The bound is checked on every step, the safe ones included: where |F(t + s) - F(t)| > L s
by more than rounding (ROUNDING units in the last place of |F(t)|, |F(t + s)|, L s, L |p|
for the rounding of the points, and the `scale` of F's terms), L was no bound; it is
raised fourfold for that ray and the step is taken again (counted in `violations`; the
largest L used is `lipschitz`). This catches an estimate that is too small unless F rises
and falls back within one step. A safe step that lands on the root (|F| at rounding level
after it, as where |dF/dt| = L) passes the check: a bracket, not a violation. Rays still
searching after `max_steps` are `unresolved` (their rows in `unresolved_rows`, for a
caller's fallback).

`curved_march`, where a bound K on |d2F/dt2| along the ray is known (the height field's is
exact: the control net's second differences): each step is the distance within which F
cannot reach 0 by the quadratic bound |F(t + s)| >= |F| - |dF/dt| s - K s^2 / 2, at least
`tolerance`, until F changes sign. It cannot step over a root either (but two closer than
`tolerance`), and where a ray is nearly tangent (|dF/dt| far below L, where sphere tracing
crawls) it converges like Newton's method near a simple root (linearly near a double one).

Refine, one for both searches and for brackets known without a search (`bracketed_newton`):
Newton's method kept inside the bracket (a step that leaves it is a bisection), from the
regula falsi point, in the trace's dtype, until no step moves t by more than `ulps` units
in its last place, or the bracket is that narrow, or |F| is within `ulps` units in the last
place of |F| + `scale` (the size of the terms F sums: below that F is rounding).

Why sphere tracing rather than interval arithmetic: F is any torch function (a scene
file's expression or Python code), for which a Lipschitz bound can be given or
estimated, while an interval extension would need every operation re-implemented.
"""
import math

import torch

from .. import kernels

OMEGA = 1.6  # over-relaxation of the steps (Keinert et al. 2014 use 1.2 to 1.9)
ZONE = 16.0  # near the surface (safe step below tolerance) steps start at tolerance / ZONE
GROWTH = 1.5  # the step near the surface starts at tolerance / ZONE and grows by this up to tolerance
ROUNDING = 8.0  # the bound check's allowance for rounding, in units in the last place


def box_span(o, d, lo, hi):
    """`(t_enter, t_exit)` `[m]` of rays inside the axis-aligned box `lo`..`hi` (`[3]` each);
    t_enter > t_exit where a ray misses it. Rays parallel to a face's axis are inside the slab
    of that axis only if they start inside it."""
    tiny = torch.finfo(d.dtype).tiny
    parallel = d.abs() <= tiny
    inv = 1.0 / torch.where(parallel, torch.ones_like(d), d)
    a, b = (lo - o) * inv, (hi - o) * inv
    near, far = torch.minimum(a, b), torch.maximum(a, b)
    inside = (o >= lo) & (o <= hi)
    big = torch.finfo(d.dtype).max
    near = torch.where(parallel, torch.where(inside, torch.full_like(near, -big), torch.full_like(near, big)), near)
    far = torch.where(parallel, torch.where(inside, torch.full_like(far, big), torch.full_like(far, -big)), far)
    return near.amax(-1), far.amin(-1)


def _per_row(value, m, like):
    if isinstance(value, torch.Tensor) and value.ndim:
        return value.to(like.dtype)
    return torch.full((m,), float(value), dtype=like.dtype, device=like.device)


def _take(x, rows):
    """`x[rows]` for sorted distinct `rows` (from `nonzero`); `x` itself when they are all of it."""
    return x if rows.numel() == x.shape[0] else x.index_select(0, rows)


def _size(scale, p):
    """The size of the terms F sums at points `p` `[k, 3]`: `scale` (a number) or `scale(p)` `[k]`."""
    return scale(p) if callable(scale) else scale


def _faster(f, f_new, step, L, p_new, scale):
    """Where F changed faster than L allows over `step` (from F = f to f_new at `p_new`),
    by more than rounding: |f_new - f| > L step beyond ROUNDING units in the last place of
    |f|, |f_new|, L step, L |p| at both ends (the rounding of the points moves F by up to
    that; |p| <= |p_new| + step for unit directions) and the size of F's terms at both."""
    reach = torch.addcmul(step, p_new.abs().amax(-1), torch.full_like(step, 2.0))
    allowance = ROUNDING * kernels.eps(f) * (torch.addcmul(f.abs() + f_new.abs(), L, reach) + 2.0 * _size(scale, p_new))
    return (f_new - f).abs() > torch.addcmul(allowance, L, step)


def bracketed_newton(slope, o, d, lo, hi, f_lo, f_hi, ulps=4.0, steps=40, scale=0.0):
    """Roots of F along rays `[k]` bracketed by `[lo, hi]` (F(lo) = f_lo and F(hi) = f_hi
    of opposite signs, or one of them 0): Newton's method kept inside the bracket (a step
    that leaves it is a bisection), from the regula falsi point, until no step moves t by
    more than `ulps` units in its last place, or the bracket is that narrow, or |F| is
    within `ulps` units of the last place of |F| + `scale` (the size of the terms F sums:
    below that F is rounding; a number, or a function of the points `[k, 3]` -> `[k]`; 0:
    only F = 0 stops there). `slope(p, d) -> (F, dF/dt)`, no gradients.
    Returns `(t [k], iterations)`. The one refine of the project: that of `nearest_root`
    and `curved_march`, and of brackets known without a search."""
    with torch.no_grad():
        side = torch.sign(f_lo)
        side = torch.where(side == 0, -torch.sign(f_hi), side)
        den = f_lo - f_hi
        t = torch.where(den != 0, lo + (hi - lo) * kernels.safe_divide(f_lo, den), lo)
        t = torch.where(f_lo == 0, lo, torch.where(f_hi == 0, hi, torch.minimum(torch.maximum(t, lo), hi)))
        out = t.clone()
        rows = ((f_lo != 0) & (f_hi != 0)).nonzero().squeeze(1)
        t, lo, hi, o, d, side = (_take(x, rows) for x in (t, lo, hi, o, d, side))
        iterations = 0
        for step in range(steps):
            if rows.numel() == 0:
                break
            iterations = step + 1
            p = torch.addcmul(o, t.unsqueeze(-1), d)
            fv, df = slope(p, d)
            same = torch.sign(fv) == side
            lo, hi = torch.where(same, t, lo), torch.where(same, hi, t)
            new = t - kernels.safe_divide(fv, df)
            outside = ~((new >= lo) & (new <= hi)) | (df == 0) | ~torch.isfinite(new)
            new = torch.where(outside, 0.5 * (lo + hi), new)
            new = torch.where(fv == 0, t, new)
            out = out.index_put((rows,), new)
            ulp = ulps * kernels.eps(new) * new.abs().clamp(min=torch.finfo(new.dtype).tiny)
            # F within a few ulps of the terms it sums is rounding: done.
            noise = ulps * kernels.eps(fv) * (fv.abs() + _size(scale, p))
            going = ((new - t).abs() > ulp) & (hi - lo > ulp) & (fv.abs() > noise)
            if not bool(going.all()):
                rows, new, lo, hi, o, d, side = (x[going] for x in (rows, new, lo, hi, o, d, side))
            t = new
        return out, iterations


def _refine(slope, o, d, found, lo, hi, f_lo, f_hi, sign, ulps, steps, scale):
    """`(t [m], iterations)`: the roots of the rays `found` from their brackets `[lo, hi]`
    (F = f_lo, f_hi there) by `bracketed_newton`; a bracket of no length is its root. Where
    `sign` is given (rays that start on the surface), F(lo) = 0 is the start, not the root:
    it stands for F just past it, of that sign."""
    t = torch.where(found, hi, torch.zeros_like(hi))
    rows = (found & (lo != hi)).nonzero().squeeze(1)
    if rows.numel() == 0:
        return t, 0
    a = _take(f_lo, rows)
    if sign is not None:
        a = torch.where(a == 0, _take(sign, rows).to(a.dtype) * torch.finfo(a.dtype).tiny, a)
    roots, iterations = bracketed_newton(slope, *(_take(x, rows) for x in (o, d, lo, hi)), a, _take(f_hi, rows),
                                         ulps=ulps, steps=steps, scale=scale)
    return t.index_put((rows,), roots), iterations


def nearest_root(value, slope, o, d, t_lo, t_hi, lipschitz, tolerance, sign=None, ulps=4.0, max_steps=2048,
                 newton_steps=40, scale=0.0):
    """The nearest root of F along each ray in `[t_lo, t_hi]` by sphere tracing, refined by
    `bracketed_newton` (see the module notes).

    value(p [k, 3]) -> F [k]; slope(p [k, 3], d [k, 3]) -> (F [k], dF/dt [k]); both are
    called under no_grad. o, d `[m, 3]`; t_lo, t_hi `[m]` (t_lo > t_hi: nothing to search).
    lipschitz: a bound on |dF/dt| (a number or `[m]`); tolerance: the search tolerance in
    units of t (a number or `[m]`); sign: `[m]` the sign of F just after t_lo (for rays
    that start on the surface), else that of F(t_lo). ulps, newton_steps: the refine's
    stop and iteration limit; scale: the size of the terms F sums (a number, or a function
    of the points `[k, 3]` -> `[k]`; 0: unknown), for the refine's stop at |F| of rounding
    level and the bound check's rounding allowance. Returns `(t [m], found [m], info)`,
    info a dict of `steps` (search iterations), `newton` (Newton iterations), `violations`,
    `lipschitz` (the largest bound used), `unresolved` (rays still searching after
    `max_steps`, taken as misses) and `unresolved_rows` (their rows, a long tensor, for a
    caller's fallback). t is not differentiable: the caller adds the differentiable step."""
    with torch.no_grad():
        o, d = o.detach(), d.detach()
        m = o.shape[0]
        lipschitz = _per_row(lipschitz, m, o).clamp(min=torch.finfo(o.dtype).tiny)
        tolerance = _per_row(tolerance, m, o)
        t_lo, t_hi = t_lo.detach().to(o.dtype), t_hi.detach().to(o.dtype)
        lo_out, hi_out = torch.zeros_like(t_lo), torch.zeros_like(t_lo)
        f_lo_out, f_hi_out = torch.zeros_like(t_lo), torch.zeros_like(t_lo)
        found = torch.zeros(m, dtype=torch.bool, device=o.device)
        info = dict(steps=0, newton=0, violations=0, unresolved=0)

        rows = (t_lo <= t_hi).nonzero().squeeze(1)
        t, oo, dd = (_take(x, rows) for x in (t_lo, o, d))
        f = value(torch.addcmul(oo, t.unsqueeze(-1), dd))
        s0 = torch.sign(f) if sign is None else _take(sign, rows).to(f.dtype)
        L, tol, end = (_take(x, rows) for x in (lipschitz, tolerance, t_hi))
        # A start exactly on a root (and not a leaving ray): the root is t_lo.
        exact = (f == 0) if sign is None else torch.zeros_like(f, dtype=torch.bool)
        if bool(exact.any()):
            done = rows[exact]
            found[done], lo_out[done], hi_out[done] = True, t[exact], t[exact]
            keep = (~exact).nonzero().squeeze(1)
            rows, t, f, s0, L, tol, end, oo, dd = (_take(x, keep) for x in (rows, t, f, s0, L, tol, end, oo, dd))
        omega = torch.full_like(t, OMEGA)
        near = tol / ZONE  # the step near the surface: grows while the ray stays near
        info["lipschitz"] = float(L.max()) if L.numel() else 0.0
        for step in range(max_steps):
            if rows.numel() == 0:
                break
            info["steps"] = step + 1
            r = f.abs() / L
            far = r >= tol
            near = torch.where(far, tol / ZONE, torch.minimum(near * GROWTH, tol))
            stride = torch.where(far, omega * r, torch.maximum(omega * r, near))
            t_new = torch.minimum(t + stride, end)
            p_new = torch.addcmul(oo, t_new.unsqueeze(-1), dd)
            f_new = value(p_new)
            # The bound checked on the step itself: where F changed faster than L allows,
            # L was no bound (it is raised for that ray and the step is taken again, below).
            wrong = _faster(f, f_new, t_new - t, L, p_new, scale)
            crossed = (torch.sign(f_new) != s0) | (f_new == 0)
            # An over-relaxed step is kept only where the two root-free intervals overlap;
            # where it is not, the safe step is taken and that ray relaxes no more.
            bad = far & ~wrong & ((r + f_new.abs() / L < t_new - t) | crossed) & (t_new - t > r)
            if bool(bad.any()):
                which = bad.nonzero().squeeze(1)
                omega[which] = 1.0
                t_safe = torch.minimum(t[which] + r[which], end[which])
                p_safe = torch.addcmul(oo[which], t_safe.unsqueeze(-1), dd[which])
                f_safe = value(p_safe)
                t_new[which], f_new[which] = t_safe, f_safe
                crossed[which] = (torch.sign(f_safe) != s0[which]) | (f_safe == 0)
                # A safe step that lands on the root (F at rounding level) brackets it; one
                # across which F changed faster than L allows is checked like any other.
                wrong[which] = _faster(f[which], f_safe, t_safe - t[which], L[which], p_safe, scale)
            if bool(wrong.any()):
                info["violations"] += int(wrong.sum())
                L = torch.where(wrong, 4.0 * L, L)
                info["lipschitz"] = max(info["lipschitz"], float(L.max()))
                t_new, f_new = torch.where(wrong, t, t_new), torch.where(wrong, f, f_new)
                crossed = crossed & ~wrong
            stop = crossed | ((t_new >= end) & ~wrong)
            if bool(stop.any()):
                done = rows[crossed]
                found[done] = True
                lo_out[done], hi_out[done] = t[crossed], t_new[crossed]
                f_lo_out[done], f_hi_out[done] = f[crossed], f_new[crossed]
                keep = (~stop).nonzero().squeeze(1)
                rows, t, f, s0, L, tol, end, oo, dd, omega, near = (
                    _take(x, keep) for x in (rows, t_new, f_new, s0, L, tol, end, oo, dd, omega, near))
            else:
                t, f = t_new, f_new
        info["unresolved"] = int(rows.numel())
        info["unresolved_rows"] = rows
        t_out, info["newton"] = _refine(slope, o, d, found, lo_out, hi_out, f_lo_out, f_hi_out, sign, ulps, newton_steps,
                                        scale)
        return t_out, found, info


def curved_march(slope, o, d, t_lo, t_hi, curvature, tolerance, sign=None, max_steps=4096, scale=0.0, ulps=4.0):
    """The nearest root of F in `[t_lo, t_hi]` along rays `[k]` given a bound on |d2F/dt2|
    (`curvature` `[k]`; see the module notes): each step is the distance within which F
    cannot reach 0 by the quadratic bound |F(t + s)| >= |F| - |F'| s - curvature s^2 / 2,
    the smaller positive root s = 2 |F| / (sqrt(F'^2 + 2 curvature |F|) - sign(F) F'), at
    least `tolerance`, until F changes sign; then `bracketed_newton`. It cannot step over a
    root either (but two closer than `tolerance`), and unlike a Lipschitz step it converges
    fast where the ray is nearly tangent (|F'| << the Lipschitz bound): like Newton's method
    near a simple root, and linearly near a double one. `sign`: as for `nearest_root`;
    `scale`: as for `bracketed_newton`. No gradients.
    Returns `(t [k], found [k], steps, newton)`. (The height field's search, whose
    curvature bound is exact: the second differences of the control net.)"""
    with torch.no_grad():
        k = o.shape[0]
        found = torch.zeros(k, dtype=torch.bool, device=o.device)
        lo_out, hi_out = torch.zeros_like(t_lo), torch.zeros_like(t_lo)
        f_lo_out, f_hi_out = torch.zeros_like(t_lo), torch.zeros_like(t_lo)
        rows = (t_lo <= t_hi).nonzero().squeeze(1)
        t, end, K = t_lo[rows], t_hi[rows], curvature[rows]
        oo, dd = o[rows], d[rows]
        f, fp = slope(torch.addcmul(oo, t.unsqueeze(-1), dd), dd)
        s0 = torch.sign(f) if sign is None else sign[rows].to(f.dtype)
        exact = f == 0  # a start on a root (not a leaving ray): the root is t_lo
        if sign is None and bool(exact.any()):
            done = rows[exact]
            found[done], lo_out[done], hi_out[done] = True, t[exact], t[exact]
            keep = ~exact
            rows, t, end, K, oo, dd, f, fp, s0 = (x[keep] for x in (rows, t, end, K, oo, dd, f, fp, s0))
        steps = 0
        for step in range(max_steps):
            if rows.numel() == 0:
                break
            steps = step + 1
            g, gp = (s0 * f).clamp(min=0.0), s0 * fp
            den = torch.sqrt(torch.addcmul(gp * gp, 2.0 * K, g)) - gp
            stride = torch.where(den > 0, 2.0 * g / torch.where(den > 0, den, torch.ones_like(den)), torch.full_like(g, math.inf))
            t_new = torch.minimum(t + torch.clamp(stride, min=tolerance), end)
            f_new, fp_new = slope(torch.addcmul(oo, t_new.unsqueeze(-1), dd), dd)
            crossed = (torch.sign(f_new) != s0) | (f_new == 0)
            stop = crossed | (t_new >= end)
            if bool(stop.any()):
                done = rows[crossed]
                found[done] = True
                lo_out[done], hi_out[done] = t[crossed], t_new[crossed]
                f_lo_out[done], f_hi_out[done] = f[crossed], f_new[crossed]
                keep = ~stop
                rows, t, end, K, oo, dd, f, fp, s0 = (x[keep] for x in (rows, t_new, end, K, oo, dd, f_new, fp_new, s0))
            else:
                t, f, fp = t_new, f_new, fp_new
        t_out, newton = _refine(slope, o, d, found, lo_out, hi_out, f_lo_out, f_hi_out, sign, ulps, 40, scale)
        return t_out, found, steps, newton


__all__ = ["nearest_root", "curved_march", "bracketed_newton", "_take", "box_span", "OMEGA", "ROUNDING"]
