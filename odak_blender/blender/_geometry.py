"""Core geometry into Blender datablocks, and Blender meshes back into core geometry.

Bulk data goes through `foreach_set` / `foreach_get` on contiguous float32 / int32
arrays; nothing here loops over rays, vertices or faces in Python.
"""
import bpy
import numpy as np
import torch

from ._color import power_to_rgb, wavelength_to_rgb_fast
from ._common import array, new_object, per_item, rgba
from ._materials import attribute_emission_material, emission_material, image_emission_material

COLOR_ATTRIBUTE = "ray_color"  # 'color' is taken by Cycles for something else and reads black
VALUE_ATTRIBUTE = "ray_value"


# --- rays and ray paths ------------------------------------------------------------------

def _colors(count, values, color_by, color):
    """Linear RGBA `[count, 4]` float32 per curve."""
    out = np.empty((count, 4), dtype=np.float32)
    out[:, 3] = 1.0
    if color_by is None:
        out[:, :3] = rgba(color)[:3]
    elif color_by == "wavelength":
        out[:, :3] = wavelength_to_rgb_fast(values)
    elif color_by == "power":
        out[:, :3] = power_to_rgb(values, rgba(color)[:3])
    else:
        raise ValueError(f"color_by: expected None, 'wavelength' or 'power', got {color_by!r}")
    return out


def _curves_object(name, positions, counts, radius, values, color_by, color, strength, material, collection, kind):
    """One Curves object of poly curves through `positions [P, 3]` float32; `counts` is
    `(curves, points per curve)` or a list of points per curve. Every array is checked
    and built before any datablock is made, so bad input leaves nothing behind."""
    curves_count = counts[0] if isinstance(counts, tuple) else len(counts)
    sizes = [counts[1]] * counts[0] if isinstance(counts, tuple) else counts
    if color_by is not None and values is None:
        raise ValueError(f"values: color_by={color_by!r} needs one value per ray, got None")
    if values is not None:
        values = per_item(values, "values", curves_count)
    colors = _colors(curves_count, values, color_by, color)
    if np.ndim(radius) == 0:
        point_radius = np.full(positions.shape[0], float(radius), dtype=np.float32)
    else:  # one radius per curve, repeated over its points
        point_radius = np.repeat(per_item(radius, "radius", curves_count), np.asarray(sizes, dtype=np.int64))
    if not (point_radius > 0).all():
        raise ValueError("radius: expected positive numbers")
    curves = bpy.data.hair_curves.new(name)
    if curves_count:
        curves.add_curves(sizes)
        curves.set_types(type="POLY")
        curves.attributes["position"].data.foreach_set("vector", positions.reshape(-1))
    curves.attributes.new("radius", "FLOAT", "POINT").data.foreach_set("value", point_radius)
    curves.attributes.new(COLOR_ATTRIBUTE, "FLOAT_COLOR", "CURVE").data.foreach_set("color", colors.reshape(-1))
    if values is not None:
        curves.attributes.new(VALUE_ATTRIBUTE, "FLOAT", "CURVE").data.foreach_set("value", values)
    if material is None:
        material = attribute_emission_material(COLOR_ATTRIBUTE, strength, name=f"{name} emission")
    curves.materials.append(material)
    obj = new_object(name, curves, collection, kind=kind)
    if color_by is not None:
        obj["odak_color_by"] = color_by
    return obj


def add_segments(starts, ends, name="rays", radius=0.002, values=None, color_by=None, color=(1.0, 0.8, 0.2),
                 strength=1.0, material=None, collection=None):
    """One Curves object drawing S straight segments, rendered by Cycles as tubes.

    starts, ends: `[S, 3]`. radius: tube radius, a number or `[S]`. values: `[S]` per-ray
    numbers (wavelength in nm, or power), stored as the curve attribute `ray_value`.
    color_by: None (every ray `color`), 'wavelength' (`wavelength_to_rgb(values)`, tabulated) or
    'power' (`color` times values / max(values)); the linear RGBA lands in the curve
    attribute `ray_color`, which the default material (an Emission of `strength`) reads.
    material: a bpy Material to use instead. collection: where to link (default the scene).
    Returns the object (type 'CURVES'; `obj.data.points` has 2 S points).
    """
    starts = array(starts, "starts", (None, 3))
    ends = array(ends, "ends", (starts.shape[0], 3))
    positions = np.stack((starts, ends), axis=1)
    return _curves_object(name, positions.reshape(-1, 3), (starts.shape[0], 2), radius, values, color_by, color,
                          strength, material, collection, "rays")


def add_paths(points, name="ray paths", radius=0.002, values=None, color_by=None, color=(1.0, 0.8, 0.2),
              strength=1.0, counts=None, material=None, collection=None):
    """One Curves object drawing S ray paths (polylines), as `add_segments` does for segments.

    points: `[S, N, 3]` (S paths of N points each), or `[P, 3]` with `counts` `[S]`
    (points per path, each >= 2, summing to P). values, color_by, color, strength,
    material, collection: as for `add_segments`. Returns the object.
    """
    if counts is None:
        points = array(points, "points", (None, None, 3))
        if points.shape[0] and points.shape[1] < 2:
            raise ValueError(f"points: expected at least 2 points per path, got {points.shape[1]}")
        return _curves_object(name, points.reshape(-1, 3), (points.shape[0], points.shape[1]), radius, values,
                              color_by, color, strength, material, collection, "ray paths")
    points = array(points, "points", (None, 3))
    counts = array(counts, "counts", (None,), np.int64)
    if (counts < 2).any() or counts.sum() != points.shape[0]:
        raise ValueError(f"counts: expected integers >= 2 summing to the {points.shape[0]} points, got sum {counts.sum()}")
    return _curves_object(name, points, counts.tolist(), radius, values, color_by, color, strength, material,
                          collection, "ray paths")


def add_rays(rays, length=1.0, name="rays", color_by=None, **options):
    """Segments from each ray's origin to `origin + length * direction`.

    rays: a `core.Rays` (or Odak's `[m, 2, 3]`); length: a number or `[m]`. color_by
    'wavelength' / 'power' reads `rays.wavelength` / `rays.power`. Other keywords as
    for `add_segments`. Returns the object.
    """
    if isinstance(rays, torch.Tensor):
        from core.ray import Rays

        rays = Rays.from_odak(rays, normalize=False)
    origin = array(rays.origin, "rays.origin", (None, 3), np.float64)
    direction = array(rays.direction, "rays.direction", (origin.shape[0], 3), np.float64)
    length = per_item(length, "length", origin.shape[0], np.float64)
    values = None
    if color_by is not None:
        values = getattr(rays, color_by, None)
        if values is None:
            raise ValueError(f"color_by: the rays carry no {color_by} (rays.{color_by} is None)")
    return add_segments(origin, origin + length[:, None] * direction, name=name, values=values, color_by=color_by,
                        **options)


def add_ray_paths(paths, name="ray paths", color_by="power", **options):
    """The segments of a trace (`core.scene.Paths`: start, end, power, wavelength) as one object.

    color_by: 'power', 'wavelength' (needs `paths.wavelength`) or None. Returns the object.
    """
    values = None if color_by is None else getattr(paths, color_by)
    if color_by is not None and values is None:
        raise ValueError(f"color_by: the paths carry no {color_by}")
    return add_segments(paths.start, paths.end, name=name, values=values, color_by=color_by, **options)


# --- meshes -------------------------------------------------------------------------------

def weld(vertices, faces, tolerance=None):
    """Merge coincident vertices of an indexed mesh (NumPy, nothing in Blender).

    vertices `[V, 3]`, faces `[F, 3]`. Two vertices are one when each of their coordinates
    agrees within `tolerance` (default 1e-9 of the largest coordinate, at least 1e-9: far
    below float32's resolution, far above float64 rounding). Returns `(vertices [U, 3]
    float64, faces [F', 3] int64, inverse [V] (the new index of each old vertex), kept [F]
    bool (faces that did not collapse onto an edge or a point))`. The first vertex of each
    group is kept, in order of first appearance: a mesh without duplicates comes back
    unchanged."""
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if v.shape[0] == 0:
        return v, f, np.zeros(0, dtype=np.int64), np.ones(f.shape[0], dtype=bool)
    if tolerance is None:
        tolerance = 1e-9 * max(1.0, float(np.abs(v).max()))
    # Each coordinate on its own: sorted values closer than the tolerance form one run, and
    # every value of a run becomes its first (no grid, so no pair straddles a cell boundary).
    snapped = np.empty_like(v)
    for axis in range(3):
        order = np.argsort(v[:, axis])
        values = v[order, axis]
        starts = np.concatenate(([True], np.diff(values) > tolerance))
        snapped[order, axis] = values[starts][np.cumsum(starts) - 1]
    _, first, inverse = np.unique(snapped, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.reshape(-1)
    order = np.argsort(first, kind="stable")  # groups in order of first appearance
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    inverse = rank[inverse]
    welded = inverse[f]
    kept = (welded[:, 0] != welded[:, 1]) & (welded[:, 1] != welded[:, 2]) & (welded[:, 0] != welded[:, 2])
    return v[first[order]], welded[kept], inverse, kept


def _edge_keys(pairs, count):
    """One int64 per undirected edge (vertex pairs `[E, 2]`, either order)."""
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    return np.minimum(pairs[:, 0], pairs[:, 1]) * count + np.maximum(pairs[:, 0], pairs[:, 1])


def _face_edges(faces):
    return np.concatenate((faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]))


def _prepare(vertices, faces, normals=None, weld_vertices=False, name="vertices"):
    """Checked arrays for one mesh: `(vertices [V, 3] float64, faces [F, 3] int64, corner
    normals [3 F, 3] float32 or None, sharp edges [S, 2] (vertex pairs) or None)`.

    With `weld_vertices`, coincident vertices are merged (`weld`); per-vertex `normals`
    become per-corner normals taken before the merge, so that a crease (a point given
    twice with two normals) stays sharp, and the edges along it (open edges of the input
    that the merge closed) are returned as sharp edges."""
    vertices = array(vertices, name, (None, 3), np.float64)
    faces = array(faces, "faces", (None, 3), np.int64)
    if faces.size and (faces.min() < 0 or faces.max() >= vertices.shape[0]):
        raise ValueError(f"faces: expected vertex indices in 0..{vertices.shape[0] - 1}, got {faces.min()}..{faces.max()}")
    if normals is not None:
        normals = array(normals, "normals", (vertices.shape[0], 3), np.float64)
    corners = None if normals is None else normals[faces].reshape(-1, 3)
    sharp = None
    if weld_vertices and vertices.shape[0]:
        original = faces
        vertices, faces, inverse, kept = weld(vertices, faces)
        if corners is not None:
            corners = corners.reshape(-1, 3, 3)[kept].reshape(-1, 3)
            # Open edges of the input (used by one face) that the merge closed: the creases.
            before = _edge_keys(_face_edges(original[kept]), len(inverse))
            keys, counts = np.unique(before, return_counts=True)
            open_edges = np.stack((keys // len(inverse), keys % len(inverse)), 1)[counts == 1]
            merged = inverse[open_edges]
            after = _edge_keys(_face_edges(faces), vertices.shape[0])
            closed, closed_counts = np.unique(after, return_counts=True)
            candidate = _edge_keys(merged, vertices.shape[0])
            interior = np.isin(candidate, closed[closed_counts >= 2])
            sharp = np.unique(np.sort(merged[interior], axis=1), axis=0)
    if corners is not None:
        length = np.linalg.norm(corners, axis=1, keepdims=True)
        if not (length > 0).all():
            raise ValueError("normals: expected non-zero normals at every vertex of a face")
        corners = (corners / length).astype(np.float32)
    return vertices, faces, corners, sharp


# Blender 5.0 stores 'free' custom normals: a float vector per face corner in the attribute
# 'custom_normal', used as given (earlier versions encode them in 16-bit angles, to ~1e-4).
FREE_NORMALS = bpy.app.version >= (5, 0, 0)


def _set_corner_normals(mesh, corners, sharp=None):
    """Smooth shading with `corners` `[3 F, 3]` as the custom normal of each face corner;
    `sharp` `[S, 2]` vertex pairs: edges marked sharp (the creases)."""
    mesh.polygons.foreach_set("use_smooth", np.ones(len(mesh.polygons), dtype=bool))
    if sharp is not None and len(sharp):
        count = len(mesh.vertices)
        edges = np.empty(len(mesh.edges) * 2, dtype=np.int32)
        mesh.edges.foreach_get("vertices", edges)
        flags = np.isin(_edge_keys(edges, count), _edge_keys(sharp, count))
        attribute = mesh.attributes.get("sharp_edge") or mesh.attributes.new("sharp_edge", "BOOLEAN", "EDGE")
        attribute.data.foreach_set("value", flags)
    if FREE_NORMALS:
        existing = mesh.attributes.get("custom_normal")
        if existing is not None:
            mesh.attributes.remove(existing)
        mesh.attributes.new("custom_normal", "FLOAT_VECTOR", "CORNER").data.foreach_set("vector", corners.reshape(-1))
    else:
        mesh.normals_split_custom_set(corners)
    mesh.update()


def _mesh_datablock(name, vertices, faces, corners=None, sharp=None, material_index=None):
    vertices = np.ascontiguousarray(vertices, dtype=np.float32)
    faces = np.ascontiguousarray(faces, dtype=np.int32)
    mesh = bpy.data.meshes.new(name)
    mesh.vertices.add(vertices.shape[0])
    mesh.vertices.foreach_set("co", vertices.reshape(-1))
    mesh.loops.add(faces.size)
    mesh.loops.foreach_set("vertex_index", faces.reshape(-1))
    mesh.polygons.add(faces.shape[0])
    mesh.polygons.foreach_set("loop_start", np.arange(0, faces.size, 3, dtype=np.int32))
    if material_index is not None:
        mesh.polygons.foreach_set("material_index", np.ascontiguousarray(material_index, dtype=np.int32))
    mesh.update(calc_edges=True)
    if corners is not None:
        _set_corner_normals(mesh, corners, sharp)
    else:  # no normals given: flat faces (Blender 5.0 makes new faces smooth, which would
        # round a welded prism's edges in the render)
        mesh.polygons.foreach_set("use_smooth", np.zeros(len(mesh.polygons), dtype=bool))
    return mesh


def add_mesh(vertices, faces=None, name="mesh", material=None, normals=None, weld=False, collection=None):
    """A mesh object from triangles.

    vertices `[V, 3]` with faces `[F, 3]` (vertex indices, counter-clockwise seen from the
    side the normal points to: Blender's face normals follow the right-hand rule, as the
    core's do), or a triangle soup `[T, 3, 3]` with faces None. weld: merge coincident
    vertices (a soup: bit-identical corners; indexed: within `weld()`'s tolerance, a
    closed solid drawn with its creases doubled becomes one closed manifold). normals:
    optional `[V, 3]` vertex normals, set as each face corner's custom normal with smooth
    shading (taken before welding: a vertex given twice with two normals is a sharp
    crease, and its edges are marked sharp). material: a bpy Material. Returns the object
    (type 'MESH').
    """
    sharp = None
    if faces is None:
        soup = array(vertices, "vertices", (None, 3, 3))
        vertices = soup.reshape(-1, 3)
        if weld:
            vertices, inverse = np.unique(vertices, axis=0, return_inverse=True)
            faces = inverse.reshape(-1, 3).astype(np.int32)
        else:
            faces = np.arange(vertices.shape[0], dtype=np.int32).reshape(-1, 3)
        corners = None
        if normals is not None:
            raise ValueError("normals: give normals with indexed vertices and faces, not with a triangle soup")
    else:
        vertices, faces, corners, sharp = _prepare(vertices, faces, normals, weld)
    mesh = _mesh_datablock(name, vertices, faces, corners, sharp)
    if material is not None:
        mesh.materials.append(material)
    return new_object(name, mesh, collection, kind="mesh")


def _spheres(sphere):
    """Centres `[m, 3]` and radii `[m]` from a core.Sphere or Odak's `[4]` / `[m, 4]`."""
    from core.surfaces import Sphere

    if isinstance(sphere, Sphere):
        center = sphere.center.detach().reshape(1, 3)
        radius = torch.as_tensor(sphere.radius).detach().reshape(1)
        return center.double().cpu(), radius.to(center).double().cpu()
    value = torch.as_tensor(array(sphere, "sphere", (None,) * np.ndim(sphere), np.float64))
    if value.ndim == 1:
        value = value.unsqueeze(0)
    if value.ndim != 2 or value.shape[1] != 4:
        raise ValueError(f"sphere: expected a core.Sphere or shape [4] / [m, 4], got {tuple(value.shape)}")
    return value[:, :3], value[:, 3]


def sphere_geometry(sphere, subdivisions=3):
    """Vertices `[m V, 3]`, faces `[m F, 3]` and outward normals of m spheres' icospheres (float64 torch)."""
    from core.geometry import icosphere

    center, radius = _spheres(sphere)
    unit, faces = icosphere(subdivisions, dtype=torch.float64)
    vertices = (center[:, None] + radius[:, None, None] * unit[None]).reshape(-1, 3)
    faces = (faces[None] + unit.shape[0] * torch.arange(center.shape[0])[:, None, None]).reshape(-1, 3)
    return vertices, faces, unit.repeat(center.shape[0], 1)


def add_sphere(sphere, name="sphere", material=None, subdivisions=3, collection=None):
    """A sphere as an icosphere mesh on the core's sphere (vertices exactly on it, smooth normals).

    sphere: a `core.Sphere`, or Odak's `[4]` / `[m, 4]` (m spheres in one object).
    subdivisions: icosphere level (V = 10 * 4^s + 2 per sphere). Returns the object.
    """
    vertices, faces, normals = sphere_geometry(sphere, subdivisions)
    obj = add_mesh(vertices, faces, name=name, material=material, normals=normals, collection=collection)
    obj["odak_kind"] = "sphere"
    return obj


def rectangle(center, normal, size, up=None):
    """Corners `[4, 3]` (float64 torch; counter-clockwise seen from the normal's side) of a
    `size = (width, height)` rectangle, framed as the core's detector is (right = up x normal)."""
    from core.geometry import rectangle_corners

    center = torch.as_tensor(array(center, "point", (3,), np.float64))
    normal = torch.as_tensor(array(normal, "normal", (3,), np.float64))
    up = None if up is None else torch.as_tensor(array(up, "up", (3,), np.float64))
    return rectangle_corners(center, normal, torch.as_tensor(np.broadcast_to(np.asarray(size, dtype=np.float64), (2,)).copy()), up)


def quad_mesh(name, corners, uv=False):
    """A one-face mesh datablock over four `corners` `[4, 3]` (counter-clockwise seen from
    the side the face normal points to); with `uv`, UVs (0,0) (1,0) (1,1) (0,1) on them."""
    mesh = bpy.data.meshes.new(name)
    mesh.vertices.add(4)
    mesh.vertices.foreach_set("co", array(corners, "corners", (4, 3)).reshape(-1))
    mesh.loops.add(4)
    mesh.loops.foreach_set("vertex_index", np.arange(4, dtype=np.int32))
    mesh.polygons.add(1)
    mesh.polygons.foreach_set("loop_start", np.zeros(1, dtype=np.int32))
    mesh.update(calc_edges=True)
    if uv:
        layer = mesh.uv_layers.new(name="UVMap")
        layer.data.foreach_set("uv", np.array([0, 0, 1, 0, 1, 1, 0, 1], dtype=np.float32))
    return mesh


def _quad_object(name, corners, material, collection, kind, uv=False):
    mesh = quad_mesh(name, corners, uv)
    if material is not None:
        mesh.materials.append(material)
    return new_object(name, mesh, collection, kind=kind)


def add_plane(point, normal=None, size=1.0, name="plane", material=None, up=None, collection=None):
    """A `size` (number or (width, height)) rectangle standing for an infinite plane.

    point: a point `[3]` on the plane with `normal` `[3]`, or a `core.Plane` (normal None).
    The rectangle is centred at the point, its face normal along the plane's normal, its
    edges along the core's detector frame (`up` hint as there). Returns the object.
    """
    from core.surfaces import Plane

    if normal is None:
        if not isinstance(point, Plane):
            raise ValueError("normal: expected a normal [3] (or a core.Plane as point), got None")
        point, normal = point.point.detach(), point.normal.detach()
    return _quad_object(name, rectangle(point, normal, size, up), material, collection, "plane")


def add_planar_mesh(surface, name="planar mesh", material=None, collection=None):
    """A core `planar_mesh` (height-field mirror) from its own `get_triangles()`, vertices welded.

    Returns the mesh object; its triangles are the core's, in the core's order.
    """
    with torch.no_grad():
        triangles = surface.get_triangles()
    obj = add_mesh(triangles, name=name, material=material, weld=True, collection=collection)
    obj["odak_kind"] = "planar mesh"
    return obj


def _drawing(drawn, detail=None):
    """`(vertices, faces, normals, error)` of a core surface (its `tessellate(detail)`) or of a
    `core.surfaces.Tessellation` (or any `(vertices, faces, normals)` triple, error None) as
    given; `error` is the drawing's measured largest distance from the true surface, or None."""
    from core.surfaces import Tessellation

    given = drawn if isinstance(drawn, (Tessellation, tuple)) else drawn.tessellate(detail)
    if len(given) < 3:
        raise ValueError(f"surface: expected a Tessellation or (vertices, faces, normals), got {len(given)} items")
    error = given[3] if len(given) > 3 else None
    return given[0], given[1], given[2], (None if error is None else float(error))


def _tessellation(drawn, detail=None):
    """`(vertices, faces, normals)` of a core surface or a Tessellation (see `_drawing`)."""
    return _drawing(drawn, detail)[:3]


def add_tessellated(surface, name="surface", material=None, collection=None, detail=None, kind=None):
    """A core surface (anything with `tessellate(detail) -> Tessellation`) or a
    `Tessellation` itself (what `element.drawables()` gives) as one mesh object: coincident
    vertices welded, so a closed solid is a closed manifold; smooth shading from its
    normals where it gives them, with the creases (a vertex given twice, with two normals)
    kept sharp; flat faces where it gives none. `obj['odak_kind']` is `kind`, else the
    surface's `kind`, else 'tessellation'. Where the drawing carries its measured `error`
    (a surface drawn to an error bound), `obj['odak_drawn_error']` holds it (scene units: the
    largest distance of the drawn triangles from the true surface). Returns the object."""
    vertices, faces, normals, error = _drawing(surface, detail)
    obj = add_mesh(vertices, faces, name=name, material=material, normals=normals, weld=True, collection=collection)
    from core.surfaces import Tessellation

    obj["odak_kind"] = kind or ("tessellation" if isinstance(surface, (Tessellation, tuple)) else surface.kind)
    if error is not None:
        obj["odak_drawn_error"] = error
    return obj


def add_pieces(pieces, name="pieces", collection=None, kind="pieces"):
    """Several tessellations as one mesh object, each piece welded on its own (pieces that
    touch, like the two glasses of a cemented doublet, stay separate closed solids) with
    its own material slot. pieces: `[(material or None, Tessellation or core surface)]`.
    Returns the object; face `i` of piece `k` has `material_index` k; where a piece carries
    its measured drawing error, `obj['odak_drawn_error']` is the largest of them."""
    parts, errors = [], []
    for k, (material, drawn) in enumerate(pieces):
        vertices, faces, normals, error = _drawing(drawn)
        parts.append(_prepare(vertices, faces, normals, True, name=f"pieces[{k}].vertices"))
        if error is not None:
            errors.append(error)
    if not parts:
        raise ValueError("pieces: expected at least one (material, tessellation) pair")
    offsets = np.cumsum([0] + [p[0].shape[0] for p in parts])[:-1]
    corners = None
    if any(p[2] is not None for p in parts):  # a flat piece among smooth ones: its faces' own normals
        corners = np.concatenate([c if c is not None else _flat_corners(v, f) for v, f, c, _ in parts])
    sharp = [s + o for (_, _, _, s), o in zip(parts, offsets) if s is not None]
    mesh = _mesh_datablock(name, np.concatenate([p[0] for p in parts]),
                           np.concatenate([p[1] + o for p, o in zip(parts, offsets)]), corners,
                           np.concatenate(sharp) if sharp else None,
                           np.concatenate([np.full(len(p[1]), k, dtype=np.int32) for k, p in enumerate(parts)]))
    for material, _ in pieces:
        mesh.materials.append(material)
    obj = new_object(name, mesh, collection, kind=kind)
    if errors:
        obj["odak_drawn_error"] = max(errors)
    return obj


def _flat_corners(vertices, faces):
    """Each face's own unit normal at its three corners `[3 F, 3]` (float32)."""
    tri = vertices[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    return np.repeat(n, 3, axis=0).astype(np.float32)


# --- points --------------------------------------------------------------------------------

def _points_node_group():
    """The geometry-nodes group that turns a mesh's vertices into a point cloud (radius from
    the vertex attribute 'radius') with the material given to the modifier's 'Material'
    input; created once per file."""
    name = "odak mesh to points"
    group = bpy.data.node_groups.get(name)
    if group is not None:
        return group
    group = bpy.data.node_groups.new(name, "GeometryNodeTree")
    group.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    group.interface.new_socket("Material", in_out="INPUT", socket_type="NodeSocketMaterial")
    group.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    nodes, links = group.nodes, group.links
    given = nodes.new("NodeGroupInput")
    result = nodes.new("NodeGroupOutput")
    to_points = nodes.new("GeometryNodeMeshToPoints")
    to_points.mode = "VERTICES"
    radius = nodes.new("GeometryNodeInputNamedAttribute")
    radius.data_type = "FLOAT"
    radius.inputs["Name"].default_value = "radius"
    set_material = nodes.new("GeometryNodeSetMaterial")
    links.new(given.outputs["Geometry"], to_points.inputs["Mesh"])
    links.new(radius.outputs["Attribute"], to_points.inputs["Radius"])
    links.new(to_points.outputs["Points"], set_material.inputs["Geometry"])
    links.new(given.outputs["Material"], set_material.inputs["Material"])
    links.new(set_material.outputs["Geometry"], result.inputs["Geometry"])
    return group


def add_points(points, name="points", radius=0.01, color=(1.0, 1.0, 1.0), strength=1.0, material=None,
               collection=None):
    """P points drawn as spheres: a mesh of P vertices turned into a point cloud by a
    geometry-nodes modifier (Cycles renders point clouds natively).

    points `[P, 3]`; radius a number or `[P]` (vertex attribute 'radius'); color,
    strength: of the default emission material. Returns the object (type 'MESH'; its
    evaluated geometry is a point cloud).
    """
    points = array(points, "points", (None, 3))
    radius = per_item(radius, "radius", points.shape[0])
    mesh = bpy.data.meshes.new(name)
    mesh.vertices.add(points.shape[0])
    mesh.vertices.foreach_set("co", points.reshape(-1))
    mesh.attributes.new("radius", "FLOAT", "POINT").data.foreach_set("value", radius)
    mesh.update()
    material = material if material is not None else emission_material(color, strength, name=f"{name} emission")
    mesh.materials.append(material)
    obj = new_object(name, mesh, collection, kind="points")
    modifier = obj.modifiers.new("points", "NODES")
    group = _points_node_group()
    modifier.node_group = group
    modifier[group.interface.items_tree["Material"].identifier] = material
    return obj


# --- the detector ------------------------------------------------------------------------------

def image_pixels(image):
    """RGBA float32 `[H, W, 4]` of a bpy Image, row 0 at the top (Blender stores bottom row first)."""
    width, height = image.size
    pixels = np.empty(width * height * 4, dtype=np.float32)
    image.pixels.foreach_get(pixels)
    return pixels.reshape(height, width, 4)[::-1]


def add_detector(detector, image=None, name="detector", normalize=True, strength=1.0, collection=None):
    """The core detector's rectangle showing its image as an emissive texture.

    detector: a `core.Detector` (resolution (W, H)). image: `[H, W]`, `[H, W, 3]` or
    `[H, W, 4]` (default zeros), row 0 at the detector's `up` edge, column 0 at its
    -right edge (`Detector.pixel_coordinates`); the UV map puts the texture that way.
    The values go unchanged into a float image (`obj['odak_image']` names it; linear,
    packed into the .blend as OpenEXR). normalize: emission strength `strength /
    max(image)` so the brightest pixel shows as `strength`. Returns the object.
    """
    width, height = detector.resolution
    if image is None:
        image = np.zeros((height, width), dtype=np.float32)
    channels = np.ndim(image) == 3 and np.shape(image)[2]
    pixels = array(image, "image", (height, width, channels) if channels else (height, width))
    rgba_pixels = np.ones((height, width, 4), dtype=np.float32)
    if pixels.ndim == 2:
        rgba_pixels[..., :3] = pixels[..., None]
    elif pixels.shape[2] in (3, 4):
        rgba_pixels[..., :pixels.shape[2]] = pixels
    else:
        raise ValueError(f"image: expected [{height}, {width}], [{height}, {width}, 3] or [..., 4], got {pixels.shape}")
    texture = bpy.data.images.new(f"{name} image", width, height, alpha=True, float_buffer=True)
    texture.pixels.foreach_set(np.ascontiguousarray(rgba_pixels[::-1]).reshape(-1))
    texture.file_format = "OPEN_EXR"
    texture.pack()
    top = float(np.abs(rgba_pixels[..., :3]).max())
    shown = strength / top if normalize and top > 0 else strength
    material = image_emission_material(texture, shown, name=f"{name} material")
    obj = _quad_object(name, detector.corners().detach(), material, collection, "detector", uv=True)
    obj["odak_image"] = texture.name
    return obj


# --- the way back -------------------------------------------------------------------------------

def _evaluated_triangles(obj, depsgraph=None):
    """World-space float64 vertices `[V, 3]` and int64 triangles `[F, 3]` of an object's
    evaluated mesh (modifiers applied), winding flipped where the transform mirrors."""
    depsgraph = depsgraph if depsgraph is not None else bpy.context.evaluated_depsgraph_get()
    evaluated = obj.evaluated_get(depsgraph)
    mesh = evaluated.to_mesh()
    try:
        if mesh is None:
            raise TypeError(f"obj: {obj.name!r} (type {obj.type}) has no mesh geometry")
        mesh.calc_loop_triangles()
        local = np.empty(len(mesh.vertices) * 3, dtype=np.float32)
        mesh.vertices.foreach_get("co", local)
        faces = np.empty(len(mesh.loop_triangles) * 3, dtype=np.int32)
        mesh.loop_triangles.foreach_get("vertices", faces)
    finally:
        evaluated.to_mesh_clear()
    world = np.array(evaluated.matrix_world, dtype=np.float64)
    vertices = local.reshape(-1, 3).astype(np.float64) @ world[:3, :3].T + world[:3, 3]
    faces = faces.reshape(-1, 3).astype(np.int64)
    if np.linalg.det(world[:3, :3]) < 0:
        faces = faces[:, [0, 2, 1]]
    return vertices, faces


def mesh_from_object(obj, dtype=torch.float32, depsgraph=None):
    """A Blender object's evaluated geometry as core data: `(vertices [V, 3], faces [F, 3])`.

    Modifiers are applied (through the depsgraph), faces triangulated (loop triangles),
    vertices in world space (`matrix_world` applied in float64, then cast to `dtype`);
    faces are long vertex indices, wound so that the right-hand rule gives Blender's
    outward normal even under a mirroring transform.
    """
    vertices, faces = _evaluated_triangles(obj, depsgraph)
    return torch.as_tensor(vertices, dtype=dtype), torch.as_tensor(faces)


def triangles_from_object(obj, dtype=torch.float32, depsgraph=None):
    """The object's world-space triangles `[F, 3, 3]` (for `core.Triangles` or `intersect_w_mesh`)."""
    vertices, faces = mesh_from_object(obj, dtype, depsgraph)
    return vertices[faces]


def core_mesh_from_object(obj, dtype=torch.float32, depsgraph=None):
    """The object as a `core.Mesh(vertices, faces)` surface (world space, modifiers applied)."""
    from core.surfaces import Mesh

    vertices, faces = mesh_from_object(obj, dtype, depsgraph)
    return Mesh(vertices, faces)
