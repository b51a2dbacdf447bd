"""The API reference (docs/API.md) against the code, the wording of argument errors, and
what a first call in a fresh process imports."""
import inspect
import json
import os
import re
import subprocess
import sys
import textwrap

import pytest
import torch

import core
from core import materials, raytracing, tools

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
API = os.path.join(ROOT, "docs", "API.md")


def public_names(module):
    """The functions and classes a user reaches as `module.X`: not starting with '_', and
    the project's own, whether defined in `module` or imported into it (re-exported)."""
    return sorted(name for name, value in vars(module).items()
                  if not name.startswith("_") and (inspect.isfunction(value) or inspect.isclass(value))
                  and (value.__module__ or "").split(".")[0] == "core")


def entries(text):
    """The entries of a Markdown file, each the text of a heading, a bullet (with its
    indented continuation lines) or a table row."""
    found, current = [], None
    for line in text.splitlines():
        if line.startswith(("#", "|", "- ", "* ")):
            current = [line]
            found.append(current)
        elif current is not None and current[0].startswith(("- ", "* ")) and line.startswith("  "):
            current.append(line)
        else:
            current = None
    return [" ".join(part.strip() for part in entry) for entry in found]


def leading_names(entry):
    """The names that an entry is about: the backticked items it starts with, e.g.
    "- `tools.rotmatx(angle)`, `tools.rotmaty(angle)`: ..." -> tools.rotmatx, tools.rotmaty."""
    rest = re.sub(r"^(#+|\||-|\*)\s*", "", entry)
    names = []
    while True:
        item = re.match(r"`([^`]+)`(?:,\s*|\s+and\s+|/)?", rest)
        if item is None:
            return names
        name = re.match(r"[\w.]*", item.group(1)).group(0)  # `tools.rotmatx(angle)` -> tools.rotmatx
        names.append(name)
        rest = rest[item.end():]


def test_public_names_are_found():
    assert {"create_ray", "intersect_w_mesh", "planar_mesh", "Rays"} <= set(public_names(raytracing))
    assert {"rotate_points", "grid_sample", "save_image", "rotmatz"} <= set(public_names(tools))
    assert "torch" not in public_names(raytracing) and "weakref" not in public_names(raytracing)
    assert leading_names("- `tools.rotmatx(angle)`, `tools.rotmaty(angle)` and `tools.rotmatz(a)` -> `[3, 3]`") == [
        "tools.rotmatx", "tools.rotmaty", "tools.rotmatz"]


@pytest.mark.parametrize("module", [raytracing, tools], ids=lambda m: m.__name__)
def test_every_public_name_of_the_odak_modules_has_an_entry_in_the_api_reference(module):
    with open(API, encoding="utf-8") as stream:
        text = stream.read()
    short = module.__name__.split(".")[-1]
    described = {name for entry in entries(text) for name in leading_names(entry)}
    missing = [f"{short}.{name}" for name in public_names(module) if f"{short}.{name}" not in described]
    assert not missing, f"docs/API.md has no heading or bullet for {', '.join(missing)}"


def test_the_structured_api_is_in_the_api_reference():
    with open(API, encoding="utf-8") as stream:
        text = stream.read()
    classes = [name for name in core.__all__ if inspect.isclass(getattr(core, name))]
    assert classes
    missing = [name for name in classes if not re.search(rf"`(\w+\.)*{name}\b", text)]
    assert not missing, missing


def _repository_files():
    """The files of the repository: what git tracks plus the new files it does not ignore
    (else every file outside .git, .venv and the ignored build folders)."""
    try:
        listed = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                                capture_output=True, check=True).stdout.decode().split("\0")
        return [os.path.join(ROOT, name) for name in listed if name and os.path.isfile(os.path.join(ROOT, name))]
    except (OSError, subprocess.CalledProcessError):
        skip = {".git", ".venv", "build", "__pycache__", ".pytest_cache"}
        files = []
        for top, folders, names in os.walk(ROOT):
            folders[:] = [f for f in folders if f not in skip and not f.endswith(".egg-info")]
            files.extend(os.path.join(top, name) for name in names)
        return files


def test_no_file_cites_a_contract_that_is_not_in_the_repository():
    missing_contract = ("SPEC" + ".md").encode()  # spelled apart so that this file does not match itself
    files = _repository_files()
    assert any(path.endswith("README.md") for path in files)
    citing = [os.path.relpath(path, ROOT) for path in files if missing_contract in open(path, "rb").read()]
    assert not citing, citing
    with open(os.path.join(ROOT, "README.md"), encoding="utf-8") as stream:
        assert "docs/API.md" in stream.read()
    assert "docs/API.md" in raytracing.__doc__


# The wording of argument errors: "NAME: expected ..., got ...".
@pytest.mark.parametrize("call, message", [
    (lambda: raytracing.propagate_ray(torch.zeros(4, 2, 3), torch.zeros(3)),
     "distance: expected a number, a [4] or a [4, 1] tensor, got shape [3]"),
    (lambda: raytracing.create_ray(torch.zeros(5, 2), [0.0, 0.0, 0.0]), "xyz: expected a [3] or a [m, 3] tensor, got shape [5, 2]"),
    (lambda: raytracing.create_ray(torch.zeros(3, 3), torch.zeros(2, 3)),
     "xyz, abg: expected as many rows in each, or one row in either, got 3 and 2 rows"),
    (lambda: raytracing.propagate_ray(torch.zeros(4, 3), 1.0), "ray: expected a [2, 3] or a [m, 2, 3] tensor, got shape [4, 3]"),
    (lambda: raytracing.intersect_w_sphere(torch.zeros(4, 2, 3), torch.zeros(3)),
     "sphere: expected a [4], a [1, 4] or a [4, 4] tensor, got shape [3]"),
    (lambda: raytracing.intersect_w_triangle(torch.zeros(4, 2, 3), torch.zeros(2, 3, 3)),
     "triangle: expected a [3, 3] or a [1, 3, 3] tensor (intersect_w_mesh takes many triangles), got shape [2, 3, 3]"),
    (lambda: raytracing.intersect_w_mesh(torch.zeros(4, 2, 3), torch.zeros(4, 3)),
     "triangles: expected a [3, 3] or a [T, 3, 3] tensor, got shape [4, 3]"),
    (lambda: raytracing.refract(torch.zeros(4, 2, 3), torch.zeros(4, 2, 3), torch.ones(3), 1.5),
     "n1: expected a number, a [4] or a [4, 1] tensor, got shape [3]"),
    (lambda: raytracing.planar_mesh(size=[1.0]), "size: expected a [2] tensor, got shape [1]"),
    (lambda: raytracing.planar_mesh(number_of_meshes=[2, 2], heights=torch.zeros(2, 2)),
     "heights: expected a [3, 3, 1] or a [3, 3] tensor (one height per grid point: number_of_meshes + 1 per side), "
     "got shape [2, 2]"),
    (lambda: raytracing.planar_mesh(number_of_meshes=[0, 2]), "number_of_meshes: expected two integers >= 1, got [0, 2]"),
    (lambda: tools.grid_sample(size=[1.0, 2.0, 3.0]), "size: expected a [2] tensor, got shape [3]"),
])
def test_shape_errors_name_the_argument_the_shapes_and_what_came(call, message):
    with pytest.raises(ValueError) as error:
        call()
    assert str(error.value) == message


def test_shape_phrases():
    from core._checks import expected_shapes

    assert expected_shapes("[m, 3]") == "a [m, 3] tensor"
    assert expected_shapes("[3] or [m, 3]") == "a [3] or a [m, 3] tensor"
    assert expected_shapes("a number, [4] or [4, 1]") == "a number, a [4] or a [4, 1] tensor"
    assert expected_shapes(("[4]", "[1, 4]", "[m, 4]")) == "a [4], a [1, 4] or a [m, 4] tensor"
    assert expected_shapes("[F, 3] integers") == "a [F, 3] tensor of integers"


def test_a_wrong_type_says_what_came():
    with pytest.raises(TypeError, match=r"^xyz: expected a tensor or a nested list of numbers, got a str \("):
        raytracing.create_ray("here", [0.0, 0.0, 0.0])


# One-time costs: a fresh process making the first call of each main function.
_FIRST_CALLS = textwrap.dedent("""\
    import json, sys
    import torch
    from core import materials, raytracing as rt, tools
    from core.scene_file import load_scene
    from core.tracer import trace
    from odak_blender.pipeline import builtin_scenes

    catalogue_parsed_at_import = materials.GLASSES._by_key is not None
    rays = rt.create_ray_from_two_points([[0.2, 0.2, 0.0], [0.3, 0.1, 0.0]], [[0.2, 0.2, 1.0], [0.3, 0.1, 1.0]])
    rt.create_ray([0.0, 0.0, 0.0], [90.0, 90.0, 0.0])
    rt.propagate_ray(rays, 1.0)
    rt.intersect_w_sphere(rays, rt.define_sphere([0.0, 0.0, 10.0], 1.0))
    plane = rt.define_plane([0.0, 0.0, 5.0])
    rt.get_triangle_normal(plane)
    rt.center_of_triangle(plane)
    normal, _ = rt.intersect_w_surface(rays, plane)
    rt.is_it_on_triangle(normal[:, 0], plane)
    rt.intersect_w_triangle(rays, plane)
    rt.refract(rays, normal, 1.0, 1.5)
    rt.reflect(rays, normal)
    triangles = torch.tensor([[[0.0, 0.0, 5.0], [1.0, 0.0, 5.0], [0.0, 1.0, 5.0]], [[0.0, 0.0, 6.0], [1.0, 0.0, 6.0], [0.0, 1.0, 6.0]]])
    rt.intersect_w_mesh(rays, triangles)
    rt.intersect_w_mesh(rays, triangles, backend="torch")
    mirror = rt.planar_mesh(number_of_meshes=[2, 2])
    reflected, _ = mirror.mirror(rt.create_ray_from_two_points([[0.1, 0.1, 1.0]], [[0.1, 0.1, -1.0]]))
    reflected.sum().backward()
    tools.grid_sample([3, 3])
    tools.rotate_points([1.0, 0.0, 0.0], [10.0, 20.0, 30.0])
    tools.rotmatx(10.0)
    collecting = __import__("gc").isenabled()
    for path in builtin_scenes().values():
        scene = load_scene(path)
        for source in scene.sources:
            source.count = 64
        trace(scene)
    print("RESULT " + json.dumps({"sympy": "sympy" in sys.modules, "bpy": "bpy" in sys.modules,
                                  "catalogue_parsed_at_import": catalogue_parsed_at_import,
                                  "catalogue_parsed": materials.GLASSES._by_key is not None,
                                  "gc_enabled_after": __import__("gc").isenabled() == collecting}))
    """)


def test_first_calls_import_no_sympy_and_no_blender():
    """torch imports sympy (about 0.4 s) the first time `torch._refs` is used, e.g. by
    `torch.broadcast_shapes`; the core's cold path stays clear of it, and a trace imports no
    Blender. The glass catalogue is parsed on first use, not at import."""
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    done = subprocess.run([sys.executable, "-c", _FIRST_CALLS], capture_output=True, text=True, cwd=ROOT, env=env,
                          timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(done.stdout.split("RESULT ")[-1])
    assert result == {"sympy": False, "bpy": False, "catalogue_parsed_at_import": False, "catalogue_parsed": True,
                      "gc_enabled_after": True}


def test_broadcast_shape_follows_torch():
    from core.kernels import broadcast_shape

    for shapes in [((5, 3), (1, 3)), ((3,), (4, 1, 3), (2, 1, 5, 3)), ((0, 3), (1, 3)), ((), (2, 3)), ((7, 1, 3),)]:
        assert broadcast_shape(*shapes) == torch.broadcast_tensors(*(torch.empty(s) for s in shapes))[0].shape
    with pytest.raises(RuntimeError, match="do not broadcast"):
        broadcast_shape((2, 3), (4, 3))
    with pytest.raises(RuntimeError, match="do not broadcast"):
        broadcast_shape((0, 3), (2, 3))


def test_the_catalogue_load_leaves_the_collector_as_it_found_it():
    import gc

    fresh = materials._Glasses(materials._DATA)
    gc.disable()
    try:
        assert len(fresh) > 500 and not gc.isenabled()
    finally:
        gc.enable()
    fresh = materials._Glasses(materials._DATA)
    assert fresh["N-BK7"].catalogue == "SCHOTT" and gc.isenabled()
