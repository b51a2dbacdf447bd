"""Clear apertures: which points of a surface, in its local (x, y), belong to it.

An aperture is a small value object with `contains(x, y) -> bool [m]`, `radius()` (the
largest distance from the axis it admits, for bounds and drawing), `plate(detail)` (its
own drawing in the plane's (x, y), or None where the plane draws it) and `to()`. With
`outside=True` the aperture is inverted: a stop's plane is the part outside its opening.
`Openings` puts several circles and rectangles in one plane (a stop with several holes).
"""
import math

import torch


class Aperture:
    outside = False

    def contains(self, x, y):
        inside = self._inside(x, y)
        return ~inside if self.outside else inside

    def to(self, dtype=None, device=None):
        return self

    def plate(self, detail=None):
        """`(vertices [V, 2], faces [F, 3])` in the plane's (x, y) where the aperture draws
        itself, else None (the plane draws it: see `Plane.tessellate`)."""
        return None


class Circular(Aperture):
    """Points with `inner <= sqrt(x^2 + y^2) <= radius` (inner > 0: an annulus)."""

    def __init__(self, radius, inner=0.0, outside=False):
        radius, inner = float(radius), float(inner)
        if not radius > 0:
            raise ValueError(f"aperture radius: expected a number > 0, got {radius}")
        if not 0 <= inner < radius:
            raise ValueError(f"aperture inner radius: expected 0 <= inner < {radius}, got {inner}")
        self.r, self.inner, self.outside = radius, inner, bool(outside)

    def _inside(self, x, y):
        r2 = torch.addcmul(x * x, y, y)
        inside = r2 <= self.r * self.r
        return inside & (r2 >= self.inner * self.inner) if self.inner > 0 else inside

    def radius(self):
        return self.r

    def __repr__(self):
        return f"Circular({self.r:g}{f', inner={self.inner:g}' if self.inner else ''}{', outside' if self.outside else ''})"


class Rectangular(Aperture):
    """Points with `|x| <= width / 2` and `|y| <= height / 2`."""

    def __init__(self, width, height, outside=False):
        width, height = float(width), float(height)
        if not (width > 0 and height > 0):
            raise ValueError(f"aperture size: expected two numbers > 0, got [{width}, {height}]")
        self.width, self.height, self.outside = width, height, bool(outside)

    def _inside(self, x, y):
        return (x.abs() <= self.width / 2) & (y.abs() <= self.height / 2)

    def radius(self):
        return 0.5 * (self.width ** 2 + self.height ** 2) ** 0.5

    def __repr__(self):
        return f"Rectangular({self.width:g}, {self.height:g}{', outside' if self.outside else ''})"


class Openings(Aperture):
    """Several openings in one plane: `openings` is a list of `(shape, (cx, cy))`, each
    shape a `Circular` (no inner radius) or a `Rectangular` opening (not inverted) centred
    at (cx, cy) of the plane's frame. A point is inside where it is inside any of them;
    with `outside=True` (a stop) the plane is everything else. Openings may touch but not
    overlap (ValueError naming them: `openings[0] and openings[1] overlap`)."""

    def __init__(self, openings, outside=False):
        if not isinstance(openings, (list, tuple)) or not openings:
            raise ValueError(f"openings: expected a non-empty list of (shape, (x, y)) pairs, got {openings!r}")
        placed = []
        for i, item in enumerate(openings):
            try:
                shape, (cx, cy) = item
                cx, cy = float(cx), float(cy)
            except (TypeError, ValueError):
                raise ValueError(f"openings[{i}]: expected a (shape, (x, y)) pair, got {item!r}") from None
            if not (math.isfinite(cx) and math.isfinite(cy)):
                raise ValueError(f"openings[{i}].center: expected two finite numbers, got [{cx}, {cy}]")
            circle = isinstance(shape, Circular) and shape.inner == 0
            if not (circle or isinstance(shape, Rectangular)) or shape.outside:
                raise ValueError(f"openings[{i}]: expected a Circular (no inner radius) or a Rectangular opening "
                                 f"(not inverted), got {shape!r}")
            placed.append((shape, (cx, cy)))
        for i in range(len(placed)):
            for j in range(i):
                if _overlap(placed[j], placed[i]):
                    raise ValueError(f"openings[{j}] and openings[{i}] overlap: {_text(placed[j])} and {_text(placed[i])}")
        self.openings, self.outside = placed, bool(outside)

    def _inside(self, x, y):
        inside = None
        for shape, (cx, cy) in self.openings:
            here = shape._inside(x - cx, y - cy)
            inside = here if inside is None else inside | here
        return inside

    def radius(self):
        return max(math.hypot(cx, cy) + shape.radius() for shape, (cx, cy) in self.openings)

    def boxes(self):
        """Each opening's bounding box `(x0, x1, y0, y1)` (a circle's: its square)."""
        out = []
        for shape, (cx, cy) in self.openings:
            a, b = _half(shape)
            out.append((cx - a, cx + a, cy - b, cy + b))
        return out

    def plate(self, detail=None):
        """A plate with the openings as exact holes (`core.geometry.plate_with_holes`): a
        square of side `detail`, by default twice the largest extent of the openings on
        either side of the centre (the single-opening stops' plates: twice their
        opening), never smaller than the openings' boxes. Circles get 64 segments."""
        from ..geometry import plate_with_holes

        boxes = self.boxes()
        reach = max(max(abs(v) for v in b) for b in boxes)
        half = 2 * reach if not detail else max(float(detail) / 2, reach)
        rectangles, circles, names, later = [], [], [], []
        for i, (b, (shape, (cx, cy))) in enumerate(zip(boxes, self.openings)):
            if isinstance(shape, Circular):
                circles.append((cx, cy, shape.r))
                later.append(f"openings[{i}]")
            else:
                rectangles.append(b)
                names.append(f"openings[{i}]")
        return plate_with_holes(half, half, rectangles, circles, segments=64, names=names + later)

    def __repr__(self):
        return f"Openings([{', '.join(_text(p) for p in self.openings)}]{', outside' if self.outside else ''})"


def _half(shape):
    """Half the width and height of an opening's bounding box."""
    if isinstance(shape, Circular):
        return shape.r, shape.r
    return shape.width / 2, shape.height / 2


def _text(placed):
    shape, (cx, cy) = placed
    what = f"diameter {2 * shape.r:g}" if isinstance(shape, Circular) else f"size [{shape.width:g}, {shape.height:g}]"
    return f"{what} at [{cx:g}, {cy:g}]"


def _overlap(a, b):
    """Whether two placed openings share an area (touching is not overlapping)."""
    (sa, (ax, ay)), (sb, (bx, by)) = a, b
    ca, cb = isinstance(sa, Circular), isinstance(sb, Circular)
    if ca and cb:
        return math.hypot(ax - bx, ay - by) < sa.r + sb.r
    if not ca and not cb:
        return abs(ax - bx) < (sa.width + sb.width) / 2 and abs(ay - by) < (sa.height + sb.height) / 2
    (circle, (px, py)), (box, (qx, qy)) = (a, b) if ca else (b, a)
    w, h = box.width / 2, box.height / 2
    dx = max(abs(px - qx) - w, 0.0)
    dy = max(abs(py - qy) - h, 0.0)
    return math.hypot(dx, dy) < circle.r
