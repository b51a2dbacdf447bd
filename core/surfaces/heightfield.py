"""A freeform height field z = h(x, y) over a rectangle, on a grid of trainable control
heights: the surface of a caustic lens or a freeform plate.

The interpolant is the uniform bicubic B-spline, chosen for three of its properties:
- it is C2, so normals are smooth and an optimisation of a caustic (which sees the
  normals' derivatives, the curvature) sees continuous curvature;
- the surface lies in the convex hull of its control heights, which gives an exact
  bounding slab for the search;
- its derivative is a B-spline whose control points are the differences of the heights
  divided by the spacing, so the largest difference bounds the slope exactly (a
  Lipschitz bound for the search, with no sampling).
The control heights are the B-spline's coefficients at nodes spaced uniformly over the
rectangle: node i at x_i = -w/2 + i w / (nx - 1) (y alike). Beyond the edge the grid is
extended by one node of linear extrapolation (P_-1 = 2 P_0 - P_1, ...), so a planar grid
gives exactly its plane (cubic B-splines reproduce linear functions) and the spline meets
the edge nodes' heights exactly ((P_-1 + 4 P_0 + P_1) / 6 = P_0). With cell coordinates
u, v in [0, 1], cell (j, i) is

    h(u, v) = sum_kl P[j-1+l, i-1+k] B_k(u) B_l(v),  B = ((1-u)^3, 3u^3 - 6u^2 + 4, -3u^3 + 3u^2 + 3u + 1, u^3) / 6

(de Boor, A Practical Guide to Splines, 1978). Per cell the 16 coefficients of its bicubic
polynomial, C = M P M^T for the 4 x 4 basis matrix M, are computed once for a set of
heights, without gradients (`spline_table`, cached until the heights change); an
evaluation is then a gather of 16 numbers and Horner's rule, and gradients reach the
heights directly (`SplineSample`: each ray's gradient G with respect to its cell's 16
coefficients becomes M^T G M on the 4 x 4 control heights the cell reads).

Intersection of the top, in the project's two phases:
1. search without gradients: each ray is clipped to the box of the rectangle and the slab
   between the smallest and largest height of the extended control net (the convex hull
   bound). Along a ray, F(t) = p_z - h(p_x, p_y) has |dF/dt| <= |d_z| + G |d_xy| with
   G = sqrt(Gx^2 + Gy^2), Gx = max |P[j, i+1] - P[j, i]| / spacing_x over the extended net
   (the derivative's convex hull), Gy alike: an exact Lipschitz bound. Where
   |d_z| > G |d_xy| (a caustic lens's beam, and 60-degree rays on gentle surfaces) the
   same bound shows dF/dt never changes sign: F is monotone along the ray, the span's two
   ends bracket its only root, and the shared refine `core.surfaces.march.bracketed_newton`
   finds it directly. Other rays are searched by a march of `core.surfaces.march` that
   cannot step over a root: by default `curved_march`, whose steps come from the exact
   bound on |d2F/dt2| (the second differences' convex hull), or (`search = "lipschitz"`)
   the sphere tracer `nearest_root` with the Lipschitz bound, which crawls where a ray is
   nearly tangent (|dF/dt| far below L) and hands the rays it leaves unresolved to
   `curved_march`. Both end in that refine, Newton's method kept inside the bracket, in
   the trace's dtype, to a few ulps. Two crossings closer together than `tolerance` may be
   passed (a ray that close to tangency grazes past).
2. one differentiable Newton step at the root, t = t* - F(o + t* d; heights) / (dF/dt),
   whose derivatives are the implicit function theorem's dt/dtheta = -(dF/dtheta) / (dF/dt):
   gradients reach the heights, ray origins and directions. The normal,
   normalize(-h_x, -h_y, 1) in the local frame, is the spline's exact one (not faceted);
   its gradient includes the hit point's motion along the ray (to first order in the
   step, with the second derivatives).
Rays that start on the top (leaving it) begin their search past the rounding of F at
their start, on the side they are on there: they never meet their start again.

With a `thickness` the field is the top of a closed solid slab (the material inside):
a flat back face at local z = -thickness and four flat side walls from the back up to the
field's edge curve; outward normals; `hit.index` 0 top, 1 back, 2 x = +w/2, 3 x = -w/2,
4 y = +h/2, 5 y = -h/2.
"""
import math

import torch

from .. import _checks, kernels
from ..geometry import orthonormal_frame
from .aperture import Aperture
from .base import Surface, Tessellation, make_hit
from .march import _take, box_span, bracketed_newton, curved_march, nearest_root

# B_k(u) = sum_p BASIS[p][k] u^p / 6: the uniform cubic B-spline's four pieces on one cell.
BASIS = ((1.0, 4.0, 1.0, 0.0), (-3.0, 0.0, 3.0, 0.0), (3.0, -6.0, 3.0, 0.0), (-1.0, 3.0, -3.0, 1.0))
SEARCH_TOLERANCE = 1e-6  # the search's tolerance, relative to the rectangle's diagonal
DRAW_ERROR = 1e-3  # the drawn mesh's default error bound, relative to the rectangle's diagonal
MAX_DRAW = 4096  # at most this many triangle-grid intervals along a side of the drawing
SPHERE_STEPS = 256  # sphere-tracing steps before the rays left are handed to `curved_march`
APERTURE_PASSES = 8  # roots outside a clear aperture are stepped over at most this many times per ray
TOP, BACK = 0, 1
WALLS = ((0, 1.0), (0, -1.0), (1, 1.0), (1, -1.0))  # (axis, side) of hit indices 2..5


def extend(heights):
    """The control net `[ny + 2, nx + 2]` extended by one node of linear extrapolation on
    every side (corners bilinearly): 2 P_0 - P_1 before the first node, 2 P_n-1 - P_n-2
    after the last. Differentiable."""
    P = torch.cat((2.0 * heights[:, :1] - heights[:, 1:2], heights, 2.0 * heights[:, -1:] - heights[:, -2:-1]), 1)
    return torch.cat((2.0 * P[:1] - P[1:2], P, 2.0 * P[-1:] - P[-2:-1]), 0)


def spline_table(heights):
    """Per cell the 16 coefficients of its bicubic polynomial, `[(ny - 1) (nx - 1), 16]`:
    row j (nx - 1) + i holds C[q, p], the coefficient of v^q u^p, at 4 q + p. Differentiable."""
    P = extend(heights)
    patches = P.unfold(0, 4, 1).unfold(1, 4, 1)  # [ny - 1, nx - 1, 4 (l along y), 4 (k along x)]
    M = torch.tensor(BASIS, dtype=heights.dtype, device=heights.device) / 6.0
    return (M @ patches @ M.T).reshape(-1, 16)


def _horner(a, v):
    """a[0] + a[1] v + a[2] v^2 + a[3] v^3 for four `[k]` tensors."""
    return torch.addcmul(a[0], torch.addcmul(a[1], torch.addcmul(a[2], a[3], v), v), v)


def cell_polynomials(columns, rows, u, v, order=1):
    """The cell polynomials at cell coordinates u, v `[k]` of the cells `rows` `[k]`, from
    the table in columns (`columns` `[16, cells]`, the transpose of `spline_table`): order
    0 `(h,)`, 1 `(h, h_u, h_v)`, 2 adds `(h_uu, h_uv, h_vv)`. Each coefficient is gathered
    as a column of its own and Horner's rule runs on `[k]` tensors (about twice as fast as
    a row gather and `[k, 4]` arithmetic). Not differentiable (see `SplineSample`)."""
    with torch.no_grad():
        c = [columns[n].index_select(0, rows) for n in range(16)]
        a = []  # a[q] = sum_p C[q, p] u^p
        for q in range(4):
            x = torch.addcmul(c[4 * q + 2], c[4 * q + 3], u)
            x = torch.addcmul(c[4 * q + 1], x, u)
            a.append(torch.addcmul(c[4 * q], x, u))
        out = [_horner(a, v)]
        if order < 1:
            return out
        # b[q] = d a[q] / du = c1 + (2 c2 + 3 c3 u) u = c1 + 2 (c2 + 1.5 c3 u) u
        b = [torch.addcmul(c[4 * q + 1], torch.addcmul(c[4 * q + 2], c[4 * q + 3], u, value=1.5), u, value=2.0)
             for q in range(4)]
        out.append(_horner(b, v))
        out.append(torch.addcmul(a[1], torch.addcmul(a[2], a[3], v, value=1.5), v, value=2.0))
        if order < 2:
            return out
        # d2 a[q] / du2 = 2 (c2 + 3 c3 u)
        e = [torch.addcmul(c[4 * q + 2], c[4 * q + 3], u, value=3.0) for q in range(4)]
        out.append(2.0 * _horner(e, v))
        out.append(torch.addcmul(b[1], torch.addcmul(b[2], b[3], v, value=1.5), v, value=2.0))
        out.append(2.0 * torch.addcmul(a[2], a[3], v, value=3.0))
        return out


def _powers(x):
    """(1, x, x^2, x^3) and their derivatives (0, 1, 2x, 3x^2)."""
    x2 = x * x
    one = torch.ones_like(x)
    return (one, x, x2, x2 * x), (torch.zeros_like(x), one, 2.0 * x, 3.0 * x2)


class SplineSample(torch.autograd.Function):
    """`(h, h_u, h_v, h_uu, h_uv, h_vv)` of the cell polynomials (`columns` `[16, cells]`, the
    table of the extended control net `net` `[ny + 2, nx + 2]`) at cells `rows` and cell
    coordinates u, v, differentiable (once) with respect to the net, u and v through the
    first three (the second derivatives are returned without gradients, for first-order
    corrections). The backward pass writes the net's gradient directly: a ray's gradient
    G `[4, 4]` with respect to its cell's coefficients C = M P M^T is M^T G M with respect to
    the 4 x 4 patch P of the net it reads, added to the net with one scatter of `[k, 16]`:
    its cost grows with the rays, not with the grid (a differentiable table would cost 16
    numbers per cell on every trace: 2.5 s of a 5.5 s design step on a 1024 x 1024 grid).
    Where there are at least twice as many rays as cells, the rays' G are summed per cell
    first (a row scatter; 4 times faster for 1,000,000 rays on 256 x 256) and each cell's
    M^T G M is added to its nodes."""

    @staticmethod
    def forward(ctx, net, columns, rows, u, v):
        out = cell_polynomials(columns, rows, u, v, order=2)
        ctx.save_for_backward(rows, u, v, *out[1:])
        ctx.net_shape = tuple(net.shape)
        ctx.mark_non_differentiable(*out[3:])
        return tuple(out)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, gh, ghu, ghv, *_):
        rows, u, v, hu, hv, huu, huv, hvv = ctx.saved_tensors
        grad_net = grad_u = grad_v = None
        if ctx.needs_input_grad[0]:
            # d h / d C[q, p] = v^q u^p, d h_u / d C[q, p] = v^q p u^(p-1), d h_v / d C[q, p] = q v^(q-1) u^p.
            U, dU = _powers(u)
            V, dV = _powers(v)
            A = torch.stack([torch.addcmul(gh * a, ghu, b) for a, b in zip(U, dU)], -1)  # [k, 4] over p
            B = torch.stack(V, -1)  # [k, 4] over q
            D = torch.stack([ghv * b for b in dV], -1)
            G = (B.unsqueeze(-1) * A.unsqueeze(-2)).addcmul_(D.unsqueeze(-1), torch.stack(U, -1).unsqueeze(-2))
            M = torch.tensor(BASIS, dtype=u.dtype, device=u.device) / 6.0
            rows_net, cols_net = ctx.net_shape
            ny, nx = rows_net - 3, cols_net - 3  # cells along y and x
            if 2 * ny * nx <= len(rows):
                # Fewer cells than rays: sum the rays' G per cell first (a row scatter), then
                # each cell's M^T G M onto its 16 nodes (16 shifted adds over the cells).
                per_cell = torch.zeros((ny * nx, 16), dtype=u.dtype, device=u.device).index_add_(0, rows, G.reshape(-1, 16))
                patch = torch.einsum("ql,cqp,pm->lmc", M, per_cell.view(-1, 4, 4), M).reshape(4, 4, ny, nx)
                grad_net = torch.zeros(ctx.net_shape, dtype=u.dtype, device=u.device)
                for l in range(4):
                    for k in range(4):
                        grad_net[l:l + ny, k:k + nx] += patch[l, k]
            else:
                patch = M.T @ G @ M  # [k, 4 (l along y), 4 (k along x)]
                j = torch.div(rows, nx, rounding_mode="floor")
                first = j * cols_net + (rows - j * nx)  # the patch's first node in the flat net
                offsets = (torch.arange(4, device=u.device).view(4, 1) * cols_net + torch.arange(4, device=u.device)).view(1, 16)
                grad_net = torch.zeros(rows_net * cols_net, dtype=u.dtype, device=u.device).index_add_(
                    0, (first.view(-1, 1) + offsets).reshape(-1), patch.reshape(-1)).view(rows_net, cols_net)
        if ctx.needs_input_grad[3]:
            grad_u = torch.addcmul(torch.addcmul(gh * hu, ghu, huu), ghv, huv)
        if ctx.needs_input_grad[4]:
            grad_v = torch.addcmul(torch.addcmul(gh * hv, ghu, huv), ghv, hvv)
        return grad_net, None, None, grad_u, grad_v


def _positive(value, name):
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or not value > 0:
        raise ValueError(f"{name}: expected a finite number > 0, got {value!r}")
    return float(value)


class Heightfield(Surface):
    """The height field (see the module notes) over the `size = (w, h)` rectangle centred at
    `center`, in the frame of `core.geometry.orthonormal_frame(normal, up)` (local x right,
    y up, z along `normal`): heights rise along the normal.

    heights: `[ny, nx]` control heights (ny, nx >= 4; a tensor, array or nested list; a
    tensor is kept as given, so a leaf that requires grad receives gradients). size: `(w, h)`
    or one number (a square). aperture: a `core.surfaces.aperture` shape in the local (x, y):
    a clear aperture of the open sheet (None: the rectangle). thickness: None, an open sheet
    whose normal points along +normal; a number > 0, a closed slab (module notes).
    tolerance: the search tolerance relative to the rectangle's diagonal (two crossings of
    a ray closer than that may be passed: a ray that close to tangency grazes past).
    draw_error: the drawn top's largest error (default 1e-3 of the diagonal).
    """

    kind = "heightfield"
    # The search for rays along which F is not monotone: "curvature" (`curved_march`, the
    # exact second-derivative bound) or "lipschitz" (`march.nearest_root`, sphere tracing
    # with the exact slope bound; slower where rays are nearly tangent). A class default.
    search = "curvature"
    # The Newton iteration stops when no step moves t by more than this many units in the
    # last place of t (a class default; set it on an instance to trade time for error).
    newton_ulps = 4.0

    def __init__(self, heights, size, center=(0.0, 0.0, 0.0), normal=(0.0, 0.0, 1.0), up=None, thickness=None,
                 aperture=None, tolerance=None, draw_error=None):
        heights = _checks.geometry(heights, "heights") if not isinstance(heights, torch.Tensor) else heights
        if not heights.is_floating_point():
            heights = heights.to(torch.float64)
        if heights.ndim != 2 or heights.shape[0] < 4 or heights.shape[1] < 4:
            raise _checks.shape_error("heights", "[ny, nx] (ny, nx >= 4)", heights)
        if not bool(torch.isfinite(heights.detach()).all()):
            raise ValueError("heights: expected finite numbers, got a NaN or an infinity")
        self.heights = heights  # first floating tensor: the surface's dtype and device
        like = heights.detach()
        self.center = _checks.points(_checks.geometry(center, "center", like=like), "center", like=like)[0]
        normal = _checks.points(normal, "normal", like=self.center)[0]
        if not bool(torch.any(normal != 0)):
            raise ValueError("normal: expected a non-zero vector, got zeros")
        up = None if up is None else _checks.points(up, "up", like=self.center)[0]
        self.right, self.up, self.normal = orthonormal_frame(normal, up)
        self.identity = bool(self.right[0] == 1) and bool(self.up[1] == 1) and bool(self.normal[2] == 1)
        if isinstance(size, torch.Tensor):
            size = size.detach().reshape(-1).tolist()
        size = [size] if isinstance(size, (int, float)) else list(size)
        if len(size) == 1:
            size = size * 2
        if len(size) != 2:
            raise ValueError(f"size: expected (width, height) or one number, got {len(size)} numbers")
        self.size = (_positive(size[0], "size[0] (width)"), _positive(size[1], "size[1] (height)"))
        self.thickness = None if thickness is None else _positive(thickness, "thickness")
        if aperture is not None and not isinstance(aperture, Aperture):
            raise TypeError(f"aperture: expected a core.surfaces.aperture shape, got {type(aperture).__name__}")
        if aperture is not None and self.thickness is not None:
            raise ValueError("aperture: a closed slab (thickness given) is bounded by its rectangle; "
                             "give an aperture only for an open sheet (thickness None)")
        self.aperture = aperture
        self.diagonal = math.hypot(*self.size)
        self.tolerance = SEARCH_TOLERANCE if tolerance is None else _positive(tolerance, "tolerance")
        self.draw_error = DRAW_ERROR * self.diagonal if draw_error is None else _positive(draw_error, "draw_error")
        self.last_info = {}
        self._cache = {}
        self._check_thickness()

    def _check_thickness(self):
        """A slab's back face must lie below the whole top: below the control net's hull
        (checked again on each trace, as an optimiser moves the heights)."""
        if self.thickness is not None:
            lo = self.hull()[0]
            if not lo > -self.thickness:
                raise ValueError(f"thickness: expected the back face (local z = -{self.thickness:g}) below the height "
                                 f"field, whose control net reaches down to z = {lo:g}; give a thickness > {-lo:g}")

    # ----------------------------------------------------------------- the spline
    @property
    def shape(self):
        return tuple(self.heights.shape)

    @property
    def spacing(self):
        """(sx, sy): the distances between neighbouring nodes along local x and y."""
        ny, nx = self.shape
        return self.size[0] / (nx - 1), self.size[1] / (ny - 1)

    def _cached(self, key, build):
        """`build()` computed once until the heights change (in place, as an optimiser
        changes them, or replaced)."""
        h = self.heights
        stamp = (h._version, h.data_ptr(), h.dtype, h.device, tuple(h.shape))
        if self._cache.get("stamp") != stamp:
            self._cache = {"stamp": stamp}
        if key not in self._cache:
            self._cache[key] = build()
        return self._cache[key]

    def hull(self):
        """`(z_min, z_max, Gx, Gy)` (floats): the extended control net's smallest and largest
        height (the surface lies between them) and its largest differences over the spacing
        (|h_x| <= Gx, |h_y| <= Gy everywhere). Cached until the heights change."""
        return self._bounds()[:4]

    def rounding_scale(self):
        """The size of the terms an evaluation of h sums (4 times the largest |height| of the
        extended net): F's rounding is a few ulps of it."""
        z_lo, z_hi = self.hull()[:2]
        return 4.0 * max(abs(z_lo), abs(z_hi))

    def _terms(self):
        """The size of the terms F = p_z - h sums at local points `[k, 3]`, 2 |p_z| plus
        `rounding_scale`: the `scale` of the shared refine and search (`march`)."""
        base = self.rounding_scale()
        return lambda p: 2.0 * p[:, 2].abs() + base

    def curvature_bounds(self):
        """`(Kxx, Kxy, Kyy)` (floats): |h_xx| <= Kxx, |h_xy| <= Kxy, |h_yy| <= Kyy everywhere
        (the second derivatives are B-splines whose control points are the net's second
        differences over the spacings: their convex hull)."""
        return self._bounds()[4:]

    def _bounds(self):
        def build():
            with torch.no_grad():
                P = extend(self.heights.detach().to(torch.float64))
                sx, sy = self.spacing
                gx = float((P[:, 1:] - P[:, :-1]).abs().max()) / sx
                gy = float((P[1:] - P[:-1]).abs().max()) / sy
                kxx = float((P[:, 2:] - 2.0 * P[:, 1:-1] + P[:, :-2]).abs().max()) / (sx * sx)
                kyy = float((P[2:] - 2.0 * P[1:-1] + P[:-2]).abs().max()) / (sy * sy)
                kxy = float((P[1:, 1:] - P[1:, :-1] - P[:-1, 1:] + P[:-1, :-1]).abs().max()) / (sx * sy)
                return float(P.min()), float(P.max()), gx, gy, kxx, kxy, kyy

        return self._cached(("bounds",), build)

    def columns(self, dtype=None, device=None):
        """The table's transpose `[16, cells]` without gradients (the search's evaluations),
        cached until the heights change."""
        dtype = dtype or self.heights.dtype
        device = torch.device(device) if device is not None else self.heights.device

        def build():
            with torch.no_grad():
                return spline_table(self.heights.detach().to(device=device, dtype=dtype)).T.contiguous()

        return self._cached(("columns", dtype, device), build)

    def _locate(self, x, y):
        """Cell rows `[k]` (long) and cell coordinates u, v of local x, y (outside the
        rectangle: its nearest cell, extrapolated; NaN and inf land in a corner cell)."""
        ny, nx = self.shape
        sx, sy = self.spacing
        fx = (x + 0.5 * self.size[0]) * (1.0 / sx)
        fy = (y + 0.5 * self.size[1]) * (1.0 / sy)
        i = fx.detach().floor().clamp(0, nx - 2)
        j = fy.detach().floor().clamp(0, ny - 2)
        rows = torch.add(i, j, alpha=nx - 1).nan_to_num_(0.0).long()
        return rows, fx - i, fy - j

    def _evaluate(self, columns, x, y, order=1):
        """h (order 0), or (h, h_x, h_y) (order 1), at local x, y `[k]`, without gradients."""
        rows, u, v = self._locate(x, y)
        out = cell_polynomials(columns, rows, u, v, order)
        if order < 1:
            return out[0]
        sx, sy = self.spacing
        return out[0], out[1] * (1.0 / sx), out[2] * (1.0 / sy)

    def _sample(self, x, y, dtype, device):
        """`(h, h_x, h_y)` and the detached second derivatives `(h_xx, h_xy, h_yy)` at local
        x, y `[k]`, differentiable with respect to x, y and the heights (once)."""
        rows, u, v = self._locate(x, y)
        columns = self.columns(dtype, device)
        heights = self.heights.requires_grad and torch.is_grad_enabled()
        if not (heights or u.requires_grad or v.requires_grad):
            out = cell_polynomials(columns, rows, u, v, order=2)
        else:
            net = extend(self.heights.to(device=device, dtype=dtype)) if heights else \
                torch.empty((self.shape[0] + 2, self.shape[1] + 2), dtype=dtype, device=device)
            out = SplineSample.apply(net, columns, rows, u, v)
        sx, sy = self.spacing
        return (out[0], out[1] * (1.0 / sx), out[2] * (1.0 / sy)), \
            (out[3] * (1.0 / (sx * sx)), out[4] * (1.0 / (sx * sy)), out[5] * (1.0 / (sy * sy)))

    def height(self, x, y):
        """`(h, dh/dx, dh/dy)` at local coordinates x, y (tensors or numbers of one shape);
        differentiable (once) with respect to x, y and the heights."""
        x = _checks.as_tensor(x, "x", like=self.heights)
        y = _checks.as_tensor(y, "y", like=self.heights)
        if x.shape != y.shape:
            raise ValueError(f"x, y: expected tensors of one shape, got {list(x.shape)} and {list(y.shape)}")
        dtype = torch.promote_types(x.dtype, y.dtype)
        (h, hx, hy), _ = self._sample(x.reshape(-1).to(dtype), y.reshape(-1).to(dtype), dtype, x.device)
        return h.reshape(x.shape), hx.reshape(x.shape), hy.reshape(x.shape)

    # ----------------------------------------------------------------- frames
    def _frame(self, dtype, device):
        return torch.stack((self.right, self.up, self.normal), 1).to(device=device, dtype=dtype)  # columns

    def to_local(self, points, vectors=None):
        """Points (and vectors) `[m, 3]` in the local frame (origin at `center`)."""
        center = self.center.to(device=points.device, dtype=points.dtype)
        local = points - center
        if not self.identity:
            local = local @ self._frame(points.dtype, points.device)
        if vectors is None:
            return local
        return local, vectors if self.identity else vectors @ self._frame(vectors.dtype, vectors.device)

    def to_world(self, vectors):
        """Local vectors `[m, 3]` rotated into the world (no translation)."""
        return vectors if self.identity else vectors @ self._frame(vectors.dtype, vectors.device).T

    # ----------------------------------------------------------------- intersection
    def intersect(self, rays, leaving=None):
        """The nearest hit in front of each ray (see the module notes); `leaving` `[m]`:
        the face each ray starts on (-1: none; the open sheet has face 0 only)."""
        o, d = self.to_local(rays.origin, rays.direction)
        m = len(rays)
        dtype, device = o.dtype, o.device
        if leaving is not None and (not isinstance(leaving, torch.Tensor) or leaving.shape != (m,)):
            raise _checks.shape_error("leaving", f"[{m}] integers", leaving)
        leave = torch.full((m,), -1, dtype=torch.long, device=device) if leaving is None else leaving
        self._check_thickness()
        # A start computed on a face is off it by the rounding of its world coordinates.
        scale = kernels.inf_norm(rays.origin.detach()) + float(self.center.detach().abs().max())
        columns = self.columns(dtype, device)
        on_top = leave >= 0 if self.thickness is None else leave == TOP
        t, found = self._search_top(o.detach(), d.detach(), columns, on_top, scale)
        t, mask, normal = self._refine_top(o, d, t, found)
        index = torch.zeros(m, dtype=torch.long, device=device)
        if self.thickness is not None:
            for face in range(1, 6):
                tf, mf, nf = self._flat_face(face, o, d, columns, leave == face, scale)
                closer = mf & (~mask | (tf < t))
                t = torch.where(closer, tf, t)
                normal = torch.where(closer.unsqueeze(-1), nf, normal)
                index = torch.where(closer, torch.full_like(index, face), index)
                mask = mask | mf
        return make_hit(rays, t, mask, self.to_world(normal), index)

    def _field(self, columns):
        """F(p) = p_z - h(p_x, p_y) and (F, dF/dt) for the search (local points `[k, 3]`)."""
        def value(p):
            return p[:, 2] - self._evaluate(columns, p[:, 0], p[:, 1], order=0)

        def slope(p, d):
            h, hx, hy = self._evaluate(columns, p[:, 0], p[:, 1])
            return p[:, 2] - h, d[:, 2] - torch.addcmul(hx * d[:, 0], hy, d[:, 1])

        return value, slope

    def _search_top(self, o, d, columns, leaving, scale):
        """Phase 1 for the top: `(t [m], found [m])` without gradients (module notes)."""
        z_lo, z_hi, gx, gy = self.hull()
        w, h = self.size
        eps = kernels.eps(o)
        tiny = torch.finfo(o.dtype).tiny
        G = math.hypot(gx, gy)
        with torch.no_grad():
            reach = max(abs(z_lo), abs(z_hi))
            pad = kernels.SELF_HIT_ULPS * eps * (1.0 + reach)  # the hull is exact; this covers the rounding of h
            lo = torch.tensor([-0.5 * w, -0.5 * h, z_lo - pad], dtype=o.dtype, device=o.device)
            hi = torch.tensor([0.5 * w, 0.5 * h, z_hi + pad], dtype=o.dtype, device=o.device)
            enter, exit_ = box_span(o, d, lo, hi)
            dxy = torch.sqrt(torch.addcmul(d[:, 0] * d[:, 0], d[:, 1], d[:, 1]))
            lipschitz = torch.addcmul(d[:, 2].abs(), dxy, torch.full_like(dxy, G))
            value, slope = self._field(columns)
            # F at a start computed on the top is off 0 by the rounding of its coordinates.
            rounding = kernels.SELF_HIT_ULPS * eps * (scale * (1.0 + G) + reach)
            t_lo = torch.maximum(enter, kernels.SELF_HIT_ULPS * eps * scale)
            inside = enter <= exit_
            # Where |d_z| > G |d_xy|, dF/dt = d_z - grad h . d_xy keeps its sign: F is strictly
            # monotone along the ray over the rectangle, with at most one root in the span,
            # which the span's ends bracket (or there is none): no search is needed. A
            # leaving ray of this kind has no root but its start.
            monotone = d[:, 2].abs() > G * (1.0 + 1e-9) * dxy
            t = torch.zeros_like(enter)
            found = torch.zeros_like(inside)
            info = dict(steps=0, newton=0, violations=0, unresolved=0)
            rows = (inside & monotone & ~leaving).nonzero().squeeze(1)
            if rows.numel():
                oo, dd, a, b = (_take(v, rows) for v in (o, d, t_lo, exit_))
                fa = value(torch.addcmul(oo, a.unsqueeze(-1), dd))
                fb = value(torch.addcmul(oo, b.unsqueeze(-1), dd))
                keep = ((torch.sign(fa) != torch.sign(fb)) | (fb == 0)).nonzero().squeeze(1)
                if keep.numel():
                    roots, info["newton"] = bracketed_newton(slope, *(_take(v, keep) for v in (oo, dd, a, b, fa, fb)),
                                                             ulps=self.newton_ulps, scale=self._terms())
                    rows = _take(rows, keep)
                    t = roots if rows.numel() == t.numel() else t.index_put((rows,), roots)
                    found = found.index_fill(0, rows, True)
            # The others: the search that cannot step over a root.
            searched = inside & ~monotone
            tolerance = max(self.tolerance, 64 * eps) * self.diagonal
            rows = searched.nonzero().squeeze(1)
            if rows.numel():
                oo, dd, a = o[rows], d[rows], t_lo[rows]
                sign = None
                on = leaving[rows]
                if bool(on.any()):
                    # Leaving rays start past that rounding (where F's sign is the side they
                    # are on, not noise); where F is 0 there, the side they go to.
                    f0, s0 = slope(oo[on], dd[on])
                    away = 2.0 * (f0.abs() + rounding[rows][on]) / s0.abs().clamp(min=tiny)
                    a = a.masked_scatter(on, torch.maximum(a[on], away))
                    sign = torch.sign(value(torch.addcmul(oo, a.unsqueeze(-1), dd)))
                    side = torch.where(s0 < 0, -torch.ones_like(s0), torch.ones_like(s0))
                    sign = torch.where(sign == 0, torch.ones_like(sign).masked_scatter(on, side), sign)
                roots, hit, more = self._root_search(slope, value, oo, dd, a, exit_[rows], lipschitz[rows], tolerance, sign)
                t, found = t.index_put((rows,), roots), found.index_put((rows,), hit)
                info = dict(more, newton=max(more["newton"], info["newton"]))
            info.update(rays=int(inside.sum()), monotone=int((inside & monotone).sum()), aperture_passes=0)
            if self.aperture is not None:
                # A root outside the clear aperture is no hit: the search goes on past it
                # (a monotone ray has no other).
                for _ in range(APERTURE_PASSES):
                    p = torch.addcmul(o, t.unsqueeze(-1), d)
                    out = found & ~self.aperture.contains(p[:, 0], p[:, 1])
                    found = found & ~(out & monotone)
                    out = out & ~monotone
                    rows = out.nonzero().squeeze(1)
                    if not rows.numel():
                        break
                    info["aperture_passes"] += 1
                    found = found & ~out
                    oo, dd, tt = o[rows], d[rows], t[rows]
                    _, s0 = slope(torch.addcmul(oo, tt.unsqueeze(-1), dd), dd)
                    side = torch.where(s0 >= 0, torch.ones_like(s0), -torch.ones_like(s0))
                    start = tt + torch.maximum(2.0 * rounding[rows] / s0.abs().clamp(min=tiny), 4.0 * eps * tt.abs())
                    at = torch.sign(value(torch.addcmul(oo, start.unsqueeze(-1), dd)))
                    side = torch.where(at == 0, side, at)
                    t2, f2, more = self._root_search(slope, value, oo, dd, start, exit_[rows], lipschitz[rows], tolerance, side)
                    t, found = t.index_put((rows,), t2), found.index_put((rows,), f2)
                    for k in ("steps", "newton", "violations", "unresolved", "curved", "curved_steps"):
                        info[k] = info.get(k, 0) + more[k]
            self.last_info = info
        return t, found

    def _root_search(self, slope, value, o, d, t_lo, t_hi, lipschitz, tolerance, sign):
        """The search for rays that are not monotone: `(t, found, info)`. `search` "curvature":
        `curved_march` with the exact curvature bound; "lipschitz": the shared sphere tracer
        `march.nearest_root` (at most SPHERE_STEPS steps), then `curved_march` for the rays it
        left unresolved (its `unresolved_rows`: rays nearly tangent to the surface, where
        |dF/dt| is far below the Lipschitz bound and sphere tracing crawls)."""
        info = dict(steps=0, newton=0, violations=0, unresolved=0, curved=0, curved_steps=0)
        again = (t_lo <= t_hi).nonzero().squeeze(1)
        t, found = torch.zeros_like(t_lo), torch.zeros_like(t_lo, dtype=torch.bool)
        if self.search == "lipschitz":
            t, found, more = nearest_root(value, slope, o, d, t_lo, t_hi, lipschitz, tolerance, sign, ulps=self.newton_ulps, max_steps=SPHERE_STEPS,
                                          scale=self._terms())
            again = more.pop("unresolved_rows")
            info.update(more)
            if not info["unresolved"]:
                return t, found, info
        elif self.search != "curvature":
            raise ValueError(f"search: expected 'curvature' or 'lipschitz', got {self.search!r}")
        kxx, kxy, kyy = self.curvature_bounds()
        dd = d[again]
        bound = kxx * dd[:, 0] * dd[:, 0] + 2.0 * kxy * (dd[:, 0] * dd[:, 1]).abs() + kyy * dd[:, 1] * dd[:, 1]
        roots, hit, steps, newton = curved_march(slope, o[again], dd, t_lo[again], t_hi[again], bound, tolerance,
                                                 None if sign is None else sign[again], scale=self._terms(), ulps=self.newton_ulps)
        t, found = t.index_put((again,), roots), found.index_put((again,), hit)
        info.update(curved=int(again.numel()), curved_steps=steps, newton=max(info["newton"], newton))
        return t, found, info

    def _refine_top(self, o, d, t, found):
        """Phase 2 for the top: the differentiable `(t, mask, local normal)` at the roots
        (misses: t = 0, evaluated at their start, masked)."""
        t = torch.where(found, t, torch.zeros_like(t)).detach()
        q = torch.addcmul(o, t.unsqueeze(-1), d)
        if not (torch.is_grad_enabled() and (self.heights.requires_grad or q.requires_grad)):
            _, hx, hy = self._evaluate(self.columns(o.dtype, o.device), q[:, 0], q[:, 1])
        else:
            (h, hx, hy), (hxx, hxy, hyy) = self._sample(q[:, 0], q[:, 1], o.dtype, o.device)
            # t = t* - F(o + t* d) / (dF/dt): its derivatives are the implicit function
            # theorem's, dt/dtheta = -(dF/dtheta) / (dF/dt) (dF/dt as a constant: F = 0 at t*).
            dd = d.detach()
            ft = (dd[:, 2] - torch.addcmul(hx.detach() * dd[:, 0], hy.detach(), dd[:, 1]))
            ft = torch.where(found & (ft != 0), ft, torch.ones_like(ft))
            f = torch.where(found, q[:, 2] - h, torch.zeros_like(h))
            step = -f / ft
            t = t + step
            # The slope at the refined point o + t d, to first order in the step (whose
            # value is ~0 but whose derivative carries the point's motion along the ray).
            dx, dy = step * d[:, 0], step * d[:, 1]
            hx, hy = hx + torch.addcmul(hxx * dx, hxy, dy), hy + torch.addcmul(hxy * dx, hyy, dy)
        inv = torch.rsqrt(torch.addcmul(torch.addcmul(torch.ones_like(hx), hx, hx), hy, hy))
        normal = torch.stack((-hx * inv, -hy * inv, inv), -1)
        return t, found, normal

    def _flat_face(self, face, o, d, columns, leaving, scale):
        """`(t, mask, local normal)` of the slab's back (1) or a wall (2..5) for local rays."""
        w, h = self.size
        eps = kernels.eps(o)
        if face == BACK:
            axis, plane, n = 2, -self.thickness, (0.0, 0.0, -1.0)
        else:
            axis, side = WALLS[face - 2]
            plane = side * 0.5 * (w if axis == 0 else h)
            n = tuple(side if k == axis else 0.0 for k in range(3))
        den = d[:, axis]
        ok = den.detach() != 0
        t = (plane - o[:, axis]) / torch.where(ok, den, torch.ones_like(den))
        with torch.no_grad():
            tt = t.detach()
            ok = ok & (tt > kernels.SELF_HIT_ULPS * eps * scale) & ~leaving  # a ray leaving a plane never meets it again
            p = torch.addcmul(o.detach(), torch.where(ok, tt, torch.zeros_like(tt)).unsqueeze(-1), d.detach())
            x, y, z = p.unbind(-1)
            if face == BACK:
                ok = ok & (x.abs() <= 0.5 * w) & (y.abs() <= 0.5 * h)
            else:
                # On the wall: within the rectangle's other side, between the back and the top's edge.
                across = y.abs() <= 0.5 * h if axis == 0 else x.abs() <= 0.5 * w
                at = (torch.full_like(x, plane), y) if axis == 0 else (x, torch.full_like(y, plane))
                top = self._evaluate(columns, *at, order=0)
                ok = ok & across & (z >= -self.thickness) & (z <= top)
        t = torch.where(ok, t, torch.zeros_like(t))
        normal = torch.tensor(n, dtype=o.dtype, device=o.device).expand(o.shape[0], 3)
        return t, ok, normal

    # ----------------------------------------------------------------- the rest of the interface
    def residual(self, points, index=None):
        """Distance (to first order) of world points from the top, |z - h| / sqrt(1 + |grad h|^2),
        or from face `index` `[m]` of the slab (None: the nearest face)."""
        p = self.to_local(points.detach())
        x, y, z = p.unbind(-1)
        with torch.no_grad():
            h, hx, hy = self._evaluate(self.columns(p.dtype, p.device), x, y)
            top = (z - h).abs() * torch.rsqrt(1.0 + hx * hx + hy * hy)
            if self.thickness is None:
                return top
            w, hh = self.size
            faces = torch.stack((top, (z + self.thickness).abs(), (x - 0.5 * w).abs(), (x + 0.5 * w).abs(),
                                 (y - 0.5 * hh).abs(), (y + 0.5 * hh).abs()), 0)
            if index is None:
                return faces.amin(0)
            return faces.gather(0, index.clamp(0, 5).unsqueeze(0)).squeeze(0)

    def bounds(self):
        z_lo, z_hi = self.hull()[:2]
        if self.thickness is not None:
            z_lo = min(z_lo, -self.thickness)
        w, h = self.size
        like = self.center.detach()
        corners = torch.tensor([[x, y, z] for x in (-0.5 * w, 0.5 * w) for y in (-0.5 * h, 0.5 * h) for z in (z_lo, z_hi)],
                               dtype=like.dtype, device=like.device)
        world = like + self.to_world(corners)
        return world.amin(0), world.amax(0)

    def tessellate(self, detail=None):
        """Triangles for drawing (float64, world coordinates): the top from the spline on a
        uniform grid fine enough that the mesh is within `draw_error` of it, with the
        spline's exact normals; the slab adds its back and walls with flat normals (their
        vertices duplicated at the creases). `detail`: the grid's intervals along the longer
        side (default: the coarsest grid that meets `draw_error`). The error, the largest
        |z_mesh - h| at the triangles' edge midpoints and centroids (the vertical distance,
        not less than the distance along the normal), comes back in `error`."""
        surface = self.to(torch.float64, "cpu")
        with torch.no_grad():
            table = surface.columns(torch.float64, "cpu")
            w, h = self.size
            long_side = max(w, h)

            def grid(n):
                nx = max(2, int(round(n * w / long_side)))
                ny = max(2, int(round(n * h / long_side)))
                return nx, ny

            if detail is not None:
                n = int(detail)
                if n < 1:
                    raise ValueError(f"detail: expected a number of intervals >= 1, got {detail!r}")
                nx, ny = grid(n)
                mesh = surface._top_mesh(table, nx, ny)
            else:
                n = surface._first_guess()
                for _ in range(12):
                    nx, ny = grid(n)
                    mesh = surface._top_mesh(table, nx, ny)
                    if mesh[3] <= self.draw_error or n >= MAX_DRAW:
                        break
                    n = min(MAX_DRAW, max(n + 1, int(math.ceil(n * 1.15 * math.sqrt(mesh[3] / self.draw_error)))))
            vertices, faces, normals, error = mesh
            if self.thickness is not None:
                vertices, faces, normals = surface._close(vertices, faces, normals, nx, ny)
            frame = torch.stack((self.right, self.up, self.normal), 0).detach().double().cpu()
            center = self.center.detach().double().cpu()
            return Tessellation(center + vertices @ frame, faces, normals @ frame, float(error))

    def _first_guess(self):
        """Grid intervals along the longer side from the second derivatives' convex hull
        bound: linear interpolation on a cell a x b errs by at most (|h_xx| a^2 + 2 |h_xy| a b + |h_yy| b^2) / 8."""
        P = extend(self.heights.detach().double().cpu())
        sx, sy = self.spacing
        hxx = float((P[:, 2:] - 2 * P[:, 1:-1] + P[:, :-2]).abs().max()) / sx ** 2
        hyy = float((P[2:] - 2 * P[1:-1] + P[:-2]).abs().max()) / sy ** 2
        hxy = float((P[1:, 1:] - P[1:, :-1] - P[:-1, 1:] + P[:-1, :-1]).abs().max()) / (sx * sy)
        w, h = self.size
        long_side = max(w, h)
        # cell a = w / nx = long_side / n (alike b): error ~ (hxx + 2 hxy + hyy) (long_side / n)^2 / 8
        curvature = hxx + 2 * hxy + hyy
        if curvature == 0:
            return 2
        return int(min(MAX_DRAW, max(2, math.ceil(long_side * math.sqrt(curvature / (8.0 * self.draw_error))))))

    def _top_mesh(self, table, nx, ny):
        """The top on an (nx + 1) x (ny + 1) vertex grid (local, float64): `(vertices, faces,
        normals, error)`."""
        w, h = self.size
        xs = torch.linspace(-0.5 * w, 0.5 * w, nx + 1, dtype=torch.float64)
        ys = torch.linspace(-0.5 * h, 0.5 * h, ny + 1, dtype=torch.float64)
        Y, X = torch.meshgrid(ys, xs, indexing="ij")  # [ny + 1, nx + 1]
        x, y = X.reshape(-1), Y.reshape(-1)
        z, hx, hy = self._evaluate(table, x, y)
        inv = torch.rsqrt(1.0 + hx * hx + hy * hy)
        normals = torch.stack((-hx * inv, -hy * inv, inv), -1)
        vertices = torch.stack((x, y, z), -1)
        ids = torch.arange((nx + 1) * (ny + 1)).reshape(ny + 1, nx + 1)
        a, b, c, e = ids[:-1, :-1].reshape(-1), ids[:-1, 1:].reshape(-1), ids[1:, 1:].reshape(-1), ids[1:, :-1].reshape(-1)
        # Counter-clockwise seen from +z (the normal side): (a, b, c) and (a, c, e).
        faces = torch.cat((torch.stack((a, b, c), 1), torch.stack((a, c, e), 1)))
        # The error at the edge midpoints (horizontal, vertical, diagonal) and the centroids.
        Z = z.reshape(ny + 1, nx + 1)
        checks = []
        for px, py, pz in (
                ((X[:, 1:] + X[:, :-1]) / 2, Y[:, 1:], (Z[:, 1:] + Z[:, :-1]) / 2),
                (X[1:], (Y[1:] + Y[:-1]) / 2, (Z[1:] + Z[:-1]) / 2),
                ((X[1:, 1:] + X[:-1, :-1]) / 2, (Y[1:, 1:] + Y[:-1, :-1]) / 2, (Z[1:, 1:] + Z[:-1, :-1]) / 2),
                ((X[:-1, :-1] + 2 * X[:-1, 1:]) / 3, (2 * Y[:-1, :-1] + Y[1:, 1:]) / 3,
                 (Z[:-1, :-1] + Z[:-1, 1:] + Z[1:, 1:]) / 3),
                ((2 * X[:-1, :-1] + X[1:, 1:]) / 3, (Y[:-1, :-1] + 2 * Y[1:, 1:]) / 3,
                 (Z[:-1, :-1] + Z[1:, 1:] + Z[1:, :-1]) / 3)):
            true = self._evaluate(table, px.reshape(-1), py.reshape(-1), order=0)
            checks.append(float((pz.reshape(-1) - true).abs().max()))
        return vertices, faces, normals, max(checks)

    def _close(self, vertices, faces, normals, nx, ny):
        """The slab's back face and four walls added to the top mesh (flat normals)."""
        w, h = self.size
        T = self.thickness
        V = [vertices]
        F = [faces]
        N = [normals]
        count = vertices.shape[0]

        def add(v, f, n):
            nonlocal count
            V.append(v)
            F.append(f + count)
            N.append(torch.tensor(n, dtype=torch.float64).expand(v.shape[0], 3))
            count += v.shape[0]

        grid = vertices.reshape(ny + 1, nx + 1, 3)
        # The back (z = -T, normal -z): a fan from its centre to the walls' bottom vertices,
        # so that every edge of the solid is shared by two triangles (no T-junctions).
        ring = torch.cat((grid[0, :-1], grid[:-1, -1], grid[-1, 1:].flip(0), grid[1:, 0].flip(0)))  # counter-clockwise
        ring = torch.cat((torch.zeros(1, 3, dtype=torch.float64), ring))
        ring[:, 2] = -T
        k = ring.shape[0] - 1
        i = torch.arange(1, k + 1)
        add(ring, torch.stack((torch.zeros_like(i), i % k + 1, i), 1), (0.0, 0.0, -1.0))
        # Each wall: the top's edge vertices and the same points dropped to the back, a strip
        # of quads wound so that the right-hand rule gives the outward normal.
        for edge, n in ((grid[:, -1], (1.0, 0.0, 0.0)), (grid[:, 0], (-1.0, 0.0, 0.0)),
                        (grid[-1], (0.0, 1.0, 0.0)), (grid[0], (0.0, -1.0, 0.0))):
            top = edge.clone()
            bottom = edge.clone()
            bottom[:, 2] = -T
            k = top.shape[0]
            v = torch.cat((top, bottom))
            i = torch.arange(k - 1)
            f = torch.cat((torch.stack((i, i + 1, k + i + 1), 1), torch.stack((i, k + i + 1, k + i), 1)))
            tri = v[f]
            out = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]) @ torch.tensor(n, dtype=torch.float64)
            f = torch.where((out < 0).unsqueeze(-1), f[:, [0, 2, 1]], f)
            add(v, f, n)
        return torch.cat(V), torch.cat(F), torch.cat(N)

    def to(self, dtype=None, device=None):
        out = super().to(dtype, device)
        if out is not self:
            out._cache = {}
        return out

    def __repr__(self):
        ny, nx = self.shape
        slab = f", thickness={self.thickness:g}" if self.thickness is not None else ""
        return f"Heightfield({ny} x {nx}, size=({self.size[0]:g}, {self.size[1]:g}){slab})"


__all__ = ["Heightfield", "extend", "spline_table", "cell_polynomials", "SplineSample", "BASIS"]
