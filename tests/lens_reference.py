"""An independent float64 NumPy sequential ray tracer for the lens tests (no core import).

Surfaces are sag surfaces of revolution about the z axis, vertex at z0:

    z = z0 + c r^2 / (1 + sqrt(1 - (1 + k) c^2 r^2)) + A4 r^4 + A6 r^6 + ...

A sphere (k = 0, no A) is met in closed form as the sphere of centre (0, 0, z0 + R) and
radius |R|, on the sheet through the vertex; any other surface by bracketing the first
sign change of z(t) - sag(r(t)) along the ray and bisecting it to the last bit.
Refraction is Snell's law in vector form. Glass indices come from the Sellmeier
coefficients typed in below from the SCHOTT datasheets (2018 catalogue).
"""
import math

import numpy as np

# SCHOTT datasheets: B1, B2, B3, C1, C2, C3 (C in um^2).
SELLMEIER = {
    "N-BK7": ((1.03961212, 0.231792344, 1.01046945), (0.00600069867, 0.0200179144, 103.560653)),
    "N-BAF10": ((1.5851495, 0.143559385, 1.08521269), (0.00926681282, 0.0424489805, 105.613573)),
    "N-SF6HT": ((1.77931763, 0.338149866, 2.08734474), (0.0133714182, 0.0617533621, 174.01759)),
}
# Fraunhofer F, helium d and C lines (nm).
F_LINE, D_LINE, C_LINE = 486.1327, 587.5618, 656.2725


def sellmeier_index(name, wavelength_nm):
    b, c = SELLMEIER[name]
    l2 = (np.asarray(wavelength_nm, np.float64) / 1000.0) ** 2
    return np.sqrt(1.0 + sum(bi * l2 / (l2 - ci) for bi, ci in zip(b, c)))


def sag(r2, radius, conic=0.0, aspheric=()):
    """z(r) - z0 at squared radius r2 (float64; NaN beyond a conic's rim)."""
    r2 = np.asarray(r2, np.float64)
    c = 0.0 if math.isinf(radius) or radius == 0 else 1.0 / radius
    with np.errstate(invalid="ignore"):
        z = c * r2 / (1.0 + np.sqrt(1.0 - (1.0 + conic) * c * c * r2))
    for i, a in enumerate(aspheric):
        z = z + a * r2 ** (i + 2)
    return z


def sag_slope(r, radius, conic=0.0, aspheric=()):
    """dz/dr at radius r (float64)."""
    r = np.asarray(r, np.float64)
    c = 0.0 if math.isinf(radius) or radius == 0 else 1.0 / radius
    slope = c * r / np.sqrt(1.0 - (1.0 + conic) * c * c * r * r)
    for i, a in enumerate(aspheric):
        slope = slope + 2 * (i + 2) * a * r ** (2 * i + 3)
    return slope


class Surface:
    def __init__(self, z0, radius, conic=0.0, aspheric=(), semi_diameter=math.inf):
        self.z0, self.radius, self.conic = float(z0), float(radius), float(conic)
        self.aspheric, self.semi = tuple(float(a) for a in aspheric), float(semi_diameter)

    @property
    def spherical(self):
        return self.conic == 0.0 and not any(self.aspheric)

    @property
    def flat(self):
        return math.isinf(self.radius) or self.radius == 0

    def normal(self, p):
        """Unit normals [m, 3] at points on the surface (pointing to -z)."""
        r = np.hypot(p[:, 0], p[:, 1])
        g = sag_slope(r, self.radius, self.conic, self.aspheric)
        with np.errstate(invalid="ignore", divide="ignore"):
            ux = np.where(r > 0, p[:, 0] / np.where(r > 0, r, 1.0), 0.0)
            uy = np.where(r > 0, p[:, 1] / np.where(r > 0, r, 1.0), 0.0)
        n = np.stack((g * ux, g * uy, -np.ones_like(g)), 1)
        return n / np.linalg.norm(n, axis=1, keepdims=True)

    def intersect(self, o, d):
        """(t [m], hit [m]) for unit directions d; the nearest t > 0 inside the aperture."""
        if self.flat and not any(self.aspheric):
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (self.z0 - o[:, 2]) / d[:, 2]
            p = o + t[:, None] * d
            ok = np.isfinite(t) & (t > 0) & (np.hypot(p[:, 0], p[:, 1]) <= self.semi)
            return np.where(ok, t, np.inf), ok
        if self.spherical:
            return self._sphere(o, d)
        return self._bisect(o, d)

    def _sphere(self, o, d):
        R = self.radius
        centre = np.array([0.0, 0.0, self.z0 + R])
        # |o - C|^2 - R^2 and (o - C).d from w = z - z0, without the cancellation of two
        # numbers of size R^2 (a near-flat surface, R = 1e6, would lose 12 digits)
        w = o[:, 2] - self.z0
        b = o[:, 0] * d[:, 0] + o[:, 1] * d[:, 1] + (w - R) * d[:, 2]
        cc = o[:, 0] ** 2 + o[:, 1] ** 2 + w * (w - 2 * R)
        disc = b * b - cc
        real = disc >= 0
        root = np.sqrt(np.where(real, disc, 0.0))
        q = -(b + np.copysign(root, b))
        with np.errstate(divide="ignore", invalid="ignore"):
            roots = np.stack((q, cc / q), 1)
        best = np.full(len(o), np.inf)
        for j in range(2):
            t = roots[:, j]
            p = o + t[:, None] * d
            # The sheet through the vertex: the hemisphere on the vertex's side of the centre.
            sheet = (p[:, 2] - centre[2]) * np.sign(R) <= 0
            ok = real & np.isfinite(t) & (t > 0) & sheet & (np.hypot(p[:, 0], p[:, 1]) <= self.semi)
            best = np.where(ok & (t < best), t, best)
        return best, np.isfinite(best)

    def f(self, o, d, t):
        p = o + t[..., None] * d
        r2 = p[..., 0] ** 2 + p[..., 1] ** 2
        return p[..., 2] - self.z0 - sag(r2, self.radius, self.conic, self.aspheric)

    def _bisect(self, o, d, samples=4001, span=None):
        """First sign change of f along the ray within `span` (default: where the ray
        crosses the slab of the surface over its aperture), bisected to convergence."""
        m = len(o)
        r = np.linspace(0.0, self.semi, 2001)
        z = self.z0 + sag(r * r, self.radius, self.conic, self.aspheric)
        lo_z, hi_z = np.nanmin(z) - 1e-6, np.nanmax(z) + 1e-6
        with np.errstate(divide="ignore", invalid="ignore"):
            a, b = (lo_z - o[:, 2]) / d[:, 2], (hi_z - o[:, 2]) / d[:, 2]
        t0 = np.maximum(np.minimum(a, b), 1e-12)
        t1 = np.maximum(a, b)
        s = np.linspace(0.0, 1.0, samples)
        ts = t0[:, None] + (t1 - t0)[:, None] * s[None, :]
        fs = self.f(o[:, None, :], d[:, None, :], ts)
        fs = np.where(np.isfinite(fs), fs, np.nan)
        sign_change = np.sign(fs[:, :-1]) * np.sign(fs[:, 1:]) <= 0
        sign_change &= np.isfinite(fs[:, :-1]) & np.isfinite(fs[:, 1:])
        any_change = sign_change.any(1)
        first = np.argmax(sign_change, 1)
        rows = np.arange(m)
        lo, hi = ts[rows, first], ts[rows, np.minimum(first + 1, samples - 1)]
        flo = fs[rows, first]
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            fm = self.f(o, d, mid)
            same = np.sign(fm) == np.sign(flo)
            lo, hi = np.where(same, mid, lo), np.where(same, hi, mid)
            flo = np.where(same, fm, flo)
        t = 0.5 * (lo + hi)
        p = o + t[:, None] * d
        ok = any_change & (t > 0) & (np.hypot(p[:, 0], p[:, 1]) <= self.semi)
        return np.where(ok, t, np.inf), ok


def refract(d, n, n1, n2):
    """Snell's law in vector form: unit d, unit normal n (either side); NaN under TIR."""
    n = np.where((np.einsum("ij,ij->i", d, n) > 0)[:, None], -n, n)
    cos_i = -np.einsum("ij,ij->i", d, n)
    mu = np.asarray(n1, np.float64) / np.asarray(n2, np.float64)
    k = 1.0 - mu * mu * (1.0 - cos_i * cos_i)
    with np.errstate(invalid="ignore"):
        out = (mu * np.ones_like(cos_i))[:, None] * d + (mu * cos_i - np.sqrt(k))[:, None] * n
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def lens_surfaces(radii, thicknesses, diameter, conics=None, z0=0.0):
    z, out = z0, []
    for j, r in enumerate(radii):
        out.append(Surface(z, r, 0.0 if conics is None else conics[j], semi_diameter=diameter / 2))
        if j < len(thicknesses):
            z += thicknesses[j]
    return out


def sequential(surfaces, indices, o, d, z_image=None):
    """Trace through `surfaces` with `indices` (len(surfaces) + 1 numbers or [m] arrays:
    the media before, between and after). Returns (points: list of [m, 3] hit points per
    surface (+ the image plane), directions after each surface, ok [m])."""
    o, d = np.array(o, np.float64), np.array(d, np.float64)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    ok = np.ones(len(o), bool)
    points, directions = [], []
    for j, s in enumerate(surfaces):
        t, hit = s.intersect(o, d)
        ok &= hit
        o = o + np.where(hit, t, 0.0)[:, None] * d
        d = refract(d, s.normal(o), indices[j], indices[j + 1])
        points.append(o.copy())
        directions.append(d.copy())
    if z_image is not None:
        t = (z_image - o[:, 2]) / d[:, 2]
        points.append(o + t[:, None] * d)
    return points, directions, ok


def paraxial_trace(radii, thicknesses, indices):
    """(efl, bfl) from a y-nu trace of a marginal ray at y = 1 parallel to the axis."""
    y, nu = 1.0, 0.0
    for j, r in enumerate(radii):
        c = 0.0 if math.isinf(r) else 1.0 / r
        nu = nu - y * c * (indices[j + 1] - indices[j])
        if j < len(thicknesses):
            y = y + thicknesses[j] * nu / indices[j + 1]
    return -1.0 / nu, -y / nu
