"""The independent ADS-B check of a version (products/adsb_check.py) on a simulated network whose
capture carries the aircraft's CAT021 reports: a version holding the true biases and the true height
offsets must leave residual offsets and height differences at the noise, the quality filter must drop
the degraded aircraft, and ADS-B must stay out of the plots."""

from __future__ import annotations

import dataclasses
import json

import polars as pl
import pytest
from click.testing import CliRunner

from pipeline import schemas
from pipeline.cli import main
from pipeline.products import adsb_check
from pipeline.run import run_report, simulate_and_ingest
from pipeline.simulation.adsb import AdsbTruth
from pipeline.simulation.simulate import SCENARIOS
from pipeline.warehouse import Warehouse


def _truth_version(wh: Warehouse, truth: dict, offsets: pl.DataFrame | None = None) -> int:
    """Publish the simulation's true constants (and height offsets) as a parametric version."""
    rows = [{"version": 0, "algorithm": "parametric", "radar": r["radar"], "range_bias_m": r["range_bias_m"],
             "range_bias_sd_m": 0.0, "range_gain_ppm": None, "range_gain_sd_ppm": None,
             "azimuth_bias_deg": r["azimuth_bias_deg"], "azimuth_bias_sd_deg": 0.0, "time_bias_s": None,
             "time_bias_sd_s": None, "n_tracks": 0, "n_plots": 0} for r in truth["radars"]]
    radar_bias = pl.DataFrame(rows, schema=pl.from_arrow(schemas.RADAR_BIAS.schema.empty_table()).schema).to_arrow()
    return wh.publish(radar_bias, schemas.BIAS_FIELD.schema.empty_table(),
                      {"algorithm": "parametric", "gauge": "the simulation's truth (test)", "n_plots": 0},
                      None if offsets is None else offsets.to_arrow())


def _true_offsets(wh: Warehouse, sim) -> pl.DataFrame:
    """Per Mode S encounter: the mean true height offset (true height minus pressure altitude) of its
    aircraft's plots over its span, in the shape of height_offsets."""
    enc = wh.query("SELECT encounter_id, substr(aircraft_key, 3) AS address, min(time_start) AS time_from, "
                   "max(time_end) AS time_to FROM encounters WHERE aircraft_key LIKE 'S:%' GROUP BY ALL")
    truth = sim.plots.filter(pl.col("address").is_not_null()).select(
        "address", pl.from_epoch((pl.col("time_s") * 1e6).round().cast(pl.Int64), time_unit="us").dt.replace_time_zone("UTC").alias("t"),
        "true_height_offset_m", "altitude_ft")
    per = enc.join(truth, on="address").filter((pl.col("t") >= pl.col("time_from")) & (pl.col("t") <= pl.col("time_to")))
    per = per.group_by("encounter_id", "time_from", "time_to").agg(
        pl.col("true_height_offset_m").mean().alias("offset_m"), pl.col("altitude_ft").mean().alias("reported_altitude_ft"),
        pl.len().alias("n_plots"))
    return per.select(
        pl.lit(0, pl.Int64).alias("version"), pl.lit("parametric").alias("algorithm"), "encounter_id", "time_from", "time_to",
        pl.lit("").alias("cell"), pl.lit(0.0).alias("mean_lat_deg"), pl.lit(0.0).alias("mean_lon_deg"), "reported_altitude_ft",
        "offset_m", pl.lit(5.0).alias("offset_sd_m"), pl.lit(None, pl.Float64).alias("slope_m_per_km"),
        pl.lit(None, pl.Float64).alias("slope_sd_m_per_km"), pl.col("n_plots").cast(pl.Int64)).sort("encounter_id")


@pytest.fixture(scope="module")
def network(tmp_path_factory, config):
    """3 radars, 20 minutes, 36 flights on a warm day (pressure altitudes 100-450 m below the true
    heights); the radars' CSV logs and the ADS-B ground station's CAT021 recording beside them; the
    truth published as version 1."""
    scenario = dataclasses.replace(SCENARIOS["pressure-tiny"], hours=1 / 3, n_flights=36, adsb=AdsbTruth())
    net = simulate_and_ingest(scenario, 7, tmp_path_factory.mktemp("adsb"), config, "csv")
    truth = json.loads(net.files["truth"].read_text())
    offsets = _true_offsets(net.warehouse, net.sim)
    version = _truth_version(net.warehouse, truth, offsets)
    figures = adsb_check.check_version(net.warehouse, net.config, version)
    return {"net": net, "truth": truth, "version": version, "figures": figures, "offsets": offsets}


def test_adsb_is_read_and_kept_out_of_the_plots(network):
    net, sim = network["net"], network["net"].sim
    wh = net.warehouse
    (n_plots,), (n_adsb, n_good) = wh.query("SELECT count(*) FROM plots").row(0), wh.query(
        "SELECT count(*), count(*) FILTER (WHERE nacp >= 8) FROM adsb_reports").row(0)
    assert n_plots == sim.plots.height and n_adsb == sim.adsb.height
    f = network["figures"]
    assert f["n_reports"] == n_adsb and f["n_usable_reports"] == n_good == int((sim.adsb["nacp"] == 9).sum())
    assert "NACp >= 8, NIC >= 6, SIL >= 2" in f["quality_filter"]


def test_the_true_biases_leave_offsets_at_the_noise(network):
    """Before correction the offsets are the true biases, after it zero, each within 4 of its
    standard error (clustered by aircraft); the ADS-B lag is the aircraft's simulated latency."""
    f, truth, sim = network["figures"], network["truth"], network["net"].sim
    sigma = {site.id: site.sigma_range_m for site in network["net"].warehouse.read_sites()}
    true = {r["radar"]: r for r in truth["radars"]}
    lag = sim.adsb.group_by("flight").agg((pl.col("time_s") - pl.col("true_time_s")).first())["time_s"].mean()
    assert len(f["per_radar"]) == 3 and f["n_plots_matched"] > 0.8 * f["n_plots_of_adsb_aircraft"]
    for r in f["per_radar"]:
        b, a, t = r["before"]["offsets"], r["after"]["offsets"], true[r["radar"]]
        assert b["n"] > 1000
        assert abs(b["range_offset_m"] - t["range_bias_m"]) < 4 * b["range_offset_se_m"], r
        assert abs(b["azimuth_offset_deg"] - t["azimuth_bias_deg"]) < 4 * b["azimuth_offset_se_deg"], r
        assert abs(a["range_offset_m"]) < 4 * a["range_offset_se_m"] and abs(a["azimuth_offset_deg"]) < 4 * a["azimuth_offset_se_deg"]
        assert abs(a["time_offset_s"] - lag) < 4 * a["time_offset_se_s"]
        # the correction moves every residual by exactly the constants
        assert b["range_offset_m"] - a["range_offset_m"] == pytest.approx(t["range_bias_m"], abs=1e-6)
        assert b["azimuth_offset_deg"] - a["azimuth_offset_deg"] == pytest.approx(t["azimuth_bias_deg"], abs=1e-9)
        # the spread: the radar's range noise with the ADS-B position noise (NACp 9: 12 m per axis) and
        # the latency's spread (0.05 s at up to 300 m/s) added, well under 1.5x the radar's own
        assert sigma[r["radar"]] < r["after"]["range_m"]["sd"] < 1.5 * sigma[r["radar"]]


def test_height_check_against_the_true_offsets(network):
    """True offsets per encounter against ADS-B geometric height minus flight level: what is left is
    the ADS-B height noise averaged over the encounter (sd 10 m, correlated over 60 s: a few metres for
    encounters of ten minutes) and the 25 ft / 6.25 ft steps. Offsets of zero would be ~300 m off."""
    h = network["figures"]["height_check"]
    assert h["n_encounters"] > 10 and h["mean_adsb_offset_m"] > 150
    assert h["rms_difference_m"] < 12.0 and abs(h["mean_difference_m"]) < 5.0
    net = network["net"]
    usable = adsb_check.usable_reports(net.warehouse.query(
        "SELECT address, epoch_us(time) / 1e6 AS time_s, lat_deg, lon_deg, geometric_height_ft, flight_level, nucp_nic, nacp, "
        "sil, ground FROM adsb_reports"), adsb_check.QualityFilter(8, 6, 2, 6))
    zero = adsb_check.height_check(usable, network["offsets"].with_columns(pl.lit(0.0).alias("offset_m")),
                                   net.warehouse.query("SELECT encounter_id, time_s, height_m FROM encounter_plots"),
                                   net.warehouse.query("SELECT DISTINCT encounter_id, aircraft_key FROM encounters"), 3.0)
    assert zero["difference_m"].mean() < -150


def test_report_and_cli_show_the_check(network, tmp_path):
    net = network["net"]
    html_path, json_path, figures = run_report(net.warehouse, net.config, network["version"], tmp_path)
    text = html_path.read_text()
    assert "Independent check against ADS-B" in text and "Height check" in text and "NACp &gt;= 8" in text
    assert json.loads(json_path.read_text())["adsb_check"]["n_usable_reports"] == network["figures"]["n_usable_reports"]
    runner = CliRunner()
    out_json = tmp_path / "adsb.json"
    result = runner.invoke(main, ["check-adsb", "--version", str(network["version"]), "--warehouse", str(net.warehouse.root),
                                  "--json", str(out_json)])
    assert result.exit_code == 0, result.output
    assert all(r in result.output for r in ("KOLT", "BERZ", "SYSE")) and "height check" in result.output
    again, before = json.loads(out_json.read_text())["per_radar"], network["figures"]["per_radar"]
    assert [r["after"]["offsets"] for r in again] == [r["after"]["offsets"] for r in before]
    empty = Warehouse.open(tmp_path / "no-adsb", create=True)
    _truth_version(empty, network["truth"])
    result = runner.invoke(main, ["check-adsb", "--version", "1", "--warehouse", str(empty.root)])
    assert result.exit_code == 1 and "no ADS-B reports in the warehouse" in result.output
