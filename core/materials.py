"""Indices of refraction and internal absorption: constants and catalogue glasses.

A material disperses only if it is a `Glass`; a scene with none traces one wavelength
and never creates a per-ray wavelength tensor.

The glasses are the SCHOTT (2018-06-01), OHARA (2018) and CDGM (2018-09) catalogues, read
from the makers' spreadsheets by tools/make_glass_catalogue.py into data/glasses.json,
plus Malitson's fused silica. `glass(name)` finds one; `GLASSES` maps every name to its
`Glass` (a name that two catalogues share is keyed "CATALOGUE:NAME"); the JSON is parsed
on first use.
"""
import difflib
import gc
import json
import pathlib
from collections import Counter
from collections.abc import Mapping

import torch

_DATA = pathlib.Path(__file__).with_name("data") / "glasses.json"


def _sellmeier(l2, k):
    """n^2 = 1 + sum B_i L^2 / (L^2 - C_i); k = (B_1..B_m, C_1..C_m), C in um^2."""
    m = len(k) // 2
    n2 = 1.0
    for b, c in zip(k[:m], k[m:]):
        n2 = n2 + b * l2 / (l2 - c)
    return n2


def _schott(l2, k):
    """n^2 = A0 + A1 L^2 + A2 L^-2 + A3 L^-4 + ...; k = (A0, A1, A2, ...)."""
    n2 = k[0] + k[1] * l2
    for power, a in enumerate(k[2:], start=1):
        n2 = n2 + a * l2 ** -power
    return n2


# Dispersion formulas by name (L: vacuum wavelength in micrometres, l2 = L^2).
FORMULAS = {"sellmeier": _sellmeier, "schott": _schott}


def _as_tensor(x, like=None):
    """`x` as a floating tensor: a floating tensor as it is; an integer tensor in float64 on
    its device; a number or list in the dtype and device of `like` (a floating tensor) or
    else in float64."""
    if isinstance(x, torch.Tensor):
        return x if x.is_floating_point() else x.to(torch.float64)
    if isinstance(like, torch.Tensor) and like.is_floating_point():
        return torch.as_tensor(x, dtype=like.dtype, device=like.device)
    return torch.as_tensor(x, dtype=torch.float64)


def _interpolate(x, xp, fp):
    """Piecewise-linear f(x) through the points (xp, fp), xp increasing, held at the end
    values outside [xp[0], xp[-1]]. x: tensor, any shape; returns its shape and dtype."""
    xp = torch.as_tensor(xp, dtype=x.dtype, device=x.device)
    fp = torch.as_tensor(fp, dtype=x.dtype, device=x.device)
    if len(xp) == 1:
        return torch.full_like(x, float(fp[0]))
    xc = x.clamp(float(xp[0]), float(xp[-1]))
    i = torch.searchsorted(xp, xc.contiguous(), right=True).clamp(1, len(xp) - 1)
    t = (xc - xp[i - 1]) / (xp[i] - xp[i - 1])
    return fp[i - 1] + t * (fp[i] - fp[i - 1])


class Glass:
    """A glass by its dispersion formula and, where known, its internal transmittance.

    Glass(name, formula, coefficients, catalogue=None, transmittance=None, nd=None, vd=None,
    wavelength_range=None):
      formula: a name in FORMULAS, "sellmeier" (coefficients B1..Bm, C1..Cm, C in um^2) or
        "schott" (coefficients A0..A5, the power series in L^2).
      catalogue: the maker's catalogue it comes from ("SCHOTT", ...), or None.
      transmittance: the internal transmittance table, a dict with "thickness_mm" (the
        sample thickness tau refers to), "wavelength_nm" (increasing) and "tau" (0..1).
      nd, vd: the catalogue's own index at 587.5618 nm and Abbe number, for checking.
      wavelength_range: (low, high) nm, the span of the catalogue's listed indices.
    Glass(name, b, c), b and c sequences of numbers, is the Sellmeier glass with B = b, C = c.
    """

    dispersive = True

    def __init__(self, name, formula, coefficients, catalogue=None, transmittance=None, nd=None, vd=None,
                 wavelength_range=None):
        if not isinstance(formula, str):  # the old Glass(name, b, c)
            b, c = tuple(formula), tuple(coefficients)
            if len(b) != len(c):
                raise ValueError(f"Glass: expected as many Sellmeier C as B terms, got {len(b)} and {len(c)}")
            formula, coefficients = "sellmeier", b + c
        if formula not in FORMULAS:
            raise ValueError(f"formula: expected one of {', '.join(FORMULAS)}, got {formula!r}")
        self.name, self.formula, self.catalogue = str(name), formula, catalogue
        self.coefficients = tuple(float(k) for k in coefficients)
        if formula == "sellmeier" and (len(self.coefficients) % 2 or not self.coefficients):
            raise ValueError(f"coefficients: expected B1..Bm, C1..Cm for a Sellmeier glass, got {coefficients!r}")
        if formula == "schott" and len(self.coefficients) < 2:
            raise ValueError(f"coefficients: expected A0, A1, ... for a Schott formula, got {coefficients!r}")
        self.nd, self.vd = nd, vd
        self.wavelength_range = tuple(wavelength_range) if wavelength_range is not None else None
        self.transmittance_table = None
        if transmittance is not None:
            w, tau = tuple(map(float, transmittance["wavelength_nm"])), tuple(map(float, transmittance["tau"]))
            thickness = float(transmittance["thickness_mm"])
            if not (w and len(w) == len(tau) and all(a < b for a, b in zip(w, w[1:]))
                    and all(0.0 <= t <= 1.0 for t in tau) and thickness > 0):
                raise ValueError(f"transmittance: expected increasing wavelengths, as many tau in [0, 1] and a "
                                 f"positive thickness_mm, got {transmittance!r}")
            self.transmittance_table = {"thickness_mm": thickness, "wavelength_nm": w, "tau": tau}

    def index(self, wavelength_nm):
        """Index of refraction at vacuum wavelengths `wavelength_nm` (nm; number, list or
        tensor of any shape). Returns a tensor of that shape, in the dtype and device of a
        floating tensor argument, else float64."""
        w = _as_tensor(wavelength_nm)
        return torch.sqrt(FORMULAS[self.formula]((w / 1000.0) ** 2, self.coefficients))

    def _tau(self, w):
        """(internal transmittance at the table's thickness, that thickness in mm) at w."""
        table = self.transmittance_table
        return _interpolate(w, table["wavelength_nm"], table["tau"]), table["thickness_mm"]

    def absorption(self, wavelength_nm):
        """Internal absorption coefficient alpha (1/mm) at wavelengths `wavelength_nm` (nm;
        number, list or tensor; dtype rules of `index`): alpha = -ln(tau)/thickness, tau the
        catalogue's internal transmittance interpolated linearly in wavelength between its
        points and held at the end values outside them. 0 where the catalogue has no table;
        inf where tau is 0 (opaque)."""
        w = _as_tensor(wavelength_nm)
        if self.transmittance_table is None:
            return torch.zeros_like(w)
        tau, thickness = self._tau(w)
        return -torch.log(tau) / thickness

    def transmittance(self, wavelength_nm, length_mm):
        """Internal transmittance exp(-alpha * length) through `length_mm` (mm, >= 0; number
        or tensor broadcasting with the wavelengths) at `wavelength_nm` (nm). Computed as
        tau ** (length / thickness), so an opaque point still gives 1 at length 0. In the
        dtype and device of the wavelength tensor, else of a length tensor, else float64."""
        w = _as_tensor(wavelength_nm, like=length_mm)
        length = _as_tensor(length_mm, like=w).to(dtype=w.dtype, device=w.device)
        if self.transmittance_table is None:
            return torch.ones_like(w * length)
        tau, thickness = self._tau(w)
        return tau ** (length / thickness)

    def __repr__(self):
        return f"Glass({self.name!r}, {self.catalogue!r})" if self.catalogue else f"Glass({self.name!r})"


class Constant:
    """A fixed index of refraction that neither disperses nor absorbs."""

    dispersive = False

    def __init__(self, n):
        n = float(n)
        if not n > 0:
            raise ValueError(f"ior: expected a positive number, got {n}")
        self.n = n
        self.name = f"n = {n:g}"

    def index(self, wavelength_nm=None):
        """The index (a float) at any wavelength."""
        return self.n

    def absorption(self, wavelength_nm=None):
        """Internal absorption coefficient (1/mm): 0.0."""
        return 0.0

    def transmittance(self, wavelength_nm=None, length_mm=None):
        """Internal transmittance through any length: 1.0."""
        return 1.0

    def __repr__(self):
        return f"Constant({self.n:g})"


# I. H. Malitson, JOSA 55(10), 1205 (1965): fused silica, n_d = 1.4585, Sellmeier terms
# 0.6961663 / 0.0684043 um, 0.4079426 / 0.1162414 um, 0.8974794 / 9.896161 um, fitted over
# 0.21 .. 3.71 um.
FUSED_SILICA = Glass("FUSED-SILICA", (0.6961663, 0.4079426, 0.8974794), (0.0684043 ** 2, 0.1162414 ** 2, 9.896161 ** 2),
                     nd=1.4585, wavelength_range=(210.0, 3710.0))


def _from_entry(entry, catalogue):
    """A Glass from one glass of glasses.json."""
    tables = entry.get("transmittance") or [None]
    listed = [w for w, _ in entry.get("indices", ())]
    return Glass(entry["name"], entry["formula"], entry["coefficients"], catalogue=catalogue, transmittance=tables[0],
                 nd=entry.get("nd"), vd=entry.get("vd"), wavelength_range=(min(listed), max(listed)) if listed else None)


class _Glasses(Mapping):
    """Every glass by name (a name in several catalogues as "CATALOGUE:NAME"), read from
    glasses.json on first use."""

    def __init__(self, path):
        self._path, self._by_key, self.all, self.catalogues = path, None, None, None

    def _load(self):
        if self._by_key is None:
            # The parse makes some 13,000 lists and dicts and 500 glasses, none in a
            # reference cycle; with the collector on, they set off the process's first
            # full collection, over the 170,000 objects of `import torch` (0.1 to 0.2 s,
            # most of a first glass() call). The collector stays off for the parse only.
            collecting = gc.isenabled()
            gc.disable()
            try:
                data = json.loads(self._path.read_text(encoding="utf-8"))
                cats = data["catalogues"]
                glasses = [_from_entry(e, key) for key, cat in cats.items() for e in cat["glasses"]] + [FUSED_SILICA]
            finally:
                if collecting:
                    gc.enable()
            count = Counter(g.name for g in glasses)
            self.catalogues = tuple(cats)
            self.all = tuple(glasses)
            self._by_key = {(g.name if count[g.name] == 1 else f"{g.catalogue}:{g.name}"): g for g in glasses}
        return self._by_key

    def __getitem__(self, key):
        return self._load()[key]

    def __iter__(self):
        return iter(self._load())

    def __len__(self):
        return len(self._load())

    def __repr__(self):
        return f"<{len(self)} glasses from {', '.join(self.catalogues)} and FUSED-SILICA>"


GLASSES = _Glasses(_DATA)


def catalogues():
    """Names of the makers' catalogues, e.g. ("SCHOTT", "OHARA", "CDGM")."""
    GLASSES._load()
    return GLASSES.catalogues


def _loose(name):
    return "".join(ch for ch in name.casefold() if ch not in " -_")


def glass(name, catalogue=None):
    """The glass called `name` (str), optionally from the catalogue `catalogue` (e.g.
    "SCHOTT"; case-insensitive; "CATALOGUE:NAME" in `name` does the same).

    A GLASSES key or the exact spelling wins; then a case-insensitive match; then one that
    also ignores spaces, hyphens and underscores. A name that matches in several
    catalogues at the same level raises ValueError naming them; an unknown one raises
    ValueError with up to 5 close names."""
    if not isinstance(name, str):
        raise ValueError(f"glass: expected a glass name (a string), got {name!r}")
    keys, cats = GLASSES._load(), catalogues()
    text = name.strip()
    if catalogue is None and text in keys:
        return keys[text]
    prefix, colon, rest = text.partition(":")
    if catalogue is None and colon and prefix.strip().upper() in cats:
        catalogue, text = prefix, rest.strip()
    pool = GLASSES.all
    if catalogue is not None:
        wanted = str(catalogue).strip().upper()
        if wanted not in cats:
            raise ValueError(f"catalogue: expected one of {', '.join(cats)}, got {catalogue!r}")
        pool = [g for g in pool if g.catalogue == wanted]
    for same in (lambda g: g.name == text, lambda g: g.name.casefold() == text.casefold(),
                 lambda g: _loose(g.name) == _loose(text)):
        found = [g for g in pool if same(g)]
        if len(found) == 1:
            return found[0]
        if found:
            where = ", ".join(f"{g.name} ({g.catalogue})" for g in found)
            raise ValueError(f"glass: {name!r} is in several catalogues: {where}; choose one with catalogue=, "
                             f"e.g. glass({found[0].name!r}, catalogue={found[0].catalogue!r})")
    by_loose = {}
    for g in pool:
        by_loose.setdefault(_loose(g.name), []).append(g)
    close = [g for k in difflib.get_close_matches(_loose(text), by_loose, n=5, cutoff=0.6) for g in by_loose[k]][:5]
    hint = "; close matches: " + ", ".join(f"{g.name} ({g.catalogue})" if g.catalogue else g.name for g in close) \
        if close else ""
    source = f"the {wanted} catalogue" if catalogue is not None else f"the {', '.join(cats)} catalogues or FUSED-SILICA"
    raise ValueError(f"glass: expected a glass name from {source}, got {name!r}{hint}")
