"""Implicit surfaces: F(p; params) = 0 for any torch function F, inside where F < 0.

Intersection, in the project's two phases:

1. Search without gradients (`core.surfaces.march.nearest_root`): each ray is clipped to
   the `bounds` box, then sphere-traced with a bound L on |grad F| over the box, which
   cannot step over a root, and the bracketed root is refined by Newton's method in the
   trace's dtype. L is the user's `lipschitz` or an estimate: the largest |grad F| at the
   points of a 33^3 grid over the box times `SAFETY`. The bound is safeguarded on every
   step (see `core.surfaces.march`): where F changes faster than it allows, it is raised
   for that ray, the step is taken again, the event is counted in
   `last_info['violations']` and the estimate kept for the next trace is the raised one.
2. One differentiable Newton step at the root: t = t* - F(o + t* d; params) / (grad F . d),
   whose derivatives are the implicit function theorem's dt/dparams = -(dF/dparams) /
   (grad F . d) (Yariv et al. 2020, IDR; Niemeyer et al. 2020, DVR), delivered through
   autograd to `params`, ray origins and directions. The normal is grad F / |grad F| at the
   differentiable point (outward: `front` is true for a ray entering the solid).

Rays that start on the surface (within rounding of it: the ones leaving it after a
refraction or reflection) start their search past that rounding, on the side they go to.

`torus`, `superellipsoid` and `gyroid` build named ones.
"""
import math

import torch

from .. import _checks, kernels
from ..geometry import orthonormal_frame
from .base import Surface, make_hit
from .march import box_span, nearest_root

SAFETY = 1.5  # the estimated Lipschitz bound: this times the largest |grad F| sampled
GRID = 33  # points per axis of the sample grid of the estimate
SEARCH_TOLERANCE = 3e-4  # the search tolerance (the longest step near the surface), relative to the box diagonal


def _parameters(parameters, like):
    """Parameters as tensors: a tensor kept as given (so gradients reach it), a number cast like `like`."""
    out = {}
    for name, value in (parameters or {}).items():
        if not isinstance(name, str) or not name.isidentifier():
            raise ValueError(f"parameters: expected names that are identifiers, got {name!r}")
        if isinstance(value, torch.Tensor):
            out[name] = value
        elif isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
            out[name] = torch.tensor(float(value), dtype=like.dtype, device=like.device)
        else:
            raise ValueError(f"parameters.{name}: expected a finite number or a tensor, got {value!r}")
    return out


class Implicit(Surface):
    """The surface F(p; params) = 0 inside the box `bounds` (see the module notes).

    function(points [m, 3], **parameters) -> F [m]: row-wise, differentiable, inside where
    F < 0. bounds: `(lo [3], hi [3])`, a box that holds the whole surface (F must be > 0 on
    its faces). parameters: name -> number or tensor (a tensor that requires grad receives
    gradients). lipschitz: a bound on |grad F| over the box (None: estimated). tolerance:
    the search tolerance relative to the box's diagonal. draw_error: the drawn mesh's
    largest distance from the surface (default 1e-3 of the diagonal).
    """

    kind = "implicit"
    # The Newton iteration stops when no step moves t by more than this many units in the
    # last place of t (a class default; set it on an instance to trade time for error).
    newton_ulps = 4.0

    def __init__(self, function, bounds, parameters=None, lipschitz=None, tolerance=None, draw_error=None):
        if not callable(function):
            raise TypeError(f"function: expected a callable F(points, **parameters), got {type(function).__name__}")
        box = _checks.as_tensor(bounds, "bounds", dtype=torch.float64 if not isinstance(bounds, torch.Tensor) else None)
        if box.shape != (2, 3):
            raise _checks.shape_error("bounds", "[2, 3] (lo, hi)", box)
        if not bool(torch.isfinite(box).all()) or not bool((box[0] < box[1]).all()):
            raise ValueError(f"bounds: expected finite lo < hi on every axis, got lo {box[0].tolist()}, hi {box[1].tolist()}")
        self.function = function
        self.lo, self.hi = box[0], box[1]
        self.parameters = _parameters(parameters, self.lo)
        if lipschitz is not None and not (isinstance(lipschitz, (int, float)) and lipschitz > 0 and math.isfinite(lipschitz)):
            raise ValueError(f"lipschitz: expected a number > 0 (a bound on |grad F|), got {lipschitz!r}")
        self.lipschitz = None if lipschitz is None else float(lipschitz)
        self.tolerance = SEARCH_TOLERANCE if tolerance is None else float(tolerance)
        diagonal = float((self.hi - self.lo).norm())
        self.draw_error = 1e-3 * diagonal if draw_error is None else float(draw_error)
        self._estimate, self._estimate_key = None, None
        self.last_info = {}
        self._check_box()

    # ----------------------------------------------------------------- the field
    def value(self, points):
        """F at `points` `[m, 3]`."""
        return self.function(points, **self.parameters)

    def gradient(self, points, create_graph=False):
        """`(F [m], grad F [m, 3])` at `points`; `create_graph`: differentiable (for normals with gradients)."""
        with torch.enable_grad():
            p = points if points.requires_grad else points.detach().requires_grad_(True)
            f = self.value(p)
            (g,) = torch.autograd.grad(f.sum(), p, create_graph=create_graph)
        return f, g

    def _slope(self, p, d):
        f, g = self.gradient(p)
        return f.detach(), kernels.dot3(g, d)

    def _key(self):
        return tuple(float(v.detach()) if v.numel() == 1 else tuple(v.detach().reshape(-1).tolist())
                     for v in self.parameters.values())

    def lipschitz_bound(self):
        """The bound on |grad F| the search uses: the given one, or the safeguarded estimate."""
        if self.lipschitz is not None:
            return self.lipschitz
        key = self._key()
        if self._estimate is None or key != self._estimate_key:
            with torch.no_grad():
                grid = self._grid(GRID)
                _, g = self.gradient(grid)
                size = g.norm(dim=-1)
                size = size[torch.isfinite(size)]
                self._estimate = SAFETY * float(size.max()) if size.numel() else 1.0
                self._estimate = max(self._estimate, 1e-300)
            self._estimate_key = key
        return self._estimate

    def _grid(self, n, dtype=torch.float64):
        axes = [torch.linspace(float(a), float(b), n, dtype=dtype) for a, b in zip(self.lo, self.hi)]
        return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3).to(self.lo.device)

    def _check_box(self):
        """F must be positive on the box's faces (else the surface is cut open there)."""
        with torch.no_grad():
            p = self._grid(17, self.lo.dtype)
            on_face = ((p == self.lo) | (p == self.hi)).any(-1)
            p = p[on_face]
            f = self.value(p)
            bad = ~(f > 0)
            if bool(bad.any()):
                where = [round(float(v), 6) for v in p[bad][0]]
                raise ValueError(f"bounds: F is {float(f[bad][0]):.3g} (not > 0) at {where} on the box's boundary; "
                                 f"the box must hold the whole surface (enlarge bounds)")

    # ----------------------------------------------------------------- intersection
    def intersect(self, rays, leaving=None):
        o, d = rays.origin, rays.direction
        m = len(rays)
        lo, hi = self.lo.to(o.dtype), self.hi.to(o.dtype)
        diagonal = float((hi - lo).norm())
        L = self.lipschitz_bound()
        with torch.no_grad():
            od, dd = o.detach(), d.detach()
            enter, leave = box_span(od, dd, lo, hi)
            t_lo = enter.clamp(min=0.0)
            # Starts within rounding of the surface: the search begins past the rounding
            # of F there, on the side the ray goes to.
            f0 = self.value(od)
            scale = kernels.inf_norm(od) + float(max(lo.abs().max(), hi.abs().max()))
            rounding = kernels.SELF_HIT_ULPS * kernels.eps(f0) * scale * L
            on = f0.abs() <= rounding
            if leaving is not None:
                on = on | (leaving >= 0)
            sign = None
            rows = on.nonzero().squeeze(1)
            if rows.numel():
                _, s0 = self._slope(od[rows], dd[rows])
                away = 2.0 * (f0[rows].abs() + rounding[rows]) / s0.abs().clamp(min=torch.finfo(f0.dtype).tiny)
                t_lo = t_lo.index_put((rows,), torch.maximum(t_lo[rows], away))
                sign = torch.sign(self.value(torch.addcmul(od, t_lo.unsqueeze(-1), dd)))
                side = torch.sign(s0)
                sign = sign.index_put((rows,), torch.where(side == 0, torch.ones_like(side), side))
                sign = torch.where(sign == 0, torch.ones_like(sign), sign)
            tolerance = max(self.tolerance, 64 * torch.finfo(o.dtype).eps) * diagonal
            # F is known to rounding only: about eps L |p| from the rounding of the point alone.
            t, found, info = nearest_root(self.value, self._slope, od, dd, t_lo, leave, L, tolerance, sign,
                                          ulps=self.newton_ulps, scale=lambda p: L * kernels.inf_norm(p))
        self.last_info = info
        if info["violations"] and self.lipschitz is None:  # the estimate was no bound somewhere: safer next time
            self._estimate = max(self._estimate, info["lipschitz"])
        return self._hit(rays, t, found)

    def _hit(self, rays, t, mask):
        """The differentiable hit at the roots `t` (implicit function theorem), normals from grad F."""
        o, d = rays.origin, rays.direction
        rows = mask.nonzero().squeeze(1)
        graded = torch.is_grad_enabled() and (o.requires_grad or d.requires_grad
                                              or any(v.requires_grad for v in self.parameters.values()))
        oo, dd, tt = o.index_select(0, rows), d.index_select(0, rows), t.index_select(0, rows)
        if graded:
            f, g = self.gradient(torch.addcmul(oo.detach(), tt.unsqueeze(-1), dd.detach()))
            slope = kernels.dot3(g, dd.detach())
            slope = torch.where(slope != 0, slope, torch.ones_like(slope))
            tt = tt - self.value(torch.addcmul(oo, tt.unsqueeze(-1), dd)) / slope
        point = torch.addcmul(oo, tt.unsqueeze(-1), dd)
        _, g = self.gradient(point, create_graph=graded)
        normal_rows = kernels.normalize(g)
        along = torch.zeros(len(rays), dtype=tt.dtype, device=tt.device).index_put((rows,), tt)
        normal = torch.zeros((len(rays), 3), dtype=normal_rows.dtype, device=o.device).index_put((rows,), normal_rows)
        return make_hit(rays, along, mask, normal)

    def residual(self, points, index=None):
        """|F| / |grad F|: the first-order distance of points from the surface."""
        f, g = self.gradient(points.detach())
        return f.detach().abs() / g.norm(dim=-1).clamp(min=torch.finfo(f.dtype).tiny)

    def bounds(self):
        return self.lo, self.hi

    def tessellate(self, detail=None):
        """Marching cubes over the box (`core.surfaces.contour`), vertices projected onto the
        surface, normals grad F; `detail`: the error bound (default `draw_error`)."""
        from .contour import contour

        surface = self.to(torch.float64, "cpu")
        parameters = {k: v.detach() for k, v in surface.parameters.items()}

        def field(points):  # differentiable in the points (contour takes grad F by autograd)
            return surface.function(points, **parameters)

        return contour(field, (surface.lo, surface.hi), self.draw_error if detail is None else float(detail))

    def to(self, dtype=None, device=None):
        out = super().to(dtype, device)
        if out is not self:
            out.parameters = {k: v.to(device=device, dtype=dtype if v.is_floating_point() else None)
                              for k, v in self.parameters.items()}
        return out

    def __repr__(self):
        return f"Implicit({getattr(self.function, 'text', getattr(self.function, '__name__', 'F'))})"


# --------------------------------------------------------------------- named surfaces
# Their fields are small classes rather than closures, so that a surface pickles (a scene
# sharded over processes) with its field.
class _Torus:
    def __init__(self, center, frame, text):
        self.center, self.frame, self.text = center, frame, text

    def __call__(self, p, R, r):
        q = (p - self.center.to(p.dtype)) @ self.frame.to(p.dtype)
        rho = torch.sqrt(q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1])
        return (rho - R) ** 2 + q[:, 2] * q[:, 2] - r * r


class _Superellipsoid:
    def __init__(self, center, e1, e2, text):
        self.center, self.e1, self.e2, self.text = center, e1, e2, text

    def __call__(self, p, radii):
        q = ((p - self.center.to(p.dtype)) / radii.to(p.dtype)).abs()
        xy = q[:, 0] ** (2.0 / self.e2) + q[:, 1] ** (2.0 / self.e2)
        return xy ** (self.e2 / self.e1) + q[:, 2] ** (2.0 / self.e1) - 1.0


class _Gyroid:
    def __init__(self, lo, hi, text):
        self.lo, self.hi, self.text = lo, hi, text

    def __call__(self, p, period, thickness):
        w = (2.0 * math.pi) / period
        x, y, z = (w * p[:, i] for i in range(3))
        g = torch.sin(x) * torch.cos(y) + torch.sin(y) * torch.cos(z) + torch.sin(z) * torch.cos(x)
        outside = torch.maximum(self.lo.to(p.dtype) - p, p - self.hi.to(p.dtype)).amax(-1)  # > 0 outside the box
        return torch.maximum(g.abs() - thickness, w * outside)


def _frame(center, axis, like=None):
    center = _checks.points(_checks.geometry(center, "center"), "center", like=like)[0]
    axis = _checks.points(axis, "axis", like=center)[0]
    if not bool(torch.any(axis != 0)):
        raise ValueError("axis: expected a non-zero vector, got zeros")
    right, up, axis = orthonormal_frame(axis)
    return center, torch.stack((right, up, axis), 1)  # columns: local x, y, z


def _positive(value, name):
    if isinstance(value, torch.Tensor):
        if not bool((value.detach() > 0).all()):
            raise ValueError(f"{name}: expected a positive number, got {value.detach().tolist()}")
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0 or not math.isfinite(value):
        raise ValueError(f"{name}: expected a positive number, got {value!r}")
    return float(value)


def torus(major_radius, minor_radius, center=(0.0, 0.0, 0.0), axis=(0.0, 0.0, 1.0), **options):
    """The torus of tube radius `minor_radius` around the circle of `major_radius` about
    `axis` through `center`: F = (sqrt(x^2 + y^2) - R)^2 + z^2 - r^2 in its frame (2 r times
    the distance from the tube near it). Both radii may be tensors that require grad."""
    _positive(major_radius, "major_radius"), _positive(minor_radius, "minor_radius")
    Rf, rf = (float(v.detach()) if isinstance(v, torch.Tensor) else float(v) for v in (major_radius, minor_radius))
    if not rf < Rf:
        raise ValueError(f"minor_radius: expected a number below major_radius = {Rf:g}, got {rf:g}")
    center, frame = _frame(center, axis)

    F = _Torus(center, frame, f"torus(R={Rf:g}, r={rf:g})")

    reach = Rf + rf
    corner = frame.abs() @ torch.tensor([reach, reach, rf], dtype=frame.dtype)
    box = torch.stack((center - 1.02 * corner, center + 1.02 * corner))
    # |grad F| = 2 sqrt((rho - R)^2 + z^2). Over the box rho and |z| are largest at a corner
    # (both convex) and rho is at least 0: a bound for any orientation of the axis.
    corners = torch.stack(torch.meshgrid(*[b for b in box.T], indexing="ij"), -1).reshape(-1, 3)
    local = (corners - center) @ frame
    rho, height = float(local[:, :2].norm(dim=-1).max()), float(local[:, 2].abs().max())
    options.setdefault("lipschitz", 2.0 * math.hypot(max(rho - Rf, Rf), height) * 1.01)
    return Implicit(F, box, {"R": major_radius, "r": minor_radius}, **options)


def superellipsoid(radii=(1.0, 1.0, 1.0), exponents=(1.0, 1.0), center=(0.0, 0.0, 0.0), **options):
    """Barr's superellipsoid (Barr 1981, "Superquadrics and angle-preserving
    transformations", IEEE CG&A 1): F = (|x/a|^(2/e2) + |y/b|^(2/e2))^(e2/e1) + |z/c|^(2/e1) - 1
    with radii (a, b, c) and exponents (e1, e2) in (0, 2] (1, 1: an ellipsoid; near 0: a box;
    above 2 F's gradient is unbounded at the axes, which no Lipschitz bound covers)."""
    radii = _checks.as_tensor(radii, "radii", dtype=torch.float64 if not isinstance(radii, torch.Tensor) else None).reshape(-1)
    exps = [float(e) for e in exponents]
    if radii.numel() != 3 or not bool((radii.detach() > 0).all()):
        raise ValueError(f"radii: expected 3 positive numbers, got {radii.detach().tolist()}")
    if len(exps) != 2 or not all(0 < e <= 2 for e in exps):
        raise ValueError(f"exponents: expected 2 numbers in (0, 2], got {list(exponents)}")
    e1, e2 = exps
    center = _checks.points(_checks.geometry(center, "center"), "center")[0]

    F = _Superellipsoid(center, e1, e2, f"superellipsoid(radii={radii.detach().tolist()}, exponents={exps})")
    reach = radii.detach().double() * 1.05
    return Implicit(F, torch.stack((center.double() - reach, center.double() + reach)), {"radii": radii}, **options)


def gyroid(period, thickness, bounds, **options):
    """A gyroid sheet clipped to the box `bounds`: the solid where |G| < thickness, with
    G = sin(kx) cos(ky) + sin(ky) cos(kz) + sin(kz) cos(kx), k = 2 pi / period (Schoen's
    gyroid, a standard approximation of the triply periodic minimal surface). thickness is
    in units of G (0 < thickness < 1.5). F = max(|G| - thickness, box), where the box term
    is k times the signed distance from the box: the solid is closed by the box's faces."""
    period = _positive(period, "period")
    thickness = _positive(thickness, "thickness")
    pf, tf = (float(v.detach()) if isinstance(v, torch.Tensor) else float(v) for v in (period, thickness))
    if not tf < 1.5:
        raise ValueError(f"thickness: expected a number below 1.5 (|G| <= 1.5 everywhere), got {tf:g}")
    box = _checks.as_tensor(bounds, "bounds", dtype=torch.float64)
    if box.shape != (2, 3) or not bool((box[0] < box[1]).all()):
        raise ValueError(f"bounds: expected [[lo x, y, z], [hi x, y, z]] with lo < hi, got {box.tolist()}")
    lo, hi = box[0], box[1]
    k = 2.0 * math.pi / pf

    F = _Gyroid(lo, hi, f"gyroid(period={pf:g}, thickness={tf:g})")
    pad = 0.02 * (hi - lo)
    # Each partial derivative of G is at most 2 k, so |grad G| <= 2 sqrt(3) k; the box term's is k.
    options.setdefault("lipschitz", 2.0 * math.sqrt(3.0) * k * 1.01)
    return Implicit(F, torch.stack((lo - pad, hi + pad)), {"period": period, "thickness": thickness}, **options)


__all__ = ["Implicit", "torus", "superellipsoid", "gyroid", "SAFETY", "SEARCH_TOLERANCE"]
