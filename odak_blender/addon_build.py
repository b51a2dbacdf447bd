"""`python -m odak_blender addon build`: the Blender extension zip.

The zip holds `addon/` at its root (blender_manifest.toml, the add-on's modules) and copies
of `core/` and `odak_blender/` as subpackages of the add-on. In the copies, the absolute
imports of one package by the other (`from core.scene import trace`) are rewritten as
relative imports (`from ..core.scene import trace`), the way Blender's manual describes
vendoring: inside Blender the add-on is `bl_ext.<repo>.odak` and its core is
`bl_ext.<repo>.odak.core`, so it changes neither `sys.path` nor `sys.modules['core']`.
torch is not in the zip; the add-on imports it from the site-packages folder its
preferences name (`--torch-env` makes one).

The zip is written deterministically (sorted entries, fixed timestamps) and atomically,
then checked with Blender's own extension validator (`blender --command extension
validate`, the same code in the bpy wheel) where that can be found. Needs no torch.
"""
import ast
import importlib.util
import os
import pathlib
import subprocess
import sys
import tempfile
import tomllib
import zipfile

ROOT = pathlib.Path(__file__).resolve().parent.parent
ADDON = ROOT / "addon"
VENDORED = ("core", "odak_blender")
MANIFEST = "blender_manifest.toml"
ZIP_TIME = (2024, 1, 1, 0, 0, 0)
TORCH = "torch==2.13.0"
SKIMAGE = "scikit-image>=0.22"


class BuildError(RuntimeError):
    """The extension cannot be built as the sources stand; the message says why."""


# ------------------------------------------------------------------ rewriting imports

def _root(dotted):
    return dotted.split(".")[0] if dotted else ""


def _vendored_name(dotted, roots):
    return dotted is not None and _root(dotted) in roots


def _import_replacement(node, dots, roots):
    """Source text for an `import a, b.c as d` statement whose vendored names become relative."""
    kept, extra = [], []
    for alias in node.names:
        if not _vendored_name(alias.name, roots):
            kept.append(alias)
            continue
        head, _, tail = alias.name.rpartition(".")
        if alias.asname:  # import core.mesh as m  ->  from ..core import mesh as m
            parent = dots + head if head else dots
            extra.append(f"from {parent} import {tail} as {alias.asname}")
        elif not head:  # import core  ->  from .. import core
            extra.append(f"from {dots} import {alias.name}")
        else:  # import core.mesh  ->  binds `core` with core.mesh loaded
            top = _root(alias.name)
            extra.append(f"from {dots} import {top}; from {dots}{head} import {tail} as _odak_vendored; "
                         f"del _odak_vendored")
    if kept:
        extra.insert(0, ast.unparse(ast.Import(names=kept)))
    return "; ".join(extra)


def _name_expression(dotted, module_parts):
    """An expression for the vendored module name of `dotted` seen from a module `module_parts` deep."""
    return f'(__name__.rsplit(".", {module_parts})[0] + {("." + dotted)!r})'


def vendor_source(source, module, is_package=False, roots=VENDORED):
    """`source` of the module `module` (dotted, relative to the add-on root, e.g.
    'odak_blender.blender._geometry') with its absolute imports of `roots` made relative,
    and `resources.files('odak_blender')` / `import_module('core.x')` names made the
    vendored ones. Returns the new source text."""
    parts = module.split(".")
    package_depth = len(parts) if is_package else len(parts) - 1
    dots = "." * (package_depth + 1)
    module_parts = len(parts)
    tree = ast.parse(source)
    edits = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and _vendored_name(node.module, roots):
            edits.append((node, ast.unparse(ast.ImportFrom(module=node.module, names=node.names,
                                                           level=package_depth + 1))))
        elif isinstance(node, ast.Import) and any(_vendored_name(a.name, roots) for a in node.names):
            edits.append((node, _import_replacement(node, dots, roots)))
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant) \
                and isinstance(node.args[0].value, str) and _vendored_name(node.args[0].value, roots):
            name = node.func.attr if isinstance(node.func, ast.Attribute) else getattr(node.func, "id", "")
            if name in ("files", "import_module"):
                edits.append((node.args[0], _name_expression(node.args[0].value, module_parts)))
    return _apply(source, edits)


def _apply(source, edits):
    """Replace the source segments of the nodes in `edits` (ast offsets are UTF-8 byte columns)."""
    lines = source.encode().splitlines(keepends=True)
    starts = [0]
    for line in lines:
        starts.append(starts[-1] + len(line))
    data = source.encode()
    spans = []
    for node, text in edits:
        begin = starts[node.lineno - 1] + node.col_offset
        end = starts[node.end_lineno - 1] + node.end_col_offset
        spans.append((begin, end, text.encode()))
    for begin, end, text in sorted(spans, reverse=True):
        data = data[:begin] + text + data[end:]
    return data.decode()


def absolute_imports(source, roots=VENDORED):
    """`[(line, statement)]` of the imports in `source` that still name `roots` absolutely."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and _vendored_name(node.module, roots):
            found.append((node.lineno, ast.unparse(node)))
        elif isinstance(node, ast.Import) and any(_vendored_name(a.name, roots) for a in node.names):
            found.append((node.lineno, ast.unparse(node)))
    return found


# ------------------------------------------------------------------ the zip

def _skipped(path):
    return any(part.startswith(".") or part == "__pycache__" or part.endswith(".egg-info") for part in path.parts) \
        or path.suffix in (".pyc", ".pyo", ".zip")


def _files(folder):
    return sorted(p for p in folder.rglob("*") if p.is_file() and not _skipped(p.relative_to(folder)))


def read_manifest(addon_dir=ADDON):
    path = pathlib.Path(addon_dir) / MANIFEST
    try:
        with open(path, "rb") as handle:
            return tomllib.load(handle)
    except FileNotFoundError:
        raise BuildError(f"{path}: no extension manifest") from None
    except tomllib.TOMLDecodeError as error:
        raise BuildError(f"{path}: not valid TOML ({error})") from None


def contents(root=ROOT, addon_dir=None):
    """`[(name in the zip, bytes)]`, sorted: the add-on at the root, then the vendored packages."""
    root = pathlib.Path(root)
    addon_dir = pathlib.Path(addon_dir) if addon_dir is not None else root / "addon"
    if not (addon_dir / "__init__.py").is_file():
        raise BuildError(f"{addon_dir}: no __init__.py (the add-on's package)")
    entries = {}
    for path in _files(addon_dir):
        name = path.relative_to(addon_dir).as_posix()
        if name.split("/")[0] in VENDORED:
            raise BuildError(f"{path}: the add-on folder must not hold {name.split('/')[0]}/ (the build adds it)")
        entries[name] = path.read_bytes()
    for package in VENDORED:
        folder = root / package
        if not (folder / "__init__.py").is_file():
            raise BuildError(f"{folder}: no __init__.py (expected the {package} package)")
        for path in _files(folder):
            name = path.relative_to(root).as_posix()
            data = path.read_bytes()
            if path.suffix == ".py":
                module = name[:-3].replace("/", ".")
                is_package = module.endswith(".__init__")
                module = module[: -len(".__init__")] if is_package else module
                try:
                    text = vendor_source(data.decode("utf-8"), module, is_package)
                    compile(text, name, "exec")
                except SyntaxError as error:
                    raise BuildError(f"{path}: {error}") from None
                left = absolute_imports(text)
                if left:
                    raise BuildError(f"{path}: line {left[0][0]}: could not make {left[0][1]!r} relative")
                data = text.encode("utf-8")
            entries[name] = data
    return sorted(entries.items())


def zip_name(manifest):
    return f"{manifest['id']}-{manifest['version']}.zip"


def _umask():
    """The umask, read without changing it where Linux shows it, else set and restored."""
    try:
        with open("/proc/self/status", "rb") as stream:
            for line in stream:
                if line.startswith(b"Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _write_zip(path, entries):
    """Write the zip to a temporary file beside `path`, then rename it over `path`; the zip gets
    the mode a new file gets under the umask (0o644 under 022), not mkstemp's private 0o600."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".tmp.zip")
    os.close(handle)
    try:
        with zipfile.ZipFile(temporary, "w", zipfile.ZIP_DEFLATED, compresslevel=9) as archive:
            for name, data in entries:
                info = zipfile.ZipInfo(name, ZIP_TIME)
                info.compress_type = zipfile.ZIP_DEFLATED
                info.external_attr = 0o644 << 16
                archive.writestr(info, data)
        os.chmod(temporary, 0o666 & ~_umask())
        os.replace(temporary, path)
    finally:
        if os.path.exists(temporary):
            os.unlink(temporary)
    return path


def build(out="build", root=ROOT, addon_dir=None, check=True):
    """Build the extension zip; returns its path.

    out: a folder (the zip is named `<id>-<version>.zip` inside it) or a path ending in .zip.
    check: run Blender's validator on the result where it can be found (a failure raises
    BuildError and removes the new zip, leaving an older one untouched).
    """
    root = pathlib.Path(root)
    addon_dir = pathlib.Path(addon_dir) if addon_dir is not None else root / "addon"
    manifest = read_manifest(addon_dir)
    for key in ("id", "version"):
        if not isinstance(manifest.get(key), str):
            raise BuildError(f"{addon_dir / MANIFEST}: {key}: expected a string, got {manifest.get(key)!r}")
    entries = contents(root, addon_dir)
    out = pathlib.Path(out)
    target = out if out.suffix == ".zip" else out / zip_name(manifest)
    if check and blender_validator() is not None:
        with tempfile.TemporaryDirectory() as scratch:
            trial = _write_zip(pathlib.Path(scratch) / target.name, entries)
            ok, messages = validate(trial)
            if not ok:
                raise BuildError("Blender's extension validator rejects the zip:\n  " + "\n  ".join(messages))
    return _write_zip(target, entries)


# ------------------------------------------------------------------ Blender's validator

def blender_validator():
    """Blender's `blender_ext` module (the code behind `blender --command extension`), loaded
    from the bpy wheel's bl_pkg add-on without importing bpy; None where bpy is not installed."""
    cached = sys.modules.get("_odak_blender_ext")
    if cached is not None:
        return cached
    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.submodule_search_locations:
        return None
    for folder in spec.submodule_search_locations:
        candidates = sorted(pathlib.Path(folder).glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
        if candidates:
            loader_spec = importlib.util.spec_from_file_location("_odak_blender_ext", candidates[-1])
            module = importlib.util.module_from_spec(loader_spec)
            sys.modules["_odak_blender_ext"] = module
            loader_spec.loader.exec_module(module)
            return module
    return None


def validate(path):
    """Blender's validation of an extension folder or zip, with Blender's list of valid tags:
    `(ok, messages)`. Raises BuildError where the validator cannot be found."""
    ext = blender_validator()
    if ext is None:
        raise BuildError("Blender's extension validator is not installed (pip install bpy==5.0.1), or run "
                         "`blender --command extension validate PATH` with a desktop Blender")
    messages = []

    def message(kind, text):
        messages.append(f"{kind}: {text}" if kind != "STATUS" else str(text))
        return False  # do not stop

    tags = pathlib.Path(ext.__file__).parents[3] / "modules" / "_bpy_internal" / "extensions" / "tags.py"
    ok = ext.subcmd_author.validate(ext.MessageLogger(message), source_path=str(path),
                                    valid_tags_filepath=str(tags) if tags.is_file() else "")
    return bool(ok), messages


# ------------------------------------------------------------------ a Python with torch for Blender

def site_packages(env, version=None, windows=None):
    """The site-packages folder of a virtual environment `env` (what the add-on's preference wants)."""
    version = version or f"{sys.version_info.major}.{sys.version_info.minor}"
    windows = os.name == "nt" if windows is None else windows
    env = pathlib.PurePath(env) if not windows else pathlib.PureWindowsPath(env)
    return env / "Lib" / "site-packages" if windows else env / "lib" / f"python{version}" / "site-packages"


def torch_env(env, python=None, torch=TORCH, index_url=None, run=subprocess.run):
    """Make a virtual environment `env` with `torch` (and scikit-image, for drawing implicit
    surfaces) for Blender's Python and return its site-packages folder. python: an interpreter of Blender's Python version (default this one)."""
    python = python or sys.executable
    probe = run([python, "-c", "import sys; print(f'{sys.version_info[0]}.{sys.version_info[1]}')"],
                capture_output=True, text=True, check=True)
    version = probe.stdout.strip()
    run([python, "-m", "venv", str(env)], check=True)
    windows = os.name == "nt"
    pip = pathlib.Path(env) / ("Scripts" if windows else "bin") / ("python.exe" if windows else "python")
    command = [str(pip), "-m", "pip", "install", torch] + (["--index-url", index_url] if index_url else [])
    run(command, check=True)
    # scikit-image draws implicit surfaces (marching cubes); numpy stays below 2, as Blender's own
    run([str(pip), "-m", "pip", "install", SKIMAGE, "numpy<2"], check=True)
    return site_packages(env, version, windows)


# ------------------------------------------------------------------ the command line

STEPS = """\
Install in Blender {blender} or later:
  1. Edit > Preferences > Get Extensions > the arrow at the top right > Install from Disk...
     and pick {zip}
  2. torch for Blender's Python (Blender 4.2 to 5.0: Python 3.11):
       python3.11 -m venv ~/odak-torch
       ~/odak-torch/bin/pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu
       ~/odak-torch/bin/pip install "scikit-image>=0.22" "numpy<2"   (draws implicit surfaces)
     (or `python -m odak_blender addon build --torch-env ~/odak-torch`; a CUDA build works too)
  3. Edit > Preferences > Add-ons > Odak > torch site-packages:
       ~/odak-torch/lib/python3.11/site-packages   (Windows: odak-torch\\Lib\\site-packages)
  4. 3D view > sidebar (N) > Odak.
"""


def add_subcommand(commands):
    """Add `addon build` to the command line's subcommands (an argparse subparsers object)."""
    addon = commands.add_parser("addon", help="the Blender add-on (an extension for Blender 4.2 and later)",
                                description="The Blender add-on.")
    actions = addon.add_subparsers(dest="addon_command", metavar="ACTION", required=True)
    build_command = actions.add_parser(
        "build", help="write the installable extension zip (the add-on with core and odak_blender)",
        description="Write the extension zip: addon/ with core/ and odak_blender/ as its subpackages, "
                    "checked with Blender's extension validator where bpy is installed.")
    build_command.add_argument("--out", default="build",
                               help="folder for <id>-<version>.zip, or a path ending in .zip (default: build)")
    build_command.add_argument("--no-validate", action="store_true", help="skip Blender's extension validator")
    build_command.add_argument("--torch-env", default=None, metavar="DIR",
                               help="also make a virtual environment DIR with torch for the add-on's preference "
                                    "(uses this Python, or --python)")
    build_command.add_argument("--python", default=None, help="the interpreter for --torch-env (Blender's version)")
    build_command.add_argument("--index-url", default=None,
                               help="pip index for --torch-env (e.g. https://download.pytorch.org/whl/cpu)")
    build_command.set_defaults(run=command)


def command(args):
    try:
        path = build(args.out, check=not args.no_validate)
    except BuildError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    manifest = read_manifest()
    with zipfile.ZipFile(path) as archive:
        names = archive.namelist()
    checked = "not checked (--no-validate)" if args.no_validate else (
        "passes Blender's extension validator" if blender_validator() is not None else
        "not checked (no bpy here: run `blender --command extension validate` on it)")
    print(f"wrote {path} ({os.path.getsize(path):,} bytes, {len(names)} files; {checked})")
    print(STEPS.format(blender=manifest.get("blender_version_min", "4.2.0"), zip=os.path.abspath(path)))
    if args.torch_env:
        try:
            folder = torch_env(args.torch_env, python=args.python, index_url=args.index_url)
        except (OSError, subprocess.CalledProcessError) as error:
            print(f"error: --torch-env: {error}", file=sys.stderr)
            return 1
        print(f"torch environment ready: set the add-on's 'torch site-packages' preference to\n  {folder}")
    return 0
