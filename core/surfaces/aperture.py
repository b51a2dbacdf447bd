"""Clear apertures: which points of a surface, in its local (x, y), belong to it.

An aperture is a small value object with `contains(x, y) -> bool [m]`, `radius()` (the
largest distance from the axis it admits, for bounds and drawing) and `to()`. With
`outside=True` the aperture is inverted: a stop's plane is the part outside its opening.
"""
import torch


class Aperture:
    outside = False

    def contains(self, x, y):
        inside = self._inside(x, y)
        return ~inside if self.outside else inside

    def to(self, dtype=None, device=None):
        return self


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
