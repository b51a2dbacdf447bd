"""What a trace leaves in the Blender scene: one object of ray paths, and the detector's image."""
import bpy
import numpy as np

IMAGE_KEY = "odak_image"      # obj[IMAGE_KEY]: the name of the detector object's image
RAYS_NAME = "Odak rays"


def remove_rays(scene):
    """Delete the scene's drawn-rays object with its curves and material; True if there was one."""
    obj = scene.odak.rays_object
    if obj is None:
        return False
    data = obj.data
    materials = [m for m in getattr(data, "materials", ()) if m is not None]
    scene.odak.rays_object = None
    bpy.data.objects.remove(obj)
    if data is not None and data.users == 0:
        bpy.data.hair_curves.remove(data)
    for material in materials:
        if material.users == 0:
            bpy.data.materials.remove(material)
    return True


def replace_rays(context, stack, paths):
    """Draw `paths` (`core.scene.Paths`) as one Curves object, replacing the last one. Returns it, or None
    where there is nothing to draw."""
    scene = context.scene
    remove_rays(scene)
    if paths is None or len(paths) == 0:
        return None
    wavelengths = paths.wavelength
    several = wavelengths is not None and np.unique(wavelengths[:4096].detach().cpu().numpy().round(3)).size > 1
    obj = stack.blender.add_ray_paths(paths, name=RAYS_NAME, color_by="wavelength" if several else "power",
                                      radius=float(scene.odak.ray_radius), collection=scene.collection)
    scene.odak.rays_object = obj
    return obj


def detector_image(obj):
    """The detector object's image (a bpy Image), or None before its first trace or detector."""
    name = obj.get(IMAGE_KEY)
    return bpy.data.images.get(name) if isinstance(name, str) else None


def _ensure_uvs(mesh):
    """A UV map spanning the mesh's local XY bounding box (u along +X, v along +Y), where it has none."""
    if mesh.uv_layers.active is not None or len(mesh.loops) == 0:
        return
    count = len(mesh.vertices)
    co = np.empty(count * 3, dtype=np.float32)
    mesh.vertices.foreach_get("co", co)
    co = co.reshape(count, 3)[:, :2]
    low, span = co.min(axis=0), np.ptp(co, axis=0)
    span[span == 0] = 1.0
    loops = np.empty(len(mesh.loops), dtype=np.int32)
    mesh.loops.foreach_get("vertex_index", loops)
    uv = ((co[loops] - low) / span).astype(np.float32)
    mesh.uv_layers.new(name="UVMap").data.foreach_set("uv", uv.reshape(-1))


def show_detector_image(obj, image, stack, strength=1.0):
    """Put `image` (`[H, W]` power per pixel, row 0 at the detector's top) into the detector object's
    float image (created, or resized, as needed; packed so it is saved with the .blend) and show it on
    the object with an emission material of strength `strength / max(image)`. Returns the Image."""
    pixels = np.asarray(image.detach().cpu().numpy() if hasattr(image, "detach") else image, dtype=np.float32)
    height, width = pixels.shape
    texture = detector_image(obj)
    if texture is not None and tuple(texture.size) != (width, height):
        texture.scale(width, height)
    if texture is None:
        texture = bpy.data.images.new(f"{obj.name} image", width, height, alpha=True, float_buffer=True)
        obj[IMAGE_KEY] = texture.name
    rgba = np.ones((height, width, 4), dtype=np.float32)
    rgba[..., :3] = pixels[..., None]
    texture.pixels.foreach_set(np.ascontiguousarray(rgba[::-1]).reshape(-1))  # Blender stores the bottom row first
    texture.file_format = "OPEN_EXR"
    texture.pack()
    peak = float(np.abs(pixels).max()) if pixels.size else 0.0
    shown = strength / peak if peak > 0 else strength
    mesh = obj.data
    _ensure_uvs(mesh)
    material = mesh.materials[0] if len(mesh.materials) else None
    nodes = material.node_tree.nodes if material is not None and material.node_tree is not None else None
    texture_node = next((n for n in nodes if n.bl_idname == "ShaderNodeTexImage"), None) if nodes else None
    if material is None or material.get("odak_kind") != "image emission" or texture_node is None:
        material = stack.materials_bridge.image_emission_material(texture, shown, name=f"{obj.name} material")
        if len(mesh.materials):
            mesh.materials[0] = material
        else:
            mesh.materials.append(material)
    else:
        texture_node.image = texture
        emission = next(n for n in nodes if n.bl_idname == "ShaderNodeEmission")
        emission.inputs["Strength"].default_value = shown
    return texture
