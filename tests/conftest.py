"""Shared pytest setup for the core tests.

The references the tests compare against are written inside each test file, in
float64 numpy, independently of core/ (no test imports a helper from core to build
its expected values).
"""
import os
import sys

import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

FLOAT_DTYPES = [torch.float32, torch.float64]


@pytest.fixture(params=FLOAT_DTYPES, ids=["float32", "float64"])
def dtype(request):
    return request.param


def _devices():
    devices = ["cpu"]
    if torch.cuda.is_available():
        devices.append("cuda")
    return devices


@pytest.fixture(params=_devices())
def device(request):
    return torch.device(request.param)


# ------------------------------------------------------------------ the Blender add-on (tests/test_addon_*.py)
# Session fixtures: the zip is built once and the add-on installed once for all the add-on test files.
# bpy and odak_blender are imported inside them, so the core tests run without Blender.

@pytest.fixture(scope="session")
def built_zip(tmp_path_factory):
    """The zip, built by the command line as a user would."""
    import subprocess

    from addon_helpers import ROOT
    from odak_blender import addon_build

    out = tmp_path_factory.mktemp("addon-build")
    result = subprocess.run([sys.executable, "-m", "odak_blender", "addon", "build", "--out", str(out)], cwd=ROOT,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
    manifest = addon_build.read_manifest()
    path = out / f"{manifest['id']}-{manifest['version']}.zip"
    assert path.is_file() and f"wrote {path}" in result.stdout and "passes Blender's extension validator" in result.stdout
    return path


@pytest.fixture(scope="session")
def addon(built_zip, tmp_path_factory):
    """The add-on installed from the zip with Blender's extension operator into a repository in a
    temporary folder, and enabled. Yields its module; afterwards disabled, the repository removed."""
    import addon_utils
    import bpy

    from addon_helpers import MODULE, REPO, _handlers
    from odak_blender import blender

    folder = tmp_path_factory.mktemp("extensions")
    # Blender reads these each time it needs a user folder: the extension system's caches (compat.dat)
    # and any preferences go to the temporary folder, not to ~/.config. Put back afterwards.
    saved_env = {key: os.environ.get(key) for key in ("BLENDER_USER_EXTENSIONS", "BLENDER_USER_CONFIG")}
    os.environ["BLENDER_USER_EXTENSIONS"] = str(folder / "user-extensions")
    os.environ["BLENDER_USER_CONFIG"] = str(folder / "user-config")
    before = {"handlers": _handlers(), "path": list(sys.path)}
    # This process imported torch before the add-on could ask OpenMP to wait passively (Blender
    # itself gets that, see the clean-install test); one thread keeps these traces fast when
    # other processes share the cores. Put back afterwards.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    repos = bpy.context.preferences.extensions.repos
    repo = repos.new(name="odak test", module=REPO, custom_directory=str(folder / "repo"), source="USER")
    try:
        result = bpy.ops.extensions.package_install_files(filepath=str(built_zip), repo=REPO, enable_on_install=True)
        assert result == {"FINISHED"}
        assert addon_utils.check(MODULE) == (True, True)
        module = sys.modules[MODULE]
        module.before = before
        assert module.__file__ == str(folder / "repo" / "odak" / "__init__.py")
        assert bpy.utils.user_resource("EXTENSIONS") == str(folder / "user-extensions")
        yield module
    finally:
        if addon_utils.check(MODULE)[1]:
            addon_utils.disable(MODULE, default_set=True)
        repos.remove(repo)
        blender.empty_scene()
        torch.set_num_threads(threads)
        for key, value in saved_env.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


@pytest.fixture
def scene(addon):
    import addon_utils

    from addon_helpers import MODULE
    from odak_blender import blender

    scene = blender.empty_scene()
    assert addon_utils.check(MODULE)[1], "the empty file disabled the add-on"
    scene.cursor.location = (0.0, 0.0, 0.0)
    return scene
