"""odak-blender's torch raytracing core. It never imports Blender.

`core.raytracing` and `core.tools` carry the Odak chapter's functions under Odak's
names; `core.Rays`, `core.Hit` and the surfaces are the structured API under them.
"""
from . import kernels, raytracing, tools
from .ray import Hit, Rays
from .surfaces import Plane, Sphere, Triangles

__all__ = ["kernels", "raytracing", "tools", "Rays", "Hit", "Sphere", "Plane", "Triangles"]

from .mesh import Mesh  # noqa: E402
from .camera import PinholeCamera  # noqa: E402

__all__ += ["Mesh", "PinholeCamera"]
