"""Scene files: TOML (read with the standard library's `tomllib`) to a `core.scene.Scene`.

The schema is in SCENES.md. Every wrong key, type, shape or value raises
`SceneFileError`, whose message names the file, the line (where it can be found), the
key path (`element[2].radius`), what was expected and what came.
"""
import difflib
import math
import os
import re
import tomllib

import torch

from . import materials
from .detector import Detector
from .scene import INTERACTIONS, Element, Light, Scene
from .sources import CollimatedSource, ConeSource, PointSource
from .surfaces import Plane, Sphere


class SceneFileError(ValueError):
    def __init__(self, message, filename=None, line=None):
        self.filename, self.line = filename, line
        where = f"{filename}:{line}: " if filename and line else (f"{filename}: " if filename else "")
        super().__init__(where + message)


def _describe(value):
    if isinstance(value, bool):
        return f"{value!r} (a boolean)"
    if isinstance(value, str):
        return f"{value!r} (a string)"
    if isinstance(value, (int, float)):
        return f"{value!r}"
    if isinstance(value, list):
        text = repr(value)
        return (text if len(text) < 60 else text[:57] + "...") + f" (a list of {len(value)})"
    if isinstance(value, dict):
        return f"a table with keys {sorted(value)}"
    return f"{value!r} ({type(value).__name__})"


class _Reader:
    """Reads one TOML table, checking each key and remembering which were used."""

    def __init__(self, table, path, context):
        self.table, self.path, self.context, self.used = table, path, context, set()
        if not isinstance(table, dict):
            self.fail(None, "a table", table)

    def key(self, name):
        return f"{self.path}.{name}" if name else self.path

    def fail(self, name, expected, got):
        raise self.context.error(self.key(name), f"expected {expected}, got {_describe(got)}")

    def has(self, name):
        return name in self.table

    def get(self, name, kind, default=None, required=False, **limits):
        self.used.add(name)
        if name not in self.table:
            if required:
                unknown = sorted(set(self.table) - self.used)
                close = difflib.get_close_matches(name, unknown, n=1)
                if close:
                    raise self.context.error(self.key(close[0]), f"unknown key (did you mean {name!r}?)")
                raise self.context.error(self.key(name), f"missing (required: {KINDS[kind][0](**limits)})", anchor=self.path)
            return default
        value = self.table[name]
        describe, check = KINDS[kind]
        ok, converted = check(value, **limits)
        if not ok:
            self.fail(name, describe(**limits), value)
        return converted

    def done(self):
        unknown = sorted(set(self.table) - self.used)
        if unknown:
            name = unknown[0]
            close = difflib.get_close_matches(name, sorted(self.used), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise self.context.error(self.key(name), f"unknown key{hint}; expected one of {', '.join(sorted(self.used))}")


def _number(value, low=None, high=None, low_open=False):
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        return False, None
    if low is not None and (value < low or (low_open and value == low)):
        return False, None
    if high is not None and value > high:
        return False, None
    return True, float(value)


def _number_text(low=None, high=None, low_open=False):
    if low is None and high is None:
        return "a finite number"
    if high is None:
        return f"a number {'>' if low_open else '>='} {low:g}"
    return f"a number in {'(' if low_open else '['}{low:g}, {high:g}]"


def _integer(value, low=1, high=None):
    if isinstance(value, bool) or not isinstance(value, int) or value < low or (high is not None and value > high):
        return False, None
    return True, value


def _vector(value, size=3, low=None, low_open=False, integer=False):
    if not isinstance(value, list) or len(value) != size:
        return False, None
    out = []
    for v in value:
        ok, x = _integer(v, low if low is not None else -(1 << 62)) if integer else _number(v, low, None, low_open)
        if not ok:
            return False, None
        out.append(x)
    return True, out


def _vector_text(size=3, low=None, low_open=False, integer=False):
    kind = "integers" if integer else "numbers"
    bound = "" if low is None else f" {'>' if low_open else '>='} {low:g}"
    return f"a list of {size} {kind}{bound}"


def _choice(value, choices=()):
    return (isinstance(value, str) and value in choices), value


def _rows(value, size=3, integer=False, low=None):
    if not isinstance(value, list) or not value:
        return False, None
    out = []
    for row in value:
        ok, converted = _vector(row, size=size, integer=integer, low=low)
        if not ok:
            return False, None
        out.append(converted)
    return True, out


def _string(value):
    return isinstance(value, str) and bool(value.strip()), value


KINDS = {
    "number": (_number_text, _number),
    "integer": (lambda low=1, high=None: f"an integer >= {low}" + (f" and <= {high}" if high is not None else ""), _integer),
    "vector": (_vector_text, _vector),
    "choice": (lambda choices=(): "one of " + ", ".join(repr(c) for c in choices), _choice),
    "rows": (lambda size=3, integer=False, low=None: f"a non-empty list of [{', '.join(['int' if integer else 'x'] * size)}] rows", _rows),
    "string": (lambda: "a non-empty string", _string),
}


class _Context:
    def __init__(self, filename, text):
        self.filename, self.lines = filename, (text or "").splitlines()

    def line_of(self, path):
        """Best-effort line number of a key path such as `element[2].radius`."""
        parts = re.findall(r"([A-Za-z_][\w-]*)(?:\[(\d+)\])?", path)
        if not parts or not self.lines:
            return None
        (table, index), rest = parts[0], parts[1:]
        header = re.compile(rf"^\s*\[\[\s*{re.escape(table)}\s*\]\]" if index else rf"^\s*\[\s*{re.escape(table)}\s*\]")
        starts = [i for i, line in enumerate(self.lines) if header.match(line)]
        which = int(index) if index else 0
        if which >= len(starts):
            return None
        start = starts[which]
        if not rest:
            return start + 1
        key = re.compile(rf"^\s*{re.escape(rest[0][0])}\s*=")
        for i in range(start + 1, len(self.lines)):
            if re.match(r"^\s*\[", self.lines[i]):
                break
            if key.match(self.lines[i]):
                return i + 1
        return start + 1

    def error(self, path, message, anchor=None):
        return SceneFileError(f"{path}: {message}", self.filename, self.line_of(anchor or path))


def _material(reader, interaction):
    if interaction != "refract":
        for name in ("ior", "glass"):
            if reader.has(name):
                reader.get(name, "number" if name == "ior" else "string")
                raise reader.context.error(reader.key(name), f"only a 'glass' material refracts; material is {interaction!r}")
        return None
    if reader.has("ior") and reader.has("glass"):
        raise reader.context.error(reader.key("glass"), "give either 'ior' or 'glass', not both")
    if reader.has("glass"):
        name = reader.get("glass", "choice", choices=tuple(sorted(materials.GLASSES)))
        return materials.glass(name)
    return materials.Constant(reader.get("ior", "number", required=True, low=1.0))


MATERIALS = {"glass": "refract", "mirror": "reflect", "absorber": "absorb"}
SHAPES = ("sphere", "plane", "rectangle", "prism", "mesh", "planar_mesh")


def rectangle_triangles(center, normal, size, up=None):
    """Two triangles `[2, 3, 3]` for a rectangle, wound so that their normal is `normal`."""
    from .detector import orthonormal_frame

    right, upv, n = orthonormal_frame(torch.as_tensor(normal, dtype=torch.get_default_dtype()),
                                      None if up is None else torch.as_tensor(up, dtype=torch.get_default_dtype()))
    c = torch.as_tensor(center, dtype=torch.get_default_dtype())
    r, u = right * size[0] / 2, upv * size[1] / 2
    a, b, cc, d = c - r - u, c + r - u, c + r + u, c - r + u
    return torch.stack((torch.stack((a, b, cc)), torch.stack((a, cc, d))))


def prism_triangles(center, side, length, axis=(0.0, 1.0, 0.0), up=(0.0, 0.0, 1.0)):
    """A closed equilateral triangular prism `[8, 3, 3]`, outward normals.

    The triangle's edge is `side`, the prism runs `length` along `axis`, one apex points
    along `up` (which must not be parallel to `axis`).
    """
    from .detector import orthonormal_frame

    a = torch.as_tensor(axis, dtype=torch.get_default_dtype())
    right, upv, n = orthonormal_frame(a, torch.as_tensor(up, dtype=torch.get_default_dtype()))
    c = torch.as_tensor(center, dtype=torch.get_default_dtype())
    radius = side / math.sqrt(3.0)
    corners = [c + radius * (math.cos(t) * right + math.sin(t) * upv) for t in (math.pi / 2, math.pi / 2 + 2 * math.pi / 3, math.pi / 2 + 4 * math.pi / 3)]
    half = n * length / 2
    front = [p + half for p in corners]
    back = [p - half for p in corners]
    tris = [(front[0], front[1], front[2]), (back[0], back[2], back[1])]
    for i in range(3):
        j = (i + 1) % 3
        tris += [(back[i], back[j], front[j]), (back[i], front[j], front[i])]
    tris = torch.stack([torch.stack(t) for t in tris])
    # Orient every face outward (away from the centre).
    normals = torch.linalg.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0])
    outward = ((tris.mean(1) - c) * normals).sum(-1) > 0
    return torch.where(outward[:, None, None], tris, tris[:, [0, 2, 1]])


def _mesh_surface(triangles):
    try:
        from .mesh import Mesh
    except ImportError:
        Mesh = None
    if Mesh is not None:
        return Mesh.from_triangles(triangles) if hasattr(Mesh, "from_triangles") else Mesh(triangles)
    from .surfaces import Triangles

    return Triangles(triangles)


def _element(reader, index):
    name = reader.get("name", "string", default=f"element {index}")
    material = reader.get("material", "choice", required=True, choices=tuple(MATERIALS))
    interaction = MATERIALS[material]
    shape = reader.get("shape", "choice", required=True, choices=SHAPES)
    if shape == "sphere":
        surface = Sphere(reader.get("center", "vector", required=True), reader.get("radius", "number", required=True, low=0.0, low_open=True))
    elif shape == "plane":
        normal = reader.get("normal", "vector", required=True)
        if not any(normal):
            reader.fail("normal", "a non-zero vector", normal)
        surface = Plane(reader.get("point", "vector", required=True), normal)
    elif shape == "rectangle":
        normal = reader.get("normal", "vector", required=True)
        if not any(normal):
            reader.fail("normal", "a non-zero vector", normal)
        surface = _mesh_surface(rectangle_triangles(reader.get("center", "vector", required=True), normal,
                                                    reader.get("size", "vector", required=True, size=2, low=0.0, low_open=True),
                                                    reader.get("up", "vector")))
    elif shape == "prism":
        surface = _mesh_surface(prism_triangles(reader.get("center", "vector", required=True),
                                                reader.get("side", "number", required=True, low=0.0, low_open=True),
                                                reader.get("length", "number", required=True, low=0.0, low_open=True),
                                                reader.get("axis", "vector", default=[0.0, 1.0, 0.0]),
                                                reader.get("up", "vector", default=[0.0, 0.0, 1.0])))
    elif shape == "mesh":
        vertices = reader.get("vertices", "rows", required=True)
        faces = reader.get("faces", "rows", required=True, integer=True, low=0)
        bad = [f for f in faces if max(f) >= len(vertices)]
        if bad:
            reader.fail("faces", f"vertex indices below {len(vertices)} (the number of vertices)", bad[0])
        v = torch.tensor(vertices)
        surface = _mesh_surface(v[torch.tensor(faces)])
    else:
        from .raytracing import planar_mesh

        pm = planar_mesh(size=reader.get("size", "vector", required=True, size=2, low=0.0, low_open=True),
                         number_of_meshes=reader.get("number_of_meshes", "vector", required=True, size=2, integer=True, low=1),
                         angles=reader.get("angles", "vector", default=[0.0, 0.0, 0.0]),
                         offset=reader.get("offset", "vector", default=[0.0, 0.0, 0.0]))
        surface = _mesh_surface(pm.get_triangles().detach())
    mat = _material(reader, interaction)
    color = reader.get("color", "vector", low=0.0)
    reader.done()
    element = Element(name, surface, interaction, mat, None if color is None else tuple(color))
    element.shape = shape
    return element


def _source(reader):
    kind = reader.get("type", "choice", required=True, choices=("point", "cone", "collimated"))
    common = dict(rays=reader.get("rays", "integer", default=1000, low=1, high=50_000_000),
                  wavelength=reader.get("wavelength", "number", default=550.0, low=100.0, high=20000.0),
                  power=reader.get("power", "number", default=1.0, low=0.0))
    if kind == "point":
        source = PointSource(reader.get("position", "vector", required=True), **common)
    elif kind == "cone":
        source = ConeSource(reader.get("position", "vector", required=True), _direction(reader),
                            reader.get("half_angle", "number", default=10.0, low=0.0, low_open=True, high=180.0), **common)
    else:
        source = CollimatedSource(reader.get("center", "vector", required=True), _direction(reader),
                                  reader.get("size", "vector", default=[1.0, 1.0], size=2, low=0.0), up=reader.get("up", "vector"), **common)
    reader.done()
    return source


def _direction(reader, name="direction"):
    value = reader.get(name, "vector", required=True)
    if not any(value):
        reader.fail(name, "a non-zero vector", value)
    return value


def _camera(reader):
    position = reader.get("position", "vector", required=True)
    look_at = reader.get("look_at", "vector", required=True)
    up = reader.get("up", "vector", default=[0.0, 0.0, 1.0])
    fov = reader.get("fov", "number", default=40.0, low=0.0, low_open=True, high=179.0)
    resolution = reader.get("resolution", "vector", default=[640, 480], size=2, integer=True, low=1)
    reader.done()
    if position == look_at:
        raise reader.context.error(reader.key("look_at"), f"expected a point other than the camera's position {position}")
    from .camera import PinholeCamera

    return PinholeCamera(resolution=tuple(resolution), fov=fov, position=position, look_at=look_at, up=up)


def parse_scene(data, filename=None, text=None):
    """A `Scene` from the parsed TOML `data` (a dict)."""
    context = _Context(filename, text)
    tables = ("scene", "source", "element", "detector", "camera", "light", "render")
    unknown = sorted(set(data) - set(tables))
    if unknown:
        close = difflib.get_close_matches(unknown[0], tables, n=1)
        hint = f" (did you mean [{close[0]}]?)" if close else ""
        raise context.error(unknown[0], f"unknown table{hint}; expected scene, source, element, detector, camera, light, render")
    head = _Reader(data.get("scene", {}), "scene", context)
    name = head.get("name", "string", default=os.path.splitext(os.path.basename(filename))[0] if filename else "scene")
    max_bounces = head.get("max_bounces", "integer", default=16, low=1, high=10_000)
    ambient = head.get("ambient_index", "number", default=1.0, low=0.0, low_open=True)
    head.done()
    for table, kind in (("source", "array"), ("element", "array"), ("light", "array")):
        if table in data and not (isinstance(data[table], list) and all(isinstance(t, dict) for t in data[table])):
            raise context.error(table, f"expected an array of tables ([[{table}]]), got {_describe(data[table])}")
    sources = [_source(_Reader(t, f"source[{i}]", context)) for i, t in enumerate(data.get("source", []))]
    if not sources:
        raise context.error("source", "missing: a scene needs at least one [[source]]")
    elements = [_element(_Reader(t, f"element[{i}]", context), i) for i, t in enumerate(data.get("element", []))]
    detector = None
    if "detector" in data:
        r = _Reader(data["detector"], "detector", context)
        normal = _direction(r, "normal")
        detector = Detector(r.get("center", "vector", required=True), normal,
                            r.get("size", "vector", required=True, size=2, low=0.0, low_open=True),
                            tuple(r.get("resolution", "vector", default=[128, 128], size=2, integer=True, low=1)),
                            up=r.get("up", "vector"))
        r.done()
    camera = _camera(_Reader(data["camera"], "camera", context)) if "camera" in data else None
    lights = []
    for i, t in enumerate(data.get("light", [])):
        r = _Reader(t, f"light[{i}]", context)
        lights.append(Light(r.get("type", "choice", required=True, choices=("point", "sun", "area")),
                            tuple(r.get("position", "vector", required=True)), r.get("power", "number", default=100.0, low=0.0),
                            tuple(r.get("color", "vector", default=[1.0, 1.0, 1.0], low=0.0)), r.get("size", "number", default=0.1, low=0.0)))
        r.done()
    render = {}
    if "render" in data:
        r = _Reader(data["render"], "render", context)
        render = dict(samples=r.get("samples", "integer", default=32, low=1, high=100_000), seed=r.get("seed", "integer", default=0, low=0),
                      draw_rays=r.get("draw_rays", "integer", default=200, low=0), ray_radius=r.get("ray_radius", "number", default=0.01, low=0.0, low_open=True),
                      background=tuple(r.get("background", "vector", default=[0.05, 0.05, 0.05], low=0.0)))
        r.done()
    return Scene(sources, elements, detector, camera, lights, ambient, max_bounces, name, render)


def load_scene(filename):
    """Read and check a scene file; raises `SceneFileError` naming the problem."""
    filename = os.fspath(filename)
    try:
        with open(filename, "rb") as stream:
            raw = stream.read()
    except OSError as error:
        raise SceneFileError(f"cannot read the scene file ({error.strerror})", filename) from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise SceneFileError("expected a UTF-8 text file (TOML)", filename) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        match = re.search(r"line (\d+)", str(error))
        raise SceneFileError(f"not valid TOML: {error}", filename, int(match.group(1)) if match else None) from None
    return parse_scene(data, filename, text)
