"""Sag surfaces: the surfaces of revolution of optical design.

    z(r) = c r^2 / (1 + sqrt(1 - (1 + k) c^2 r^2)) + A4 r^4 + A6 r^6 + ...

about an axis through a vertex, with the conventions of optical design programs:
`radius` is the signed radius of curvature (positive: the centre of curvature lies on
the side the light travels to, +axis; `inf` or 0: flat), `conic` the conic constant k
(0 sphere, -1 paraboloid, < -1 hyperboloid, between -1 and 0 prolate and > 0 oblate
ellipsoid), `aspheric` the even coefficients A4, A6, ... (in length^(1 - 2i)).

A sphere cap or a conic is solved in closed form (`kernels.conic_roots`, both roots,
the one on the sheet through the vertex); an asphere by a safeguarded Newton iteration
started from its conic, bracketed by the slab of z the surface fills over its aperture
(it never leaves the bracket: a step outside is a bisection), at most `NEWTON_STEPS`
steps, run without gradients; then one differentiable Newton step at the converged root,
whose derivative is the implicit function theorem's dt/dp = -(df/dp) / (df/dt).

Normals point to -axis (against the light): `front` is true for a ray travelling along
+axis, which in a lens passes from the medium before the surface to the one after it.
"""
import math

import torch

from .. import _checks, kernels
from ..geometry import orthonormal_frame, revolve
from .aperture import Circular
from .base import Surface, Tessellation, make_hit

NEWTON_STEPS = 32  # cap of the asphere iteration (it converges in 3 to 6 steps in practice)
CHECK_EVERY = 8  # the iteration's convergence read every this many steps inside `kernels.no_host_reads`


def curvature_of(radius, like):
    """1 / radius as a tensor (0 for a flat surface: radius inf or 0); differentiable."""
    if isinstance(radius, torch.Tensor):
        radius = radius.to(like.dtype)
        flat = (radius == 0) | torch.isinf(radius)
        return torch.where(flat, torch.zeros_like(radius), 1.0 / torch.where(flat, torch.ones_like(radius), radius)).reshape(())
    radius = float(radius)
    return torch.tensor(0.0 if radius == 0 or math.isinf(radius) else 1.0 / radius, dtype=like.dtype, device=like.device)


class Sag(Surface):
    """A sag surface (see the module notes).

    radius: signed radius of curvature (number or 0-d tensor; inf or 0 flat). conic: k.
    aspheric: A4, A6, ... (list or `[n]` tensor). position: the vertex `[3]`; axis: the
    direction light travels `[3]`; up: the hint for the local y axis (x = up x axis).
    aperture: a `core.surfaces.aperture` shape in the local (x, y); None: the whole
    sheet (a conic's sheet ends where its square root does). Every float may require grad.
    """

    kind = "sag"
    # The asphere iteration stops when no step moves t by more than this many units in
    # the last place of t (a class default; set it on an instance to trade time for error).
    newton_ulps = 4.0

    def __init__(self, radius=math.inf, conic=0.0, aspheric=(), position=(0.0, 0.0, 0.0), axis=(0.0, 0.0, 1.0),
                 aperture=None, up=None):
        self.position = _checks.points(_checks.geometry(position, "position"), "position")[0]
        like = self.position
        if not isinstance(radius, torch.Tensor) and not isinstance(radius, (int, float)):
            raise TypeError(f"radius: expected a number or a 0-d tensor, got {type(radius).__name__}")
        # The radius as given (a tensor that may require grad, or a float64 number): the
        # curvature is recomputed from it on every use, so each trace builds its own graph.
        self.radius_of_curvature = radius.reshape(()) if isinstance(radius, torch.Tensor) else torch.tensor(float(radius), dtype=like.dtype, device=like.device)
        self._curvature = None  # (key, c): see `curvature`
        self.conic = _checks.as_tensor(conic, "conic", like=like).reshape(())
        self.aspheric = _checks.as_tensor(list(aspheric) if not isinstance(aspheric, torch.Tensor) else aspheric,
                                          "aspheric", like=like).reshape(-1)
        axis = _checks.points(axis, "axis", like=like)[0]
        if not bool(torch.any(axis != 0)):
            raise ValueError("axis: expected a non-zero vector, got zeros")
        self.right, self.up, self.axis = orthonormal_frame(axis, None if up is None else _checks.points(up, "up", like=like)[0])
        # The vertex frame is the world's (axis +z, x +x): local coordinates need no rotation.
        self.identity = bool(self.right[0] == 1) and bool(self.up[1] == 1) and bool(self.axis[2] == 1)
        self.aperture = aperture
        rim = self.rim_radius()
        if rim is not None and aperture is not None and aperture.radius() > rim * (1 + 1e-12):
            raise ValueError(f"aperture: a radius of {aperture.radius():g} goes beyond the conic's rim at r = {rim:g} "
                             f"(1 - (1 + k) c^2 r^2 < 0 inside the aperture)")
        self._bracket = None

    # ----------------------------------------------------------------- the shape
    @property
    def curvature(self):
        """c = 1 / radius (0 for flat), recomputed from the radius each time it requires grad
        (differentiable: each trace builds its own graph); from a radius without gradient,
        kept while its value, dtype and device stay (a trace reads it many times)."""
        radius = self.radius_of_curvature
        if radius.requires_grad:
            return curvature_of(radius, self.position)
        key = (kernels.host_float(radius), self.position.dtype, self.position.device)
        if self._curvature is None or self._curvature[0] != key:
            self._curvature = (key, curvature_of(radius, self.position))
        return self._curvature[1]

    @property
    def radius(self):
        c = float(self.curvature.detach())
        return math.inf if c == 0 else 1.0 / c

    @property
    def aspheric_terms(self):
        return bool(self.aspheric.numel()) and any(v != 0 for v in kernels.host_value(self.aspheric))

    def rim_radius(self):
        """The r at which the conic's square root reaches 0 (None if it never does)."""
        ck = kernels.host_float(self.curvature) ** 2 * (1.0 + kernels.host_float(self.conic))
        return None if ck <= 0 else 1.0 / math.sqrt(ck)

    def sag(self, r2):
        """z at squared radius `r2` and dz/d(r^2): `(z, slope)`."""
        z, slope = kernels.conic_sag(r2, self.curvature, self.conic)
        if self.aspheric_terms:
            a, b = kernels.even_asphere(r2, self.aspheric)
            z, slope = z + a, slope + b
        return z, slope

    def to_local(self, points, vectors=None):
        """Points (and vectors) `[m, 3]` in the vertex frame (x, y, z = along the axis)."""
        frame = torch.stack((self.right, self.up, self.axis), 1)  # columns
        rel = points - self.position
        local = rel if self.identity else rel @ frame
        if vectors is None:
            return local
        return local, vectors if self.identity else vectors @ frame

    def vector_to_local(self, vectors):
        return vectors if self.identity else vectors @ torch.stack((self.right, self.up, self.axis), 1)

    def to_world(self, vectors):
        if self.identity:
            return vectors
        return vectors @ torch.stack((self.right, self.up, self.axis), 0)

    # ----------------------------------------------------------------- intersection
    def local_intersect(self, o, d, leaving=None, scale=None):
        """Nearest hit in the vertex frame: `(t, mask)` for local origins and directions
        `[m, 3]`. `leaving` `[m]` bool: rays starting on this surface (their ~0 root is
        the start, never a hit). `scale` `[m]`: the magnitude of the world coordinates the
        start points were rounded in (default: their local magnitude)."""
        c, k = self.curvature, self.conic
        x, y, z = kernels.columns(o)
        L, M, N = kernels.columns(d)
        t1, t2, real, q = kernels.conic_roots((x, y, z), (L, M, N), c, k)
        eps = kernels.eps(t1)
        rho = torch.maximum(torch.maximum(x.abs(), y.abs()), z.abs())
        scale = rho if scale is None else torch.maximum(scale, rho)
        # A start on the surface is off it by the rounding of its coordinates: F moves by
        # about 2 |grad| eps scale, and t1 = F / q with it (see kernels.conic_roots).
        bound = kernels.SELF_HIT_ULPS * eps * (2.0 * scale * (1.0 + c.abs() * rho) + c.abs() * rho * rho + 2.0 * z.abs())
        tolerance = bound / q.abs().clamp(min=torch.finfo(q.dtype).tiny)
        ck = c * (1.0 + k)

        def valid(t):
            za = torch.addcmul(z, t, N)
            ok = real & (t > tolerance) & torch.isfinite(t) & (ck * za <= 1.0)
            if self.aperture is not None:
                ok = ok & self.aperture.contains(torch.addcmul(x, t, L), torch.addcmul(y, t, M))
            return ok

        ok1, ok2 = valid(t1), valid(t2)
        if leaving is not None:
            ok1 = ok1 & ~leaving
        use1 = ok1 & (~ok2 | (t1 <= t2))
        mask = use1 | ok2
        t = torch.where(use1, t1, torch.where(ok2, t2, torch.zeros_like(t1)))
        if self.aspheric_terms:
            t, mask = self._newton(o, d, t, mask, tolerance, leaving)
        return t, mask

    def _bracket_slab(self):
        """(z_min, z_max, reach) of the surface over its aperture (sampled finely, widened;
        recomputed when a parameter changes, e.g. in an optimization loop)."""
        key = (kernels.host_float(self.radius_of_curvature), kernels.host_float(self.conic),
               tuple(kernels.host_value(self.aspheric)))
        if self._bracket is None or self._bracket_key != key:
            self._bracket_key = key
            with torch.no_grad():
                reach = self.aperture.radius() if self.aperture is not None else (self.rim_radius() or 1.0)
                r = torch.linspace(0.0, reach, 4097, dtype=torch.float64)
                z, slope = self.to(torch.float64, "cpu").sag(r * r)
                pad = 2.0 * reach / 4096 * float((2 * r * slope).abs().max()) + 1e-12 * (1 + float(z.abs().max()))
                self._bracket = (float(z.min()) - pad, float(z.max()) + pad, reach)
        return self._bracket

    def _newton(self, o, d, t_start, started, tolerance, leaving):
        """The asphere's root along each ray (see the module notes): `(t, mask)`."""
        z_lo, z_hi, reach = self._bracket_slab()
        with torch.no_grad():
            od, dd = o.detach(), d.detach()
            n = dd[:, 2]
            # The ray's span inside the slab z_lo..z_hi and inside the cylinder r <= reach.
            inv = 1.0 / torch.where(n.abs() > 0, n, torch.full_like(n, 1e-300))
            a, b = (z_lo - od[:, 2]) * inv, (z_hi - od[:, 2]) * inv
            lo, hi = torch.minimum(a, b), torch.maximum(a, b)
            c1, c2, real = kernels.cylinder_roots(od, dd, od.new_full((), reach))  # (new_full: no copy from the host)
            lo = torch.where(real, torch.maximum(lo, c1), lo)
            hi = torch.where(real, torch.minimum(hi, c2), hi)
            inside = torch.addcmul(od[:, 0] * od[:, 0], od[:, 1], od[:, 1]) <= reach * reach
            hi = torch.where(~real & ~inside, torch.full_like(hi, -1.0), hi)  # never inside the cylinder
            lo = torch.maximum(lo, tolerance.detach() * 4)
            f_lo, f_hi = self._f(od, dd, lo)[0], self._f(od, dd, hi)[0]
            bracketed = (lo < hi) & (f_lo * f_hi <= 0) & torch.isfinite(f_lo) & torch.isfinite(f_hi)
            t = torch.where(started & (t_start > lo) & (t_start < hi), t_start.detach(), 0.5 * (lo + hi))
            t = torch.where(bracketed, t, torch.zeros_like(t))
            lo, hi = torch.where(bracketed, lo, torch.zeros_like(lo)), torch.where(bracketed, hi, torch.zeros_like(hi))
            sign_lo = torch.sign(f_lo)
            self.last_iterations = 0
            for step in range(NEWTON_STEPS):
                f, df = self._f(od, dd, t)
                # Keep the bracket: the side with the sign of f_lo moves to t.
                same = torch.sign(f) == sign_lo
                lo, hi = torch.where(same, t, lo), torch.where(same, hi, t)
                new = t - kernels.safe_divide(f, df)
                outside = ~((new >= lo) & (new <= hi)) | (df == 0)
                new = torch.where(outside, 0.5 * (lo + hi), new)
                moved = (new - t).abs()
                t = torch.where(bracketed, new, t)
                self.last_iterations = step + 1
                # (converged? asked every step; every CHECK_EVERY steps where the host should not
                # wait for the device, `kernels.no_host_reads`: steps at a converged root stay there)
                if kernels.host_reads() or (step + 1) % CHECK_EVERY == 0:
                    if not bool((bracketed & (moved > self.newton_ulps * kernels.eps(t) * t.abs().clamp(min=1e-30))).any()):
                        break
            mask = bracketed
            if self.aperture is not None:
                p = torch.addcmul(od, t.unsqueeze(-1), dd)
                mask = mask & self.aperture.contains(p[:, 0], p[:, 1])
            mask = mask & (t > tolerance.detach())
        # One differentiable Newton step at the root: exact gradients (implicit function theorem).
        t = t.detach()
        if o.requires_grad or d.requires_grad or any(p.requires_grad for p in (self.curvature, self.conic, self.aspheric)):
            f, df = self._f(o, d, t)
            df = torch.where(mask, df, torch.ones_like(df))
            t = t - torch.where(mask, f, torch.zeros_like(f)) / df
        return torch.where(mask, t, torch.zeros_like(t)), mask

    def _f(self, o, d, t):
        """f(t) = z(t) - sag(r(t)^2) and df/dt along the rays."""
        p = torch.addcmul(o, t.unsqueeze(-1), d)
        r2 = torch.addcmul(p[:, 0] * p[:, 0], p[:, 1], p[:, 1])
        z, slope = self.sag(r2)
        radial = torch.addcmul(p[:, 0] * d[:, 0], p[:, 1], d[:, 1])
        return p[:, 2] - z, d[:, 2] - 2.0 * slope * radial

    def local_normal(self, p):
        """Unit normals `[m, 3]` in the vertex frame at local points on the surface, pointing to -z."""
        return torch.stack(self.normal_columns(*kernels.columns(p)), -1)

    def normal_columns(self, x, y, z, ckz=None):
        """`local_normal` on columns: three `[m]` tensors in, three out (`ckz`: c (1 + k) z,
        where the caller has it)."""
        if not self.aspheric_terms:  # the conic's gradient (c x, c y, c (1 + k) z - 1), of length sqrt(1 - k c^2 r^2)
            c, k = self.curvature, self.conic
            n = (c * x, c * y, (c * (1.0 + k) * z if ckz is None else ckz) - 1.0)
            if not k.requires_grad and kernels.host_float(k) == 0:  # (the length's derivative in k is not 0 at k = 0)
                return n
            r2 = torch.addcmul(x * x, y, y)
            # (clamped: off the surface, for the misses, the root stays finite)
            inv = torch.rsqrt((1.0 - k * c * c * r2).clamp(min=torch.finfo(r2.dtype).tiny))
            return tuple(v * inv for v in n)
        r2 = torch.addcmul(x * x, y, y)
        _, slope = self.sag(r2)
        g = 2.0 * slope
        inv = torch.rsqrt(torch.addcmul(torch.ones_like(g), g * g, r2))
        return g * x * inv, g * y * inv, -inv

    def intersect(self, rays, leaving=None):
        o, d = self.to_local(rays.origin, rays.direction)
        leave = None if leaving is None else leaving >= 0
        t, mask = self.local_intersect(o, d, leave, kernels.inf_norm(rays.origin))
        point = rays.at(t)
        normal = self.to_world(self.local_normal(torch.addcmul(o, t.unsqueeze(-1), d)))
        return make_hit(rays, t, mask, normal)

    def residual(self, points, index=None):
        return self.local_residual(self.to_local(points))

    def local_residual(self, p):
        """Distance (to first order) of points in the vertex frame from the surface."""
        if not self.aspheric_terms:  # the conic's F / |grad F| (|grad F| / 2 = sqrt(1 - k c^2 r^2) on it)
            c, k = self.curvature, self.conic
            x, y, z = p.unbind(-1)
            r2 = torch.addcmul(x * x, y, y)
            F = torch.addcmul(c * r2, c * (1.0 + k) * z - 2.0, z)
            return F.abs() * (0.5 if kernels.host_float(k) == 0 else 0.5 * torch.rsqrt((1.0 - k * c * c * r2).clamp(min=1e-300)))
        r2 = torch.addcmul(p[:, 0] * p[:, 0], p[:, 1], p[:, 1])
        z, slope = self.sag(r2)
        return (p[:, 2] - z).abs() * torch.rsqrt(1.0 + 4.0 * slope * slope * r2)

    def bounds(self):
        z_lo, z_hi, reach = self._bracket_slab()
        corners = torch.tensor([[x, y, z] for x in (-reach, reach) for y in (-reach, reach) for z in (z_lo, z_hi)],
                               dtype=self.position.dtype, device=self.position.device)
        world = self.position + self.to_world(corners)
        return world.amin(0), world.amax(0)

    def profile(self, samples=256):
        """(r, z) of the surface's profile from the axis to its aperture's edge `[samples, 2]`
        (float64) and the profile's unit normals (n_r, n_z) toward -z."""
        reach = self._bracket_slab()[2]
        inner = getattr(self.aperture, "inner", 0.0) if self.aperture is not None else 0.0
        # Denser towards the rim, where sag and slope change fastest.
        u = torch.linspace(0.0, 1.0, samples, dtype=torch.float64)
        r = inner + (reach - inner) * torch.sin(u * math.pi / 2)
        z, slope = self.to(torch.float64, "cpu").sag(r * r)
        g = 2.0 * slope * r
        norm = torch.sqrt(1.0 + g * g)
        return torch.stack((r, z.detach()), -1), torch.stack((g / norm, -1.0 / norm), -1).detach()

    def tessellate(self, detail=None):
        """The cap over the aperture (circular; other shapes are drawn by their circumscribed
        circle), `detail` segments around (default 128) with smooth normals."""
        segments = 128 if detail is None else int(detail)
        profile, normals = self.profile()
        vertices, faces, vnormals = revolve(profile, normals, segments)
        # revolve faces +z for an outward profile; this surface's normals face -z.
        faces = faces[:, [0, 2, 1]]
        frame = torch.stack((self.right, self.up, self.axis), 0).detach().double().cpu()
        return Tessellation(self.position.detach().double().cpu() + vertices @ frame, faces, vnormals @ frame)

    def __repr__(self):
        parts = [f"radius={self.radius:g}"]
        if float(self.conic.detach()):
            parts.append(f"conic={float(self.conic.detach()):g}")
        if self.aspheric_terms:
            parts.append(f"aspheric={self.aspheric.tolist()}")
        return f"Sag({', '.join(parts)})"


__all__ = ["Sag", "Circular", "curvature_of", "NEWTON_STEPS"]
