"""Blender materials for the core's interactions: glass, mirror, diffuse, emission."""
import bpy

from ._common import rgba


def _node_tree(name):
    """A new material with an empty node tree and its output node: `(material, nodes, links, output)`."""
    material = bpy.data.materials.new(name)
    if material.node_tree is None:  # Blender before 5.0 creates materials without nodes
        material.use_nodes = True
    tree = material.node_tree
    tree.nodes.clear()
    output = tree.nodes.new("ShaderNodeOutputMaterial")
    output.location = (300, 0)
    return material, tree.nodes, tree.links, output


def _ior_value(ior, wavelength):
    """A number from a number, a 0-d tensor or a core material (`Constant`, `Glass`)."""
    from core.materials import Constant, Glass

    if isinstance(ior, (Constant, Glass)):
        ior = ior.index(wavelength)
    ior = float(ior)
    if not ior > 0:
        raise ValueError(f"ior: expected a positive index of refraction, got {ior}")
    return ior


def glass_material(ior=1.5, name="glass", color=(1.0, 1.0, 1.0), roughness=0.0, wavelength=587.6):
    """A clear dielectric: Principled BSDF with transmission 1 and the given index of refraction.

    ior: a number, or a core material (`core.materials.Constant`, `Glass`), whose index is
    taken at `wavelength` nm (default the helium d line, where catalogues quote n_d).
    color: linear RGB(A) tint. Returns the bpy Material; its Principled node is
    `material.node_tree.nodes['Principled BSDF']`.
    """
    material, nodes, links, output = _node_tree(name)
    bsdf = nodes.new("ShaderNodeBsdfPrincipled")
    bsdf.inputs["Base Color"].default_value = rgba(color)
    bsdf.inputs["Transmission Weight"].default_value = 1.0
    bsdf.inputs["IOR"].default_value = _ior_value(ior, wavelength)
    bsdf.inputs["Roughness"].default_value = float(roughness)
    links.new(bsdf.outputs["BSDF"], output.inputs["Surface"])
    material["odak_kind"] = "glass"
    return material


def mirror_material(name="mirror", color=(1.0, 1.0, 1.0), roughness=0.0):
    """A perfect metal mirror: Principled BSDF, metallic 1, roughness 0 (by default). Returns the Material."""
    material, nodes, links, output = _node_tree(name)
    bsdf = nodes.new("ShaderNodeBsdfPrincipled")
    bsdf.inputs["Base Color"].default_value = rgba(color)
    bsdf.inputs["Metallic"].default_value = 1.0
    bsdf.inputs["Roughness"].default_value = float(roughness)
    links.new(bsdf.outputs["BSDF"], output.inputs["Surface"])
    material["odak_kind"] = "mirror"
    return material


def diffuse_material(color=(0.8, 0.8, 0.8), name="diffuse"):
    """A Lambertian surface (Diffuse BSDF) of linear RGB(A) `color`. Returns the Material."""
    material, nodes, links, output = _node_tree(name)
    bsdf = nodes.new("ShaderNodeBsdfDiffuse")
    bsdf.inputs["Color"].default_value = rgba(color)
    links.new(bsdf.outputs["BSDF"], output.inputs["Surface"])
    material["odak_kind"] = "diffuse"
    return material


def _emission(name, kind, strength):
    """A material whose surface is one Emission shader of `strength`: `(material, nodes, links, emission)`."""
    material, nodes, links, output = _node_tree(name)
    emission = nodes.new("ShaderNodeEmission")
    emission.inputs["Strength"].default_value = float(strength)
    links.new(emission.outputs["Emission"], output.inputs["Surface"])
    material["odak_kind"] = kind
    return material, nodes, links, emission


def emission_material(color=(1.0, 1.0, 1.0), strength=1.0, name="emission"):
    """A light-emitting surface (Emission shader) of linear RGB(A) `color` and `strength`. Returns the Material."""
    material, _, _, emission = _emission(name, "emission", strength)
    emission.inputs["Color"].default_value = rgba(color)
    return material


def attribute_emission_material(attribute, strength=1.0, name="attribute emission"):
    """An Emission shader whose colour is the geometry attribute `attribute` (e.g. the rays' `ray_color`)."""
    material, nodes, links, emission = _emission(name, "attribute emission", strength)
    read = nodes.new("ShaderNodeAttribute")
    read.attribute_type = "GEOMETRY"
    read.attribute_name = attribute
    read.location = (-300, 0)
    links.new(read.outputs["Color"], emission.inputs["Color"])
    return material


def image_emission_material(image, strength=1.0, name="image emission", interpolation="Closest"):
    """An Emission shader showing `image` (a bpy Image) through the UV map; pixels stay sharp by default."""
    material, nodes, links, emission = _emission(name, "image emission", strength)
    texture = nodes.new("ShaderNodeTexImage")
    texture.image = image
    texture.interpolation = interpolation
    texture.extension = "EXTEND"
    texture.location = (-300, 0)
    links.new(texture.outputs["Color"], emission.inputs["Color"])
    return material


def material_for_element(element, name=None):
    """A material for a core `scene.Element`: glass for refract (its index at 587.6 nm),
    mirror for reflect, dark diffuse for absorb and detect; the element's `color`, if any,
    tints the glass or mirror and colours the diffuse surface."""
    name = name or f"{element.name} material"
    color = element.color
    if element.kind == "refract":
        return glass_material(element.material, name=name, **({} if color is None else {"color": color}))
    if element.kind == "reflect":
        return mirror_material(name=name, **({} if color is None else {"color": color}))
    return diffuse_material((0.05, 0.05, 0.05) if color is None else color, name=name)


def ior_of(material):
    """The IOR a material's Principled BSDF or Glass BSDF carries (None if it has neither)."""
    for node in material.node_tree.nodes:
        if node.bl_idname in ("ShaderNodeBsdfPrincipled", "ShaderNodeBsdfGlass", "ShaderNodeBsdfRefraction"):
            return node.inputs["IOR"].default_value
    return None
