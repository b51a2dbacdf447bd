"""Scene files: every mistake gets a message naming the key, the expectation and what came."""
import pathlib

import pytest

from core.scene_file import SceneFileError, load_scene

GOOD = """\
[scene]
name = "test"
max_bounces = 8

[[source]]
type = "cone"
position = [0.0, 0.0, 0.0]
direction = [1.0, 0.0, 0.0]
half_angle = 3.0
rays = 100

[[element]]
name = "ball"
shape = "sphere"
center = [4.0, 0.0, 0.0]
radius = 1.0
material = "glass"
ior = 1.5

[[element]]
name = "mirror"
shape = "rectangle"
center = [8.0, 0.0, 0.0]
normal = [-1.0, 1.0, 0.0]
size = [2.0, 2.0]
material = "mirror"

[detector]
center = [8.0, 4.0, 0.0]
normal = [0.0, -1.0, 0.0]
size = [2.0, 2.0]
resolution = [16, 16]
"""


def write(tmp_path, text):
    path = tmp_path / "scene.toml"
    path.write_text(text)
    return path


def test_the_good_file_loads(tmp_path):
    scene = load_scene(write(tmp_path, GOOD))
    assert scene.name == "test" and scene.max_bounces == 8
    assert [e.name for e in scene.elements] == ["ball", "mirror"]
    assert scene.elements[0].material.n == 1.5 and scene.elements[1].kind == "reflect"
    assert scene.detector.resolution == (16, 16)


CASES = [
    # (what to change, expected fragments of the message, expected line)
    (("radius = 1.0", "radius = -1.0"), ["element[0].radius", "expected a number > 0", "-1.0"], 16),
    (("radius = 1.0", 'radius = "big"'), ["element[0].radius", "'big' (a string)"], 16),
    (("radius = 1.0", "radus = 1.0"), ["element[0].radus", "unknown key", "did you mean 'radius'"], 16),
    (("center = [4.0, 0.0, 0.0]", "center = [4.0, 0.0]"), ["element[0].center", "a list of 3 numbers", "(a list of 2)"], 15),
    (('material = "glass"\nior = 1.5', 'material = "glas"\nior = 1.5'), ["element[0].material", "one of 'glass', 'mirror', 'absorber'", "'glas'"], 17),
    (("ior = 1.5", "ior = 0.5"), ["element[0].ior", ">= 1", "0.5"], 18),
    (("ior = 1.5", 'glass = "BK-8"'), ["element[0].glass", "SCHOTT, OHARA, CDGM catalogues", "'BK-8'"], 18),
    (('type = "cone"', 'type = "laser"'), ["source[0].type", "'point', 'cone', 'collimated'", "'laser'"], 6),
    (("rays = 100", "rays = 0"), ["source[0].rays", "an integer >= 1", "0"], 10),
    (("rays = 100", "rays = 10.5"), ["source[0].rays", "an integer", "10.5"], 10),
    (("half_angle = 3.0", "half_angle = 270.0"), ["source[0].half_angle", "(0, 180]", "270.0"], 9),
    (("direction = [1.0, 0.0, 0.0]", "direction = [0.0, 0.0, 0.0]"), ["source[0].direction", "a non-zero vector"], 8),
    (("resolution = [16, 16]", "resolution = [16, 0]"), ["detector.resolution", "integers >= 1"], 32),
    (("max_bounces = 8", "max_bounces = true"), ["scene.max_bounces", "True (a boolean)"], 3),
    (("[detector]", "[detectr]"), ["detectr", "unknown table", "did you mean [detector]"], 28),
    (('shape = "sphere"', ""), ["element[0].shape", "missing"], 12),
    (("size = [2.0, 2.0]\nmaterial", "size = [2.0, -2.0]\nmaterial"), ["element[1].size", "a list of 2 numbers > 0"], 25),
    (("center = [4.0, 0.0, 0.0]", "center = [4.0, 0.0, 0.0"), ["not valid TOML", "line 16"], 16),
]


@pytest.mark.parametrize("change, fragments, line", CASES, ids=[c[1][0] for c in CASES])
def test_each_mistake_is_named(tmp_path, change, fragments, line):
    old, new = change
    assert old in GOOD
    path = write(tmp_path, GOOD.replace(old, new, 1))
    with pytest.raises(SceneFileError) as info:
        load_scene(path)
    message = str(info.value)
    assert str(path) in message
    for fragment in fragments:
        assert fragment in message, message
    assert info.value.line == line, message


def test_missing_file_and_missing_sources(tmp_path):
    with pytest.raises(SceneFileError, match="cannot read"):
        load_scene(tmp_path / "nope.toml")
    text = GOOD.split("[[source]]")[0] + "[[element]]" + GOOD.split("[[element]]", 1)[1]
    with pytest.raises(SceneFileError, match="at least one \\[\\[source\\]\\]"):
        load_scene(write(tmp_path, text))


def test_mesh_faces_must_index_vertices(tmp_path):
    text = GOOD + """
[[element]]
shape = "mesh"
material = "absorber"
vertices = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]
faces = [[0, 1, 3]]
"""
    with pytest.raises(SceneFileError) as info:
        load_scene(write(tmp_path, text))
    assert "element[2].faces" in str(info.value) and "below 3" in str(info.value)


def test_every_scene_in_the_repository_is_valid():
    folder = pathlib.Path(__file__).resolve().parents[1] / "odak_blender" / "scenes"
    files = sorted(folder.glob("*.toml"))
    assert files, "no built-in scenes found"
    for path in files:
        scene = load_scene(path)
        assert scene.sources and scene.elements
