"""Surfaces: every shape rays can hit, behind one interface (`Surface`, see base.py).

    sphere.py     Sphere: a whole sphere in closed form
    plane.py      Plane: infinite, or bounded by an aperture (windows, stops)
    sag.py        Sag: surfaces of revolution of optical design (sphere cap, conic, even asphere)
    cylinder.py   Cylinder: a finite tube (a lens's edge)
    mesh.py       Mesh (Embree or torch BVH search), Triangles (exhaustive)
    triangles.py  the one differentiable second phase of every triangle search
    aperture.py   clear apertures: Circular (and annular), Rectangular, Openings (several), inverted for stops
    implicit.py   Implicit: F(p; params) = 0 for any torch function; torus, superellipsoid, gyroid
    parametric.py Parametric: S(u, v; params) over a rectangle; revolution, zernike
    heightfield.py Heightfield: z = h(x, y), a bicubic B-spline of trainable control heights
    march.py      the root search along rays the implicit surface and the height field share
    contour.py    marching cubes (scikit-image) for drawing implicit surfaces to an error bound
"""
from .aperture import Aperture, Circular, Openings, Rectangular
from .base import Surface, Tessellation, make_hit
from .heightfield import Heightfield
from .implicit import Implicit
from .mesh import Mesh, Triangles
from .parametric import Parametric
from .plane import Plane
from .sphere import Sphere

__all__ = ["Surface", "Tessellation", "make_hit", "Aperture", "Circular", "Rectangular", "Openings",
           "Sphere", "Plane", "Mesh", "Triangles", "Implicit", "Parametric", "Heightfield"]
