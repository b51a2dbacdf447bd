"""The nearest root of F(o + t d) along each ray: a search that cannot step over a root,
then a bracketed Newton iteration. Shared by the implicit surfaces and the height field.

Search (no gradients): sphere tracing (Hart 1996, "Sphere tracing: a geometric method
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

The bound is checked on every step: where |F(t + s) - F(t)| > L s, L was no bound; it is
raised fourfold for that ray and the step is taken again (counted in `violations`; the
largest L used is `lipschitz`). This catches an estimate that is too small unless F
rises and falls back within one step.

Refine: a Newton iteration kept inside the bracket (a step that leaves it is a bisection),
in the trace's dtype, until no step moves t by more than `ulps` units in its last place.

Why sphere tracing rather than interval arithmetic: F is any torch function (a scene
file's expression or Python code), for which a Lipschitz bound can be given or
estimated, while an interval extension would need every operation re-implemented.
"""
import torch

from .. import kernels

OMEGA = 1.6  # over-relaxation of the steps (Keinert et al. 2014 use 1.2 to 1.9)
ZONE = 16.0  # near the surface (safe step below tolerance) steps start at tolerance / ZONE
GROWTH = 1.5  # the step near the surface starts at tolerance / ZONE and grows by this up to tolerance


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


def nearest_root(value, slope, o, d, t_lo, t_hi, lipschitz, tolerance, sign=None, ulps=4.0, max_steps=2048,
                 newton_steps=40):
    """The nearest root of F along each ray in `[t_lo, t_hi]` (see the module notes).

    value(p [k, 3]) -> F [k]; slope(p [k, 3], d [k, 3]) -> (F [k], dF/dt [k]); both are
    called under no_grad. o, d `[m, 3]`; t_lo, t_hi `[m]` (t_lo > t_hi: nothing to search).
    lipschitz: a bound on |dF/dt| (a number or `[m]`); tolerance: the search tolerance in
    units of t (a number or `[m]`); sign: `[m]` the sign of F just after t_lo (for rays
    that start on the surface), else that of F(t_lo). Returns `(t [m], found [m], info)`,
    info a dict of `steps` (search iterations), `newton` (Newton iterations), `violations`,
    `lipschitz` (the largest bound used) and `unresolved` (rays still searching after
    `max_steps`, taken as misses). t is not
    differentiable: the caller adds the differentiable step."""
    with torch.no_grad():
        o, d = o.detach(), d.detach()
        m = o.shape[0]
        lipschitz = _per_row(lipschitz, m, o).clamp(min=torch.finfo(o.dtype).tiny)
        tolerance = _per_row(tolerance, m, o)
        t_lo, t_hi = t_lo.detach().to(o.dtype), t_hi.detach().to(o.dtype)
        lo_out, hi_out = torch.zeros_like(t_lo), torch.zeros_like(t_lo)
        f_lo_out = torch.zeros_like(t_lo)
        found = torch.zeros(m, dtype=torch.bool, device=o.device)
        info = dict(steps=0, newton=0, violations=0, unresolved=0)

        rows = (t_lo <= t_hi).nonzero().squeeze(1)
        t = t_lo.index_select(0, rows)
        oo, dd = o.index_select(0, rows), d.index_select(0, rows)
        f = value(torch.addcmul(oo, t.unsqueeze(-1), dd))
        s0 = torch.sign(f) if sign is None else sign.index_select(0, rows).to(f.dtype)
        L, tol, end = lipschitz.index_select(0, rows), tolerance.index_select(0, rows), t_hi.index_select(0, rows)
        # A start exactly on a root (and not a leaving ray): the root is t_lo.
        exact = (f == 0) if sign is None else torch.zeros_like(f, dtype=torch.bool)
        if bool(exact.any()):
            done = rows[exact]
            found[done], lo_out[done], hi_out[done] = True, t[exact], t[exact]
            keep = ~exact
            rows, t, f, s0, L, tol, end, oo, dd = (x[keep] for x in (rows, t, f, s0, L, tol, end, oo, dd))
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
            f_new = value(torch.addcmul(oo, t_new.unsqueeze(-1), dd))
            # The bound checked on the step itself: where F changed faster than L allows,
            # L was no bound; it is raised for that ray and the step is taken again.
            wrong = (f_new - f).abs() > L * (t_new - t) * (1.0 + 1e-6)
            if bool(wrong.any()):
                info["violations"] += int(wrong.sum())
                L = torch.where(wrong, 4.0 * L, L)
                info["lipschitz"] = max(info["lipschitz"], float(L.max()))
                t_new, f_new = torch.where(wrong, t, t_new), torch.where(wrong, f, f_new)
                far = far & ~wrong
            crossed = ((torch.sign(f_new) != s0) | (f_new == 0)) & ~wrong
            # An over-relaxed step is kept only where the two root-free intervals overlap;
            # where it is not, the safe step is taken and that ray relaxes no more.
            bad = far & ((r + f_new.abs() / L < t_new - t) | crossed) & (t_new - t > r)
            if bool(bad.any()):
                which = bad.nonzero().squeeze(1)
                omega[which] = 1.0
                t_safe = torch.minimum(t[which] + r[which], end[which])
                t_new[which] = t_safe
                f_new[which] = value(torch.addcmul(oo[which], t_safe.unsqueeze(-1), dd[which]))
                crossed[which] = (torch.sign(f_new[which]) != s0[which]) | (f_new[which] == 0)
                info["violations"] += int(crossed[which].sum())  # a safe step across a root: L was no bound
            out = (t_new >= end) & ~wrong
            stop = crossed | out
            if bool(stop.any()):
                hit = crossed
                done = rows[hit]
                found[done] = True
                lo_out[done], hi_out[done], f_lo_out[done] = t[hit], t_new[hit], f[hit]
                keep = (~stop).nonzero().squeeze(1)
                rows, t, f, s0, L, tol, end, oo, dd, omega, near = (
                    x.index_select(0, keep) for x in (rows, t_new, f_new, s0, L, tol, end, oo, dd, omega, near))
            else:
                t, f = t_new, f_new
        info["unresolved"] = int(rows.numel())

        # Refine the bracketed roots: Newton kept inside [lo, hi] (bisection where it steps out).
        t_out = torch.zeros_like(t_lo)
        rows = found.nonzero().squeeze(1)
        if rows.numel():
            lo, hi = lo_out.index_select(0, rows), hi_out.index_select(0, rows)
            oo, dd = o.index_select(0, rows), d.index_select(0, rows)
            side = torch.sign(f_lo_out.index_select(0, rows))
            if sign is not None:
                side = torch.where(side == 0, sign.index_select(0, rows).to(side.dtype), side)
            t = hi.clone()
            t_out[rows] = t
            for step in range(newton_steps):
                if rows.numel() == 0:
                    break
                info["newton"] = step + 1
                fv, df = slope(torch.addcmul(oo, t.unsqueeze(-1), dd), dd)
                same = torch.sign(fv) == side
                lo, hi = torch.where(same, t, lo), torch.where(same, hi, t)
                new = t - kernels.safe_divide(fv, df)
                outside = ~((new >= lo) & (new <= hi)) | (df == 0) | ~torch.isfinite(new)
                new = torch.where(outside, 0.5 * (lo + hi), new)
                new = torch.where(fv == 0, t, new)
                ulp = ulps * kernels.eps(new) * new.abs().clamp(min=torch.finfo(new.dtype).tiny)
                t_out[rows] = new
                # Converged: the step, or the bracket, within `ulps` units in the last place.
                going = ((new - t).abs() > ulp) & (hi - lo > ulp)
                if not bool(going.all()):
                    keep = going.nonzero().squeeze(1)
                    rows, new, lo, hi, oo, dd, side = (x.index_select(0, keep) for x in (rows, new, lo, hi, oo, dd, side))
                t = new
        return t_out, found, info


__all__ = ["nearest_root", "box_span", "OMEGA"]
