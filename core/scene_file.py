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
from .expressions import FUNCTIONS, RESERVED, ExpressionError, compile_expression
from .detector import Detector
from .interactions import INTERACTIONS
from .elements import Element, IdealLens, Lens, Stop
from .scene import Light, Scene
from .sources import MAX_RAYS, CollimatedSource, ConeSource, PointSource
from .geometry import prism_triangles, rectangle_triangles
from .surfaces import Circular, Mesh, Plane, Rectangular, Sphere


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


def _numbers(value):
    ok = isinstance(value, list) and bool(value) and all(_number(v)[0] for v in value)
    return ok, [float(v) for v in value] if ok else None


def _booleans(value, size=2):
    return isinstance(value, list) and len(value) == size and all(isinstance(v, bool) for v in value), value


def _grid_or_file(value):
    """A file name, or a list of lists of finite numbers (the rows' lengths are checked later)."""
    if isinstance(value, str):
        return bool(value.strip()), value
    ok = isinstance(value, list) and bool(value) and all(_numbers(row)[0] for row in value)
    return ok, [_numbers(row)[1] for row in value] if ok else None


KINDS = {
    "number": (_number_text, _number),
    "integer": (lambda low=1, high=None: f"an integer >= {low}" + (f" and <= {high}" if high is not None else ""), _integer),
    "vector": (_vector_text, _vector),
    "choice": (lambda choices=(): "one of " + ", ".join(repr(c) for c in choices), _choice),
    "rows": (lambda size=3, integer=False, low=None: f"a non-empty list of [{', '.join(['int' if integer else 'x'] * size)}] rows", _rows),
    "string": (lambda: "a non-empty string", _string),
    "boolean": (lambda: "true or false", lambda value: (isinstance(value, bool), value)),
    "numbers": (lambda: "a non-empty list of numbers", _numbers),
    "booleans": (lambda size=2: f"a list of {size} booleans (true or false)", _booleans),
    "heights": (lambda: "a .npy or .png file name, or an inline array [[h, h, ...], ...] of numbers", _grid_or_file),
}


class _Context:
    def __init__(self, filename, text):
        self.filename, self.lines = filename, (text or "").splitlines()
        # files a scene names (height fields) are relative to the scene file's folder
        self.directory = os.path.dirname(os.path.abspath(filename)) if filename else os.getcwd()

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


def _glass(reader, name, value, key):
    """A catalogue glass by name, or an index for a number; errors name `key`."""
    if isinstance(value, bool) or not isinstance(value, (str, int, float)):
        raise reader.context.error(key, f"expected a glass name or an index of refraction, got {_describe(value)}")
    if isinstance(value, str):
        try:
            return materials.glass(value)
        except ValueError as error:
            raise reader.context.error(key, str(error).replace("glass: ", "")) from None
    if not value >= 1.0:
        raise reader.context.error(key, f"expected an index of refraction >= 1, got {value!r}")
    return materials.Constant(value)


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
        return _glass(reader, "glass", reader.get("glass", "string"), reader.key("glass"))
    return materials.Constant(reader.get("ior", "number", required=True, low=1.0))


MATERIALS = {"glass": "refract", "mirror": "reflect", "absorber": "absorb"}


def _aperture(reader):
    """An optional clear aperture: `diameter` (and `inner_diameter`) or `size` [w, h]."""
    diameter = reader.get("diameter", "number", low=0.0, low_open=True)
    size = reader.get("size", "vector", size=2, low=0.0, low_open=True)
    inner = reader.get("inner_diameter", "number", low=0.0)
    if diameter is not None and size is not None:
        raise reader.context.error(reader.key("size"), "give either 'diameter' or 'size', not both")
    if diameter is not None:
        if inner is not None and not inner < diameter:
            raise reader.context.error(reader.key("inner_diameter"), f"expected a number below diameter = {diameter:g}, got {inner!r}")
        return Circular(diameter / 2, (inner or 0.0) / 2)
    if inner is not None:
        raise reader.context.error(reader.key("inner_diameter"), "needs 'diameter' (an annulus)")
    return None if size is None else Rectangular(*size)


def _sphere(reader):
    return Sphere(reader.get("center", "vector", required=True), reader.get("radius", "number", required=True, low=0.0, low_open=True))


def _plane(reader):
    normal = _direction(reader, "normal")
    return Plane(reader.get("point", "vector", required=True), normal, _aperture(reader), reader.get("up", "vector"))


def _rectangle(reader):
    normal = _direction(reader, "normal")
    return Mesh.from_triangles(rectangle_triangles(reader.get("center", "vector", required=True), normal,
                                                   reader.get("size", "vector", required=True, size=2, low=0.0, low_open=True),
                                                   reader.get("up", "vector")))


def _prism(reader):
    return Mesh.from_triangles(prism_triangles(reader.get("center", "vector", required=True),
                                               reader.get("side", "number", required=True, low=0.0, low_open=True),
                                               reader.get("length", "number", required=True, low=0.0, low_open=True),
                                               reader.get("axis", "vector", default=[0.0, 1.0, 0.0]),
                                               reader.get("up", "vector", default=[0.0, 0.0, 1.0])))


def _mesh(reader):
    vertices = reader.get("vertices", "rows", required=True)
    faces = reader.get("faces", "rows", required=True, integer=True, low=0)
    bad = [f for f in faces if max(f) >= len(vertices)]
    if bad:
        reader.fail("faces", f"vertex indices below {len(vertices)} (the number of vertices)", bad[0])
    return Mesh(vertices, faces)


def _planar_mesh(reader):
    from .raytracing import planar_mesh

    pm = planar_mesh(size=reader.get("size", "vector", required=True, size=2, low=0.0, low_open=True),
                     number_of_meshes=reader.get("number_of_meshes", "vector", required=True, size=2, integer=True, low=1),
                     angles=reader.get("angles", "vector", default=[0.0, 0.0, 0.0]),
                     offset=reader.get("offset", "vector", default=[0.0, 0.0, 0.0]))
    return Mesh.from_triangles(pm.get_triangles().detach().double())


def _sag_values(reader, table, key):
    """radius, conic, aspheric of one sag surface table; errors name `key`."""
    if not isinstance(table, dict):
        raise reader.context.error(key, f"expected a table such as {{ radius = 50.0 }}, got {_describe(table)}")
    unknown = sorted(set(table) - {"radius", "conic", "aspheric"})
    if unknown:
        raise reader.context.error(f"{key}.{unknown[0]}", "unknown key; expected radius, conic, aspheric")
    out = {}
    for name, default in (("radius", math.inf), ("conic", 0.0)):
        value = table.get(name, default)
        ok, value = (True, value) if name == "radius" and isinstance(value, float) and math.isinf(value) else _number(value)
        if not ok:
            raise reader.context.error(f"{key}.{name}", f"expected a number (inf or 0: flat), got {_describe(table[name])}")
        out[name] = value
    aspheric = table.get("aspheric", [])
    if not isinstance(aspheric, list) or not all(_number(a)[0] for a in aspheric):
        raise reader.context.error(f"{key}.aspheric", f"expected a list of numbers A4, A6, ..., got {_describe(aspheric)}")
    out["aspheric"] = [float(a) for a in aspheric]
    return out


def _lens(reader, name, color):
    raw = reader.table.get("surfaces")
    reader.used.add("surfaces")
    if not isinstance(raw, list) or len(raw) < 2:
        if raw is None:
            raise reader.context.error(reader.key("surfaces"), "missing (required: a list of 2 or more tables such as { radius = 50.0 })", anchor=reader.path)
        raise reader.context.error(reader.key("surfaces"), f"expected a list of 2 or more tables such as {{ radius = 50.0 }}, got {_describe(raw)}")
    surfaces = [_sag_values(reader, t, f"{reader.key('surfaces')}[{j}]") for j, t in enumerate(raw)]
    gaps = len(surfaces) - 1
    thickness = reader.table.get("thickness")
    reader.used.add("thickness")
    if isinstance(thickness, (int, float)) and not isinstance(thickness, bool):
        thickness = [thickness]
    ok = isinstance(thickness, list) and all(_number(t, 0.0)[0] for t in thickness)
    if not ok or len(thickness) != gaps:
        what = "missing" if thickness is None else f"got {_describe(reader.table.get('thickness'))}"
        raise reader.context.error(reader.key("thickness"), f"expected {gaps} centre thickness(es) >= 0, one per gap between "
                                   f"the {len(surfaces)} surfaces; {what}", anchor=reader.path if thickness is None else None)
    glass = reader.table.get("glass")
    reader.used.add("glass")
    if isinstance(glass, (str, int, float)) and not isinstance(glass, bool):
        glass = [glass]
    if not isinstance(glass, list) or len(glass) != gaps:
        what = "missing" if glass is None else f"got {_describe(reader.table.get('glass'))}"
        raise reader.context.error(reader.key("glass"), f"expected {gaps} glass(es), one per gap (catalogue names or indices); {what}",
                                   anchor=reader.path if glass is None else None)
    glasses = [_glass(reader, "glass", g, f"{reader.key('glass')}[{j}]") for j, g in enumerate(glass)]
    diameter = reader.get("diameter", "number", required=True, low=0.0, low_open=True)
    position = reader.get("position", "vector", default=[0.0, 0.0, 0.0])
    axis = reader.get("axis", "vector", default=[0.0, 0.0, 1.0])
    if not any(axis):
        reader.fail("axis", "a non-zero vector", axis)
    up = reader.get("up", "vector")
    try:
        return Lens(name, surfaces, [float(t) for t in thickness], glasses, diameter, position, axis, up, color)
    except ValueError as error:
        text = str(error)
        text = text[len(name) + 2:] if text.startswith(name + ": ") else text
        key, _, rest = text.partition(": ")
        path = reader.key(key) if re.fullmatch(r"[a-z_]+(\[\d+\])?", key) else reader.path
        raise reader.context.error(path, rest if path != reader.path else text) from None


def _stop(reader, name, color):
    diameter = reader.get("diameter", "number", low=0.0, low_open=True)
    size = reader.get("size", "vector", size=2, low=0.0, low_open=True)
    openings = _openings(reader) if reader.has("openings") else None
    reader.used.add("openings")
    given = [key for key, value in (("diameter", diameter), ("size", size), ("openings", openings)) if value is not None]
    if len(given) != 1:
        if given:
            raise reader.context.error(reader.key(given[1]), f"give a stop exactly one of 'diameter', 'size' [w, h] or "
                                       f"'openings' (its opening), not both {given[0]!r} and {given[1]!r}")
        raise reader.context.error(reader.key("diameter"), "give a stop either 'diameter', 'size' [w, h] or 'openings' (its opening)",
                                   anchor=reader.path)
    center, normal, up = reader.get("center", "vector", required=True), _direction(reader, "normal"), reader.get("up", "vector")
    try:
        return Stop(name, center, normal, diameter, size, up, color, openings=openings)
    except ValueError as error:
        raise _element_error(reader, name, error) from None


def _element_error(reader, name, error):
    """A ValueError of an element's constructor ('name: key: message', the key possibly
    `openings[1].size`) as a SceneFileError naming the key path in the file."""
    text = str(error)
    text = text[len(name) + 2:] if text.startswith(name + ": ") else text
    key, _, rest = text.partition(": ")
    if re.fullmatch(r"[a-z_]+(\[\d+\])?(\.[a-z_]+)?", key):
        return reader.context.error(reader.key(key), rest)
    if re.match(r"openings\[\d+\] and openings\[\d+\]", text):  # two openings overlap
        return reader.context.error(reader.key("openings"), text)
    return reader.context.error(reader.path, text)


def _openings(reader):
    """A stop's `openings`: an array of inline tables `{ center = [x, y], size = [w, h] }`
    or `{ center = [x, y], diameter = D }`; errors name `element[i].openings[j].key`."""
    key = reader.key("openings")
    value = reader.table["openings"]
    example = "{ center = [x, y], size = [w, h] } or { center = [x, y], diameter = D }"
    if not isinstance(value, list) or not value:
        raise reader.context.error(key, f"expected a non-empty array of inline tables such as {example}, got {_describe(value)}")
    out = []
    for j, table in enumerate(value):
        item = _Reader(table, f"{key}[{j}]", reader.context) if isinstance(table, dict) else None
        if item is None:
            raise reader.context.error(f"{key}[{j}]", f"expected an inline table such as {example}, got {_describe(table)}")
        center = item.get("center", "vector", required=True, size=2)
        size = item.get("size", "vector", size=2, low=0.0, low_open=True)
        diameter = item.get("diameter", "number", low=0.0, low_open=True)
        item.done()
        if (size is None) == (diameter is None):
            raise reader.context.error(item.key("size" if size is not None else ""),
                                       "give an opening either 'size' [w, h] (a rectangle) or 'diameter' (a circle), "
                                       f"not {'both' if size is not None else 'neither'}")
        out.append({"center": center, "size": size} if size is not None else {"center": center, "diameter": diameter})
    return out


def _ideal_lens(reader, name, color):
    center = reader.get("center", "vector", required=True)
    normal = _direction(reader, "normal")
    focal_length = reader.get("focal_length", "number", required=True)
    if focal_length == 0:
        reader.fail("focal_length", "a non-zero number (> 0 converging, < 0 diverging)", 0.0)
    diameter = reader.get("diameter", "number", low=0.0, low_open=True)
    up = reader.get("up", "vector")
    try:
        return IdealLens(name, center, normal, focal_length, diameter, up, color)
    except ValueError as error:
        raise _element_error(reader, name, error) from None


# ------------------------------------------------------- implicit, parametric, height fields
class _Field:
    """F(points [m, 3], **parameters) from an expression in x, y, z (picklable: it holds the text)."""

    def __init__(self, expression):
        self.expression, self.text = expression, expression.text

    def __call__(self, points, **parameters):
        return self.expression(x=points[:, 0], y=points[:, 1], z=points[:, 2], **parameters)


class _Patch:
    """points(u [m], v [m], **parameters) -> [m, 3] from three expressions in u, v."""

    def __init__(self, x, y, z):
        self.coordinates, self.text = (x, y, z), f"({x.text}, {y.text}, {z.text})"

    def __call__(self, u, v, **parameters):
        return torch.stack([c(u=u, v=v, **parameters) for c in self.coordinates], -1)


class _Profile:
    """f(u [m], **parameters) -> [m] from an expression in u (a surface of revolution's profile)."""

    def __init__(self, expression):
        self.expression, self.text = expression, expression.text

    def __call__(self, u, **parameters):
        return self.expression(u=u, **parameters)


def _parameters(reader, coordinates):
    """The `parameters` table: name -> finite number, names clear of coordinates and functions."""
    reader.used.add("parameters")
    table = reader.table.get("parameters", {})
    key = reader.key("parameters")
    if not isinstance(table, dict):
        raise reader.context.error(key, f"expected a table of numbers such as {{ a = 0.1 }}, got {_describe(table)}")
    out = {}
    for name, value in table.items():
        if not name.isidentifier() or name.startswith("_"):
            raise reader.context.error(key, f"expected parameter names such as a or k2 (letters, digits and _, not starting with _), got {name!r}")
        if name in coordinates:
            raise reader.context.error(f"{key}.{name}", f"the parameter name {name!r} is taken by a coordinate "
                                       f"({', '.join(coordinates)}); choose another name")
        if name in RESERVED:
            what = f"the function {name}()" if name in FUNCTIONS else f"the constant {name}"
            raise reader.context.error(f"{key}.{name}", f"the parameter name {name!r} is taken by {what} of expressions; "
                                       "choose another name")
        ok, number = _number(value)
        if not ok:
            raise reader.context.error(f"{key}.{name}", f"expected a finite number, got {_describe(value)}")
        out[name] = number
    return out


def _expression(reader, name, names):
    """The required expression key `name`, compiled; its errors name the key."""
    text = reader.get(name, "string", required=True)
    try:
        return compile_expression(text, names, reader.key(name))
    except ExpressionError as error:
        raise reader.context.error(error.key, error.reason) from None


def _unused(reader, parameters, expressions):
    used = set().union(*(e.names for e in expressions))
    keys = [e.key.rsplit(".", 1)[-1] for e in expressions]
    keys = keys[0] if len(keys) == 1 else ", ".join(keys[:-1]) + " or " + keys[-1]
    for name in parameters:
        if name not in used:
            raise reader.context.error(f"{reader.key('parameters')}.{name}", f"unused parameter {name!r}: not used by {keys}")


def _range(reader, name):
    value = reader.get(name, "vector", size=2, required=True)
    if not value[0] < value[1]:
        reader.fail(name, f"[{name}0, {name}1] with {name}0 < {name}1", value)
    return tuple(value)


def _bounds(reader, name="bounds"):
    rows = reader.get(name, "rows", required=True)
    if len(rows) != 2:
        reader.fail(name, "two rows [[lo x, y, z], [hi x, y, z]]", reader.table[name])
    lo, hi = rows
    bad = [i for i in range(3) if not lo[i] < hi[i]]
    if bad:
        i = bad[0]
        raise reader.context.error(reader.key(name), f"expected lo < hi on every axis, got lo {lo} and hi {hi} "
                                   f"({'xyz'[i]}: {lo[i]:g} >= {hi[i]:g})")
    return (lo, hi)


def _construct(reader, constructor, *args, **kwargs):
    """Calls a surface's constructor; its ValueError `key: reason` is reported at that key."""
    try:
        return constructor(*args, **kwargs)
    except (ValueError, TypeError) as error:
        text = str(error)
        key, _, rest = text.partition(": ")
        if rest and re.fullmatch(r"[A-Za-z_]\w*(\[\d+\])?(\.[A-Za-z_]\w*)*", key) and key.split(".")[0].split("[")[0] in reader.table:
            raise reader.context.error(reader.key(key), rest) from None
        raise reader.context.error(reader.path, text) from None


def _implicit(reader):
    from .surfaces.implicit import Implicit

    coordinates = ("x", "y", "z")
    parameters = _parameters(reader, coordinates)
    expression = _expression(reader, "expression", coordinates + tuple(parameters))
    _unused(reader, parameters, [expression])
    bounds = _bounds(reader)
    lipschitz = reader.get("lipschitz", "number", low=0.0, low_open=True)
    return _construct(reader, Implicit, _Field(expression), bounds, parameters, lipschitz)


def _torus(reader):
    from .surfaces.implicit import torus

    major = reader.get("major_radius", "number", required=True, low=0.0, low_open=True)
    minor = reader.get("minor_radius", "number", required=True, low=0.0, low_open=True)
    if not minor < major:
        reader.fail("minor_radius", f"a number below major_radius = {major:g}", reader.table["minor_radius"])
    return _construct(reader, torus, major, minor, reader.get("center", "vector", default=[0.0, 0.0, 0.0]),
                      _direction(reader, "axis", [0.0, 0.0, 1.0]))


def _superellipsoid(reader):
    from .surfaces.implicit import superellipsoid

    return _construct(reader, superellipsoid, reader.get("radii", "vector", required=True, low=0.0, low_open=True),
                      reader.get("exponents", "vector", size=2, default=[1.0, 1.0], low=0.0, low_open=True),
                      reader.get("center", "vector", default=[0.0, 0.0, 0.0]))


def _gyroid(reader):
    from .surfaces.implicit import gyroid

    return _construct(reader, gyroid, reader.get("period", "number", required=True, low=0.0, low_open=True),
                      reader.get("thickness", "number", required=True, low=0.0, low_open=True), _bounds(reader))


def _parametric(reader):
    from .surfaces.parametric import Parametric

    coordinates = ("u", "v")
    parameters = _parameters(reader, coordinates)
    x, y, z = (_expression(reader, name, coordinates + tuple(parameters)) for name in ("x", "y", "z"))
    _unused(reader, parameters, [x, y, z])
    periodic = reader.get("periodic", "booleans", default=[False, False])
    return _construct(reader, Parametric, _Patch(x, y, z), _range(reader, "u"), _range(reader, "v"), parameters,
                      tuple(periodic))


def _revolution(reader):
    from .surfaces.parametric import revolution

    parameters = _parameters(reader, ("u",))
    radius, height = (_expression(reader, name, ("u",) + tuple(parameters)) for name in ("radius", "height"))
    _unused(reader, parameters, [radius, height])
    return _construct(reader, revolution, _Profile(radius), _Profile(height), _range(reader, "u"),
                      reader.get("center", "vector", default=[0.0, 0.0, 0.0]), _direction(reader, "axis", [0.0, 0.0, 1.0]),
                      parameters)


def _zernike(reader):
    from .surfaces.parametric import zernike

    coefficients = reader.get("coefficients", "numbers", required=True)
    return _construct(reader, zernike, coefficients, reader.get("radius", "number", required=True, low=0.0, low_open=True),
                      reader.get("center", "vector", default=[0.0, 0.0, 0.0]), _direction(reader, "axis", [0.0, 0.0, 1.0]))


MIN_HEIGHTS = 4  # a height field's grid has at least this many points along each side
LUMA = (0.2126, 0.7152, 0.0722)  # Rec. 709 luminance of an RGB height image's values


def _heights_png(reader, path):
    import numpy as np
    from PIL import Image

    key = reader.key("heights")
    try:
        with Image.open(path) as image:
            image.load()
            mode = image.mode
            if mode in ("I;16", "I;16B", "I;16L", "I"):
                grey, full = np.asarray(image, dtype=np.float64), 65535.0
            else:
                if mode in ("P", "PA", "1", "CMYK", "YCbCr", "LAB", "HSV"):
                    image, mode = image.convert("RGB"), "RGB"
                values = np.asarray(image, dtype=np.float64)
                full = 255.0
                if values.ndim == 3:  # L+alpha or RGB(A): the alpha channel is ignored
                    values = values[..., 0] if values.shape[-1] <= 2 else values[..., :3] @ np.array(LUMA)
                grey = values
    except (OSError, Image.DecompressionBombError) as error:
        raise reader.context.error(key, f"cannot read the PNG file {path!r} ({error})") from None
    return grey[::-1] / full  # the image's top row is the +y edge: the grid's last row


def _heights(reader):
    """The grid of control heights [ny, nx] as `Heightfield` takes it (row j at
    y = -h/2 + j h / (ny - 1)): a .npy file or an inline array as given, a PNG flipped
    (its top row is the +y edge, as the image is seen)."""
    import numpy as np

    key = reader.key("heights")
    value = reader.get("heights", "heights", required=True)
    if isinstance(value, str):
        path = os.path.join(reader.context.directory, os.path.expanduser(value))
        extension = os.path.splitext(value)[1].lower()
        if extension not in (".npy", ".png"):
            raise reader.context.error(key, f"expected a .npy or .png file, or an inline [[...]] array of numbers, got {value!r}")
        if not os.path.isfile(path):
            raise reader.context.error(key, f"no such file {value!r} (looked for {path})")
        if extension == ".png":
            heights, source = _heights_png(reader, path), f"the image {value!r}"
        else:
            try:
                heights = np.load(path, allow_pickle=False)
            except (OSError, ValueError) as error:
                raise reader.context.error(key, f"cannot read the .npy file {value!r} ({error})") from None
            if heights.dtype.kind not in "fiu":
                raise reader.context.error(key, f"expected an array of numbers in {value!r}, got dtype {heights.dtype}")
            source = f"the array in {value!r}"
    else:
        if len({len(row) for row in value}) != 1:
            raise reader.context.error(key, f"expected rows of equal length, got lengths {[len(row) for row in value]}")
        heights, source = np.array(value, dtype=np.float64), "the inline array"
    if heights.ndim != 2 or min(heights.shape) < MIN_HEIGHTS:
        raise reader.context.error(key, f"expected a 2-D grid of at least {MIN_HEIGHTS} x {MIN_HEIGHTS} heights, "
                                   f"got {source} of shape {list(heights.shape)}")
    heights = heights.astype(np.float64)
    if not np.isfinite(heights).all():
        row, column = np.argwhere(~np.isfinite(heights))[0]
        raise reader.context.error(key, f"expected finite heights, got {heights[row, column]} at row {row}, column {column} of {source}")
    return heights


def _heightfield(reader):
    from .surfaces.heightfield import Heightfield

    heights = _heights(reader) * reader.get("height_scale", "number", default=1.0)
    thickness = reader.get("thickness", "number", low=0.0, low_open=True)
    return _construct(reader, Heightfield, torch.from_numpy(heights.copy()), reader.get("size", "vector", required=True, size=2, low=0.0, low_open=True),
                      reader.get("center", "vector", required=True), _direction(reader, "normal", [0.0, 0.0, 1.0]),
                      reader.get("up", "vector"), thickness)


# The registry of shapes: name -> reader of its keys. A reader returns a surface (the
# element's `material` then says what happens there) or a whole element (lens, stop).
SURFACE_SHAPES = {"sphere": _sphere, "plane": _plane, "rectangle": _rectangle, "prism": _prism, "mesh": _mesh,
                  "planar_mesh": _planar_mesh, "implicit": _implicit, "parametric": _parametric, "heightfield": _heightfield,
                  "torus": _torus, "superellipsoid": _superellipsoid, "gyroid": _gyroid, "revolution": _revolution,
                  "zernike": _zernike}
ELEMENT_SHAPES = {"lens": _lens, "stop": _stop, "ideal_lens": _ideal_lens}
SHAPES = tuple(SURFACE_SHAPES) + tuple(ELEMENT_SHAPES)


def _element(reader, index):
    name = reader.get("name", "string", default=f"element {index}")
    shape = reader.get("shape", "choice", required=True, choices=SHAPES)
    color = reader.get("color", "vector", low=0.0)
    color = None if color is None else tuple(color)
    if shape in ELEMENT_SHAPES:
        element = ELEMENT_SHAPES[shape](reader, name, color)
        reader.done()
        return element
    material = reader.get("material", "choice", required=True, choices=tuple(MATERIALS))
    interaction = MATERIALS[material]
    surface = SURFACE_SHAPES[shape](reader)
    mat = _material(reader, interaction)
    reader.done()
    return Element(name, surface, interaction, mat, color)


def _source(reader):
    kind = reader.get("type", "choice", required=True, choices=("point", "cone", "collimated"))
    power = reader.get("power", "number", low=0.0)
    amplitude = reader.get("amplitude", "number", low=0.0)
    if power is not None and amplitude is not None:
        raise reader.context.error(reader.key("amplitude"), "give either 'amplitude' or 'power' (the amplitude squared), "
                                   "not both 'amplitude' and 'power'")
    power = amplitude * amplitude if amplitude is not None else (1.0 if power is None else power)
    common = dict(rays=reader.get("rays", "integer", default=1000, low=1, high=MAX_RAYS),
                  wavelength=reader.get("wavelength", "number", default=550.0, low=100.0, high=20000.0),
                  power=power, phase=reader.get("phase", "number", default=0.0))
    if kind == "point":
        source = PointSource(reader.get("position", "vector", required=True), **common)
    elif kind == "cone":
        source = ConeSource(reader.get("position", "vector", required=True), _direction(reader),
                            reader.get("half_angle", "number", default=10.0, low=0.0, low_open=True, high=180.0), **common)
    else:
        source = CollimatedSource(reader.get("center", "vector", required=True), _direction(reader),
                                  reader.get("size", "vector", default=[1.0, 1.0], size=2, low=0.0), up=reader.get("up", "vector"),
                                  jitter=reader.get("jitter", "boolean", default=False),
                                  seed=reader.get("seed", "integer", default=0, low=0, high=2 ** 31 - 1), **common)
    reader.done()
    return source


def _direction(reader, name="direction", default=None):
    value = reader.get(name, "vector", required=default is None, default=default)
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
    fresnel = head.get("fresnel", "boolean", default=False)
    fresnel_mode = head.get("fresnel_mode", "choice", default="roulette", choices=("roulette", "weight"))
    absorption = head.get("absorption", "boolean", default=False)
    seed = head.get("seed", "integer", default=0, low=0)
    unit = head.get("unit", "choice", default="mm", choices=("mm", "um", "cm", "m", "in"))
    coherent = head.get("coherent", "boolean", default=False)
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
        resolution = tuple(r.get("resolution", "vector", default=[128, 128], size=2, integer=True, low=1))
        field = r.get("field", "choice", choices=Detector.FIELDS)
        huygens_distance = r.get("huygens_distance", "number", low=0.0, low_open=True)
        try:
            detector = Detector(r.get("center", "vector", required=True), normal,
                                r.get("size", "vector", required=True, size=2, low=0.0, low_open=True),
                                resolution, up=r.get("up", "vector"), field=field, huygens_distance=huygens_distance)
        except ValueError as error:
            key = str(error).split(":")[0]
            raise context.error(f"detector.{key}", str(error).split(": ", 1)[-1]) from None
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
                      background=tuple(r.get("background", "vector", default=[0.3, 0.32, 0.36], low=0.0)),
                      world=r.get("world", "choice", default="studio", choices=("studio", "uniform")),
                      world_up=tuple(r.get("world_up", "vector", default=[0.0, 0.0, 1.0])),
                      denoise=r.get("denoise", "boolean", default=True),
                      clamp=r.get("clamp", "number", default=4.0, low=0.0),
                      detector_image=r.get("detector_image", "choice", default="color", choices=("color", "intensity")))
        if not any(render["world_up"]):
            r.fail("world_up", "a non-zero vector", list(render["world_up"]))
        r.done()
    return Scene(sources, elements, detector, camera, lights, ambient, max_bounces, name, render, fresnel, absorption, seed, unit,
                 fresnel_mode, coherent=coherent)


def load_scene(filename, dtype=None, device=None):
    """Read and check a scene file; raises `SceneFileError` naming the problem. With `dtype`
    or `device`, the scene cast there (`Scene.to`: every element and the detector; a trace
    casts its scene itself, so this is for working with the geometry before one)."""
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
    scene = parse_scene(data, filename, text)
    if dtype is None and device is None:
        return scene
    from .tracer import check_device

    return scene.to(dtype, None if device is None else check_device(device))
