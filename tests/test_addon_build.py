"""The add-on's extension zip (addon/), headless: the manifest checked with Blender's own extension
validator (bl_pkg's blender_ext, the code behind `blender --command extension validate`), the zip
built by the command line (`python -m odak_blender addon build`, the `built_zip` fixture in
conftest.py) with vendored copies of core/ and odak_blender/ whose imports are made relative, and
the venv for torch the add-on's preferences can point at.
"""
import ast
import subprocess
import textwrap
import tomllib
import zipfile

import pytest

bpy = pytest.importorskip("bpy", reason="Blender as a Python module (pip install bpy==5.0.1)")

from addon_helpers import ROOT  # noqa: E402
from odak_blender import addon_build  # noqa: E402


def test_manifest_passes_blenders_validator_and_a_broken_one_does_not(tmp_path):
    ok, messages = addon_build.validate(ROOT / "addon")
    assert ok, messages
    manifest = addon_build.read_manifest()
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert manifest["version"] == project["version"] and manifest["blender_version_min"] == "4.2.0"
    assert manifest["id"] == "odak" and manifest["type"] == "add-on" and "wheels" not in manifest
    broken = tmp_path / "addon"
    broken.mkdir()
    (broken / "__init__.py").write_text("")
    text = (ROOT / "addon" / addon_build.MANIFEST).read_text()
    (broken / addon_build.MANIFEST).write_text(text.replace('tags = ["3D View"', 'tags = ["Optics"'))
    ok, messages = addon_build.validate(broken)
    assert not ok and any("Optics" in m for m in messages), messages


def test_build_zip_holds_the_addon_core_and_odak_blender(built_zip, tmp_path):
    with zipfile.ZipFile(built_zip) as archive:
        names = archive.namelist()
        sources = {n: archive.read(n).decode() for n in names if n.endswith(".py")}
        manifest = tomllib.loads(archive.read("blender_manifest.toml").decode())
    assert manifest == addon_build.read_manifest()
    addon_files = sorted(p.relative_to(ROOT / "addon").as_posix() for p in (ROOT / "addon").iterdir()
                         if p.is_file() and not p.name.startswith("."))
    for name in addon_files:
        assert name in names, name
    for package in addon_build.VENDORED:
        expected = sorted(p.relative_to(ROOT).as_posix() for p in (ROOT / package).rglob("*")
                          if p.is_file() and "__pycache__" not in p.parts and p.suffix != ".pyc")
        assert sorted(n for n in names if n.startswith(package + "/")) == expected
    assert "odak_blender/scenes/default.toml" in names and "core/__init__.py" in names
    assert not [n for n in names if "__pycache__" in n or n.endswith(".pyc") or "/." in n or n.startswith(".")]
    assert sorted(names) == names  # deterministic order
    for name, text in sources.items():
        compile(text, name, "exec")
        if name.split("/")[0] in addon_build.VENDORED:
            assert addon_build.absolute_imports(text) == [], name
    assert "from ...core.surfaces import Mesh" in sources["odak_blender/blender/_geometry.py"]
    assert "from ..core.scene import trace" in sources["odak_blender/pipeline.py"]
    ok, messages = addon_build.validate(built_zip)
    assert ok, messages
    again = addon_build.build(tmp_path / "again.zip")
    assert again.read_bytes() == built_zip.read_bytes()  # the same sources give the same bytes


def test_a_failed_build_leaves_the_old_zip(tmp_path):
    target = tmp_path / "odak.zip"
    good = addon_build.build(target)
    before = good.read_bytes()
    broken = tmp_path / "addon"
    broken.mkdir()
    for path in (ROOT / "addon").glob("*.py"):
        (broken / path.name).write_bytes(path.read_bytes())
    text = (ROOT / "addon" / addon_build.MANIFEST).read_text()
    (broken / addon_build.MANIFEST).write_text(text.replace('tagline = "', 'tagline = "Ends with a full stop.'))
    with pytest.raises(addon_build.BuildError, match="tagline"):
        addon_build.build(target, addon_dir=broken)
    assert target.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["addon", "odak.zip"]  # no temporary file left


def test_vendoring_makes_every_import_form_relative():
    source = textwrap.dedent("""\
        import os, core
        import core.mesh as m
        import core.mesh
        from core.scene import trace  # noqa
        from core import (kernels,
                          tools)
        from odak_blender.blender import add_rays
        from .pipeline import run
        import odak_blenderish


        def later():
            from core.ray import Rays
            return resources.files("odak_blender") / "scenes", importlib.import_module("core.tools")
        """)
    text = addon_build.vendor_source(source, "odak_blender.blender._geometry")
    assert addon_build.absolute_imports(text) == []
    assert "import odak_blenderish" in text and "from .pipeline import run" in text and "# noqa" in text
    imports = {ast.unparse(node) for node in ast.walk(ast.parse(text)) if isinstance(node, (ast.Import, ast.ImportFrom))}
    for expected in ("import os", "from ... import core", "from ...core import mesh as m", "from ...core.scene import trace",
                     "from ...core import kernels, tools", "from ...odak_blender.blender import add_rays",
                     "from ...core.ray import Rays"):
        assert expected in imports, (expected, imports)
    assert "(__name__.rsplit('.', 3)[0] + '.odak_blender')" in text.replace('"', "'")
    package = addon_build.vendor_source("from core import kernels\n", "core", is_package=True)
    assert package.strip() == "from ..core import kernels"


def test_torch_env_makes_a_venv_and_names_its_site_packages(tmp_path):
    commands = []

    def run(command, **options):
        commands.append(command)
        return subprocess.CompletedProcess(command, 0, stdout="3.11\n", stderr="")

    env = tmp_path / "odak-torch"
    folder = addon_build.torch_env(env, python="/usr/bin/python3.11", run=run,
                                   index_url="https://download.pytorch.org/whl/cpu")
    assert commands[1] == ["/usr/bin/python3.11", "-m", "venv", str(env)]
    assert commands[2][1:] == ["-m", "pip", "install", "torch==2.13.0", "--index-url",
                               "https://download.pytorch.org/whl/cpu"]
    assert commands[2][0] == str(env / "bin" / "python") and folder == env / "lib" / "python3.11" / "site-packages"
    assert commands[3] == [str(env / "bin" / "python"), "-m", "pip", "install", "scikit-image>=0.22", "numpy<2"]
    assert str(addon_build.site_packages("C:\\odak-torch", "3.11", windows=True)) == "C:\\odak-torch\\Lib\\site-packages"
