"""The bpy bridge: core objects become Blender datablocks, Blender meshes become core meshes.

`from odak_blender import blender` imports bpy (Blender 5.0 as a Python module, or the
`bpy` of Blender's own Python: the same functions run in both). Everything is built with
`bpy.data` (no operators, no selection or context juggling), bulk data through
`foreach_set` on float32 / int32 arrays.

    scene:     empty_scene, set_background, add_light, add_camera, camera_frame, camera_matrix_world
    geometry:  add_segments, add_paths, add_rays, add_ray_paths, add_mesh, add_sphere,
               add_plane, add_planar_mesh, add_triangles, add_core_mesh, add_points,
               add_detector, add_surface
    way back:  mesh_from_object, triangles_from_object, core_mesh_from_object
    materials: glass_material, mirror_material, diffuse_material, emission_material,
               material_for_element, ior_of
    files:     render, save_blend, open_blend, read_image, image_pixels, atomic_path
    colours:   wavelength_to_rgb, power_to_rgb
"""
import bpy  # noqa: F401  (this package is the Blender half; importing it means Blender)

from ._camera import add_camera, camera_frame, camera_matrix_world
from ._color import power_to_rgb, wavelength_to_rgb
from ._geometry import (COLOR_ATTRIBUTE, VALUE_ATTRIBUTE, add_core_mesh, add_detector, add_mesh, add_paths,
                        add_planar_mesh, add_plane, add_points, add_ray_paths, add_rays, add_segments, add_sphere,
                        add_triangles, core_mesh_from_object, image_pixels, mesh_from_object, quad_mesh, rectangle,
                        sphere_geometry, triangles_from_object)
from ._io import atomic_path, configure_cycles, open_blend, read_image, render, save_blend
from ._materials import (diffuse_material, emission_material, glass_material, ior_of, material_for_element,
                         mirror_material)
from ._scene import add_light, empty_scene, set_background


def add_surface(surface, name=None, material=None, collection=None, **options):
    """Any core surface as a Blender object, by its type: `Sphere` -> `add_sphere`,
    `Plane` -> `add_plane`, `Detector` -> `add_detector`, `planar_mesh` -> `add_planar_mesh`,
    a mesh (`vertices`, `faces`) -> `add_core_mesh`, `Triangles` -> `add_triangles`.
    Extra keywords go to that function. Returns the object."""
    kind = type(surface).__name__
    named = {} if name is None else {"name": name}
    if kind == "Detector":
        return add_detector(surface, collection=collection, **named, **options)
    if hasattr(surface, "radius") and hasattr(surface, "center"):
        return add_sphere(surface, material=material, collection=collection, **named, **options)
    if kind == "Plane" or (hasattr(surface, "point") and hasattr(surface, "normal")):
        return add_plane(surface, material=material, collection=collection, **named, **options)
    if hasattr(surface, "get_triangles"):
        return add_planar_mesh(surface, material=material, collection=collection, **named, **options)
    if hasattr(surface, "vertices") and hasattr(surface, "faces"):
        return add_core_mesh(surface, material=material, collection=collection, **named, **options)
    if hasattr(surface, "triangles"):
        return add_triangles(surface, material=material, collection=collection, **named, **options)
    raise TypeError(f"surface: expected a core Sphere, Plane, Detector, Mesh, planar_mesh or Triangles, got {kind}")


__all__ = [
    "empty_scene", "set_background", "add_light", "add_camera", "camera_frame", "camera_matrix_world",
    "add_segments", "add_paths", "add_rays", "add_ray_paths", "add_mesh", "add_sphere", "add_plane",
    "add_planar_mesh", "add_triangles", "add_core_mesh", "add_points", "add_detector", "add_surface",
    "mesh_from_object", "triangles_from_object", "core_mesh_from_object", "quad_mesh",
    "glass_material", "mirror_material", "diffuse_material", "emission_material", "material_for_element", "ior_of",
    "render", "save_blend", "open_blend", "read_image", "image_pixels", "atomic_path", "configure_cycles",
    "wavelength_to_rgb", "power_to_rgb", "rectangle", "sphere_geometry", "COLOR_ATTRIBUTE", "VALUE_ATTRIBUTE",
]
