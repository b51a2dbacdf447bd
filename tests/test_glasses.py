"""The glass catalogues against the makers' own listed numbers and datasheet values.

Truth here is what each catalogue lists beside its formula coefficients (nd, ne, vd, its
table of indices, its second transmittance table), read straight from
core/data/glasses.json, and a few values copied by hand from the makers' data sheets.
"""
import json
import math

import pytest
import torch

from core import materials
from core.materials import GLASSES, Constant, Glass, catalogues, glass

D, F, C, E = 587.5618, 486.1327, 656.2725, 546.0740  # nm; SCHOTT.xls sheet "Description"

with open(materials._DATA, encoding="utf-8") as f:
    DATA = json.load(f)["catalogues"]

# The catalogues list nd to 5 decimals (+-5e-6 rounding) and vd to 2; the rest is the
# maker's fit. Largest misfits measured: nd 4.8e-6 (SCHOTT N-LAK21), 5.1e-6 (OHARA
# S-LAL8), 1.05e-5 (CDGM H-LaF1); ne 5.3e-6 (OHARA S-BAH28), 2.7e-5 (CDGM H-ZF88);
# vd 0.005 (SCHOTT P-LASF51), 0.016 (OHARA S-FPL53),
# 0.066 (CDGM D-ZK79); over all listed indices 3.8e-5 (SCHOTT F2 at 334.1 nm), 6.5e-6
# (OHARA), 5.5e-5 (CDGM H-ZF88 at 404.7 nm).
TOLERANCE = {  # nd, ne, vd, any listed index
    "SCHOTT": (1e-5, 1e-5, 0.02, 5e-5),
    "OHARA": (1e-5, 1e-5, 0.02, 1e-5),
    "CDGM": (1.5e-5, 3e-5, 0.08, 7e-5),
}
# SCHOTT.xls lists ne = 1.72883 for P-SF69 in its ne column but 1.72833 in its own table
# of indices (and the Sellmeier formula gives 1.72833): a slip in the catalogue.
NE_MISPRINTS = {("SCHOTT", "P-SF69"): 1.72883}


def entries():
    return [(cat, e) for cat, c in DATA.items() for e in c["glasses"]]


def test_three_catalogues_with_all_their_glasses():
    assert catalogues() == ("SCHOTT", "OHARA", "CDGM")
    # Rows in SCHOTT.xls (2018-06-01), OHARA.xlsx (both sheets) and CDGM.xls (201809).
    assert {cat: len(c["glasses"]) for cat, c in DATA.items()} == {"SCHOTT": 123, "OHARA": 153, "CDGM": 240}
    assert {e["formula"] for cat, e in entries() if cat != "CDGM"} == {"sellmeier"}
    assert {e["formula"] for cat, e in entries() if cat == "CDGM"} == {"schott"}
    # F2 and F5 are in SCHOTT and CDGM; every other name once; plus FUSED-SILICA.
    assert len(GLASSES) == 123 + 153 + 240 + 1
    assert {k for k in GLASSES if ":" in k} == {"SCHOTT:F2", "CDGM:F2", "SCHOTT:F5", "CDGM:F5"}
    assert GLASSES["FUSED-SILICA"] is glass("FUSED-SILICA")


@pytest.mark.parametrize("cat", list(DATA))
def test_formula_gives_the_catalogues_own_nd_ne_and_vd(cat):
    tol_d, tol_e, tol_v, _ = TOLERANCE[cat]
    for e in DATA[cat]["glasses"]:
        g = glass(e["name"], catalogue=cat)
        nd, nf, nc, ne = g.index([D, F, C, E]).tolist()
        assert abs(nd - e["nd"]) < tol_d, e["name"]
        assert abs((nd - 1) / (nf - nc) - e["vd"]) < tol_v, e["name"]
        if (cat, e["name"]) in NE_MISPRINTS:
            assert e["ne"] == NE_MISPRINTS[cat, e["name"]] and abs(ne - 1.72833) < tol_e
        else:
            assert abs(ne - e["ne"]) < tol_e, e["name"]
        assert (g.nd, g.vd) == (e["nd"], e["vd"])


@pytest.mark.parametrize("cat", list(DATA))
def test_formula_gives_every_index_the_catalogue_lists(cat):
    tol = TOLERANCE[cat][3]
    for e in DATA[cat]["glasses"]:
        w, n = torch.tensor(e["indices"], dtype=torch.float64).T
        assert len(w) >= 12 and (glass(e["name"], catalogue=cat).index(w) - n).abs().max() < tol, e["name"]


@pytest.mark.parametrize("name, cat, nd, vd", [
    # SCHOTT optical glass data sheets: N-BK7 1.51680 / 64.17, N-SF6HT 1.80518 / 25.36,
    # N-BAF10 1.67003 / 47.11; OHARA S-BSL7 1.51633 / 64.14; CDGM H-K9L 1.51680 / 64.20.
    ("N-BK7", "SCHOTT", 1.51680, 64.17),
    ("N-SF6HT", "SCHOTT", 1.80518, 25.36),
    ("N-BAF10", "SCHOTT", 1.67003, 47.11),
    ("S-BSL7", "OHARA", 1.51633, 64.14),
    ("H-K9L", "CDGM", 1.51680, 64.20),
])
def test_datasheet_values(name, cat, nd, vd):
    g = glass(name)
    assert (g.name, g.catalogue, g.nd, g.vd) == (name, cat, nd, vd)
    n_d, n_f, n_c = g.index(torch.tensor([D, F, C], dtype=torch.float64)).tolist()
    assert abs(n_d - nd) < 1e-5
    assert abs((n_d - 1) / (n_f - n_c) - vd) < 0.02


def test_schott_power_series_by_hand():
    # n^2 = A0 + A1 L^2 + A2 L^-2 + A3 L^-4 + A4 L^-6 + A5 L^-8, L = 0.5875618 um.
    g = glass("H-K9L")
    a, l2 = g.coefficients, (D / 1000) ** 2
    n = math.sqrt(a[0] + a[1] * l2 + sum(a[k] * l2 ** (1 - k) for k in range(2, 6)))
    assert g.formula == "schott" and float(g.index(D)) == pytest.approx(n, abs=1e-14)


def test_dtype_and_shape_follow_the_argument():
    g = glass("N-BK7")
    assert g.index(587.5618).dtype == torch.float64 and g.index(587.5618).shape == ()
    assert g.index([500.0, 600.0]).dtype == torch.float64
    assert g.index(torch.tensor(550)).dtype == torch.float64  # an integer tensor
    w32 = torch.full((2, 3), 550.0, dtype=torch.float32)
    for f in (g.index, g.absorption, lambda w: g.transmittance(w, 5.0), glass("H-K9L").index):
        assert f(w32).dtype == torch.float32 and f(w32).shape == (2, 3)
    assert g.transmittance(550.0, torch.tensor([1.0, 2.0], dtype=torch.float32)).dtype == torch.float32
    assert float(g.index(torch.tensor(D, dtype=torch.float32))) == pytest.approx(1.5168, abs=1e-5)
    assert g.dispersive and g.wavelength_range == (312.6, 2325.4)  # SCHOTT lists N-BK7 from 312.6 nm


def test_nbk7_internal_transmittance():
    g = glass("N-BK7")
    # SCHOTT N-BK7 data sheet: internal transmittance at 400 nm 0.997 (10 mm), 0.992 (25 mm).
    assert g.transmittance_table["thickness_mm"] == 10.0
    assert abs(float(g.transmittance(400.0, 10.0)) - 0.997) < 5e-4
    assert abs(float(g.transmittance(400.0, 25.0)) - 0.992) < 5e-4
    w = torch.tensor([300.0, 395.0, 400.0, 550.0, 1530.0], dtype=torch.float64)
    alpha = g.absorption(w)
    assert alpha.min() > 0
    for length in (0.0, 1.0, 10.0, 37.5):
        assert torch.allclose(g.transmittance(w, length), torch.exp(-alpha * length), rtol=1e-12, atol=0)
    assert torch.allclose(g.transmittance(w, 20.0), g.transmittance(w, 10.0) ** 2)
    # Linear in tau between the catalogue's points (390, 400 nm), held beyond its ends.
    table = dict(zip(g.transmittance_table["wavelength_nm"], g.transmittance_table["tau"]))
    assert float(g.transmittance(395.0, 10.0)) == pytest.approx((table[390.0] + table[400.0]) / 2, rel=1e-12)
    assert float(g.transmittance(3000.0, 10.0)) == pytest.approx(table[2500.0], rel=1e-12)
    assert float(g.transmittance(200.0, 10.0)) == pytest.approx(table[290.0], rel=1e-12)


def test_opaque_points_and_glasses_without_a_table():
    f2 = glass("F2", catalogue="SCHOTT")  # SCHOTT F2: tau = 0.0 at 310 nm (10 mm)
    assert dict(zip(f2.transmittance_table["wavelength_nm"], f2.transmittance_table["tau"]))[310.0] == 0.0
    assert math.isinf(float(f2.absorption(310.0)))
    assert float(f2.transmittance(310.0, 0.0)) == 1.0 and float(f2.transmittance(310.0, 5.0)) == 0.0
    silica = glass("FUSED-SILICA")
    assert silica.transmittance_table is None
    assert torch.equal(silica.absorption([400.0, 500.0]), torch.zeros(2, dtype=torch.float64))
    assert torch.equal(silica.transmittance([400.0, 500.0], 100.0), torch.ones(2, dtype=torch.float64))
    n = Constant(1.5)
    assert (n.index(500.0), n.absorption(500.0), n.transmittance(500.0, 3.0), n.dispersive) == (1.5, 0.0, 1.0, False)


@pytest.mark.parametrize("cat", ["SCHOTT", "CDGM"])
def test_exponential_law_reproduces_the_catalogues_other_thickness(cat):
    # SCHOTT also lists tau at 25 mm and CDGM at 5 mm. From the 10 mm table the law
    # reproduces them to 0.0085 wherever they are >= 0.3; at the UV edge the two
    # tables disagree more than any law allows (SCHOTT N-LAF35 at 320 nm: 25 mm 0.2,
    # 10 mm implies 0.07), so those points are left out.
    for e in DATA[cat]["glasses"]:
        (first, other), g = e["transmittance"], glass(e["name"], catalogue=cat)
        assert first["thickness_mm"] == 10.0 and other["thickness_mm"] == {"SCHOTT": 25.0, "CDGM": 5.0}[cat]
        tau = torch.tensor(other["tau"], dtype=torch.float64)
        predicted = g.transmittance(other["wavelength_nm"], other["thickness_mm"])
        assert ((predicted - tau).abs() * (tau >= 0.3)).max() < 0.01, e["name"]


def test_lookup_by_name():
    bk7 = glass("N-BK7")
    assert glass("n-bk7") is bk7 and glass(" n bk7 ") is bk7 and glass("NBK7") is bk7
    assert glass("N-BK7", catalogue="schott") is bk7 and glass("SCHOTT:N-BK7") is bk7
    assert glass("S-BSL 7") is glass("S-BSL7")  # OHARA's spreadsheet spelling
    assert glass("H-K9L*").name == "H-K9L*" and glass("h-bak1").name == "H-BaK1"
    for key, g in GLASSES.items():
        assert glass(key) is g
    assert glass("F2", catalogue="CDGM").catalogue == "CDGM" and glass("cdgm:f2") is GLASSES["CDGM:F2"]


def test_ambiguous_and_unknown_names():
    for name in ("F2", "f5"):
        with pytest.raises(ValueError, match=r"several catalogues.*SCHOTT.*CDGM.*catalogue="):
            glass(name)
    with pytest.raises(ValueError, match=r"^glass: expected .*got 'N-BK8'; close matches: N-BK7 \(SCHOTT\)") as err:
        glass("N-BK8")
    assert str(err.value).count("(") <= 6  # at most 5 close matches
    with pytest.raises(ValueError, match="^glass: expected .* from the OHARA catalogue, got 'N-BK7'"):
        glass("N-BK7", catalogue="OHARA")
    with pytest.raises(ValueError, match="^catalogue: expected one of SCHOTT, OHARA, CDGM, got 'HOYA'"):
        glass("N-BK7", catalogue="HOYA")
    with pytest.raises(ValueError, match="^glass: expected a glass name"):
        glass(None)


def test_exact_spelling_wins(tmp_path, monkeypatch):
    # Two catalogues whose names differ only in case: the exact one wins, a third
    # spelling is ambiguous.
    sellmeier = {"formula": "sellmeier", "coefficients": [1.0, 0.0, 0.0, 0.01, 0.02, 100.0]}
    path = tmp_path / "glasses.json"
    path.write_text(json.dumps({"catalogues": {"ONE": {"glasses": [dict(name="ab-1", **sellmeier)]},
                                               "TWO": {"glasses": [dict(name="AB-1", **sellmeier)]}}}))
    monkeypatch.setattr(materials, "GLASSES", materials._Glasses(path))
    assert glass("ab-1").catalogue == "ONE" and glass("AB-1").catalogue == "TWO"
    with pytest.raises(ValueError, match="several catalogues"):
        glass("Ab-1")
    assert glass("Ab 1", catalogue="two").catalogue == "TWO" and materials.catalogues() == ("ONE", "TWO")


def test_catalogue_is_read_once_on_first_use():
    fresh = materials._Glasses(materials._DATA)
    assert fresh._by_key is None  # nothing read yet
    first = fresh._load()
    assert len(fresh) == len(GLASSES) and fresh._load() is first


def test_old_three_term_constructor():
    b, c = (1.03961212, 0.231792344, 1.01046945), (0.00600069867, 0.0200179144, 103.560653)  # SCHOTT N-BK7
    old = Glass("N-BK7", b, c)
    assert old.formula == "sellmeier" and old.coefficients == b + c and old.catalogue is None
    assert torch.equal(old.index([D, F]), glass("N-BK7").index([D, F]))
    assert float(old.absorption(400.0)) == 0.0
    with pytest.raises(ValueError, match="formula"):
        Glass("x", "cauchy", (1.0, 2.0))
