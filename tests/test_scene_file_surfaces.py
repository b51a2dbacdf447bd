"""Scene files with implicit, parametric and height-field surfaces (and the named ones):
what they build, and every mistake's message naming its key and line."""
import math
import pickle

import numpy as np
import pytest
import torch
from PIL import Image

from core.scene_file import SHAPES, SceneFileError, load_scene, parse_scene

SOURCE = """\
[[source]]
type = "point"
position = [0.0, 0.0, 20.0]
"""

TORUS = """
[[element]]
name = "torus"
material = "glass"
ior = 1.5
shape = "implicit"
expression = "(sqrt(x**2 + y**2) - R)**2 + z**2 - r**2"   # F(x, y, z): inside where F < 0
parameters = { R = 2.0, r = 0.5 }
bounds = [[-2.6, -2.6, -0.6], [2.6, 2.6, 0.6]]            # a box that holds the surface
# lipschitz = 1.0                                         # optional bound on |grad F|
"""

SADDLE = """
[[element]]
name = "saddle"
material = "mirror"
shape = "parametric"
x = "u"
y = "v"
z = "a * (u**2 - v**2)"
parameters = { a = 0.1 }
u = [-1.0, 1.0]
v = [-1.0, 1.0]
periodic = [false, false]
"""

FREEFORM = """
[[element]]
name = "freeform"
material = "glass"
glass = "N-BK7"
shape = "heightfield"
center = [0, 0, 10]          # centre of the height field's base rectangle
normal = [0, 0, 1]           # heights rise along the normal
size = [50.0, 50.0]
heights = "heights.npy"      # a path (relative to the scene file) to .npy or .png, or an inline [[...]] array
height_scale = 1.0           # for a PNG: 0..1 grey times this
thickness = 5.0              # optional: a solid slab with a flat back face this far below the base
"""

HEIGHTS = np.add.outer(np.linspace(0.0, 1.5, 6), np.cos(np.linspace(0.0, 3.0, 7)))  # [6 rows, 7 columns]


def write(tmp_path, *elements, name="scene.toml"):
    path = tmp_path / name
    path.write_text(SOURCE + "".join(elements))
    return path


def f64(rows):
    return torch.tensor(rows, dtype=torch.float64)


def test_the_three_contract_elements_build_their_surfaces(tmp_path):
    np.save(tmp_path / "heights.npy", HEIGHTS)
    scene = load_scene(write(tmp_path, TORUS, SADDLE, FREEFORM))
    torus, saddle, freeform = scene.elements
    assert (torus.name, torus.kind, torus.material.n) == ("torus", "refract", 1.5)
    assert (saddle.kind, freeform.kind) == ("reflect", "refract") and freeform.material is not None

    p = f64([[2.0, 0.0, 0.0], [0.0, 0.0, 0.0], [1.0, 2.0, 0.3], [-2.4, 0.1, -0.2]])
    rho = np.hypot(p[:, 0].numpy(), p[:, 1].numpy())
    expected = (rho - 2.0) ** 2 + p[:, 2].numpy() ** 2 - 0.25
    np.testing.assert_allclose(torus.surface.value(p).numpy(), expected, rtol=1e-14, atol=1e-14)
    assert torus.surface.lo.tolist() == [-2.6, -2.6, -0.6] and torus.surface.hi.tolist() == [2.6, 2.6, 0.6]
    assert torus.surface.lipschitz is None

    u, v = f64([-1.0, 0.3, 0.9]), f64([0.5, -0.7, 1.0])
    points = saddle.surface.function(u, v, **saddle.surface.parameters)
    np.testing.assert_allclose(points.numpy(), np.stack([u, v, 0.1 * (u ** 2 - v ** 2)], -1), rtol=1e-15)
    assert saddle.surface.u == (-1.0, 1.0) and saddle.surface.periodic == (False, False)

    surface = freeform.surface
    np.testing.assert_array_equal(surface.heights.numpy(), HEIGHTS)
    assert surface.size == (50.0, 50.0) and surface.thickness == 5.0 and surface.center.tolist() == [0.0, 0.0, 10.0]


def test_surfaces_read_from_a_file_pickle(tmp_path):
    scene = load_scene(write(tmp_path, TORUS, SADDLE))
    torus = pickle.loads(pickle.dumps(scene.elements[0].surface))
    assert float(torus.value(f64([[0.0, 0.0, 0.0]]))[0]) == pytest.approx(3.75)
    patch = pickle.loads(pickle.dumps(scene.elements[1].surface.function))
    assert patch(f64([1.0]), f64([0.0]), a=0.1).tolist() == [[1.0, 0.0, 0.1]]


def test_lipschitz_and_a_float32_trace_of_the_expression(tmp_path):
    scene = load_scene(write(tmp_path, TORUS.replace("# lipschitz = 1.0", "lipschitz = 12.0")))
    surface = scene.elements[0].surface
    assert surface.lipschitz == 12.0
    assert surface.function(torch.zeros(4, 3), R=torch.tensor(2.0, dtype=torch.float64), r=0.5).dtype == torch.float32


@pytest.mark.parametrize("mode", ["L", "I;16", "RGB"])
def test_png_heights_top_row_is_the_plus_y_edge(tmp_path, mode):
    grey = np.linspace(0.0, 1.0, 5 * 6).reshape(5, 6)
    if mode == "I;16":
        Image.fromarray(np.round(grey * 65535).astype(np.uint16)).save(tmp_path / "h.png")
        expected = np.round(grey * 65535) / 65535
    else:
        values = np.round(grey * 255).astype(np.uint8)
        Image.fromarray(values if mode == "L" else np.stack([values] * 3, -1)).save(tmp_path / "h.png")
        expected = values / 255.0
    assert Image.open(tmp_path / "h.png").mode == mode
    text = FREEFORM.replace('"heights.npy"', '"h.png"').replace("height_scale = 1.0", "height_scale = 2.5")
    surface = load_scene(write(tmp_path, text)).elements[0].surface
    # the image's row 0 (its top) is the +y edge: the grid's last row (node y = +h/2)
    np.testing.assert_allclose(surface.heights.numpy(), 2.5 * expected[::-1], rtol=1e-12, atol=1e-15)


def test_inline_heights_and_a_relative_path_without_a_file_name(tmp_path, monkeypatch):
    rows = [[0.0, 0.1, 0.2, 0.3], [0.0, 0.2, 0.4, 0.5], [0.1, 0.2, 0.3, 0.4], [0.0, 0.0, 0.0, 1.0], [1, 2, 3, 4]]
    text = FREEFORM.replace('"heights.npy"', repr(rows)).replace("thickness = 5.0", "")
    surface = load_scene(write(tmp_path, text)).elements[0].surface
    np.testing.assert_array_equal(surface.heights.numpy(), np.array(rows, dtype=float))
    assert surface.thickness is None
    np.save(tmp_path / "heights.npy", HEIGHTS)
    monkeypatch.chdir(tmp_path)  # parse_scene with no file name: paths are relative to the working folder
    import tomllib

    scene = parse_scene(tomllib.loads(SOURCE + FREEFORM))
    np.testing.assert_array_equal(scene.elements[0].surface.heights.numpy(), HEIGHTS)


TORUS_NAMED = """
[[element]]
shape = "torus"
material = "mirror"
major_radius = 2.0
minor_radius = 0.5
center = [0, 0, 1]
"""

SUPERELLIPSOID = """
[[element]]
shape = "superellipsoid"
material = "absorber"
radii = [1.0, 2.0, 0.5]
exponents = [0.5, 1.0]
"""

GYROID = """
[[element]]
shape = "gyroid"
material = "glass"
ior = 1.4
period = 2.0
thickness = 0.3
bounds = [[-1, -1, -1], [1, 1, 1]]
"""

REVOLUTION = """
[[element]]
shape = "revolution"
material = "mirror"
radius = "1 + b * u**2"
height = "u"
u = [-1.0, 1.0]
parameters = { b = 0.25 }
center = [0, 0, 5]
"""

ZERNIKE = """
[[element]]
shape = "zernike"
material = "mirror"
coefficients = [0.0, 0.0, 0.0, 0.01]
radius = 3.0
axis = [0, 0, 1]
"""


def test_the_named_surfaces(tmp_path):
    torus, blob, sheet, vase, disk = (e.surface for e in load_scene(write(tmp_path, TORUS_NAMED, SUPERELLIPSOID, GYROID, REVOLUTION, ZERNIKE)).elements)
    assert [type(s).__name__ for s in (torus, blob, sheet, vase, disk)] == ["Implicit"] * 3 + ["Parametric"] * 2
    assert float(torus.value(f64([[2.0, 0.0, 1.0]]))[0]) == pytest.approx(-0.25)
    assert float(blob.value(f64([[0.0, 0.0, 0.5]]))[0]) == pytest.approx(0.0, abs=1e-12)
    assert float(sheet.value(f64([[0.0, 0.0, 0.0]]))[0]) == pytest.approx(-0.3)
    u, v = f64([0.5, -1.0]), f64([0.0, math.pi / 2])
    points = vase.function(u, v, **vase.parameters).numpy()
    np.testing.assert_allclose(points, [[1.0625, 0.0, 5.5], [0.0, 1.25, 4.0]], atol=1e-12)
    assert vase.periodic == (False, True)
    # Noll's Z_4 = sqrt(3) (2 rho^2 - 1): the disk's centre lies at -0.01 sqrt(3), its rim at +0.01 sqrt(3)
    centre, rim = disk.function(f64([0.0, 3.0]), f64([0.0, 0.0]), **disk.parameters)[:, 2].tolist()
    assert centre == pytest.approx(-0.01 * math.sqrt(3)) and rim == pytest.approx(0.01 * math.sqrt(3))
    assert {"implicit", "parametric", "heightfield", "torus", "superellipsoid", "gyroid", "revolution", "zernike"} <= set(SHAPES)


# (element text, (old, new) replacement, fragments of the message, the key on the message's line)
ERRORS = [
    (TORUS, ("- r**2", "- foo**2"), ["element[0].expression: unknown name 'foo' at column 37",
                                     "expected one of x, y, z, R, r, pi"], "expression"),
    (TORUS, ("R)**2", "R)^2"), ["element[0].expression: operator '^'", "a power is **"], "expression"),
    (TORUS, ("sqrt(x**2", "sqrt(x.real**2"), ["element[0].expression: attribute access '.real'"], "expression"),
    (TORUS, ("- r**2\"", "- r**2 +\""), ["element[0].expression: not a valid expression"], "expression"),
    (TORUS, ("r = 0.5 }", "r = 0.5, s = 1.0 }"), ["element[0].parameters.s: unused parameter 's': not used by expression"], "parameters"),
    (TORUS, ("{ R = 2.0,", "{ R = 2.0, x = 1.0,"), ["element[0].parameters.x: the parameter name 'x' is taken by a coordinate"], "parameters"),
    (TORUS, ("{ R = 2.0,", "{ R = 2.0, sqrt = 1.0,"), ["element[0].parameters.sqrt", "taken by the function sqrt()"], "parameters"),
    (TORUS, ("r = 0.5", "r = true"), ["element[0].parameters.r: expected a finite number, got True (a boolean)"], "parameters"),
    (TORUS, ("[2.6, 2.6, 0.6]]", "[2.6, -2.6, 0.6]]"), ["element[0].bounds: expected lo < hi on every axis", "y: -2.6 >= -2.6"], "bounds"),
    (TORUS, ("[2.6, 2.6, 0.6]]", "[2.6, 2.6, 0.6], [3, 3, 3]]"), ["element[0].bounds: expected two rows"], "bounds"),
    (TORUS, ("[2.6, 2.6, 0.6]]", "[2.0, 2.6, 0.6]]"), ["element[0].bounds: F is", "enlarge bounds"], "bounds"),
    (TORUS, ("# lipschitz = 1.0", "lipschitz = 0"), ["element[0].lipschitz: expected a number > 0, got 0"], "lipschitz"),
    (TORUS, ("expression =", "expresion ="), ["element[0].expresion: unknown key (did you mean 'expression'?)"], "expresion"),
    (SADDLE, ("z = \"a * (u**2 - v**2)\"", "z = \"a * (u**2 - w**2)\""), ["element[0].z: unknown name 'w' at column 13",
                                                                     "expected one of u, v, a, pi"], "z"),
    (SADDLE, ("u = [-1.0, 1.0]", "u = [1.0, -1.0]"), ["element[0].u: expected [u0, u1] with u0 < u1, got [1.0, -1.0]"], "u"),
    (SADDLE, ("periodic = [false, false]", "periodic = [0, 1]"), ["element[0].periodic: expected a list of 2 booleans"], "periodic"),
    (SADDLE, ("{ a = 0.1 }", "{ a = 0.1, v = 2.0 }"), ["element[0].parameters.v", "taken by a coordinate (u, v)"], "parameters"),
    (SADDLE, ("{ a = 0.1 }", "{ a = 0.1, b = 2.0 }"), ["element[0].parameters.b: unused parameter 'b': not used by x, y or z"], "parameters"),
    (SADDLE, ('y = "v"\n', ""), ["element[0].y: missing (required: a non-empty string)"], "[[element]]"),
    (FREEFORM, ("heights.npy", "missing.npy"), ["element[0].heights: no such file 'missing.npy' (looked for ", "missing.npy)"], "heights"),
    (FREEFORM, ("heights.npy", "line.npy"), ["element[0].heights: expected a 2-D grid of at least 4 x 4 heights",
                                             "the array in 'line.npy' of shape [12]"], "heights"),
    (FREEFORM, ("heights.npy", "heights.txt"), ["element[0].heights: expected a .npy or .png file"], "heights"),
    (FREEFORM, ('"heights.npy"', "[[1, 2, 3, 4], [1, 2, 3]]"), ["element[0].heights: expected rows of equal length"], "heights"),
    (FREEFORM, ('"heights.npy"', "[[1, 2, 3, 4], [1, 2, 3, 4]]"), ["at least 4 x 4", "the inline array of shape [2, 4]"], "heights"),
    (FREEFORM, ('"heights.npy"', "3.0"), ["element[0].heights: expected a .npy or .png file name, or an inline array"], "heights"),
    (FREEFORM, ("thickness = 5.0", "thickness = 0.5"), ["element[0].thickness: expected the back face"], "thickness"),
    (TORUS_NAMED, ("minor_radius = 0.5", "minor_radius = 2.5"), ["element[0].minor_radius: expected a number below "
                                                                            "major_radius = 2, got 2.5"], "minor_radius"),
    (SUPERELLIPSOID, ("exponents = [0.5, 1.0]", "exponents = [0.5, 3.0]"), ["element[0].exponents: expected 2 numbers in (0, 2]"], "exponents"),
    (REVOLUTION, ("radius = \"1 + b * u**2\"", "radius = \"1 + b * v**2\""), ["element[0].radius: unknown name 'v'"], "radius"),
]


@pytest.mark.parametrize("element, change, fragments, key", ERRORS, ids=[f"{i}-{e[1][1][:24]}" for i, e in enumerate(ERRORS)])
def test_mistakes_name_the_key_and_line(tmp_path, element, change, fragments, key):
    np.save(tmp_path / "heights.npy", HEIGHTS)
    np.save(tmp_path / "line.npy", np.arange(12.0))
    old, new = change
    assert old in element
    path = write(tmp_path, element.replace(old, new, 1))
    with pytest.raises(SceneFileError) as caught:
        load_scene(path)
    message = str(caught.value)
    for fragment in fragments:
        assert fragment in message, (fragment, message)
    line = next(i for i, text in enumerate(path.read_text().splitlines(), 1) if text.startswith(key))
    assert caught.value.line == line, message
