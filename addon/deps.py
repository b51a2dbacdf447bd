"""What the add-on needs beyond Blender, imported only when an operator runs.

torch: Blender does not ship it and its wheels are too large to bundle, so it comes from
a site-packages folder named in the add-on's preferences (a virtual environment made with
Blender's Python version), appended to `sys.path` the first time an operator needs it and
removed again on unregister. Where the preference is empty, torch is imported from
Blender's own Python path (Blender as a Python module in a venv that has torch).

core and odak_blender: the extension carries copies as its own subpackages
(`bl_ext.<repo>.odak.core`, `...odak.odak_blender`, their imports of each other made
relative by the build), so it neither touches `sys.path` for them nor meets another
add-on's `core`. Enabled from the source folder instead (`addon/` of a checkout, no
copies beside it), the add-on falls back to the installed top-level packages.
"""
import importlib
import importlib.machinery
import importlib.util
import os
import sys
from types import SimpleNamespace

ADDON = __package__
TORCH_MAJOR = 2

_added_paths = []  # sys.path entries this add-on appended


class MissingTorch(RuntimeError):
    """torch cannot be imported; the message says what to do."""


def python_version():
    return f"{sys.version_info.major}.{sys.version_info.minor}"


def torch_message(detail=""):
    text = (f"torch is not importable: set the path in the add-on preferences to a site-packages with "
            f"torch {TORCH_MAJOR}.x for Python {python_version()}")
    return f"{text} ({detail})" if detail else text


def preferences(context=None):
    """The add-on's preferences, or None where it was registered without addon_utils."""
    import bpy

    addon = (context or bpy.context).preferences.addons.get(ADDON)
    return None if addon is None else addon.preferences


def torch_path(context=None):
    """The site-packages folder from the preferences ('' when none is set), user-expanded and absolute."""
    prefs = preferences(context)
    path = prefs.torch_path.strip() if prefs is not None else ""
    return os.path.abspath(os.path.expanduser(path)) if path else ""


def torch_status(context=None):
    """`(ok, text)` for the panel, without importing torch (a search of the paths only)."""
    if "torch" in sys.modules and sys.modules["torch"] is not None:
        torch = sys.modules["torch"]
        return True, f"torch {getattr(torch, '__version__', '?')}"
    path = torch_path(context)
    if path and not os.path.isdir(path):
        return False, torch_message(f"{path!r} is not a folder")
    spec = None
    try:
        if path:
            spec = importlib.machinery.PathFinder.find_spec("torch", [path])
        if spec is None:
            spec = importlib.util.find_spec("torch")  # Blender's own path (None where torch is blocked)
    except (ImportError, ValueError):
        spec = None
    if spec is None:
        return False, torch_message(f"no torch in {path!r}" if path else "no torch on Blender's Python path")
    return True, f"torch found in {os.path.dirname(os.path.dirname(spec.origin or path))}"


def _append_path(path):
    if path not in sys.path:
        sys.path.append(path)  # appended: Blender's own numpy and modules keep precedence
        _added_paths.append(path)


def remove_paths():
    """Take out of `sys.path` what this add-on put there (on unregister). An imported torch stays imported."""
    while _added_paths:
        path = _added_paths.pop()
        while path in sys.path:
            sys.path.remove(path)


def import_torch(context=None):
    """torch, or MissingTorch with the message for the user."""
    path = torch_path(context)
    if path:
        if not os.path.isdir(path):
            raise MissingTorch(torch_message(f"{path!r} is not a folder"))
        _append_path(path)
    if "torch" not in sys.modules:
        # OpenMP threads that sleep rather than spin while they wait: Blender's own threads (the UI,
        # a Cycles viewport) compete for the cores, and spinning threads then slow a trace's many
        # small operations tens of times over. Read once, when torch loads its OpenMP runtime.
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    try:
        import torch
    except Exception as error:  # ImportError, or a broken install raising anything else
        raise MissingTorch(torch_message(f"{type(error).__name__}: {error}")) from None
    version = getattr(torch, "__version__", "0")
    try:
        major = int(version.split(".")[0])
    except ValueError:
        major = 0
    if major < TORCH_MAJOR:
        raise MissingTorch(torch_message(f"found torch {version} in {os.path.dirname(torch.__file__ or '')}"))
    return torch


def vendored(name):
    """`<add-on>.<name>` (the copy in the extension), else the top-level `name` (development)."""
    try:
        return importlib.import_module(f"{ADDON}.{name}")
    except ModuleNotFoundError as error:
        if error.name != f"{ADDON}.{name.split('.')[0]}":
            raise
    return importlib.import_module(name)


def stack(context=None):
    """The modules the operators use: torch, the core's (`scene`, `sources`, `detector`,
    `materials`, `surfaces`, `elements`) and the bridge (`blender`). Raises MissingTorch."""
    torch = import_torch(context)
    return SimpleNamespace(
        torch=torch,
        scene=vendored("core.scene"),
        sources=vendored("core.sources"),
        detector=vendored("core.detector"),
        materials=vendored("core.materials"),
        surfaces=vendored("core.surfaces"),
        elements=vendored("core.elements"),
        blender=vendored("odak_blender.blender"),
        materials_bridge=vendored("odak_blender.blender._materials"),
    )
