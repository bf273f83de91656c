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


def test_report_is_self_contained_and_consistency_improves(tiny_network, parametric_version, tmp_path):
    wh, cfg = tiny_network["warehouse"], tiny_network["config"]
    html_path, json_path, figures = run_report(wh, cfg, parametric_version, tmp_path, tiny_network["files"]["truth"])
    text = html_path.read_text()
    # self-contained: outside the embedded pictures, no external reference of any kind
    outside = re.sub(r"data:image/png;base64,[A-Za-z0-9+/=]+", "", text)
    assert not re.search(r"(?i)(https?:|//[a-z]|<link|<script|@import|url\(|src=\"(?!\"))", outside)
    images = re.findall(r'<img alt="[^"]*" src="([^"]*)"', text)
    assert len(images) == 2 + 3 + 1  # pair bars, histogram, one field map per radar, the height offsets
    for src in images:
        assert src.startswith("data:image/png;base64,")
        picture = matplotlib.image.imread(io.BytesIO(base64.b64decode(src.split(",", 1)[1])), format="png")
        assert picture.shape[0] > 100 and picture.shape[1] > 100
    saved = json.loads(json_path.read_text())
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
    result = runner.invoke(main, ["report", "--version", str(parametric_version), "--warehouse", wh, "--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "report.html").exists() and (tmp_path / "report.json").exists()
    result = runner.invoke(main, ["report", "--version", "999", "--warehouse", wh])
    assert result.exit_code == 1 and "version 999 is not published" in result.output
