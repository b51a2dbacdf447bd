"""Surfaces: every shape rays can hit, behind one interface (`Surface`, see base.py).

    sphere.py     Sphere: a whole sphere in closed form
    plane.py      Plane: infinite, or bounded by an aperture (windows, stops)
    sag.py        Sag: surfaces of revolution of optical design (sphere cap, conic, even asphere)
    cylinder.py   Cylinder: a finite tube (a lens's edge)
    mesh.py       Mesh (Embree or torch BVH search), Triangles (exhaustive)
    triangles.py  the one differentiable second phase of every triangle search
    aperture.py   clear apertures: Circular (and annular), Rectangular, inverted for stops
"""
from .aperture import Aperture, Circular, Rectangular
from .base import Surface, Tessellation, make_hit
from .mesh import Mesh, Triangles
from .plane import Plane
from .sphere import Sphere

__all__ = ["Surface", "Tessellation", "make_hit", "Aperture", "Circular", "Rectangular",
           "Sphere", "Plane", "Mesh", "Triangles"]
