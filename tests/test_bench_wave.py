"""The wave rows of `python -m odak_blender bench` (quick): they run, and their errors are
the figures README quotes (each against a longdouble reference computed in the bench)."""
from odak_blender import bench, bench_wave


def test_wave_rows_run_and_their_errors_hold():
    rows = bench_wave.rows(quick=True)
    by = {}
    for row in rows:
        by.setdefault((row["method"].split(",")[0], row["dtype"]), []).append(row)
        assert row["time_s"] > 0 and row["worst_error"] == row["worst_error"]  # not NaN
    assert max(r["worst_error"] for r in by[("Huygens sum (Rayleigh-Sommerfeld I)", "float64")]) < 1e-8
    assert max(r["worst_error"] for r in by[("Huygens sum (Rayleigh-Sommerfeld I)", "float32")]) < 1e-5
    all_pass = [r for r in rows if "all-pass" in r["method"]]
    assert all_pass and max(r["worst_error"] for r in all_pass) < 1e-10  # Parseval
    phase = {(r["method"], r["dtype"]): r["worst_error"] for r in rows if r["method"].startswith("coherent trace")}
    long_path = "coherent trace, plane wave after 1e+06 wavelengths"
    assert phase[(long_path, "float64")] < 1e-8 and phase[(long_path, "float32")] > 0.05
    text = bench._table(["method", "dtype", "size", "time", "rate", "worst error", "error measure"], rows,
                        ["method", "dtype", "size", "time_s", "rate", "worst_error", "note"],
                        [str, str, str, bench._ms, str, bench._e, str])
    assert len(text.splitlines()) == len(rows) + 2 and all(line.count("|") == 8 for line in text.splitlines())
