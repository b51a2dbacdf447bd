"""Drawing an implicit surface F(p) = 0 to a stated error: marching cubes on a sampled grid
(scikit-image's `marching_cubes`), every vertex projected onto the surface by Newton steps,
the drawn triangles' distance from the surface measured, the grid refined until it is
within the bound. NumPy, torch and scikit-image only (no bpy)."""
import math
import time

import numpy as np
import torch

from .base import Tessellation

CHUNK = 1 << 20            # points per call of F (sampling) and per autograd pass (gradients)
START_CELLS = 16           # cells along the longest side of the box in the first grid
SIGN_CELLS = 64            # a box where F shows one sign is sampled this finely before giving up
GROWTH = 1.2               # the next grid aims 1.2x finer than the error ~ h^2 rule asks for
LEAST_GROWTH = 1.25        # and is at least this much finer than the last one
DIFFERENCE_STEP = 6e-6     # central differences' step (where F has no autograd gradient), of the box's side
NEWTON_STEPS = 12          # Newton steps at most per vertex (quadratic: 3 or 4 do)
# The grid starts this fraction of a cell outside the box on every side: a surface touching
# the box is closed by the layer of samples beyond it, and a centred, symmetric surface rarely
# passes exactly through a sample (the golden ratio's fraction: far from simple fractions).
OFFSET = (math.sqrt(5.0) - 1.0) / 2.0

last_report = {}  # the figures of the latest `contour` call (grids tried, measured errors, seconds)


def _box(bounds):
    """`(lo [3], hi [3], device)` as float64 tensors from `bounds`, checked."""
    try:
        lo, hi = bounds
    except (TypeError, ValueError):
        raise ValueError(f"bounds: expected (lo [3], hi [3]), got {type(bounds).__name__}") from None
    device = lo.device if isinstance(lo, torch.Tensor) else torch.device("cpu")
    lo = torch.as_tensor(lo.detach() if isinstance(lo, torch.Tensor) else lo, dtype=torch.float64, device=device)
    hi = torch.as_tensor(hi.detach() if isinstance(hi, torch.Tensor) else hi, dtype=torch.float64, device=device)
    if lo.shape != (3,) or hi.shape != (3,):
        raise ValueError(f"bounds: expected lo and hi of shape [3], got {tuple(lo.shape)} and {tuple(hi.shape)}")
    if not (torch.isfinite(lo).all() and torch.isfinite(hi).all() and (hi > lo).all()):
        raise ValueError(f"bounds: expected finite lo < hi on every axis, got lo {lo.tolist()}, hi {hi.tolist()}")
    return lo, hi, device


class _Field:
    """F with checked values and its gradient: by torch autograd where F is differentiable in
    the points, else (F computed under no_grad, detached, or outside torch) by central
    differences with `step` (scene units), which err in the normals' direction by about
    (step / curvature radius)^2 + rounding / step: ~1e-10 rad for a step of 6e-6 of the box."""

    def __init__(self, function, step):
        if not callable(function):
            raise TypeError(f"function: expected a callable F(points [m, 3]) -> [m], got {type(function).__name__}")
        self.function, self.step = function, step
        self.method = None  # 'autograd' or 'central differences', fixed by the first gradient asked for

    def value(self, points):
        """F at `points [m, 3]` as a float64 `[m]` tensor, checked."""
        value = self.function(points)
        if not isinstance(value, torch.Tensor):
            raise TypeError(f"function: expected a torch tensor F [m] from points [m, 3], got {type(value).__name__}")
        if value.shape != (points.shape[0],):
            raise ValueError(f"function: expected F of shape [{points.shape[0]}] from points [{points.shape[0]}, 3], "
                             f"got {tuple(value.shape)}")
        return value.to(torch.float64)

    def _differences(self, p):
        with torch.no_grad():
            value = self.value(p)
            gradient = torch.empty_like(p)
            for axis in range(3):
                shift = torch.zeros(3, dtype=p.dtype, device=p.device)
                shift[axis] = self.step
                gradient[:, axis] = (self.value(p + shift) - self.value(p - shift)) / (2 * self.step)
        return value, gradient

    def both(self, points):
        """`(F [m], grad F [m, 3])` at `points [m, 3]` (float64), in chunks."""
        values, gradients = [], []
        for start in range(0, points.shape[0], CHUNK):
            p = points[start:start + CHUNK].detach()
            if self.method != "central differences":
                q = p.clone().requires_grad_(True)
                with torch.enable_grad():
                    value = self.value(q)
                    if value.requires_grad:
                        (gradient,) = torch.autograd.grad(value.sum(), q)
                        self.method = "autograd"
                        values.append(value.detach())
                        gradients.append(gradient)
                        continue
                if self.method == "autograd":
                    raise TypeError("function: expected F differentiable in the points throughout, got a result "
                                    "without a gradient after earlier ones with")
                self.method = "central differences"
            value, gradient = self._differences(p)
            values.append(value)
            gradients.append(gradient)
        if not values:
            return points.new_zeros(0), points.new_zeros(0, 3)
        return torch.cat(values), torch.cat(gradients)


def _grid(field, origin, h, counts, device):
    """F sampled at `origin + h * (i, j, k)` for 0 <= i, j, k <= counts: float64 NumPy
    `[nx + 1, ny + 1, nz + 1]`, evaluated in chunks of about CHUNK points (whole x slabs)."""
    nx, ny, nz = (c + 1 for c in counts)
    y = origin[1] + h * torch.arange(ny, dtype=torch.float64, device=device)
    z = origin[2] + h * torch.arange(nz, dtype=torch.float64, device=device)
    yz = torch.stack(torch.meshgrid(y, z, indexing="ij"), -1).reshape(-1, 2)
    slabs = max(1, CHUNK // yz.shape[0])
    out = np.empty((nx, ny, nz), dtype=np.float64)
    with torch.no_grad():
        for start in range(0, nx, slabs):
            x = origin[0] + h * torch.arange(start, min(nx, start + slabs), dtype=torch.float64, device=device)
            points = torch.cat((x.repeat_interleave(yz.shape[0])[:, None], yz.repeat(x.shape[0], 1)), 1)
            out[start:start + x.shape[0]] = field.value(points).reshape(-1, ny, nz).cpu().numpy()
    if not np.isfinite(out).all():
        raise ValueError(f"function: expected finite F over the box, got {int((~np.isfinite(out)).sum())} "
                         f"non-finite values on the {counts[0]}x{counts[1]}x{counts[2]} grid")
    return out


def _distance(value, gradient):
    """First-order distance |F| / |grad F| of points from the surface (0 where F = 0, inf
    where F != 0 and grad F = 0)."""
    length = gradient.norm(dim=1)
    safe = torch.where(length > 0, length, torch.ones_like(length))
    d = value.abs() / safe
    return torch.where(length > 0, d, torch.where(value == 0, torch.zeros_like(d), torch.full_like(d, math.inf)))


def _project(field, points, h):
    """Newton steps p -= F grad F / |grad F|^2 (each at most one cell `h` long) until every
    point is within 1e-14 of the box's scale (first order) or NEWTON_STEPS are taken.
    Returns `(points, F, grad F)` at the final points."""
    tolerance = 1e-14 * max(1.0, float(points.abs().max()) if points.numel() else 1.0)
    value, gradient = field.both(points)
    for _ in range(NEWTON_STEPS):
        if not points.shape[0] or float(_distance(value, gradient).max()) <= tolerance:
            break
        length2 = (gradient * gradient).sum(1, keepdim=True)
        safe = torch.where(length2 > 0, length2, torch.ones_like(length2))
        step = torch.where(length2 > 0, value[:, None] * gradient / safe, torch.zeros_like(gradient))
        size = step.norm(dim=1, keepdim=True)
        step = torch.where(size > h, step * (h / torch.where(size > 0, size, torch.ones_like(size))), step)
        points = points - step
        value, gradient = field.both(points)
    return points, value, gradient


def _sample_points(vertices, faces):
    """Points on the drawn triangles where their distance from the surface is measured: each
    face's centroid, its edges' midpoints and its circumcentre where that lies inside it (for
    a surface of equal curvature every way, the largest distance of a flat triangle through
    three of its points is at the point of the triangle nearest its circumcentre: the
    circumcentre, or the midpoint of the longest edge)."""
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    u, v = b - a, c - a
    n = torch.linalg.cross(u, v)
    n2 = (n * n).sum(1, keepdim=True)
    # circumcentre: a + (|u|^2 (v x n) + |v|^2 (n x u)) / (2 |n|^2)
    uu, vv = (u * u).sum(1, keepdim=True), (v * v).sum(1, keepdim=True)
    ok = n2[:, 0] > 0
    safe = torch.where(n2 > 0, n2, torch.ones_like(n2))
    centre = a + (uu * torch.linalg.cross(v, n) + vv * torch.linalg.cross(n, u)) / (2 * safe)
    # inside: barycentric coordinates all >= 0 (areas of the sub-triangles along n)
    inside = ok.clone()
    for p, q in ((b, c), (c, a), (a, b)):
        inside &= (torch.linalg.cross(q - p, centre - p) * n).sum(1) >= 0
    return torch.cat(((a + b + c) / 3, (a + b) / 2, (b + c) / 2, (c + a) / 2, centre[inside]))


def _counts(lo, hi, cells):
    """`(origin [3], h, counts (nx, ny, nz))`: `cells` cells along the box's longest side,
    cubic cells, the grid OFFSET of a cell beyond the box on every side."""
    size = hi - lo
    h = float(size.max()) / cells
    counts = tuple(int(math.ceil(float(s) / h + 2 * OFFSET)) for s in size)
    origin = lo - OFFSET * h
    return origin, h, counts


def _marching_cubes(values, h, origin):
    """Vertices `[V, 3]` (float64, scene units) and faces `[F, 3]` (int64) of F = 0."""
    try:
        from skimage.measure import marching_cubes
    except ImportError:
        raise ImportError("drawing an implicit surface needs scikit-image (pip install 'scikit-image>=0.22' 'numpy<2'; "
                          "inside Blender: into the add-on's torch site-packages)") from None

    vertices, faces, _, _ = marching_cubes(values, level=0.0, spacing=(h, h, h), allow_degenerate=True)
    vertices = torch.as_tensor(vertices, dtype=torch.float64, device=origin.device) + origin
    return vertices, torch.as_tensor(faces.astype(np.int64), device=origin.device)


def contour(function, bounds, error, max_cells=256, project=True):
    """The surface F(p) = 0 inside `bounds`, drawn as triangles within `error` of it.

    function: F(points [m, 3] float64 tensor) -> [m], inside where F < 0; grad F (for the
    normals, the projection and the measure) by torch autograd where F is differentiable in
    the points, else by central differences (`_Field`; `last_report['gradient']` says
    which). bounds: `(lo [3], hi [3])`, the box holding the surface (the grid reaches 0.62 of
    a cell beyond it, so a surface touching the box is still closed; one crossing the box is
    drawn open, cut there). error: the bound on the distance of the drawn
    triangles from the surface (scene units, > 0). max_cells: the finest grid's cells along
    the box's longest side. project: move every vertex onto the surface (Newton steps along
    grad F); False keeps marching cubes' vertices (on the grid's edges, linear in F).

    F is sampled on a grid of cubic cells (START_CELLS along the longest side first),
    triangulated at F = 0 by marching cubes, the vertices projected, and the distance of the
    drawn triangles measured at the vertices, each face's centroid, edge midpoints and
    circumcentre (where inside the face), each point's distance estimated to first order as
    |F| / |grad F|. While that exceeds `error`, the grid is refined (the error of a drawn
    triangle grows as h^2: the next grid aims at it with a 1.2 margin, at least 1.25x finer)
    up to `max_cells`. Returns `Tessellation(vertices [V, 3], faces [F, 3] (right-hand rule:
    outward, towards increasing F), normals grad F / |grad F| [V, 3], error=the measured
    largest distance)`, float64 on the box's device; where `max_cells` is reached first the
    measured error is larger than `error` and the caller reports it. `last_report` holds the
    grids tried, their errors and the time. ValueError where F shows one sign on a 64^3 grid
    (or `max_cells`, if coarser) over the box.
    """
    lo, hi, device = _box(bounds)
    try:
        error = float(error)
    except (TypeError, ValueError):
        raise TypeError(f"error: expected a positive number (scene units), got {type(error).__name__}") from None
    if not (error > 0 and math.isfinite(error)):
        raise ValueError(f"error: expected a positive finite number (scene units), got {error}")
    if isinstance(max_cells, bool) or not isinstance(max_cells, (int, np.integer)) or max_cells < 2:
        raise ValueError(f"max_cells: expected an integer >= 2, got {max_cells!r}")
    start = time.perf_counter()
    field = _Field(function, DIFFERENCE_STEP * float((hi - lo).max()))
    report = {"grids": [], "errors": [], "error_bound": error}
    cells = min(START_CELLS, int(max_cells))
    while True:
        origin, h, counts = _counts(lo, hi, cells)
        values = _grid(field, origin, h, counts, device)
        values[values == 0] = np.finfo(np.float64).tiny  # a sample exactly on the surface counts as outside
        if not (values.min() < 0 < values.max()):
            finest = min(SIGN_CELLS, int(max_cells))
            if cells < finest:
                cells = finest
                continue
            shape = f"{counts[0]}^3" if counts[0] == counts[1] == counts[2] else "x".join(map(str, counts))
            raise ValueError(f"bounds: F does not change sign on a {shape} grid over bounds (lo {lo.tolist()}, "
                             f"hi {hi.tolist()}): F ranges over [{values.min():.3g}, {values.max():.3g}] there, "
                             f"so the box holds no surface F = 0 to draw (or only features finer than a cell)")
        vertices, faces = _marching_cubes(values, h, origin)
        del values
        if project:
            vertices, value, gradient = _project(field, vertices, h)
        else:
            value, gradient = field.both(vertices)
        length = gradient.norm(dim=1, keepdim=True)
        normals = gradient / torch.where(length > 0, length, torch.ones_like(length))
        # Faces towards increasing F: compare the right-hand-rule normals with grad F.
        tri = vertices[faces]
        facing = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        if float((facing * normals[faces].sum(1)).sum()) < 0:
            faces, facing = faces[:, [0, 2, 1]], -facing
        flat = length[:, 0] == 0  # no gradient (a singular point): the faces' own normal there
        if bool(flat.any()):
            summed = torch.zeros_like(vertices).index_add_(0, faces.reshape(-1), facing.repeat_interleave(3, 0))
            normals[flat] = summed[flat] / summed[flat].norm(dim=1, keepdim=True).clamp_min(1e-300)
        samples = _sample_points(vertices, faces)
        measured = float(torch.cat((_distance(value, gradient), _distance(*field.both(samples)))).max())
        report["grids"].append(counts)
        report["errors"].append(measured)
        if measured <= error or cells >= max_cells:
            break
        aim = GROWTH * cells * math.sqrt(measured / error)
        cells = min(int(max_cells), max(int(math.ceil(aim)), int(math.ceil(LEAST_GROWTH * cells))))
    report.update(seconds=time.perf_counter() - start, cells=cells, vertices=int(vertices.shape[0]),
                  faces=int(faces.shape[0]), error=measured, within=measured <= error, gradient=field.method)
    last_report.clear()
    last_report.update(report)
    return Tessellation(vertices.detach(), faces, normals.detach(), error=measured)
