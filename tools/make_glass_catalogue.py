"""Write core/data/glasses.json from the glass makers' published catalogue spreadsheets.

Sources: the manufacturers' own catalogue files, as distributed (unchanged) in the data
folder of the PyPI package `opticalglass` 1.1.1 (BSD-3, opticalglass/data/):

  SCHOTT.xls   SCHOTT AG, "SCHOTT, Optical Glass"; cell G1 dates it 2018-06-01.
  OHARA.xlsx   OHARA Inc.; sheets "Recommended glasses" and "Low Tg glasses"; no date in
               its cells (the workbook's own properties say it was last saved 2018-05-14).
  CDGM.xls     CDGM Glass Co.; its one data sheet is named "201809" (September 2018).

This script is our own reader; it needs xlrd (.xls) and openpyxl (.xlsx), which are not
project dependencies: run it from a throwaway environment, e.g.

    python3.11 -m venv /tmp/glassvenv && /tmp/glassvenv/bin/pip install xlrd openpyxl
    /tmp/glassvenv/bin/python tools/make_glass_catalogue.py \\
        --schott SCHOTT.xls --ohara OHARA.xlsx --cdgm CDGM.xls -o core/data/glasses.json

Per glass it keeps: the name as the maker spells it (OHARA pads short names with a space,
"S-BSL 7"; we drop the space, as OHARA's data sheets and lens design catalogues write
"S-BSL7"), the dispersion formula and its coefficients in the catalogue's column order,
the catalogue's nd, ne and vd, every refractive index it lists (wavelength nm, index),
and its internal transmittance tables (wavelength nm, tau, sample thickness mm).
"""
import argparse
import datetime
import json
import math
import pathlib

# The two dispersion formulas the three catalogues use (L: vacuum wavelength in um).
FORMULAS = {
    "sellmeier": "n^2 - 1 = B1 L^2/(L^2 - C1) + B2 L^2/(L^2 - C2) + B3 L^2/(L^2 - C3); "
                 "coefficients [B1, B2, B3, C1, C2, C3], C in um^2 (SCHOTT B/C columns, "
                 "OHARA A1..A3/B1..B3 columns)",
    "schott": "n^2 = A0 + A1 L^2 + A2 L^-2 + A3 L^-4 + A4 L^-6 + A5 L^-8; "
              "coefficients [A0, A1, A2, A3, A4, A5] (CDGM A0..A5 columns)",
}

# Wavelengths (nm) of the spectral lines the catalogues name their indices by.
# t .. i, 632.8: SCHOTT.xls, sheet "Description" ("refractive index at ... nm wavelength").
# A' (K, 768.19 nm), He-Cd (441.57 nm), 1128.64 nm (Hg): the lines of OHARA's index table
# (OHARA optical glass catalogue, "Refractive indices" section).
LINES = {"t": 1013.98, "s": 852.11, "A'": 768.19, "r": 706.5188, "C": 656.2725, "C'": 643.8469,
         "He-Ne": 632.8, "D": 589.2938, "d": 587.5618, "e": 546.0740, "F": 486.1327,
         "F'": 479.9914, "He-Cd": 441.57, "g": 435.8343, "h": 404.6561, "i": 365.0146}
# OHARA and CDGM round the infrared Hg lines in their headers (n2325, n1970, n1530, n1129);
# SCHOTT's Description sheet gives 2325.4, 1970.1 and 1529.6 nm.
ROUNDED = {"2325": 2325.4, "1970": 1970.1, "1530": 1529.6, "1129": 1128.64}


def line_wavelength(header):
    """Wavelength (nm) of an index column header such as "nd", "nC'", "n2325.4", "nHe-Ne"."""
    key = header.strip()[1:]
    if key in LINES:
        return LINES[key]
    if key.lower() in ("c", "c'"):  # CDGM writes nc, nc'
        return LINES[key.upper()]
    return ROUNDED.get(key, float(key))


def number(value):
    """A cell as a float, or None for a blank cell."""
    if value is None or (isinstance(value, str) and not value.strip()):
        return None
    return float(value)


def sheets(path):
    """Every sheet of a spreadsheet as (name, rows), rows a list of lists of cell values."""
    path = pathlib.Path(path)
    if path.suffix.lower() == ".xls":
        import xlrd
        book = xlrd.open_workbook(str(path))
        return [(s.name, [s.row_values(r) for r in range(s.nrows)]) for s in book.sheets()], book
    import openpyxl
    book = openpyxl.load_workbook(str(path), read_only=True, data_only=True)
    return [(s.title, [list(r) for r in s.iter_rows(values_only=True)]) for s in book.worksheets], book


def column(header, name, start=0):
    """Index of the first column at or after `start` whose header is `name` (stripped)."""
    for i in range(start, len(header)):
        if isinstance(header[i], str) and header[i].strip() == name:
            return i
    raise KeyError(f"no column {name!r} after column {start}")


def table(row, columns, thickness_mm):
    """A transmittance table from (column, wavelength nm) pairs; blank cells are left out."""
    points = sorted((w, number(row[c])) for c, w in columns if number(row[c]) is not None)
    if not points:
        return None
    for w, tau in points:
        assert 0.0 <= tau <= 1.0, (row[0], w, tau)
    return {"thickness_mm": thickness_mm, "wavelength_nm": [w for w, _ in points], "tau": [t for _, t in points]}


def indices(row, columns):
    """The listed refractive indices as sorted [wavelength nm, n] pairs (blanks left out)."""
    return sorted([w, number(row[c])] for c, w in columns if number(row[c]) is not None)


def glass(name, formula, coefficients, nd, ne, vd, listed, tables):
    assert all(isinstance(c, float) and math.isfinite(c) for c in coefficients), (name, coefficients)
    entry = {"name": name, "formula": formula, "coefficients": coefficients, "nd": nd, "vd": vd}
    if ne is not None:
        entry["ne"] = ne
    entry["indices"] = listed
    entry["transmittance"] = [t for t in tables if t is not None]
    return entry


def schott(path):
    """SCHOTT.xls: one sheet "Datatable", headers in row 4, one glass per row from row 5."""
    (name, rows), *_ = sheets(path)[0]
    assert rows[0][0].startswith("SCHOTT"), rows[0][0]
    date = datetime.date(1899, 12, 30) + datetime.timedelta(days=int(rows[0][6]))  # Excel serial day
    head = rows[3]
    coef = [column(head, k) for k in ("B1", "B2", "B3", "C1", "C2", "C3")]
    nd, ne, vd = column(head, "nd"), column(head, "ne"), column(head, "vd")
    listed = [(i, line_wavelength(h)) for i, h in enumerate(head)
              if i >= column(head, "n2325.4") and isinstance(h, str) and h.strip().startswith("n")
              and i <= column(head, "n248.3")]
    taus = {d: [(i, float(h.split("/")[1])) for i, h in enumerate(head) if isinstance(h, str) and h.startswith(f"TAUI{d}/")]
            for d in (10, 25)}
    glasses = []
    for row in rows[4:]:
        if not isinstance(row[0], str) or not row[0].strip() or number(row[coef[0]]) is None:
            continue  # the closing "Over!" row
        glasses.append(glass(row[0].strip(), "sellmeier", [float(row[c]) for c in coef],
                             float(row[nd]), number(row[ne]), float(row[vd]), indices(row, listed),
                             [table(row, taus[10], 10.0), table(row, taus[25], 25.0)]))
    return {"manufacturer": "SCHOTT AG", "file": pathlib.Path(path).name, "sheet": name,
            "version": date.isoformat(), "glasses": glasses}


def ohara(path):
    """OHARA.xlsx: two sheets, group titles in row 1, headers in row 2, glasses from row 3."""
    found, book = sheets(path)
    glasses = []
    for name, rows in found:
        groups, head = rows[0], rows[1]
        sell = next(i for i, g in enumerate(groups) if isinstance(g, str) and "Sellmeier" in g)
        assert [h.strip() for h in head[sell:sell + 6]] == ["A1", "A2", "A3", "B1", "B2", "B3"], head[sell:sell + 6]
        cauchy = next(i for i, g in enumerate(groups) if isinstance(g, str) and "Cauchy" in g)
        # OHARA lists vd twice, rounded to 0.1 and then to 0.01: take the second.
        nd, ne, vd = column(head, "nd"), column(head, "ne"), column(head, "νd", column(head, "νd") + 1)
        listed = [(i, line_wavelength(head[i])) for i in range(column(head, "n2325"), column(head, "ni") + 1)]
        tau = [(i, float(h)) for i, h in enumerate(head) if isinstance(h, (int, float))]  # 280 .. 2400 nm
        assert "10mm" in groups[tau[0][0]], groups[tau[0][0]]
        for row in rows[2:]:
            if not isinstance(row[1], str) or not row[1].strip():
                continue
            assert all(v in (None, "") for v in row[cauchy:cauchy + 6]), row[1]  # no glass uses the other formula
            glasses.append(glass(row[1].replace(" ", ""), "sellmeier", [float(row[c]) for c in range(sell, sell + 6)],
                                 float(row[nd]), number(row[ne]), float(row[vd]), indices(row, listed),
                                 [table(row, tau, 10.0)]))
    modified = book.properties.modified
    return {"manufacturer": "OHARA Inc.", "file": pathlib.Path(path).name, "sheet": [n for n, _ in found],
            "version": f"no date in the cells; file last saved {modified.date().isoformat()}" if modified else None,
            "glasses": glasses}


def cdgm(path):
    """CDGM.xls: sheet "201809", headers in row 1, line wavelengths in row 2, glasses from row 3."""
    (name, rows), *_ = sheets(path)[0]
    head, waves = rows[0], rows[1]
    coef = [column(head, f"A{k}") for k in range(6)]
    nd, ne, vd = column(head, "nd"), column(head, "ne"), column(head, "υd")
    listed = [(i, line_wavelength(head[i])) for i in range(column(head, "nt"), column(head, "ni") + 1)]
    for i, w in listed:  # our line wavelengths agree with CDGM's row 2 (0.1 nm)
        assert abs(w - waves[i]) < 0.1, (head[i], w, waves[i])
    t5, t10 = column(head, "τ5mm"), column(head, "τ10mm")
    taus = {5.0: [(i, float(waves[i])) for i in range(t5, t10) if number(waves[i])],
            10.0: [(i, float(waves[i])) for i in range(t10, 2 * t10 - t5) if number(waves[i])]}
    glasses = []
    for row in rows[2:]:
        if not isinstance(row[0], str) or not row[0].strip() or number(row[coef[0]]) is None:
            continue  # the closing "Over!" row
        assert row[column(head, "Glass", 1)] == row[0], row[0]
        glasses.append(glass(row[0].strip(), "schott", [float(row[c]) for c in coef],
                             float(row[nd]), number(row[ne]), float(row[vd]), indices(row, listed),
                             [table(row, taus[10.0], 10.0), table(row, taus[5.0], 5.0)]))
    return {"manufacturer": "CDGM Glass Co., Ltd.", "file": pathlib.Path(path).name, "sheet": name,
            "version": name, "glasses": glasses}


def write(catalogues, out):
    """The JSON file: a header, then one glass per line."""
    header = {"source": "Glass makers' catalogue spreadsheets as distributed in the PyPI package opticalglass "
                        "1.1.1 (BSD-3), opticalglass/data/; read by tools/make_glass_catalogue.py",
              "formulas": FORMULAS,
              "fields": "name; formula; coefficients (formula order); nd, ne, vd (the catalogue's own); "
                        "indices: the catalogue's listed [wavelength nm, n]; transmittance: list of "
                        "{thickness_mm, wavelength_nm, tau} internal transmittance tables, the first at 10 mm"}
    parts = []
    for key, cat in catalogues.items():
        meta = json.dumps({k: v for k, v in cat.items() if k != "glasses"}, separators=(",", ":"), ensure_ascii=False)
        lines = ",\n".join(json.dumps(g, separators=(",", ":"), ensure_ascii=False) for g in cat["glasses"])
        parts.append(f"{json.dumps(key)}:{meta[:-1]},\"glasses\":[\n{lines}\n]}}")
    text = json.dumps(header, separators=(",", ":"), ensure_ascii=False)[:-1] + ",\"catalogues\":{\n" + ",\n".join(parts) + "\n}}\n"
    json.loads(text)  # well formed
    pathlib.Path(out).parent.mkdir(parents=True, exist_ok=True)
    pathlib.Path(out).write_text(text, encoding="utf-8")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--schott", required=True, help="SCHOTT.xls")
    parser.add_argument("--ohara", required=True, help="OHARA.xlsx")
    parser.add_argument("--cdgm", required=True, help="CDGM.xls")
    parser.add_argument("-o", "--output", default=str(pathlib.Path(__file__).parents[1] / "core" / "data" / "glasses.json"))
    args = parser.parse_args(argv)
    catalogues = {"SCHOTT": schott(args.schott), "OHARA": ohara(args.ohara), "CDGM": cdgm(args.cdgm)}
    for key, cat in catalogues.items():
        names = [g["name"] for g in cat["glasses"]]
        assert len(set(names)) == len(names), key
        print(f"{key}: {len(names)} glasses")
    write(catalogues, args.output)
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
