"""Pure geometry shared by the core and the Blender bridge: frames, rectangles, prisms,
icospheres and solids of revolution. Torch only; float64 unless told otherwise."""
import bisect
import math

import torch

from . import _checks, kernels


def orthonormal_frame(normal, up=None):
    """Unit (right, up, normal) for a plane normal; `up` is a hint for the image's up direction.

    `right = up x normal`, so (right, up) read as x to the right and y up when seen from
    the side the normal points to."""
    n = kernels.normalize(normal)
    if up is None:
        up = torch.tensor([0.0, 1.0, 0.0], dtype=n.dtype, device=n.device)
        if abs(float(kernels.dot(up, n).detach())) > 0.99:
            up = torch.tensor([0.0, 0.0, 1.0], dtype=n.dtype, device=n.device) if abs(float(n[2])) < 0.99 else torch.tensor([1.0, 0.0, 0.0], dtype=n.dtype, device=n.device)
    up = up.to(n.dtype)
    right = torch.linalg.cross(up, n)
    if float(kernels.safe_norm(right).detach()) == 0:
        raise ValueError("up: expected a direction not parallel to the normal")
    right = kernels.normalize(right)
    return right, torch.linalg.cross(n, right), n


def rectangle_corners(center, normal, size, up=None):
    """The four corners `[4, 3]` of a `size = (width, height)` rectangle: bottom-left,
    bottom-right, top-right, top-left, counter-clockwise seen from the side `normal`
    points to, framed by `orthonormal_frame` (right = up x normal). Differentiable."""
    center = _checks.points(center, "center")[0]
    normal = _checks.points(normal, "normal", like=center)[0]
    up = None if up is None else _checks.points(up, "up", like=center)[0]
    size = _checks.as_tensor(size, "size", like=center).reshape(-1).expand(2)
    right, upv, _ = orthonormal_frame(normal, up)
    r, u = right * (size[0] / 2), upv * (size[1] / 2)
    return torch.stack((center - r - u, center + r - u, center + r + u, center - r + u))


def rectangle_triangles(center, normal, size, up=None):
    """Two triangles `[2, 3, 3]` for a rectangle, wound so that their normal is `normal`."""
    a, b, c, d = rectangle_corners(_checks.geometry(center, "center"), normal, size, up)
    return torch.stack((torch.stack((a, b, c)), torch.stack((a, c, d))))


def prism_triangles(center, side, length, axis=(0.0, 1.0, 0.0), up=(0.0, 0.0, 1.0)):
    """A closed equilateral triangular prism `[8, 3, 3]`, outward normals.

    The triangle's edge is `side`, the prism runs `length` along `axis`, one apex points
    along `up` (which must not be parallel to `axis`).
    """
    c = _checks.points(_checks.geometry(center, "center"), "center")[0]
    a = _checks.points(axis, "axis", like=c)[0]
    right, upv, n = orthonormal_frame(a, _checks.points(up, "up", like=c)[0])
    radius = side / math.sqrt(3.0)
    corners = [c + radius * (math.cos(t) * right + math.sin(t) * upv) for t in (math.pi / 2, math.pi / 2 + 2 * math.pi / 3, math.pi / 2 + 4 * math.pi / 3)]
    half = n * length / 2
    front = [p + half for p in corners]
    back = [p - half for p in corners]
    tris = [(front[0], front[1], front[2]), (back[0], back[2], back[1])]
    for i in range(3):
        j = (i + 1) % 3
        tris += [(back[i], back[j], front[j]), (back[i], front[j], front[i])]
    tris = torch.stack([torch.stack(t) for t in tris])
    # Orient every face outward (away from the centre).
    normals = torch.linalg.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    outward = ((tris.mean(1) - c) * normals).sum(-1) > 0
    return torch.where(outward[:, None, None], tris, tris[:, [0, 2, 1]])


def icosphere(subdivisions=0, radius=1.0, dtype=None, device=None):
    """A geodesic sphere: an icosahedron whose faces are split in four `subdivisions`
    times, every vertex projected onto the sphere. Returns `(vertices [V, 3], faces [F, 3])`
    with `F = 20 * 4**subdivisions`, faces wound counter-clockwise seen from outside
    (normals by the right-hand rule point outward)."""
    dtype = dtype or torch.get_default_dtype()
    g = (1.0 + 5.0 ** 0.5) / 2.0
    v = torch.tensor([[-1, g, 0], [1, g, 0], [-1, -g, 0], [1, -g, 0], [0, -1, g], [0, 1, g], [0, -1, -g], [0, 1, -g],
                      [g, 0, -1], [g, 0, 1], [-g, 0, -1], [-g, 0, 1]], dtype=torch.float64, device=device)
    f = torch.tensor([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4], [11, 10, 2],
                      [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5],
                      [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]], device=device)
    v = v / v.norm(dim=1, keepdim=True)
    for _ in range(int(subdivisions)):
        edges = torch.cat((f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]])).sort(dim=1).values
        unique, inverse = torch.unique(edges, dim=0, return_inverse=True)
        middle = v[unique[:, 0]] + v[unique[:, 1]]
        middle = middle / middle.norm(dim=1, keepdim=True)
        m = inverse.reshape(3, -1).T + v.shape[0]
        v = torch.cat((v, middle))
        a, b, c = f.T
        ab, bc, ca = m.T
        f = torch.cat((torch.stack((a, ab, ca), 1), torch.stack((b, bc, ab), 1),
                       torch.stack((c, ca, bc), 1), torch.stack((ab, bc, ca), 1)))
    return (v * radius).to(dtype), f



def revolve(profile, normals=None, segments=128):
    """A surface of revolution about the local z axis: `(vertices [V, 3], faces [F, 3],
    normals [V, 3] or None)` in float64.

    profile `[P, 2]`: (r, z) points in order, r >= 0; a point with r = 0 becomes one
    vertex on the axis, the others a ring of `segments` vertices. The faces' normals (by
    the right-hand rule) point to the left of the profile's direction in the (r, z)
    plane: a profile running outward in r at fixed z faces +z. normals `[P, 2]`: the
    profile's unit normals (n_r, n_z) at its points, revolved with it (smooth shading).
    A point given twice in a row makes a crease: one ring for each of its two normals."""
    profile = torch.as_tensor(profile, dtype=torch.float64)
    phi = torch.arange(segments, dtype=torch.float64) * (2 * math.pi / segments)
    cos, sin = torch.cos(phi), torch.sin(phi)
    rings, vertices, vertex_normals, offset = [], [], [], 0
    for i in range(profile.shape[0]):
        r, z = float(profile[i, 0]), float(profile[i, 1])
        nr, nz = (0.0, 0.0) if normals is None else (float(normals[i][0]), float(normals[i][1]))
        if r == 0.0:
            vertices.append(torch.tensor([[0.0, 0.0, z]], dtype=torch.float64))
            vertex_normals.append(torch.tensor([[0.0, 0.0, nz]], dtype=torch.float64))
            rings.append(torch.full((segments,), offset, dtype=torch.long))
            offset += 1
        else:
            vertices.append(torch.stack((r * cos, r * sin, torch.full_like(cos, z)), -1))
            vertex_normals.append(torch.stack((nr * cos, nr * sin, torch.full_like(cos, nz)), -1))
            rings.append(torch.arange(offset, offset + segments))
            offset += segments
    faces = []
    for i, (a, b) in enumerate(zip(rings[:-1], rings[1:])):
        if bool((profile[i] == profile[i + 1]).all()):
            continue  # a repeated point is a crease (two normals), not a band
        a1, b1 = a.roll(-1), b.roll(-1)
        for tri in (torch.stack((a, b1, a1), 1), torch.stack((a, b, b1), 1)):
            keep = (tri[:, 0] != tri[:, 1]) & (tri[:, 1] != tri[:, 2]) & (tri[:, 0] != tri[:, 2])
            faces.append(tri[keep])
    return torch.cat(vertices), torch.cat(faces), (torch.cat(vertex_normals) if normals is not None else None)


def plate_with_holes(half_width, half_height, rectangles=(), circles=(), segments=64, names=None):
    """A flat `2 half_width x 2 half_height` plate centred at the origin of the (x, y) plane
    with exact holes: `(vertices [V, 2], faces [F, 3])` in float64, every triangle wound
    counter-clockwise (its normal +z) and no two overlapping.

    rectangles: `(x0, x1, y0, y1)` boxes; circles: `(cx, cy, r)`. Holes may touch but
    not overlap, and each circle's bounding square must overlap no other hole or square
    (ValueError naming them: `names`, in the order of `rectangles + circles`, default
    `holes[i]`).

    The plate is a non-uniform grid whose lines are the plate's and every hole's edges
    (a circle counting as its bounding square); the cells outside every box are kept. Each
    circle's square minus its disc is a ring of quads between `segments` points on the
    circle (a multiple of 8: the square's corners are among them) and the points of the
    square at the same angles, plus the grid's own lines where they meet the square. A
    cell with such points on its edges is a fan about its centre: no vertex of one
    triangle lies inside another's edge (no T-junctions)."""
    segments = int(segments)
    if segments < 8 or segments % 8:
        raise ValueError(f"segments: expected a multiple of 8 (>= 8), got {segments}")
    X, Y = float(half_width), float(half_height)
    boxes = [tuple(float(v) for v in b) for b in rectangles]
    circles = [tuple(float(v) for v in c) for c in circles]
    squares = [(cx - r, cx + r, cy - r, cy + r) for cx, cy, r in circles]
    every = boxes + squares
    names = [f"holes[{i}]" for i in range(len(every))] if names is None else list(names)
    for i, a in enumerate(every):
        if not (a[0] < a[1] and a[2] < a[3]):
            raise ValueError(f"{names[i]}: expected a box with x0 < x1 and y0 < y1, got {list(a)}")
        if a[0] < -X or a[1] > X or a[2] < -Y or a[3] > Y:
            raise ValueError(f"{names[i]}: {list(a)} reaches beyond the plate (+-{X:g}, +-{Y:g})")
        for j in range(i):
            b = every[j]
            if a[0] < b[1] and b[0] < a[1] and a[2] < b[3] and b[2] < a[3]:
                raise ValueError(f"{names[j]} and {names[i]}: cannot be drawn: a circle is drawn as a ring in its bounding "
                                 "square, which must be clear of the other openings and their squares")
    # Edges within rounding of each other (0.3 + 1.0 and 1.4 - 0.1) are one grid line: no
    # sliver cells between them.
    tolerance = 1e-9 * max(X, Y)
    snap_x = _snap([-X, X, *(v for b in every for v in b[:2])], tolerance)
    snap_y = _snap([-Y, Y, *(v for b in every for v in b[2:])], tolerance)
    every = [(snap_x[b[0]], snap_x[b[1]], snap_y[b[2]], snap_y[b[3]]) for b in every]
    squares = every[len(boxes):]
    xs, ys = sorted(set(snap_x.values())), sorted(set(snap_y.values()))
    nx, ny = len(xs), len(ys)
    ix, iy = {x: i for i, x in enumerate(xs)}, {y: j for j, y in enumerate(ys)}
    extra = {}  # points off the grid (the rings' own points, the circles' points) -> id after the grid's

    def vertex(x, y):
        """The id of a point: grid point (i, j) is i * ny + j, the others follow."""
        if x in ix and y in iy:
            return ix[x] * ny + iy[y]
        if (x, y) not in extra:
            extra[(x, y)] = nx * ny + len(extra)
        return extra[(x, y)]

    # Each circle's ring: its own points at `segments` angles (corners included) and the
    # grid lines crossing its square's sides, in order of angle about the centre.
    on_edge = {}  # (axis, value) -> the coordinates along that grid line of the ring points on it
    special = set()  # the cells with ring points inside their edges: fans
    rings = []
    angles = [2 * math.pi * k / segments for k in range(segments)]
    sets = []
    for (cx, cy, r), (x0, x1, y0, y1) in zip(circles, squares):
        found = set()
        for t in angles:
            c, s = math.cos(t), math.sin(t)
            m = max(abs(c), abs(s))
            k = round(t / (math.pi / 4))
            if abs(t - k * math.pi / 4) < 1e-12 and k % 2:  # a corner: exactly the square's own
                found.add((x1 if c > 0 else x0, y1 if s > 0 else y0))
            elif abs(c) >= abs(s):
                found.add((x1 if c > 0 else x0, _nearest(ys, cy + r * s / m, tolerance)))
            else:
                found.add((_nearest(xs, cx + r * c / m, tolerance), y1 if s > 0 else y0))
        for x in xs:
            if x0 < x < x1:
                found.update(((x, y0), (x, y1)))
        for y in ys:
            if y0 < y < y1:
                found.update(((x0, y), (x1, y)))
        sets.append(found)
        for x, y in found:
            if x in (x0, x1) and y not in iy:
                on_edge.setdefault(("x", x), set()).add(y)
            if y in (y0, y1) and x not in ix:
                on_edge.setdefault(("y", y), set()).add(x)
    for (cx, cy, r), (x0, x1, y0, y1), found in zip(circles, squares, sets):
        # the points of squares that share a side with this one: on its ring too
        for x in (x0, x1):
            found.update((x, y) for y in on_edge.get(("x", x), ()) if y0 < y < y1)
        for y in (y0, y1):
            found.update((x, y) for x in on_edge.get(("y", y), ()) if x0 < x < x1)
        rings.append((cx, cy, r, sorted(found, key=lambda p: math.atan2(p[1] - cy, p[0] - cx) % (2 * math.pi))))
    for (axis, value), along in on_edge.items():
        for u in along:
            if axis == "x":
                j = bisect.bisect_left(ys, u) - 1
                special.update((i, j) for i in (ix[value] - 1, ix[value]) if 0 <= i < nx - 1)
            else:
                i = bisect.bisect_left(xs, u) - 1
                special.update((i, j) for j in (iy[value] - 1, iy[value]) if 0 <= j < ny - 1)
    covered = torch.zeros(nx - 1, ny - 1, dtype=torch.bool)
    for b in every:
        covered[ix[b[0]]:ix[b[1]], iy[b[2]]:iy[b[3]]] = True
    fans = torch.zeros_like(covered)
    for i, j in special:
        fans[i, j] = True
    # the plain cells: two triangles each, all at once
    i, j = (~covered & ~fans).nonzero().unbind(1)
    v00, v10, v11, v01 = i * ny + j, (i + 1) * ny + j, (i + 1) * ny + j + 1, i * ny + j + 1
    faces = [torch.stack((v00, v10, v11), 1), torch.stack((v00, v11, v01), 1)]
    more = []
    for i, j in sorted(special):
        if covered[i, j]:
            continue
        a0, a1, b0, b1 = xs[i], xs[i + 1], ys[j], ys[j + 1]
        # the cell's boundary, counter-clockwise, with the ring points inside its edges
        bottom = sorted(x for x in on_edge.get(("y", b0), ()) if a0 < x < a1)
        right = sorted(y for y in on_edge.get(("x", a1), ()) if b0 < y < b1)
        top = sorted((x for x in on_edge.get(("y", b1), ()) if a0 < x < a1), reverse=True)
        left = sorted((y for y in on_edge.get(("x", a0), ()) if b0 < y < b1), reverse=True)
        loop = ([(a0, b0)] + [(x, b0) for x in bottom] + [(a1, b0)] + [(a1, y) for y in right] + [(a1, b1)]
                + [(x, b1) for x in top] + [(a0, b1)] + [(a0, y) for y in left])
        ids = [vertex(*p) for p in loop]
        centre = vertex(0.5 * (a0 + a1), 0.5 * (b0 + b1))
        more += [(centre, ids[k], ids[(k + 1) % len(ids)]) for k in range(len(ids))]
    for cx, cy, r, ordered in rings:
        inner = []
        for x, y in ordered:
            dx, dy = x - cx, y - cy
            length = math.hypot(dx, dy)
            px, py = cx + r * dx / length, cy + r * dy / length
            if math.hypot(px - x, py - y) <= tolerance:  # where the circle touches its square
                px, py = x, y
            inner.append(vertex(px, py))
        outer = [vertex(x, y) for x, y in ordered]
        n = len(ordered)
        for k in range(n):
            q = (k + 1) % n
            # where the circle touches its square (0, 90, 180, 270 degrees) a quad is a triangle
            more += [t for t in ((inner[k], outer[k], outer[q]), (inner[k], outer[q], inner[q])) if len(set(t)) == 3]
    faces = torch.cat(faces + [torch.tensor(more, dtype=torch.long).reshape(-1, 3)])
    grid = torch.stack((torch.tensor(xs, dtype=torch.float64).repeat_interleave(ny), torch.tensor(ys, dtype=torch.float64).repeat(nx)), 1)
    points = torch.cat((grid, torch.tensor(list(extra), dtype=torch.float64).reshape(-1, 2)))
    used, faces = torch.unique(faces, return_inverse=True)  # the grid points inside holes are left out
    return points[used], faces


def _snap(values, tolerance):
    """Each value -> the smallest of the run of sorted values within `tolerance` of their
    neighbours that it belongs to."""
    out, first, last = {}, None, None
    for v in sorted(values):
        if last is None or v - last > tolerance:
            first = v
        out[v] = first
        last = v
    return out


def _nearest(lines, value, tolerance):
    """`value`, or the grid line within `tolerance` of it (one point, not two a rounding apart)."""
    k = bisect.bisect_left(lines, value)
    for line in lines[max(k - 1, 0):k + 1]:
        if abs(line - value) <= tolerance:
            return line
    return value
