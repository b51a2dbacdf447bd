"""odak-blender's torch raytracing core. It never imports Blender.

`core.raytracing` and `core.tools` carry the Odak chapter's functions under Odak's
names; `core.Rays`, `core.Hit`, the surfaces and the elements are the structured API under them.
"""
from . import kernels, raytracing, tools
from .camera import PinholeCamera
from .ray import Hit, Rays
from .surfaces import Heightfield, Implicit, Mesh, Parametric, Plane, Sphere, Surface, Triangles

__all__ = ["kernels", "raytracing", "tools", "Rays", "Hit", "Surface", "Sphere", "Plane", "Triangles", "Mesh",
           "Implicit", "Parametric", "Heightfield", "PinholeCamera"]
