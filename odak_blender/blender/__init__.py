"""The bpy bridge: core objects become Blender datablocks, Blender meshes become core meshes.

`from odak_blender import blender` imports bpy (Blender 5.0 as a Python module, or the
`bpy` of Blender's own Python: the same functions run in both). Everything is built with
`bpy.data` (no operators, no selection or context juggling), bulk data through
`foreach_set` on float32 / int32 arrays.

    scene:     empty_scene, set_background, add_light, add_camera, camera_frame, camera_matrix_world
    geometry:  add_segments, add_paths, add_rays, add_ray_paths, add_mesh, add_sphere,
               add_plane, add_planar_mesh, add_tessellated, add_pieces, add_points,
               add_detector, add_surface (any core surface, from its tessellate()),
               add_element (a core element, from its drawables()), weld
    way back:  mesh_from_object, triangles_from_object, core_mesh_from_object
    materials: glass_material, mirror_material, diffuse_material, emission_material,
               material_for_element, ior_of
    files:     render, save_blend, open_blend, read_image, image_pixels, atomic_path
    colours:   wavelength_to_rgb, power_to_rgb
"""
import bpy  # noqa: F401  (this package is the Blender half; importing it means Blender)

from ._camera import add_camera, camera_frame, camera_matrix_world
from ._color import power_to_rgb, wavelength_to_rgb
from ._geometry import (COLOR_ATTRIBUTE, VALUE_ATTRIBUTE, add_detector, add_mesh, add_paths, add_pieces,
                        add_planar_mesh, add_plane, add_points, add_ray_paths, add_rays, add_segments, add_sphere,
                        add_tessellated, core_mesh_from_object, image_pixels, mesh_from_object, quad_mesh, rectangle,
                        sphere_geometry, triangles_from_object, weld)
from ._io import atomic_path, configure_cycles, open_blend, read_image, render, save_blend
from ._materials import (diffuse_material, emission_material, glass_material, ior_of, material_for_element,
                         mirror_material)
from ._scene import add_light, empty_scene, set_background


def add_surface(surface, name=None, material=None, collection=None, detail=None):
    """Any core surface as a Blender mesh object, drawn from its own `tessellate(detail)`:
    smooth shading where the surface is smooth. `detail` goes to `tessellate` (for an
    infinite plane the square's side; for a sphere the icosphere level). A surface drawn to an
    error bound (implicit, parametric, height field) gives its measured error, which lands in
    `obj['odak_drawn_error']`. Returns the object."""
    from core.raytracing import planar_mesh
    from core.surfaces import Surface

    if not isinstance(surface, (Surface, planar_mesh)):
        raise TypeError(f"surface: expected a core surface (core.surfaces.Surface) or a planar_mesh, got {type(surface).__name__}")
    return add_tessellated(surface, name=name or surface.kind, material=material,
                           collection=collection, detail=detail)


def add_element(element, collection=None, detail=None):
    """A core element (`core.elements.Element`, `Lens`, `Stop`, ...) as Blender objects, one
    per piece of its `drawables(detail)`: each named by the piece, welded into one closed
    manifold where the piece is a solid (a lens: one per glass), with its glass material
    (the index at 587.6 nm, the element's `color` as a tint) where the piece carries a
    material, else the element's own (mirror, dark absorber). A piece whose Tessellation
    carries its measured `error` keeps it as `obj['odak_drawn_error']`. Returns the objects."""
    color = element.color
    tint = {} if color is None else {"color": color}
    objects = []
    for name, medium, tessellation in element.drawables(detail):
        material = (glass_material(medium, name=f"{name} material", **tint) if medium is not None
                    else material_for_element(element, name=f"{name} material"))
        obj = add_tessellated(tessellation, name=name, material=material, collection=collection, kind="element")
        obj["odak_element"] = element.name
        objects.append(obj)
    return objects


__all__ = [
    "empty_scene", "set_background", "add_light", "add_camera", "camera_frame", "camera_matrix_world",
    "add_segments", "add_paths", "add_rays", "add_ray_paths", "add_mesh", "add_sphere", "add_plane",
    "add_planar_mesh", "add_tessellated", "add_pieces", "add_points", "add_detector", "add_surface", "add_element", "weld",
    "mesh_from_object", "triangles_from_object", "core_mesh_from_object", "quad_mesh",
    "glass_material", "mirror_material", "diffuse_material", "emission_material", "material_for_element", "ior_of",
    "render", "save_blend", "open_blend", "read_image", "image_pixels", "atomic_path", "configure_cycles",
    "wavelength_to_rgb", "power_to_rgb", "rectangle", "sphere_geometry", "COLOR_ATTRIBUTE", "VALUE_ATTRIBUTE",
]
