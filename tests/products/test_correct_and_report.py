"""Correction (the exact inverse; the field interpolated), consistency, and the report."""

from __future__ import annotations

import base64
import io
import json
import re

import matplotlib.image
import numpy as np
import polars as pl
import pytest
from click.testing import CliRunner

from pipeline.cli import main
from pipeline.products.correction import correct_constants, interpolate_shift
from pipeline.run import run_correct, run_estimate, run_report


def test_constants_correction_is_the_exact_inverse(tiny_network):
    """Plots made from the truth with known constants (contract sign) come back to the truth."""
    sim = tiny_network["sim"]
    wh = tiny_network["warehouse"]
    truth = sim.plots.filter(~pl.col("outlier")).head(3000)
    constants = pl.DataFrame({"radar": ["KOLT", "BERZ", "SYSE"], "range_bias_m": [120.0, -60.0, 40.0],
                              "range_gain_ppm": [400.0, -250.0, 0.0], "azimuth_bias_deg": [0.15, -0.08, 0.2],
                              "time_bias_s": [1.5, -2.0, 0.0]})
    biased = truth.join(constants, on="radar").select(
        "radar",
        (pl.col("true_range_m") * (1 + pl.col("range_gain_ppm") * 1e-6) + pl.col("range_bias_m")).alias("range_m"),
        ((pl.col("true_azimuth_deg") + pl.col("azimuth_bias_deg")) % 360).alias("azimuth_deg"),
        (pl.col("true_time_s") + pl.col("time_bias_s")).alias("time_s"),
        pl.col("true_height_m").alias("height_m"), "true_range_m", "true_azimuth_deg", "true_time_s",
    )
    back = correct_constants(biased, constants, wh.read_sites(), wh.network_frame())
    assert back["corrected"].all()
    np.testing.assert_allclose(back["range_m"], back["true_range_m"], atol=1e-6)
    d_az = (back["azimuth_deg"] - back["true_azimuth_deg"] + 180) % 360 - 180
    np.testing.assert_allclose(d_az, 0.0, atol=1e-9)
    np.testing.assert_allclose(back["time_s"], back["true_time_s"], atol=1e-6)


def test_field_interpolation_is_bilinear_and_flags_unsupported_cells():
    size = 20000.0
    field = pl.DataFrame({
        "radar": ["A"] * 4,
        "cell": ["20000_E0_N0", "20000_E1_N0", "20000_E0_N1", "20000_E1_N1"],
        "shift_east_m": [0.0, 100.0, 0.0, 100.0], "shift_north_m": [10.0, 10.0, 50.0, 50.0],
    })
    east = np.array([10000.0, 20000.0, 25000.0, 30000.0, 90000.0])
    north = np.array([10000.0, 20000.0, 15000.0, 30000.0, 10000.0])
    shift, ok = interpolate_shift(field, "A", east, north, size)
    assert ok.tolist() == [True, True, True, True, False]
    np.testing.assert_allclose(shift[:4], [[0.0, 10.0], [50.0, 30.0], [75.0, 20.0], [100.0, 50.0]], atol=1e-9)
    assert np.all(shift[4] == 0.0)


@pytest.fixture(scope="module")
def parametric_version(tiny_network, dask_client):
    return run_estimate(tiny_network["warehouse"], tiny_network["config"], "parametric", client=dask_client).version


def test_correct_writes_a_dataset_and_leaves_the_plots(tiny_network, parametric_version):
    wh, cfg = tiny_network["warehouse"], tiny_network["config"]
    before = sorted(p.stat().st_mtime_ns for p in wh.plots_dir.rglob("*.parquet"))
    path, stats = run_correct(wh, cfg, parametric_version)
    assert sorted(p.stat().st_mtime_ns for p in wh.plots_dir.rglob("*.parquet")) == before
    con = wh.connect()
    try:
        n_plots = con.execute("SELECT count(*) FROM plots WHERE height_m IS NOT NULL").fetchone()[0]
        n_corr = con.execute(f"SELECT count(*), count(DISTINCT plot_id) FROM corrected_plots WHERE version = {parametric_version}").fetchone()
    finally:
        con.close()
    assert n_corr == (n_plots, n_plots) and stats["n_corrected"] == n_plots


def test_report_is_self_contained_and_consistency_improves(tiny_network, parametric_version, tmp_path, monkeypatch):
    from pipeline.products import report
    from pipeline.products.report_plots import value_bars

    def plots_hook(ctx):  # a section another part of the pipeline adds (SECTION_HOOKS), reading the warehouse
        n = ctx.warehouse.query("SELECT radar, count(*) AS n FROM plots GROUP BY radar ORDER BY radar")
        return report.Section("hooked", "A hooked section", "<p>hooked</p>", [value_bars(
            "hooked_plots", "Plots per radar", n["radar"].to_list(), n["n"].to_list(), "plots")], {"n": n.height})

    monkeypatch.setattr(report, "SECTION_HOOKS", [plots_hook, lambda ctx: None])
    wh, cfg = tiny_network["warehouse"], tiny_network["config"]
    html_path, json_path, figures = run_report(wh, cfg, parametric_version, tmp_path, tiny_network["files"]["truth"])
    text = html_path.read_text()
    # self-contained: outside the embedded pictures, no external reference of any kind
    outside = re.sub(r"data:image/png;base64,[A-Za-z0-9+/=]+", "", text)
    assert not re.search(r"(?i)(https?:|//[a-z]|<link|<script|@import|url\(|src=\"(?!\"))", outside)
    images = re.findall(r'<img alt="[^"]*" src="([^"]*)"', text)
    for src in images:  # every picture decodes
        assert src.startswith("data:image/png;base64,")
        picture = matplotlib.image.imread(io.BytesIO(base64.b64decode(src.split(",", 1)[1])), format="png")
        assert picture.shape[0] > 100 and picture.shape[1] > 100
    # every figure shown is in report.json under the id its picture carries, with the numbers drawn
    shown = re.findall(r'<figure[^>]* data-figure="([^"]+)"><img ', text)
    assert len(shown) == len(images) == len(set(shown))
    saved = json.loads(json_path.read_text())
    assert set(shown) == set(saved["figures"])
    assert all(saved["figures"][f]["data"] and saved["figures"][f]["title"] for f in shown)
    assert {"plots_over_time", "coverage_map", "residual_rms_per_radar", "consistency_per_pair", "consistency_per_radar",
            "distance_histogram", "consistency_per_cell_map", "height_offsets_map",
            "field_map_KOLT", "field_map_BERZ", "field_map_SYSE", "hooked_plots"} <= set(shown)
    assert saved["sections"]["hooked"] == {"title": "A hooked section", "n": 3} and '<section id="hooked">' in text
    # the per-cell map holds the per-cell consistency of report.json
    cells = saved["figures"]["consistency_per_cell_map"]["data"]["before"]
    assert cells["rms_m"] == [c["rms_m"] for c in saved["consistency_per_cell_before"]]
    # first screen: KOLT's 120 m range bias (0.8 m sd) is beyond the 100 m limit; the lights are in the table
    health = saved["sections"]["health"]
    assert health["lights"]["KOLT"]["range_bias_m"] == "red" and health["lights"]["KOLT"]["time_bias_s"] == "none"
    first = text[text.index('<section id="health"'):text.index('<section id="input"')]
    assert re.search(r'<td class="red">1[12]\d\.\d \+- \d\.\d m</td>', first)
    assert "time bias" not in first and "range gain" not in first.split("Tolerances")[0]  # not estimated: no column
    assert saved["sections"]["input"]["n_read"] == saved["sections"]["input"]["n_accepted"] + saved["sections"]["input"]["n_rejected"]
    assert not re.search(r"\d\d:\d\d:\d\d\.\d", re.sub(r"data:image/png;base64,[A-Za-z0-9+/=]+", "", text))  # UTC to the second
    assert saved["consistency_rms_before_m"] == pytest.approx(figures["consistency_rms_before_m"])
    # constant biases of 40-120 m and 0.08-0.2 deg put the radars ~500 m apart; after the correction
    # what is left is the smoothing noise of the synchronised positions (~100 m)
    assert saved["consistency_rms_before_m"] > 400
    assert saved["consistency_rms_before_m"] / saved["consistency_rms_after_m"] > 4
    assert {c["quantity"] for c in saved["truth"]["constants"]} == {"range_bias_m", "azimuth_bias_deg"}


def test_cli_correct_and_report(tiny_network, parametric_version, tmp_path):
    wh = str(tiny_network["warehouse"].root)
    runner = CliRunner()
    result = runner.invoke(main, ["correct", "--version", str(parametric_version), "--warehouse", wh])
    assert result.exit_code == 0 and "corrected" in result.output, result.output
    lenient = tmp_path / "lenient.toml"
    lenient.write_text("[tolerances]\nrange_bias_m = 1000.0\nazimuth_bias_deg = 1.0\n")
    result = runner.invoke(main, ["report", "--version", str(parametric_version), "--warehouse", wh,
                                  "--tolerances", str(lenient)])
    assert result.exit_code == 0, result.output
    assert "3 of 3 radars within tolerance" in result.output
    folder = tiny_network["warehouse"].version_dir("radar_bias", parametric_version)
    assert (folder / "report.html").exists() and (folder / "report.json").exists()
    index = (tiny_network["warehouse"].root / "reports" / "index.html").read_text()
    assert f'href="../bias/radar_bias/version={parametric_version}/report.html"' in index
    assert "3 of 3 radars within tolerance" in index
    result = runner.invoke(main, ["report", "--version", "999", "--warehouse", wh])
    assert result.exit_code == 1 and "version 999 is not published" in result.output
