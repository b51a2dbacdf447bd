"""Parametric surfaces: S(u, v; parameters) -> points, over a rectangle of (u, v).

    Parametric(function, u=(u0, u1), v=(v0, v1), parameters={...}, periodic=(pu, pv))

`function(u [m], v [m], **parameters) -> [m, 3]` must work row by row (row i of the
output depends on u[i], v[i] only) and be written in torch: its derivatives S_u, S_v
come from forward-mode autograd (`torch.func.jvp`), exactly. Each of u and v is open
(the surface ends at its bounds) or periodic (it wraps around). Normals are
normalize(S_u x S_v) as the parametrisation gives them; `front` is true for a ray
meeting the side that normal points to (d . n < 0). Where S_u x S_v vanishes (a pole
of a sphere, the centre of a disk in polar coordinates) the normal is its limit,
S_u x S_uv or S_uv x S_v (the first-order term of the cross product off the
degenerate row), turned to the side the neighbouring normals point to.

The intersection follows the project's two phases (DESIGN.md):

1. *Search without gradients* on a tessellation. The (u, v) grid, 32 x 32 cells at
   first, is measured: its chord error is the distance between S at the centroid and
   the edge midpoints of each triangle in (u, v) and the flat triangle's point there.
   Two sheets are laid at +/- delta along the vertex normals, delta = SAFETY x the
   chord error of the triangles around each vertex (at least DELTA_FLOOR of the
   surface's size); along an open edge of the domain the sheets reach delta beyond it
   and a wall closes them, so that sheets and walls bound a thin closed shell holding
   the whole surface (a collapsed edge, a pole, is one welded vertex instead). A ray
   that meets the surface must enter the shell first, so the first hit of the shell
   (a `Mesh`: Embree on the CPU, the torch BVH elsewhere) comes before the surface's,
   also for silhouette rays that the plain tessellation misses. The candidate is the
   hit's t and the hit triangle's (u, v) interpolated barycentrically. The grid is
   doubled until delta is below SEARCH_FRACTION of the surface's size and Newton
   converges from the candidates of probe rays (through triangle centroids along the
   normal, both ways, and PROBE_TILT degrees from it); it is cached for the
   parameters' values and rebuilt when they change (an optimisation loop), starting
   from the grid the last build settled on.
2. *Newton on (t, u, v)* solving G = o + t d - S(u, v) = 0, the Jacobian [d, -S_u, -S_v]
   (3 x 3, Cramer's rule; a damped least-squares step where it is singular, on a
   pole), in the rays' dtype, without gradients, at most NEWTON_STEPS steps. It has
   converged when a step moves the point by no more than `newton_ulps` units in the
   last place of the coordinates (or `tolerance`), or when |G| is RESIDUAL_ULPS of them.
   Periodic parameters wrap. Next to a pole, steps are taken in the plane about it
   (polar coordinates read off a Cartesian step), so that they cross it as a straight
   line would. Elsewhere a step that would leave an open parameter's bounds is
   shortened to land half way there; OUTSIDE_STEPS of those in a row mean that the
   root lies outside the domain: no hit. A root nearer than the rounding of the start
   point (SELF_HIT_ULPS, as for the other surfaces) is the start itself: a ray leaving
   the surface (`leaving` >= 0) never meets it at t ~ 0.
   The shell orders the roots. The stretch of a ray inside the shell, from where it
   enters it, holds the first root: Newton's root is taken when it crosses the surface
   away from the side the ray came in from (for a ray entering through the outer
   sheet, towards -n). Otherwise (Newton failed, left the domain, or met the second
   root of a grazing pair, crossing back) the stretch is measured: its end is the
   ray's next shell hit, the signed distance g(t) of the ray's points from the surface
   (a Gauss-Newton foot point) and g' = d . n are bracketed: a sign change of g is its
   root; equal signs at both ends with g' changing sign is a grazing pass, whose point
   of closest approach (g' = 0, regula falsi) tells whether g dips through zero before
   it, the first root then bracketed on [entry, that point]. The bracketed root goes
   to Newton again. A stretch without a root sends the ray on beyond it (SEARCH_PASSES
   stretches in all). A ray starting inside the shell (within delta of the surface)
   begins with the stretch from its start to where it leaves the shell.
3. *One differentiable Newton step at the root* (the implicit function theorem): with
   x = (t, u, v) detached at the root, x - J^-1 G(x; parameters, o, d), J detached. Its
   derivatives are the exact dt/dparameters, dt/do, dt/dd, and (u, v) carry theirs into
   the normal, which is evaluated there with gradients. The step's value (rounding, at
   a converged root) is left out. Within POLE_CHART of a pole the step is taken in the
   plane about it (x, y = r cos phi, r sin phi), whose coordinates are regular there:
   in (u, v) the angle of a point r from the pole is only known to eps / r, and the
   derivatives with it. There t's row is n . G / n . d with the root's own (limit)
   normal, and within POLE_NEAR of the pole, where the plane's second derivatives lose
   eps / r in turn, the normal's derivatives are interpolated (cubic) from points 1 and
   2 POLE_NEAR away on either side. Only the rows that hit take part, so misses put
   nothing (no NaN) into any gradient.

Measured (tests/test_parametric.py, a sphere written as S(u, v) against the closed-form
`Sphere`, 94,869 rays with 63,245 hits, near-tangent and polar ones among them, float64):
t, points and normals within 3e-13; gradients with respect to ray origins, directions,
centre and radius within 1e-12 (relative to 1 + |g|) where |d . n| >= 0.1, the poles
included (about 2e-14 there); 5.3 Newton steps on average, 16 at most; 0.5 to 0.8 s for
100,000 rays in float64 or float32 on two CPU cores, the search grid (64 x 64 cells for
the sphere) built once in about 0.5 s (2 s with the first call's warm-up).

Also here: `revolution` (a profile turned about an axis) and `zernike` (a disk whose
height is a sum of Zernike polynomials in Noll's ordering).
"""
import math

import torch
from torch.func import jvp

from .. import _checks, kernels
from ..geometry import orthonormal_frame
from ..ray import Rays
from .base import Surface, Tessellation, make_hit
from .mesh import Mesh

SEARCH_START = 32  # cells along u and along v of the first search grid
SEARCH_FRACTION = 2.0 ** -9  # the search grid is refined until delta < this x the bounds' diagonal
SEARCH_CACHE = 4  # search shells kept per device (for as many parameter sets)
MAX_SEARCH_CELLS = 256  # cells along either parameter of the search grid at most
MAX_CELLS = 512  # cells along either parameter of a drawing at most
SAFETY = 4.0  # delta = SAFETY x the measured chord error around a vertex
DELTA_FLOOR = 2.0 ** -16  # delta is at least this x the diagonal (Embree searches in float32)
NEWTON_STEPS = 16  # steps of one Newton solve at most
OUTSIDE_STEPS = 4  # shortened steps in a row (towards a bound of an open parameter) that mean "outside"
SEARCH_PASSES = 5  # searches of the shell per ray at most (the first and the ones beyond failed candidates)
ADVANCE = 2.0 ** -20  # a repeated search starts this x the diagonal beyond the last candidate
PROBE_FACES = 256  # triangles whose centroids the probe rays of a search grid aim at
PROBE_TILT = 75.0  # degrees from the normal of the tilted probe rays
RESIDUAL_ULPS = 4.0  # Newton has also converged where |o + t d - S| is this many units in the last place
BRACKET_STEPS = 24  # steps of a bracketed search along a ray at most
RESIDUAL_STEPS = 24  # Gauss-Newton steps of residual()'s foot points
DEGENERATE = 4.0  # |S_v| <= DEGENERATE eps |S_u| (or the other way round): the normal is the limit
POLE_CHART = 2.0 ** -4  # the differentiable step is taken in the plane about a pole this near it (of the span)
# Nearer a pole than this (of the span, in float64; in another dtype scaled by the cube
# root of its epsilon's ratio to float64's), the normal's derivatives are interpolated
# (see _refine): their error is about 1e-11 (relative) on a sphere's pole.
POLE_NEAR = 1e-6

# Barycentric points at which a triangle's chord error is measured: the centroid and the
# three edge midpoints (the search grid), and three points half way from the centroid
# to the corners (drawing).
_SAMPLES = ((1 / 3, 1 / 3, 1 / 3), (0.5, 0.5, 0.0), (0.0, 0.5, 0.5), (0.5, 0.0, 0.5),
            (2 / 3, 1 / 6, 1 / 6), (1 / 6, 2 / 3, 1 / 6), (1 / 6, 1 / 6, 2 / 3))


def _bounds_pair(value, name):
    try:
        lo, hi = (float(x) for x in value)
    except (TypeError, ValueError):
        raise TypeError(f"{name}: expected a pair of numbers (low, high), got {value!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise ValueError(f"{name}: expected finite bounds with low < high, got ({lo}, {hi})")
    return lo, hi


def _cross(a, b):
    """a x b over a last dimension of 3, by columns."""
    a0, a1, a2 = a.unbind(-1)
    b0, b1, b2 = b.unbind(-1)
    return torch.stack((a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0), -1)


def _solve3(c0, c1, c2, rhs):
    """The solution `[m, 3]` of [c0 c1 c2] x = rhs (columns `[m, 3]` each) by Cramer's rule,
    and the determinant `[m]` (rows where it is 0 get x = 0)."""
    k12 = _cross(c1, c2)
    det = kernels.dot3(c0, k12)
    safe = torch.where(det != 0, det, torch.ones_like(det))
    x0 = kernels.dot3(rhs, k12)
    x1 = kernels.dot3(c0, _cross(rhs, c2))
    x2 = kernels.dot3(c0, _cross(c1, rhs))
    x = torch.stack((x0, x1, x2), -1) / safe.unsqueeze(-1)
    return torch.where((det != 0).unsqueeze(-1), x, torch.zeros_like(x)), det


def _least_squares3(c0, c1, c2, rhs):
    """The Levenberg-Marquardt step `[m, 3]` for [c0 c1 c2] x = rhs: (J^T J + lambda I) x = J^T rhs,
    lambda a 1e-12 of J^T J's trace (finite where a column vanishes)."""
    cols = (c0, c1, c2)
    A = [[kernels.dot3(a, b) for b in cols] for a in cols]
    lam = 1e-12 * (A[0][0] + A[1][1] + A[2][2]) + torch.finfo(c0.dtype).tiny
    rows = [torch.stack([A[i][j] + (lam if i == j else 0) for j in range(3)], -1) for i in range(3)]
    b = torch.stack([kernels.dot3(a, rhs) for a in cols], -1)
    return _solve3(rows[0], rows[1], rows[2], b)[0]  # (symmetric: its rows are its columns)


def _lagrange(x, nodes, i):
    """The Lagrange basis polynomial of node i of `nodes` at x (a tensor)."""
    out = torch.ones_like(x)
    for j, node in enumerate(nodes):
        if j != i:
            out = out * (x - node) / (nodes[i] - node)
    return out


def _norm(v):
    return kernels.dot3(v, v).sqrt()


class _Grid:
    """A measured (u, v) grid: the points, the faces over them (degenerate rows welded to
    one vertex) and each face's chord error. Internal: float64, no gradients."""

    def __init__(self, surface, nu, nv, device, samples=4):
        (u0, u1), (v0, v1) = surface.u, surface.v
        pu, pv = surface.periodic
        f64 = dict(dtype=torch.float64, device=device)
        us, vs = torch.linspace(u0, u1, nu + 1, **f64), torch.linspace(v0, v1, nv + 1, **f64)
        Nu, Nv = (nu if pu else nu + 1), (nv if pv else nv + 1)
        U, V = torch.meshgrid(us[:Nu], vs[:Nv], indexing="ij")
        self.u, self.v = U.reshape(-1), V.reshape(-1)
        S, Su, Sv = surface._derivatives(self.u, self.v, torch.float64, device, graph=False)
        self.points, self.su, self.sv = S, Su, Sv
        self.shape = (Nu, Nv)
        lo, hi = S.amin(0), S.amax(0)
        self.diagonal = float(_norm(hi - lo))
        if not math.isfinite(self.diagonal):
            raise ValueError("function: gave non-finite points on the (u, v) grid")
        if self.diagonal == 0:
            raise ValueError("function: every point of the (u, v) grid is the same point (a surface of no size)")
        idx = torch.arange(Nu * Nv, device=device).reshape(Nu, Nv)
        # Boundary rows (columns) of an open parameter that collapse to one point (a pole)
        # are welded to one vertex: no gap, and one normal and one offset there.
        self.collapsed = {}
        spread_tol = 1e-12 * self.diagonal
        if not pu:
            for row in (0, Nu - 1):
                pts = S.reshape(Nu, Nv, 3)[row]
                if float((pts - pts[0]).abs().max()) <= spread_tol:
                    idx[row] = idx[row, 0].clone()
                    self.collapsed[("u", row)] = True
        if not pv:
            for col in (0, Nv - 1):
                pts = S.reshape(Nu, Nv, 3)[:, col]
                if float((pts - pts[0]).abs().max()) <= spread_tol:
                    idx[:, col] = idx[0, col].clone()
                    self.collapsed[("v", col)] = True
        self.index = idx
        self.poles = tuple(f"u{0 if k == 0 else 1}" for a, k in self.collapsed if a == "u" and pv) + \
            tuple(f"v{0 if k == 0 else 1}" for a, k in self.collapsed if a == "v" and pu)
        # Where exactly each pole lies: its row collapses at a parameter a rounding off the
        # bound (sin(pi) != 0): the offset e with S_v(bound + e) = 0, to first order.
        self.pole_offset = {}
        for pole in self.poles:
            bound = {"u0": u0, "u1": u1, "v0": v0, "v1": v1}[pole]
            other = torch.linspace(*((v0, v1) if pole[0] == "u" else (u0, u1)), 9, **f64)[:8]
            fixed = torch.full_like(other, bound)
            a, b = (fixed, other) if pole[0] == "u" else (other, fixed)
            one = torch.ones_like(a)
            params = surface._params(torch.float64, device, detach=True)
            call = lambda x, y: surface._call(x, y, params, torch.float64)
            if pole[0] == "u":
                along, mixed = jvp(lambda x: jvp(lambda y: call(x, y), (b,), (one,)), (a,), (one,))
            else:
                along, mixed = jvp(lambda y: jvp(lambda x: call(x, y), (a,), (one,)), (b,), (one,))
            # (jvp of a jvp: `along` is (S, S_v) at the bound, `mixed` their derivatives along the other)
            tangent, cross = along[1], mixed[1]
            offset = -kernels.dot3(tangent, cross) / kernels.dot3(cross, cross).clamp(min=torch.finfo(torch.float64).tiny)
            self.pole_offset[pole] = float(offset.median())
        i, j = torch.arange(nu, device=device), torch.arange(nv, device=device)
        I, J = torch.meshgrid(i, j, indexing="ij")
        I1, J1 = (I + 1) % Nu, (J + 1) % Nv
        a, b, c, d = idx[I, J], idx[I1, J], idx[I1, J1], idx[I, J1]
        ua, ub = us[I], us[I + 1]
        va, vb = vs[J], vs[J + 1]
        # Two triangles per cell, wound so that the right-hand rule gives S_u x S_v.
        faces = torch.cat((torch.stack((a, b, c), -1).reshape(-1, 3), torch.stack((a, c, d), -1).reshape(-1, 3)))
        uv = torch.cat((torch.stack((torch.stack((ua, va), -1), torch.stack((ub, va), -1), torch.stack((ub, vb), -1)), -2).reshape(-1, 3, 2),
                        torch.stack((torch.stack((ua, va), -1), torch.stack((ub, vb), -1), torch.stack((ua, vb), -1)), -2).reshape(-1, 3, 2)))
        keep = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
        self.faces, self.face_uv = faces[keep], uv[keep]
        self.chord = self._chord_error(surface, device, samples)
        self.error = float(self.chord.max()) if self.chord.numel() else 0.0

    def _chord_error(self, surface, device, samples):
        """Per face the largest distance between S at the first `samples` of _SAMPLES in
        (u, v) and the flat triangle there."""
        B = torch.tensor(_SAMPLES[:samples], dtype=torch.float64, device=device)  # [k, 3]
        out = []
        step = max(1, (1 << 20) // samples)
        for lo in range(0, self.faces.shape[0], step):
            f, uv = self.faces[lo:lo + step], self.face_uv[lo:lo + step]
            corners = self.points[f]  # [n, 3, 3]
            flat = torch.einsum("kc,ncx->nkx", B, corners)
            at = torch.einsum("kc,ncx->nkx", B, uv)
            S = surface._evaluate(at[..., 0].reshape(-1), at[..., 1].reshape(-1), torch.float64, device)
            out.append(_norm(S.reshape(flat.shape) - flat).amax(-1))
        return torch.cat(out) if out else torch.zeros(0, dtype=torch.float64, device=device)

    def vertex_normals(self, exact):
        """Unit normals `[V, 3]`: `exact` `[V, 3]` (S_u x S_v, or its limit) where it is
        non-zero and the vertex is not welded, else the area-weighted mean of the faces'."""
        v = self.points
        tri = v[self.faces]
        area = _cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        mean = torch.zeros_like(v).index_add_(0, self.faces.reshape(-1), area.repeat_interleave(3, 0))
        welded = torch.zeros(v.shape[0], dtype=torch.bool, device=v.device)
        for (axis, k) in self.collapsed:
            welded[self.index[k] if axis == "u" else self.index[:, k]] = True
        use = (_norm(exact) > 0) & ~welded
        return torch.where(use.unsqueeze(-1), kernels.normalize(exact), kernels.normalize(mean))


class _SearchMesh:
    """The shell of one measured grid (see the module notes): the `Mesh` searched, each of
    its faces' (u, v) corners, and the sheets' bounds."""

    def __init__(self, surface, grid):
        device = grid.points.device
        P, faces = grid.points, grid.faces
        V = P.shape[0]
        Nu, Nv = grid.shape
        pu, pv = surface.periodic
        normal = grid.vertex_normals(surface._normal_limit(grid.u, grid.v, grid.su, grid.sv, torch.float64, device))
        delta = torch.zeros(V, dtype=torch.float64, device=device)
        delta.scatter_reduce_(0, faces.reshape(-1), grid.chord.repeat_interleave(3), reduce="amax")
        delta = (SAFETY * delta).clamp(min=DELTA_FLOOR * grid.diagonal)
        self.delta = delta
        # Along the open edges of the domain the sheets reach delta beyond the surface.
        side = torch.zeros_like(P)
        walls, wall_uv = [], []
        uvs = torch.stack((grid.u, grid.v), -1)
        edges = []  # (vertex indices along an open edge, the outward direction there, whether it closes on itself)
        if not pu:
            for row, sign in ((0, -1.0), (Nu - 1, 1.0)):
                if ("u", row) not in grid.collapsed:
                    k = grid.index[row]
                    edges.append((k, sign * grid.su[k], pv))
        if not pv:
            for col, sign in ((0, -1.0), (Nv - 1, 1.0)):
                if ("v", col) not in grid.collapsed:
                    k = grid.index[:, col]
                    edges.append((k, sign * grid.sv[k], pu))
        for k, outward, closed in edges:
            n = normal[k]
            tangential = outward - kernels.dot3(outward, n).unsqueeze(-1) * n
            side.index_add_(0, k, kernels.normalize(tangential))
            a, b = k, k.roll(-1)
            if not closed:  # the edge's last point has no successor
                a, b = a[:-1], b[:-1]
            ua, ub = uvs[a], uvs[b]
            if closed:  # the wrapped segment's (u, v) runs on past the period
                ub = ub.clone()
                period = torch.tensor((surface.u[1] - surface.u[0], surface.v[1] - surface.v[0]), dtype=torch.float64, device=device)
                wrap = (ub - ua).abs() > 0.5 * period
                ub = torch.where(wrap, ub + period * torch.sign(ua - ub), ub)
            walls += [torch.stack((a, b, b + V), -1), torch.stack((a, b + V, a + V), -1)]
            wall_uv += [torch.stack((ua, ub, ub), -2), torch.stack((ua, ub, ua), -2)]
        lateral = delta.unsqueeze(-1) * side
        offset = delta.unsqueeze(-1) * normal
        vertices = torch.cat((P + offset + lateral, P - offset + lateral))
        inner = faces[:, [0, 2, 1]] + V  # the inner sheet faces away from the surface too
        if walls:  # walls face outward, along the sheets' widening
            walls, wall_uv = torch.cat(walls), torch.cat(wall_uv)
            tri = vertices[walls]
            wn = _cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            flip = kernels.dot3(wn, side[walls[:, 0] % V] + side[walls[:, 1] % V]) < 0
            walls = torch.where(flip.unsqueeze(-1), walls[:, [0, 2, 1]], walls)
            wall_uv = torch.where(flip.view(-1, 1, 1), wall_uv[:, [0, 2, 1]], wall_uv)
            walls, wall_uv = [walls], [wall_uv]
        all_faces = torch.cat([faces, inner] + walls)
        self.face_uv = torch.cat([grid.face_uv, grid.face_uv[:, [0, 2, 1]]] + wall_uv)
        self.sheet_faces = faces.shape[0]
        self.mesh = Mesh(vertices, all_faces)
        self.lo, self.hi = vertices.amin(0), vertices.amax(0)
        self.diagonal = grid.diagonal
        self.grid = grid

    def candidates(self, origin, direction):
        """First shell hit of each ray (float64 rays `[k, 3]`): `(mask, t, u, v, side,
        entering)`: side +1 the outer sheet (towards the normal), -1 the inner, 0 a wall;
        entering, whether the ray enters the shell there (else it started inside)."""
        hit = self.mesh.intersect(Rays(origin, direction))
        face = hit.index.clamp(min=0)
        v0, _, a1, a2 = (x.index_select(0, face) for x in self.mesh.face_table(torch.float64)[:4])
        w = hit.point - v0
        b1, b2 = kernels.dot3(w, a1).clamp(0, 1), kernels.dot3(w, a2).clamp(0, 1)
        b0 = (1 - b1 - b2).clamp(min=0)
        uv = self.face_uv.index_select(0, face)
        u = b0 * uv[:, 0, 0] + b1 * uv[:, 1, 0] + b2 * uv[:, 2, 0]
        v = b0 * uv[:, 0, 1] + b1 * uv[:, 1, 1] + b2 * uv[:, 2, 1]
        F = self.sheet_faces
        side = torch.where(face < F, 1, torch.where(face < 2 * F, -1, 0))
        return hit.mask, torch.where(hit.mask, hit.t, torch.zeros_like(hit.t)), u, v, side, hit.front


class Parametric(Surface):
    """A parametric surface S(u, v; parameters) (see the module notes).

    function: `function(u [m], v [m], **parameters) -> [m, 3]`, row by row, in torch.
    u, v: the bounds `(low, high)` of each parameter. parameters: a dict name -> number
    or tensor (tensors are kept as given: those that require grad receive gradients).
    periodic: `(bool, bool)`, whether u and v wrap around (their bounds then span one
    period). tolerance: the Newton convergence threshold on a step, in length units
    (None: `newton_ulps` units in the last place of the coordinates involved).
    draw_error: the largest chord error of `tessellate()` (None: 1e-3 x the bounds' diagonal).
    Hit records: `index` 0 for a hit (-1 a miss); the normal is normalize(S_u x S_v).
    After each `intersect`, `last_iterations` is the most Newton steps of any solve,
    `last_unconverged` the number of rays whose bracketed root Newton then failed to
    converge to (they count as misses; the Newton solves from shell hits that fail and
    are rescued by measuring the stretch are `last_statistics["fast_unconverged"]`),
    `last_uv` the (u, v) of each ray's hit, and `last_statistics` a few more figures
    (passes, solves, steps, mean_steps, measured, cells of the search grid).
    """

    kind = "parametric"
    newton_ulps = 8.0  # see the module notes (a class default; set it on an instance)

    def __init__(self, function, u=(0.0, 1.0), v=(0.0, 1.0), parameters=None, periodic=(False, False),
                 tolerance=None, draw_error=None):
        if not callable(function):
            raise TypeError(f"function: expected a callable function(u, v, **parameters) -> [m, 3], got {type(function).__name__}")
        self.function = function
        self.u, self.v = _bounds_pair(u, "u"), _bounds_pair(v, "v")
        try:
            pu, pv = periodic
        except (TypeError, ValueError):
            raise TypeError(f"periodic: expected a pair of booleans (u, v), got {periodic!r}") from None
        self.periodic = (bool(pu), bool(pv))
        parameters = {} if parameters is None else parameters
        if not isinstance(parameters, dict):
            raise TypeError(f"parameters: expected a dict name -> number or tensor, got {type(parameters).__name__}")
        self.parameters = {}
        for name, value in parameters.items():
            if not isinstance(name, str):
                raise TypeError(f"parameters: expected names as strings, got {name!r}")
            if isinstance(value, torch.Tensor):
                if not value.is_floating_point():
                    raise TypeError(f"parameters[{name!r}]: expected a floating tensor, got {value.dtype}")
                self.parameters[name] = value
            elif isinstance(value, (int, float)) and not isinstance(value, bool):
                self.parameters[name] = float(value)
            else:
                raise TypeError(f"parameters[{name!r}]: expected a number or a tensor, got {type(value).__name__}")
        tensors = [p for p in self.parameters.values() if isinstance(p, torch.Tensor)]
        self._dtype = tensors[0].dtype if tensors else torch.float64
        self._device = tensors[0].device if tensors else torch.device("cpu")
        if tolerance is not None and not (float(tolerance) > 0):
            raise ValueError(f"tolerance: expected a positive length or None, got {tolerance!r}")
        self.tolerance = None if tolerance is None else float(tolerance)
        if draw_error is not None and not (float(draw_error) > 0):
            raise ValueError(f"draw_error: expected a positive length or None, got {draw_error!r}")
        self.draw_error = None if draw_error is None else float(draw_error)
        self._cache = {}  # shared with the copies `to` makes: keyed on the parameters' values
        self.last_iterations, self.last_unconverged, self.last_statistics = 0, 0, {}
        # One evaluation up front, so that a function of the wrong shape fails here.
        probe_u = torch.tensor([0.5 * (self.u[0] + self.u[1])] * 2, dtype=self._dtype, device=self._device)
        probe_v = torch.tensor([0.5 * (self.v[0] + self.v[1])] * 2, dtype=self._dtype, device=self._device)
        with torch.no_grad():
            out = self._evaluate(probe_u, probe_v, self._dtype, self._device)
        del out

    # ----------------------------------------------------------------- evaluation
    @property
    def dtype(self):
        return self._dtype

    @property
    def device(self):
        return self._device

    def _params(self, dtype, device, detach=False):
        out = {}
        for name, value in self.parameters.items():
            if isinstance(value, torch.Tensor):
                value = value.detach() if detach else value
                value = value.to(dtype=dtype, device=device)
            out[name] = value
        return out

    def _call(self, u, v, params, dtype):
        S = self.function(u, v, **params)
        if not isinstance(S, torch.Tensor) or S.ndim != 2 or S.shape != (u.shape[0], 3):
            raise _checks.shape_error("function", f"[{u.shape[0]}, 3]", S,
                                      note=f"the points of {u.shape[0]} (u, v) pairs") if isinstance(S, torch.Tensor) else \
                TypeError(f"function: expected a [{u.shape[0]}, 3] tensor, got a {type(S).__name__}")
        return S if S.dtype == dtype else S.to(dtype)

    def _evaluate(self, u, v, dtype, device, graph=False):
        """S at (u, v) `[m, 3]` in `dtype` (parameters with their gradients when `graph`)."""
        return self._call(u, v, self._params(dtype, device, detach=not graph), dtype)

    def _derivatives(self, u, v, dtype, device, graph=False):
        """(S, S_u, S_v) at (u, v), each `[m, 3]`, by forward-mode autograd: one call of the
        function on the rows twice over, with the tangents (1, 0) and (0, 1)."""
        params = self._params(dtype, device, detach=not graph)
        m = u.shape[0]
        one, zero = torch.ones_like(u), torch.zeros_like(u)
        S2, T = jvp(lambda a, b: self._call(a, b, params, dtype), (torch.cat((u, u)), torch.cat((v, v))),
                    (torch.cat((one, zero)), torch.cat((zero, one))))
        return S2[:m], T[:m], T[m:]

    def _normal_limit(self, u, v, Su, Sv, dtype, device, graph=False):
        """S_u x S_v, and where it degenerates (see DEGENERATE) its limit off the degenerate
        row: h S_u x S_uv (S_v vanishes) or h S_uv x S_v (S_u vanishes), h pointing into
        the domain. Not normalized."""
        n = _cross(Su, Sv)
        eps = torch.finfo(dtype).eps
        nu, nv = _norm(Su), _norm(Sv)
        dead_v = nv <= DEGENERATE * eps * nu
        dead_u = nu <= DEGENERATE * eps * nv
        dead = (dead_u | dead_v) & ~(dead_u & dead_v)
        if not bool(dead.any()):
            return n
        rows = dead.nonzero().squeeze(1)
        ur, vr = u.index_select(0, rows), v.index_select(0, rows)
        params = self._params(dtype, device, detach=not graph)
        one = torch.ones_like(ur)
        # S_uv = d/du (dS/dv), forward over forward.
        Suv = jvp(lambda a: jvp(lambda b: self._call(a, b, params, dtype), (vr,), (one,))[1], (ur,), (one,))[1]
        Sur, Svr = Su.index_select(0, rows), Sv.index_select(0, rows)
        (u0, u1), (v0, v1) = self.u, self.v
        hu = torch.where((ur - u0) <= (u1 - ur), one, -one) if not self.periodic[0] else one
        hv = torch.where((vr - v0) <= (v1 - vr), one, -one) if not self.periodic[1] else one
        dv = dead_v.index_select(0, rows).unsqueeze(-1)
        limit = torch.where(dv, hu.unsqueeze(-1) * _cross(Sur, Suv), hv.unsqueeze(-1) * _cross(Suv, Svr))
        return n.index_put((rows,), limit)

    def evaluate(self, u, v):
        """Points S(u, v) `[m, 3]` for `u`, `v` `[m]` (differentiable), in the surface's dtype."""
        u, v = self._uv(u, v)
        return self._evaluate(u, v, self.dtype, self.device, graph=True)

    def normal(self, u, v):
        """Unit normals normalize(S_u x S_v) `[m, 3]` (the limit where it degenerates), differentiable."""
        u, v = self._uv(u, v)
        _, Su, Sv = self._derivatives(u, v, self.dtype, self.device, graph=True)
        return kernels.normalize(self._normal_limit(u, v, Su, Sv, self.dtype, self.device, graph=True))

    def _uv(self, u, v):
        u = _checks.as_tensor(u, "u", like=torch.zeros((), dtype=self.dtype, device=self.device)).reshape(-1)
        v = _checks.as_tensor(v, "v", like=torch.zeros((), dtype=self.dtype, device=self.device)).reshape(-1)
        if u.shape != v.shape:
            raise ValueError(f"u, v: expected as many values in each, got {u.shape[0]} and {v.shape[0]}")
        return u.to(self.dtype), v.to(self.dtype)

    # ----------------------------------------------------------------- the search grid
    def _key(self):
        parts = []
        for name in sorted(self.parameters):
            value = self.parameters[name]
            if isinstance(value, torch.Tensor):
                value = value.detach().to("cpu", torch.float64).contiguous().numpy().tobytes()
            parts.append((name, value))
        return tuple(parts)

    def _search(self, device):
        """The search shell for the parameters' current values on `device` (cached)."""
        device = torch.device(device)
        key = (self._key(), str(device))
        entry = self._cache.get(("search", key))
        if entry is None:
            # A few parameter sets per device (an optimisation loop changes them each step).
            kept = [k for k in self._cache if k[0] == "search" and k[1][1] == str(device)]
            for k in kept[:max(0, len(kept) - SEARCH_CACHE + 1)]:
                del self._cache[k]
            entry = self._cache[("search", key)] = self._build_search(device)
        return entry

    def _build_search(self, device):
        # A rebuild (new parameter values) starts at the grid the last one settled on.
        cells, shell = self._cache.get(("cells", str(device)), SEARCH_START), None
        while True:
            grid = _Grid(self, cells, cells, device)
            shell = _SearchMesh(self, grid)
            finest = 2 * cells > MAX_SEARCH_CELLS
            if float(shell.delta.max()) <= SEARCH_FRACTION * grid.diagonal or finest:
                if finest or self._probes_converge(shell, device):
                    shell.cells = cells
                    self._cache[("cells", str(device))] = cells
                    return shell
            cells *= 2

    def _probes_converge(self, shell, device):
        """True when Newton converges from the candidates of probe rays through triangle
        centroids of the grid, along the normal (both ways) and PROBE_TILT degrees from it."""
        grid = shell.grid
        g = torch.Generator(device="cpu").manual_seed(7)
        F = grid.faces.shape[0]
        pick = torch.randperm(F, generator=g)[:PROBE_FACES].to(device)
        uv = grid.face_uv.index_select(0, pick).mean(1)
        u, v = uv[:, 0], uv[:, 1]
        S, Su, Sv = self._derivatives(u, v, torch.float64, device)
        n = kernels.normalize(self._normal_limit(u, v, Su, Sv, torch.float64, device))
        tangent = kernels.normalize(Su - kernels.dot3(Su, n).unsqueeze(-1) * n)
        tilt = math.radians(PROBE_TILT)
        dirs = [-n, n, -math.cos(tilt) * n + math.sin(tilt) * tangent, math.cos(tilt) * n - math.sin(tilt) * tangent]
        d = kernels.normalize(torch.cat(dirs))
        target = S.repeat(len(dirs), 1)
        o = target - grid.diagonal * d
        ok = (_norm(n) > 0).repeat(len(dirs))
        o, d = o[ok], d[ok]
        found = self._trace(o, d, None, shell)[3]
        return bool(found.all())

    # ----------------------------------------------------------------- intersection
    def _move(self, u, v, du, dv, poles=()):
        """(u + du, v + dv) kept in the domain. Next to a pole (see `_newton`) the step is
        taken in the plane about it: the point r (cos phi, sin phi), r the distance in the
        open parameter from the pole and phi the periodic one as an angle, moves by
        du e_r + r dphi e_phi, and (r, phi) are read off its new place (a step across the
        pole comes out on the other side, half a turn round; a large turn is a chord, not
        an arc). To first order this is the step itself. Periodic parameters wrap, open
        ones are clamped."""
        (u0, u1), (v0, v1) = self.u, self.v
        un, vn = u + du, v + dv
        for name in poles:
            radial_u = name[0] == "u"
            lo, hi = (u0, u1) if radial_u else (v0, v1)
            period = (v1 - v0) if radial_u else (u1 - u0)
            x, dx, y, dy = (u, du, v, dv) if radial_u else (v, dv, u, du)
            at_low = name[1] == "0"
            r = (x - lo) if at_low else (hi - x)
            dr = dx if at_low else -dx
            near = r < 0.5 * (hi - lo)
            k = 2 * math.pi / period
            radial, across = r + dr, r * k * dy
            r_new = torch.hypot(radial, across)
            y_new = y + torch.atan2(across, radial) / k
            x_new = lo + r_new if at_low else hi - r_new
            if radial_u:
                un, vn = torch.where(near, x_new, un), torch.where(near, y_new, vn)
            else:
                vn, un = torch.where(near, x_new, vn), torch.where(near, y_new, un)
        un = un.clamp(u0, u1) if not self.periodic[0] else u0 + torch.remainder(un - u0, u1 - u0)
        vn = vn.clamp(v0, v1) if not self.periodic[1] else v0 + torch.remainder(vn - v0, v1 - v0)
        return un, vn

    def _project(self, p, u, v, poles=(), steps=4):
        """The foot point of points `p` `[k, 3]` on the surface by Gauss-Newton on (u, v) from
        (u, v): `(u, v, S, n)`, n the unit normal there (no gradients)."""
        dtype, device = p.dtype, p.device
        for _ in range(steps):
            S, Su, Sv = self._derivatives(u, v, dtype, device)
            r = S - p
            a, b, c = kernels.dot3(Su, Su), kernels.dot3(Su, Sv), kernels.dot3(Sv, Sv)
            ga, gb = kernels.dot3(Su, r), kernels.dot3(Sv, r)
            reg = 1e-12 * (a + c) + torch.finfo(dtype).tiny
            a, c = a + reg, c + reg
            det = a * c - b * b
            det = torch.where(det > 0, det, torch.ones_like(det))
            u, v = self._move(u, v, -(c * ga - b * gb) / det, -(a * gb - b * ga) / det, poles)
        S, Su, Sv = self._derivatives(u, v, dtype, device)
        return u, v, S, kernels.normalize(self._normal_limit(u, v, Su, Sv, dtype, device))

    def _along(self, o, d, t, u, v, poles, steps=4):
        """Signed distance g(t) of the ray points from the surface (along its normal) and
        g'(t) = d . n, with the foot points' (u, v): `(g, dg, u, v)`."""
        p = torch.addcmul(o, t.unsqueeze(-1), d)
        u, v, S, n = self._project(p, u, v, poles, steps)
        return kernels.dot3(p - S, n), kernels.dot3(d, n), u, v

    def _bracketed(self, o, d, lo, hi, f_lo, f_hi, u, v, poles, slope=False):
        """A zero of g (or of g' = d . n with `slope`) between lo and hi, where the function
        has the sign of f_lo at lo and the other at hi: by Newton's steps on g, or by
        regula falsi (Illinois) on g' from its values f_lo and f_hi, each step kept inside
        the bracket (else a bisection), to sqrt(eps) of the bracket: `(t, u, v)`."""
        width = hi - lo
        tol = math.sqrt(torch.finfo(lo.dtype).eps) * (hi.abs() + width)
        sign_lo = torch.sign(f_lo)
        t = 0.5 * (lo + hi)
        side = torch.zeros_like(lo)  # Illinois: which end was kept last (-1 lo, +1 hi)
        for _ in range(BRACKET_STEPS):
            g, dg, u, v = self._along(o, d, t, u, v, poles, steps=3)
            f = dg if slope else g
            low = torch.sign(f) == sign_lo
            lo, hi = torch.where(low, t, lo), torch.where(low, hi, t)
            if slope:  # regula falsi on g', the retained end's value halved when kept twice
                f_hi = torch.where(low, torch.where(side > 0, 0.5 * f_hi, f_hi), f)
                f_lo = torch.where(low, f, torch.where(side < 0, 0.5 * f_lo, f_lo))
                side = torch.where(low, torch.ones_like(side), -torch.ones_like(side))
                den = f_hi - f_lo
                guess = lo - f_lo * (hi - lo) / torch.where(den != 0, den, torch.ones_like(den))
            else:  # Newton on g
                guess = t - g / torch.where(dg != 0, dg, torch.ones_like(dg))
            mid = 0.5 * (lo + hi)
            inside = (guess > lo) & (guess < hi) & torch.isfinite(guess)
            new = torch.where(inside, guess, mid)
            if not bool(((new - t).abs() > tol).any()) or not bool((hi - lo > tol).any()):
                t = new
                break
            t = new
        return t, u, v

    def _interval(self, o, d, a, b, sign_a, sign_b, u, v, poles):
        """The first root in [a, b] of the ray's signed distance g, the ray inside the shell
        there; `sign_a`, `sign_b` the sign of g at the ends (0: not known, measured here).
        Opposite signs: g's root, bracketed. Equal ones with g' = d . n changing sign: the
        point of closest approach (g' = 0, bracketed), and g's root on [a, that point] if
        g has changed sign by then (a grazing pair of roots). Returns `(t, u, v, found)`,
        a start for Newton where found."""
        ga, dga, ua, va = self._along(o, d, a, u, v, poles, steps=6)
        gb, dgb, ub, vb = self._along(o, d, b, ua, va, poles, steps=6)
        sa = torch.where(sign_a != 0, sign_a.to(ga.dtype), torch.sign(ga))
        sb = torch.where(sign_b != 0, sign_b.to(gb.dtype), torch.sign(gb))
        t, uu, vv = 0.5 * (a + b), 0.5 * (ua + ub), 0.5 * (va + vb)
        found = torch.zeros_like(a, dtype=torch.bool)
        cross = sa * sb < 0
        pair = (sa * sb > 0) & (torch.sign(dga) * torch.sign(dgb) < 0)
        if bool(pair.any()):
            rows = pair.nonzero().squeeze(1)
            o_, d_ = o.index_select(0, rows), d.index_select(0, rows)
            lo, hi = a.index_select(0, rows), b.index_select(0, rows)
            e, ue, ve = self._bracketed(o_, d_, lo, hi, dga.index_select(0, rows), dgb.index_select(0, rows),
                                        ua.index_select(0, rows), va.index_select(0, rows), poles, slope=True)
            ge = self._along(o_, d_, e, ue, ve, poles, steps=3)[0]
            dips = torch.sign(ge) == -sa.index_select(0, rows)  # g crosses zero before the closest approach
            b = b.index_put((rows,), torch.where(dips, e, hi))
            cross = cross.index_put((rows,), dips)
        if bool(cross.any()):
            rows = cross.nonzero().squeeze(1)
            lo = a.index_select(0, rows)
            r, ur, vr = self._bracketed(o.index_select(0, rows), d.index_select(0, rows), lo, b.index_select(0, rows),
                                        sa.index_select(0, rows), torch.zeros_like(lo), ua.index_select(0, rows),
                                        va.index_select(0, rows), poles)
            t, uu, vv = t.index_put((rows,), r), uu.index_put((rows,), ur), vv.index_put((rows,), vr)
            found = found.index_put((rows,), torch.ones_like(rows, dtype=torch.bool))
        return t, uu, vv, found

    def _newton(self, o, d, t, u, v, poles=()):
        """Newton on (t, u, v) from the candidates, without gradients (see the module notes).
        `poles`: the bounds ("u0", "u1", "v0", "v1") of an open parameter whose row of the grid
        collapses to one point while the other parameter is periodic (a pole, about which
        the periodic one turns): steps near it are taken as in polar coordinates (`_move`).
        Returns `(t, u, v, status, steps, Su, Sv)`: status 0 converged, 1 outside the domain,
        2 not converged in NEWTON_STEPS, 3 a singular system or a non-finite value."""
        dtype, device = o.dtype, o.device
        eps = torch.finfo(dtype).eps
        k = o.shape[0]
        (u0, u1), (v0, v1) = self.u, self.v
        pu, pv = self.periodic
        t, u, v = t.clone(), u.clone(), v.clone()
        status = torch.full((k,), 2, dtype=torch.long, device=device)
        steps = torch.zeros(k, dtype=torch.long, device=device)
        outside = torch.zeros(k, dtype=torch.long, device=device)
        Su_out, Sv_out = torch.zeros_like(o), torch.zeros_like(o)
        scale_o = kernels.inf_norm(o)
        active = torch.arange(k, device=device)
        for step in range(NEWTON_STEPS):
            if active.numel() == 0:
                break
            oa, da = o.index_select(0, active), d.index_select(0, active)
            ta, ua, va = t.index_select(0, active), u.index_select(0, active), v.index_select(0, active)
            S, Su, Sv = self._derivatives(ua, va, dtype, device)
            G = torch.addcmul(oa, ta.unsqueeze(-1), da) - S
            dx, det = _solve3(da, -Su, -Sv, -G)
            singular = det == 0
            if bool(singular.any()):  # (on a pole, where S_v or S_u vanishes): a damped least-squares step
                dx = torch.where(singular.unsqueeze(-1), _least_squares3(da, -Su, -Sv, -G), dx)
            dt, du, dv = dx.unbind(-1)
            # The size of the coordinates whose rounding limits G = o + t d - S.
            X = torch.maximum(torch.maximum(scale_o.index_select(0, active), ta.abs()), kernels.inf_norm(S))
            tol = self.newton_ulps * eps * X if self.tolerance is None else torch.full_like(X, self.tolerance)
            move = torch.maximum(torch.maximum(dt.abs(), du.abs() * kernels.inf_norm(Su)), dv.abs() * kernels.inf_norm(Sv))
            bad = ~torch.isfinite(dx).all(-1) | ~torch.isfinite(G).all(-1)
            # Cross a pole; shorten a step that would leave an open parameter's bounds
            # elsewhere: land half way there.
            ones = torch.ones_like(dt)
            scale = ones
            for periodic, x, dx, lo, hi, name in ((pu, ua, du, u0, u1, "u"), (pv, va, dv, v0, v1, "v")):
                if periodic:
                    continue
                new_x, safe = x + dx, dx.where(dx != 0, ones)
                if name + "1" not in poles:
                    scale = torch.where(new_x > hi, torch.minimum(scale, 0.5 * (hi - x) / safe), scale)
                if name + "0" not in poles:
                    scale = torch.where(new_x < lo, torch.minimum(scale, 0.5 * (lo - x) / safe), scale)
            done = ~bad & ((~singular & (move <= tol)) | (kernels.inf_norm(G) <= RESIDUAL_ULPS * eps * X))
            short = (scale < 1) & ~done & ~bad
            scale = torch.where(done | bad, torch.ones_like(scale), scale.clamp(min=0))
            tn = ta + scale * dt
            un, vn = self._move(ua, va, scale * du, scale * dv, poles)
            out_a = torch.where(short, outside.index_select(0, active) + 1, torch.zeros_like(active))
            outside.index_copy_(0, active, out_a)
            t.index_copy_(0, active, torch.where(bad, ta, tn))
            u.index_copy_(0, active, torch.where(bad, ua, un))
            v.index_copy_(0, active, torch.where(bad, va, vn))
            steps.index_copy_(0, active, torch.full_like(active, step + 1))
            Su_out.index_copy_(0, active, Su)
            Sv_out.index_copy_(0, active, Sv)
            st = torch.where(done, torch.zeros_like(active), torch.where(bad, torch.full_like(active, 3),
                             torch.where(out_a >= OUTSIDE_STEPS, torch.ones_like(active), torch.full_like(active, 2))))
            status.index_copy_(0, active, st)
            active = active[st == 2]
        return t, u, v, status, steps, Su_out, Sv_out

    def _trace(self, origin, direction, leaving, shell):
        """The search and Newton passes for rays `[m, 3]` (any dtype; detached): `(t, u, v,
        found, statistics)`, t, u, v in the rays' dtype.

        Each pass takes the next stretch of each ray inside the shell, [a, b]: from where
        it enters (a) or from its start when it starts inside (then b is where it leaves).
        Newton from the shell hit is the answer when it converges to a root that crosses
        the surface from the side the ray came from (for a ray entering through a sheet,
        the sheet's side) and lies in the stretch. Otherwise the stretch is measured
        (`_interval`: its end found by a second search) and its first root, if it has
        one, goes to Newton again; a stretch without a root sends the ray on beyond b."""
        dtype, device = origin.dtype, origin.device
        m = origin.shape[0]
        eps = torch.finfo(dtype).eps
        poles = shell.grid.poles
        o64, d64 = origin.to(torch.float64), direction.to(torch.float64)
        t_out = torch.zeros(m, dtype=dtype, device=device)
        u_out, v_out = torch.zeros_like(t_out), torch.zeros_like(t_out)
        found = torch.zeros(m, dtype=torch.bool, device=device)
        start = torch.zeros(m, dtype=torch.float64, device=device)
        leave = torch.zeros(m, dtype=torch.bool, device=device) if leaving is None else (leaving >= 0).to(device)
        pending = torch.arange(m, device=device)
        stats = dict(passes=0, solves=0, steps=0, most_steps=0, outside=0, fast_unconverged=0, measured=0, unconverged=0)
        advance = ADVANCE * shell.diagonal

        def newton(rows, o, d, t, u, v, polish=False):
            t, u, v, status, steps, Su, Sv = self._newton(o, d, t, u, v, poles)
            stats["unconverged" if polish else "fast_unconverged"] += int((status >= 2).sum())
            stats["solves"] += int(rows.numel())
            stats["steps"] += int(steps.sum())
            stats["most_steps"] = max(stats["most_steps"], int(steps.max()) if steps.numel() else 0)
            stats["outside"] += int((status == 1).sum())
            n = kernels.normalize(self._normal_limit(u, v, Su, Sv, dtype, device))
            # A root nearer than the rounding of the start point is the start (a ray leaving the surface).
            X = kernels.inf_norm(o) + t.abs() + kernels.inf_norm(torch.addcmul(o, t.unsqueeze(-1), d))
            cos = kernels.dot3(d, n)
            rounding = kernels.SELF_HIT_ULPS * eps * X / cos.abs().clamp(min=eps)
            return t, u, v, (status == 0) & (t > rounding), cos

        def to(x):
            return x.to(dtype)

        def accept(rows, t, u, v):
            found[rows] = True
            t_out[rows], u_out[rows], v_out[rows] = t, u, v

        for attempt in range(SEARCH_PASSES):
            if pending.numel() == 0:
                break
            stats["passes"] = attempt + 1
            s = start.index_select(0, pending)
            dp = d64.index_select(0, pending)
            mask, th, uc, vc, side, entering = shell.candidates(torch.addcmul(o64.index_select(0, pending), s.unsqueeze(-1), dp), dp)
            keep = mask.nonzero().squeeze(1)
            pending, s, th = pending[keep], s[keep], (s + th)[keep]
            uc, vc, side, entering = uc[keep], vc[keep], side[keep], entering[keep]
            if pending.numel() == 0:
                break
            o, d = origin.index_select(0, pending), direction.index_select(0, pending)
            t, u, v, root, cos = newton(pending, o, d, to(th), to(uc), to(vc))
            # The stretch inside the shell and the sign of g at its ends (0: not known).
            inf = torch.full_like(th, math.inf)
            a, b = torch.where(entering, th, s), torch.where(entering, inf, th)
            sign_a = torch.where(entering, side, torch.zeros_like(side))
            sign_b = torch.where(entering, torch.zeros_like(side), side)
            inside = (~entering).nonzero().squeeze(1)
            if inside.numel():
                # A start inside the shell: the sign of g there, or for a start on the surface
                # (leaving it, or within rounding) the side the ray heads to.
                oi, di = o.index_select(0, inside), d.index_select(0, inside)
                g, dg, _, _ = self._along(oi, di, to(s.index_select(0, inside)), to(uc.index_select(0, inside)),
                                          to(vc.index_select(0, inside)), poles, steps=8)
                X = kernels.inf_norm(oi) + kernels.inf_norm(shell.lo.to(dtype)) + kernels.inf_norm(shell.hi.to(dtype))
                on = (g.abs() <= kernels.SELF_HIT_ULPS * eps * X) | (leave.index_select(0, pending.index_select(0, inside)) & (attempt == 0))
                sign_a = sign_a.index_put((inside,), torch.where(on, torch.sign(dg), torch.sign(g)).to(side.dtype))
            first = (sign_a == 0) | (torch.sign(cos) == -sign_a.to(cos.dtype))
            good = root & first & (t.to(torch.float64) <= b + advance)
            accept(pending[good], t[good], u[good], v[good])
            # Newton met a root crossing back (the second of a pair): g changes sign before it.
            back = root & ~first & (t.to(torch.float64) > a) & (t.to(torch.float64) <= b)
            b = torch.where(back, t.to(torch.float64), b)
            sign_b = torch.where(back, -sign_a, sign_b)
            rest = (~good).nonzero().squeeze(1)
            pending, a, b, sign_a, sign_b, uc, vc, o, d = (x.index_select(0, rest) for x in (pending, a, b, sign_a, sign_b, uc, vc, o, d))
            if pending.numel() == 0:
                break
            stats["measured"] += int(pending.numel())
            # Where the stretch's end is not known yet: the ray's next shell hit.
            open_end = torch.isinf(b).nonzero().squeeze(1)
            if open_end.numel():
                rows = pending.index_select(0, open_end)
                ae = a.index_select(0, open_end) + advance
                de = d64.index_select(0, rows)
                mask_e, te, _, _, side_e, _ = shell.candidates(torch.addcmul(o64.index_select(0, rows), ae.unsqueeze(-1), de), de)
                b = b.index_put((open_end,), torch.where(mask_e, ae + te, ae))
                sign_b = sign_b.index_put((open_end,), side_e)
            ok = b > a
            t, u, v, cross = self._interval(o, d, to(a), to(b), sign_a, sign_b, to(uc), to(vc), poles)
            cross = cross & ok
            rows = cross.nonzero().squeeze(1)
            if rows.numel():
                t2, u2, v2, root2, _ = newton(pending.index_select(0, rows), o.index_select(0, rows), d.index_select(0, rows),
                                             t.index_select(0, rows), u.index_select(0, rows), v.index_select(0, rows), polish=True)
                accept(pending.index_select(0, rows)[root2], t2[root2], u2[root2], v2[root2])
                cross = cross.index_put((rows,), root2)
            rest = (~cross).nonzero().squeeze(1)
            pending = pending.index_select(0, rest)
            start = start.index_put((pending,), b.index_select(0, rest) + advance)
        return t_out, u_out, v_out, found, stats

    def intersect(self, rays, leaving=None):
        """The nearest hit of each ray in front of it (`Hit`, differentiable); see the module notes."""
        if not isinstance(rays, Rays):
            raise TypeError(f"rays: expected core.Rays, got {type(rays).__name__} (use Rays.from_odak for [m, 2, 3])")
        dtype, device = rays.dtype, rays.device
        m = len(rays)
        if leaving is not None and (not isinstance(leaving, torch.Tensor) or leaving.shape != (m,) or leaving.is_floating_point()):
            raise _checks.shape_error("leaving", f"[{m}] integers", leaving)
        shell = self._search(device)
        with torch.no_grad():
            t, u, v, found, stats = self._trace(rays.origin.detach(), rays.direction.detach(), leaving, shell)
        self.last_iterations, self.last_unconverged = stats["most_steps"], stats["unconverged"]
        stats["cells"] = shell.cells
        stats["mean_steps"] = stats["steps"] / max(1, stats["solves"])
        self.last_statistics = stats
        rows = found.nonzero().squeeze(1)
        o, d = rays.origin.index_select(0, rows), rays.direction.index_select(0, rows)
        tr, ur, vr = t.index_select(0, rows), u.index_select(0, rows), v.index_select(0, rows)
        graded = torch.is_grad_enabled() and (rays.origin.requires_grad or rays.direction.requires_grad or any(
            isinstance(p, torch.Tensor) and p.requires_grad for p in self.parameters.values()))
        if graded:
            tr, normal = self._refine(o, d, tr, ur, vr, shell.grid.poles, shell.grid.pole_offset)
        else:
            with torch.no_grad():
                _, Su, Sv = self._derivatives(ur, vr, dtype, device)
                normal = kernels.normalize(self._normal_limit(ur, vr, Su, Sv, dtype, device))
        t_full = torch.zeros(m, dtype=dtype, device=device).index_put((rows,), tr)
        n_full = torch.zeros(m, 3, dtype=dtype, device=device).index_put((rows,), normal)
        hit = make_hit(rays, t_full, found, n_full)
        self.last_uv = (u, v)
        return hit

    def _chart(self, pole, dtype, device, params, offset=0.0):
        """The plane about a pole (see `_move`): `(to_plane, surface)`, where to_plane(u, v)
        gives (x, y) = r (cos phi, sin phi) and surface(x, y) the points there; r is
        measured from where the row collapses, `offset` beyond the bound."""
        (u0, u1), (v0, v1) = self.u, self.v
        radial_u = pole[0] == "u"
        lo, hi = (u0, u1) if radial_u else (v0, v1)
        base, period = (v0, v1 - v0) if radial_u else (u0, u1 - u0)
        k = 2 * math.pi / period
        at_low = pole[1] == "0"

        def to_plane(u, v):
            x, y = (u, v) if radial_u else (v, u)
            r = ((x - lo) - offset) if at_low else ((hi - x) + offset)
            phi = k * (y - base)
            return r * torch.cos(phi), r * torch.sin(phi)

        def surface(x, y):
            r, phi = torch.hypot(x, y), torch.atan2(y, x)
            a = lo + (r + offset) if at_low else hi - (r - offset)
            b = base + phi / k
            return self._call(a, b, params, dtype) if radial_u else self._call(b, a, params, dtype)

        return to_plane, surface

    def _refine(self, o, d, t, u, v, poles, offsets=None):
        """One differentiable Newton step at the roots (the implicit function theorem): `(t,
        normal)` with the derivatives of x = (t, u, v) - J^-1 G(x; parameters, o, d), J
        detached. The step's value (rounding, at a converged root) is left out, so that the
        values stay the root's. Within POLE_CHART of a pole the step is taken in the plane
        about it (`_chart`), where the coordinates are regular: in (u, v) the angle of a
        point a distance r from the pole is only known to eps / r, and its derivatives with
        it. There t's row of the step is n . G / n . d with the root's own (limit) normal,
        which is exact on the pole too; the normal's derivatives come from the plane, whose
        second derivatives (through hypot and atan2) lose about eps / r: within POLE_NEAR
        they are interpolated (cubic) from the points 1 and 2 POLE_NEAR away on either side
        of the pole, along the point's direction (an error of fourth order in POLE_NEAR)."""
        dtype, device = o.dtype, o.device
        params = self._params(dtype, device)
        with torch.no_grad():
            _, Su0, Sv0 = self._derivatives(u, v, dtype, device)
            value = kernels.normalize(self._normal_limit(u, v, Su0, Sv0, dtype, device))
        charts = []
        plain = torch.ones_like(t, dtype=torch.bool)
        for pole in poles:
            radial_u = pole[0] == "u"
            lo, hi = self.u if radial_u else self.v
            x = u if radial_u else v
            r = (x - lo) if pole[1] == "0" else (hi - x)
            near = plain & (r < POLE_CHART * (hi - lo))
            if bool(near.any()):
                charts.append((pole, near.nonzero().squeeze(1)))
                plain = plain & ~near
        t_new, normal = t.clone(), value.clone()

        def step(f, o_, d_, t_, a, b):
            """The step in coordinates (a, b) of f: `(t, a, b)` with their derivatives, and
            S_a, S_b after it."""
            one, zero = torch.ones_like(a), torch.zeros_like(a)
            with torch.no_grad():
                T = jvp(f, (torch.cat((a, a)), torch.cat((b, b))), (torch.cat((one, zero)), torch.cat((zero, one))))[1]
            k = a.shape[0]
            G = torch.addcmul(o_, t_.unsqueeze(-1), d_) - f(a, b)
            dx, _ = _solve3(d_.detach(), -T[:k], -T[k:], G)
            dx = dx - dx.detach()
            aa, ba = a - dx[:, 1], b - dx[:, 2]
            Sa, Sb = jvp(f, (torch.cat((aa, aa)), torch.cat((ba, ba))), (torch.cat((one, zero)), torch.cat((zero, one))))[1].split(k)
            return t_ - dx[:, 0], aa, ba, Sa, Sb

        groups = [(None, plain.nonzero().squeeze(1))] + charts
        for pole, rows in groups:
            if rows.numel() == 0:
                continue
            o_, d_, t_ = o.index_select(0, rows), d.index_select(0, rows), t.index_select(0, rows)
            ur, vr = u.index_select(0, rows), v.index_select(0, rows)
            if pole is None:
                f = lambda x, y: self._call(x, y, params, dtype)
                ta, aa, ba, Sa, Sb = step(f, o_, d_, t_, ur, vr)
                t_new = t_new.index_put((rows,), ta)
                normal = normal.index_put((rows,), kernels.normalize(self._normal_limit(aa, ba, Sa, Sb, dtype, device, graph=True)))
                continue
            to_plane, f = self._chart(pole, dtype, device, params, (offsets or {}).get(pole, 0.0))
            x, y = to_plane(ur, vr)
            nv = value.index_select(0, rows)
            # t's row of J^-1 G is n . G / n . d: at the root itself, with its own (limit) normal.
            G0 = torch.addcmul(o_, t_.unsqueeze(-1), d_) - self._call(ur, vr, params, dtype)
            dt = kernels.dot3(nv, G0) / kernels.dot3(nv, d_.detach())
            t_new = t_new.index_put((rows,), t_ - (dt - dt.detach()))
            # The normal's derivatives in the plane: off the pole as they are; within
            # POLE_NEAR of it (where the plane's second derivatives, through hypot and
            # atan2, lose eps / r) interpolated (cubic, Lagrange) from the points 1 and 2
            # POLE_NEAR away on either side, along the point's direction.
            r = torch.hypot(x, y)
            span = (self.u[1] - self.u[0]) if pole[0] == "u" else (self.v[1] - self.v[0])
            h = POLE_NEAR * span * (torch.finfo(dtype).eps / torch.finfo(torch.float64).eps) ** (1 / 3)
            close = r < h
            ex = torch.where(close & (r > 0), x / torch.where(r > 0, r, torch.ones_like(r)), torch.ones_like(r))
            ey = torch.where(close & (r > 0), y / torch.where(r > 0, r, torch.ones_like(r)), torch.zeros_like(r))
            nodes = (-2.0, -1.0, 1.0, 2.0)
            points = [(torch.where(close, 1.0 * h * ex, x), torch.where(close, 1.0 * h * ey, y))]
            weights = [torch.where(close, _lagrange(r / h, nodes, 2), torch.ones_like(r))]
            if bool(close.any()):
                for i in (0, 1, 3):
                    points.append((nodes[i] * h * ex, nodes[i] * h * ey))
                    weights.append(torch.where(close, _lagrange(r / h, nodes, i), torch.zeros_like(r)))
            n = nv
            for (a, b), weight in zip(points, weights):
                _, _, _, Sa, Sb = step(f, o_, d_, t_, a, b)
                m_ = kernels.normalize(_cross(Sa, Sb))
                m_ = m_ * torch.sign(kernels.dot3(m_.detach(), nv)).unsqueeze(-1)  # the plane may be oriented the other way
                n = n + weight.unsqueeze(-1) * (m_ - m_.detach())
            normal = normal.index_put((rows,), n)
        return t_new, normal

    # ----------------------------------------------------------------- the rest of the interface
    def residual(self, points, index=None):
        """Distance `[m]` of points from the surface: the foot point by Gauss-Newton on (u, v)
        (`_project`) from the nearest vertex of a 32 x 32 grid, the distance then evaluated
        with gradients (exact to first order: the foot point is stationary). `index` is not
        needed (one primitive)."""
        points = _checks.points(points, "points")
        dtype, device = points.dtype, points.device
        key = ("residual", self._key(), str(device))
        grid = self._cache.get(key)
        if grid is None:
            for k in [k for k in self._cache if k[0] == "residual"]:
                del self._cache[k]
            grid = self._cache[key] = _Grid(self, SEARCH_START, SEARCH_START, device)
        p = points.detach()
        with torch.no_grad():
            nearest = [torch.cdist(p[lo:lo + 4096].to(torch.float64), grid.points).argmin(1) for lo in range(0, p.shape[0], 4096)]
            nearest = torch.cat(nearest) if nearest else torch.zeros(0, dtype=torch.long, device=device)
            u, v = grid.u.index_select(0, nearest).to(dtype), grid.v.index_select(0, nearest).to(dtype)
            u, v, _, _ = self._project(p, u, v, grid.poles, steps=RESIDUAL_STEPS)
        return kernels.safe_norm(points - self._evaluate(u, v, dtype, device, graph=True))

    def bounds(self):
        """An axis-aligned box `(lo [3], hi [3])` holding the surface: that of the search shell."""
        shell = self._search(self.device)
        return shell.lo.to(self.dtype), shell.hi.to(self.dtype)

    def tessellate(self, detail=None):
        """Triangles over the (u, v) grid with exact normals (float64, CPU). `detail`: cells
        along u and v (a number or a pair); None: the grid is doubled from 16 x 16 until its
        measured chord error is at most `draw_error` (or MAX_CELLS is reached)."""
        device = torch.device("cpu")
        if detail is None:
            target = self.draw_error
            cells = 16
            while True:
                grid = _Grid(self, cells, cells, device, samples=len(_SAMPLES))
                if target is None:
                    target = 1e-3 * self._search(device).diagonal
                if grid.error <= target or 2 * cells > MAX_CELLS:
                    break
                cells *= 2
        else:
            try:
                nu, nv = (int(detail), int(detail)) if not isinstance(detail, (tuple, list)) else (int(detail[0]), int(detail[1]))
            except (TypeError, ValueError):
                raise TypeError(f"detail: expected a number of cells or a pair of them, got {detail!r}") from None
            if nu < 1 or nv < 1:
                raise ValueError(f"detail: expected at least one cell along u and v, got {detail!r}")
            grid = _Grid(self, nu, nv, device, samples=len(_SAMPLES))
        # Exact normals (the limit on a pole: its welded vertex is its row's first point);
        # the faces' mean only where even the limit vanishes.
        exact = self._normal_limit(grid.u, grid.v, grid.su, grid.sv, torch.float64, device)
        normals = torch.where((_norm(exact) > 0).unsqueeze(-1), kernels.normalize(exact), grid.vertex_normals(exact))
        used = torch.unique(grid.faces.reshape(-1))
        remap = torch.full((grid.points.shape[0],), -1, dtype=torch.long)
        remap[used] = torch.arange(used.numel())
        self.last_draw_error = grid.error
        return Tessellation(grid.points[used].detach(), remap[grid.faces], normals[used].detach())

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_cache"] = {}  # search structures are rebuilt, never shipped
        state.pop("last_uv", None)
        return state

    def to(self, dtype=None, device=None):
        """The same surface with its tensor parameters cast (differentiably); `self` when nothing changes."""
        dtype = dtype or self.dtype
        device = torch.device(device) if device is not None else self.device
        if dtype == self.dtype and device == self.device:
            return self
        out = object.__new__(type(self))
        out.__dict__.update(self.__dict__)
        out.parameters = {k: (p.to(dtype=dtype, device=device) if isinstance(p, torch.Tensor) else p)
                          for k, p in self.parameters.items()}
        out._dtype, out._device = dtype, device
        return out

    def __repr__(self):
        return (f"Parametric(u={self.u}, v={self.v}, periodic={self.periodic}, "
                f"parameters={sorted(self.parameters)})")


# ----------------------------------------------------------------------------- builders
def _frame(center, axis):
    center = _checks.points(_checks.geometry(center, "center"), "center")[0].detach().to(torch.float64)
    axis = _checks.points(_checks.geometry(axis, "axis"), "axis")[0].detach().to(torch.float64)
    if not bool(torch.any(axis != 0)):
        raise ValueError("axis: expected a non-zero vector, got zeros")
    right, up, axis = orthonormal_frame(axis)
    return center, right, up, axis


class _Placed:
    """A local surface (x, y, z) placed in a frame: center + x right + y up + z axis
    (a class rather than a closure, so that the surfaces built here pickle)."""

    def __init__(self, center, axis):
        self.frame = _frame(center, axis)

    def place(self, x, y, z):
        c, e1, e2, a = (k.to(dtype=x.dtype, device=x.device) for k in self.frame)
        return c + x.unsqueeze(-1) * e1 + y.unsqueeze(-1) * e2 + z.unsqueeze(-1) * a


class _Revolved(_Placed):
    def __init__(self, radius, height, center, axis):
        super().__init__(center, axis)
        self.radius, self.height = radius, height

    def __call__(self, u, v, **parameters):
        r, h = self.radius(u, **parameters), self.height(u, **parameters)
        for name, x in (("radius", r), ("height", h)):
            if not isinstance(x, torch.Tensor):
                raise TypeError(f"{name}: expected a [{u.shape[0]}] tensor, got a {type(x).__name__}")
            if x.shape != u.shape:
                raise _checks.shape_error(name, f"[{u.shape[0]}]", x)
        return self.place(r * torch.cos(v), r * torch.sin(v), h)


def revolution(radius, height, u=(0.0, 1.0), center=(0.0, 0.0, 0.0), axis=(0.0, 0.0, 1.0), parameters=None):
    """A surface of revolution: the profile (radius(u), height(u)) turned about `axis`
    through `center`. `radius(u [m], **parameters) -> [m]`, `height(u [m], **parameters) -> [m]`;
    v is the angle in [0, 2 pi), periodic, measured from the frame's x axis
    (`core.geometry.orthonormal_frame(axis)`) towards its y axis. center and axis are
    fixed (write the surface with `Parametric` to optimise them).

    S_u x S_v = r (r' axis - h' e_r): the normals point away from the axis where the
    profile's height falls along u and towards it where it rises (run the profile the
    other way to turn them)."""
    for name, f in (("radius", radius), ("height", height)):
        if not callable(f):
            raise TypeError(f"{name}: expected a callable {name}(u, **parameters) -> [m], got {type(f).__name__}")
    return Parametric(_Revolved(radius, height, center, axis), u=u, v=(0.0, 2.0 * math.pi), parameters=parameters,
                      periodic=(False, True))


def noll_index(j):
    """The (n, m) of Noll's index j >= 1 (Noll 1976, J. Opt. Soc. Am. 66, 207, Table 1):
    n the radial order; |m| rises through the row, an even j takes the cosine (m > 0), an
    odd j the sine (m < 0)."""
    if isinstance(j, bool) or not isinstance(j, int) or j < 1:
        raise ValueError(f"j: expected a Noll index, an integer >= 1, got {j!r}")
    n = 0
    while (n + 1) * (n + 2) // 2 < j:
        n += 1
    k = j - n * (n + 1) // 2 - 1  # position in the row, 0..n
    m = 2 * ((k + 1) // 2) if n % 2 == 0 else 2 * (k // 2) + 1
    return n, (m if j % 2 == 0 or m == 0 else -m)


def zernike_radial(n, m, rho):
    """R_n^|m|(rho) by its sum: sum_s (-1)^s (n - s)! / (s! ((n + |m|)/2 - s)! ((n - |m|)/2 - s)!) rho^(n - 2s)."""
    m = abs(m)
    out = torch.zeros_like(rho)
    if (n - m) % 2 or m > n:
        return out
    for s in range((n - m) // 2 + 1):
        coefficient = (-1) ** s * math.factorial(n - s) / (
            math.factorial(s) * math.factorial((n + m) // 2 - s) * math.factorial((n - m) // 2 - s))
        out = out + coefficient * rho ** (n - 2 * s)
    return out


def zernike_term(j, rho, theta):
    """Noll's Z_j(rho, theta): sqrt(n + 1) R_n^0 for m = 0, else sqrt(2 (n + 1)) R_n^|m| times
    cos(m theta) (even j) or sin(|m| theta) (odd j); unit rms over the unit disk."""
    n, m = noll_index(j)
    radial = math.sqrt(n + 1) * zernike_radial(n, m, rho)
    if m == 0:
        return radial
    return math.sqrt(2.0) * radial * (torch.cos(m * theta) if m > 0 else torch.sin(-m * theta))


class _ZernikeDisk(_Placed):
    def __init__(self, radius, count, center, axis):
        super().__init__(center, axis)
        self.radius, self.count = radius, count

    def __call__(self, u, v, coefficients):
        rho = u / self.radius
        z = torch.zeros_like(u)
        for j in range(1, self.count + 1):
            z = z + coefficients[j - 1] * zernike_term(j, rho, v)
        return self.place(u * torch.cos(v), u * torch.sin(v), z)


def zernike(coefficients, radius, center=(0.0, 0.0, 0.0), axis=(0.0, 0.0, 1.0)):
    """The disk of `radius` about `axis` through `center` whose height along the axis is
    sum_j c_j Z_j(rho, theta), the Zernike polynomials in Noll's ordering (Noll 1976, J.
    Opt. Soc. Am. 66, 207) of the normalised radius rho = r / radius. `coefficients`:
    c_1, c_2, ... (a list or a `[J]` tensor, which may require grad: the parameter
    "coefficients"). u = rho radius in [0, radius] (open), v = theta in [0, 2 pi)
    (periodic) from the frame's x axis (`core.geometry.orthonormal_frame(axis)`) towards
    its y axis. The normals point to +axis (S_u x S_v)."""
    radius = float(radius)
    if not (radius > 0 and math.isfinite(radius)):
        raise ValueError(f"radius: expected a positive number, got {radius}")
    if isinstance(coefficients, torch.Tensor):
        if coefficients.ndim != 1 or not coefficients.is_floating_point():
            raise _checks.shape_error("coefficients", "[J] floats", coefficients)
    else:
        try:
            coefficients = torch.as_tensor([float(x) for x in coefficients], dtype=torch.float64)
        except (TypeError, ValueError):
            raise TypeError(f"coefficients: expected a list of numbers or a [J] tensor, got {coefficients!r}") from None
    if coefficients.numel() == 0:
        raise ValueError("coefficients: expected at least one coefficient (c_1), got none")
    return Parametric(_ZernikeDisk(radius, coefficients.numel(), center, axis), u=(0.0, radius), v=(0.0, 2.0 * math.pi),
                      parameters={"coefficients": coefficients}, periodic=(False, True))


__all__ = ["Parametric", "revolution", "zernike", "noll_index", "zernike_radial", "zernike_term"]
