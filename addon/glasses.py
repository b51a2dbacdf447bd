"""The core's glass catalogue by name, for the panel's glass fields, without importing the core
(and torch): read from the catalogue file the core reads (core/data/glasses.json, beside the
add-on in the extension zip, or the installed top-level `core` in development).

`names()` are the keys of `core.materials.GLASSES` (a name in several catalogues as
"CATALOGUE:NAME"), `search(text)` what a glass field's search lists, `match(name)` the catalogue
name a typed name stands for (None: the trace will refuse it, naming close matches).
"""
import importlib.util
import json
import os

_cache = {}


def catalogue_file():
    """The path of glasses.json the core reads, or None where there is none."""
    package = __package__ or ""
    for name in (f"{package}.core" if package else None, "core"):
        if not name:
            continue
        try:
            spec = importlib.util.find_spec(name)
        except (ImportError, ValueError):
            spec = None
        if spec is not None and spec.submodule_search_locations:
            for folder in spec.submodule_search_locations:
                path = os.path.join(folder, "data", "glasses.json")
                if os.path.isfile(path):
                    return path
    return None


def _load():
    if "entries" not in _cache:
        entries = []
        path = catalogue_file()
        if path is not None:
            with open(path, encoding="utf-8") as handle:
                data = json.load(handle)
            for catalogue, table in data["catalogues"].items():
                for glass in table["glasses"]:
                    entries.append((glass["name"], catalogue, glass.get("nd"), glass.get("vd")))
        entries.append(("FUSED-SILICA", None, 1.4585, None))  # core.materials.FUSED_SILICA (Malitson 1965)
        counts = {}
        for name, *_ in entries:
            counts[name] = counts.get(name, 0) + 1
        keyed = {}
        for name, catalogue, nd, vd in entries:
            key = name if counts[name] == 1 else f"{catalogue}:{name}"
            where = catalogue or "Malitson 1965"
            figures = ", ".join(f for f in (f"nd {nd:.4f}" if nd else "", f"vd {vd:.2f}" if vd else "") if f)
            keyed[key] = f"{where}{': ' + figures if figures else ''}"
        _cache["entries"] = keyed
        _cache["names"] = tuple(sorted(keyed))
        _cache["loose"] = {key: _loose(key) for key in keyed}
    return _cache["entries"]


def _loose(text):
    return "".join(ch for ch in text.casefold() if ch not in " -_")


def names():
    """Every glass name the core's catalogue holds (its `GLASSES` keys), sorted."""
    _load()
    return _cache["names"]


def describe(name):
    """'SCHOTT: nd 1.5168, vd 64.17' for a catalogue name, '' for another."""
    return _load().get(name, "")


def match(name):
    """The catalogue name `name` stands for: itself, else the one name equal to it ignoring case,
    spaces, hyphens and underscores (the core's own loosest rule); None where there is none or
    several (the trace then says which)."""
    entries = _load()
    name = (name or "").strip()
    if name in entries:
        return name
    loose = _loose(name)
    found = [key for key, value in _cache["loose"].items() if value.split(":")[-1] == loose or value == loose]
    return found[0] if len(found) == 1 else None


def search(text=""):
    """`[(name, description)]` of the glasses whose name contains `text` (ignoring case, spaces,
    hyphens and underscores; a "CATALOGUE:" prefix narrows to that catalogue), those that begin
    with it first. Every glass for an empty text."""
    entries = _load()
    loose = _cache["loose"]
    text = (text or "").strip()
    catalogue, colon, rest = text.partition(":")
    if colon and catalogue.strip().upper() in {d.split(":")[0] for d in entries.values()}:
        wanted, text = catalogue.strip().upper(), rest
    else:
        wanted = None
    needle = _loose(text)
    found = []
    for name in _cache["names"]:
        if wanted is not None and not entries[name].startswith(wanted):
            continue
        where = loose[name].find(needle) if needle else 0
        if where >= 0:
            found.append((where != 0 and not loose[name].split(":")[-1].startswith(needle), name))
    return [(name, entries[name]) for _, name in sorted(found)]
