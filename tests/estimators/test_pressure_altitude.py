"""Reported altitudes are pressure altitudes: every estimator fits each aircraft's height.

The network: `pressure-tiny` (3 radars, 1 hour, ISA+10 and QNH sloping across the network,
so the reports sit 100-600 m below the true heights), cut to 45 minutes and 70 flights to
keep the suite short. Tolerances: with the height unknowns the parametric range sds are
about 1.5-2.5 m here, so an error within 4 sd and within 10 m is what a right model gives
and a wrong one (about 30 m) cannot; without them the range biases must be visibly off
(more than 10 m) and the version must say that the model does not fit.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import polars as pl
import pytest

from conftest import build_network
from pipeline.products.evaluation import CELL_HEIGHTS_SQL, field_truth, relative_shift_error
from pipeline.run import run_estimate
from pipeline.simulation.simulate import SCENARIOS


@pytest.fixture(scope="module")
def pressure_network(tmp_path_factory, config):
    scenario = dataclasses.replace(SCENARIOS["pressure-tiny"], hours=0.75, n_flights=70)
    return build_network(tmp_path_factory, "pressure", scenario, 2, config)


def _errors(outcome, network):
    truth = {r["radar"]: r for r in network["truth"]["radars"]}
    rb = outcome.radar_bias.sort("radar")
    err_r = np.array([row["range_bias_m"] - truth[row["radar"]]["range_bias_m"] for row in rb.iter_rows(named=True)])
    err_a = np.array([row["azimuth_bias_deg"] - truth[row["radar"]]["azimuth_bias_deg"] for row in rb.iter_rows(named=True)])
    return err_r, err_a, rb["range_bias_sd_m"].to_numpy(), rb["azimuth_bias_sd_deg"].to_numpy()


@pytest.mark.parametrize("variant", ["nonlinear", "linearized"])
def test_parametric_with_height_unknowns_recovers_the_biases(pressure_network, dask_client, variant):
    offsets = pressure_network["sim"].plots["true_height_offset_m"].to_numpy()
    assert np.median(offsets) > 150  # the reports really are far below the true heights
    outcome = run_estimate(pressure_network["warehouse"], pressure_network["config"], "parametric",
                           ("range", "azimuth"), variant, client=dask_client)
    err_r, err_a, sd_r, sd_a = _errors(outcome, pressure_network)
    assert np.all(np.abs(err_r) < 10.0) and np.all(np.abs(err_r) < 4 * sd_r), (err_r, sd_r)
    assert np.all(np.abs(err_a) < 0.003) and np.all(np.abs(err_a) < 4 * sd_a), (err_a, sd_a)
    assert outcome.fields["sd_inflation"] == 1.0 and outcome.fields["encounter_spread"] < 1.5
    # the by-product: each encounter's fitted offset against the simulated one, at its mean height
    offsets = pressure_network["warehouse"].query(
        "SELECT * FROM height_offsets WHERE version = ?", params=[outcome.version])
    assert offsets.height == outcome.fields["n_encounters"]
    assert 150 < offsets["offset_m"].median() < 600
    assert not any("beyond" in w and "height offset" in w for w in outcome.warnings)  # 100-600 m: physical


def test_an_offset_beyond_the_physical_bound_is_a_warning(pressure_network, dask_client):
    """The bound is twice the prior sd (1.5 km by default): with a 100 m prior, the 150-600 m offsets
    of this day lie beyond its 200 m (those the 100 m prior does not pull back), and the version
    says exactly how many encounters do: as many as the published offsets show."""
    cfg = pressure_network["config"].override(heights__prior_offset_m=100.0)
    outcome = run_estimate(pressure_network["warehouse"], cfg, "parametric", ("range", "azimuth"), "linearized",
                           client=dask_client)
    offsets = pressure_network["warehouse"].query("SELECT offset_m FROM height_offsets WHERE version = ?",
                                                  params=[outcome.version])["offset_m"]
    n_far = int((offsets.abs() > 200.0).sum())
    assert n_far >= 5
    assert f"{n_far} encounter(s) fitted a height offset beyond 200 m" in " ".join(outcome.warnings)


def test_without_height_unknowns_the_biases_are_off_and_the_version_says_so(pressure_network, dask_client):
    cfg = pressure_network["config"].override(heights__terms="")
    outcome = run_estimate(pressure_network["warehouse"], cfg, "parametric", client=dask_client)
    err_r, _, sd_r, _ = _errors(outcome, pressure_network)
    assert np.all(err_r > 10.0)  # the reports below the true heights read as longer ranges: positive errors
    assert outcome.fields["sd_inflation"] > 1.5
    assert any(w.startswith("the model does not fit") for w in outcome.warnings)
    inflated = outcome.radar_bias["range_bias_sd_m"].to_numpy()
    assert np.all(inflated > 1.5 * 0.2)  # not the fraction of a metre the unscaled fit would claim


def test_nonparametric_field_with_heights(pressure_network, dask_client):
    outcome = run_estimate(pressure_network["warehouse"], pressure_network["config"], "nonparametric", client=dask_client)
    field = outcome.bias_field
    radars = {r.site.id: r for r in SCENARIOS["pressure-tiny"].radars}
    wh = pressure_network["warehouse"]
    truth = field_truth(field, radars, wh.network_frame(), pressure_network["config"].grid.cell_size_m,
                        wh.query(CELL_HEIGHTS_SQL))
    result = relative_shift_error(field, truth[:, 0], truth[:, 1])
    assert result["n_cells"] > 30
    assert result["ratio"] < 0.10, result  # the contract test's 15% on geometric data, tighter: heights fitted


def test_a_geometric_site_needs_no_height_unknowns(pressure_network, tmp_path):
    """Sites may declare their altitudes geometric: their plots get no height correction, so an
    encounter seen only by such sites keeps its reports, however the others' are fitted."""
    from pipeline.estimators.encounter_fit import EncounterModel, FitSettings
    from pipeline.estimators.measurement import NetworkGeometry
    from pipeline.estimators.partitions import encounters_from_table
    from pipeline.sites import load_sites, sites_to_toml
    import dataclasses as dc
    import pyarrow.parquet as pq

    sites = load_sites(pressure_network["files"]["sites"])
    text = sites_to_toml([dc.replace(s, altitude_reference="geometric") if s.id == "KOLT" else s for s in sites])
    assert text.count('altitude_reference = "geometric"') == 1  # the default is not written
    (tmp_path / "sites.toml").write_text(text)
    reloaded = load_sites(tmp_path / "sites.toml")
    wh = pressure_network["warehouse"]
    geom = NetworkGeometry.from_sites(reloaded, wh.network_frame())
    assert geom.geometric_heights.tolist() == [s.id == "KOLT" for s in reloaded]
    cfg = pressure_network["config"]
    kolt_index = geom.radars.index("KOLT")
    encounters = [e for p in sorted(wh.stage_dir("encounter_plots").rglob("*.parquet"))
                  for e in encounters_from_table(pq.read_table(p), geom, wh.network_frame())]
    enc = next(e for e in encounters if len(set(e.points.radar.tolist()) - {kolt_index}) and kolt_index in e.points.radar)
    model = EncounterModel(enc, geom, FitSettings.from_config(cfg.parametric, cfg.heights, ("range", "azimuth"), False))
    kolt = enc.points.radar == kolt_index
    assert kolt.any() and np.all(model.height_basis[kolt] == 0) and np.any(model.height_basis[~kolt] != 0)


def test_the_days_weather_as_the_prior_mean_of_the_offsets(pressure_network, dask_client):
    """A weather table (the simulated day's QNH and temperature, as stations 50 km apart every
    30 min: ``weather.csv``) centres each encounter's height prior on what it predicts. Held to a
    tight prior (10 m on the offset, 3 m/km on the slope), the fit is then as right as the free
    one: the prior mean is within a few metres of the true offsets, which are 100-600 m. The same
    tight prior centred on 0 (no table) drags the heights to the reports, and the range biases go
    off by tens of metres as if there were no height unknowns: so the table is what is used."""
    cfg = pressure_network["config"].override(heights__prior_offset_m=10.0, heights__prior_slope_m_per_km=3.0)
    with_met = cfg.override(heights__met_file=str(pressure_network["files"]["weather"]))
    outcome = run_estimate(pressure_network["warehouse"], with_met, "parametric", ("range", "azimuth"), "linearized",
                           client=dask_client)
    err_r, err_a, sd_r, sd_a = _errors(outcome, pressure_network)
    assert np.all(np.abs(err_r) < 10.0) and np.all(np.abs(err_r) < 4 * sd_r), (err_r, sd_r)
    assert np.all(np.abs(err_a) < 0.003) and np.all(np.abs(err_a) < 4 * sd_a), (err_a, sd_a)
    offsets = pressure_network["warehouse"].query("SELECT * FROM height_offsets WHERE version = ?",
                                                  params=[outcome.version])
    assert 150 < offsets["offset_m"].median() < 600
    without = run_estimate(pressure_network["warehouse"], cfg, "parametric", ("range", "azimuth"), "linearized",
                           client=dask_client)
    err_r0, _, _, _ = _errors(without, pressure_network)
    assert np.all(err_r0 > 10.0), err_r0


def test_weather_table_rows_are_checked(tmp_path):
    """Each unusable row is left out with its reason; METAR-style temperature and elevation give
    the ISA deviation; a table without QNH is one error naming the columns."""
    from pipeline.met import MetError, read_met

    path = tmp_path / "met.csv"
    path.write_text("time,lat_deg,lon_deg,qnh_hpa,temperature_c,elevation_m\n"
                    "2026-03-01T00:00:00Z,46.0,14.5,1020.0,25.0,0\n"
                    "2026-03-01T00:30:00,46.0,14.5,1020.0,18.5,1000\n"
                    "yesterday,46.0,14.5,1020.0,25.0,0\n"
                    "2026-03-01T01:00:00Z,95.0,14.5,1020.0,25.0,0\n"
                    "2026-03-01T01:00:00Z,46.0,14.5,720.0,25.0,0\n")
    met = read_met(path)
    assert met.n == 2 and met.temperature_deviation_k.tolist() == [10.0, 10.0]
    assert met.rejects["line"].to_list() == [4, 5, 6]
    assert [r.split(" ")[0] for r in met.rejects["reason"]] == ["time", "lat_deg", "qnh_hpa"]
    weather = met.at(met.time_s[0] + 600.0, 46.1, 14.6)
    assert weather.qnh_hpa == pytest.approx(1020.0, abs=1e-9) and weather.temperature_deviation_k == pytest.approx(10.0)
    assert met.at(met.time_s[0] + 86400.0, 46.0, 14.5) is None  # a day away: out of reach
    (tmp_path / "bad.csv").write_text("time,lat_deg,lon_deg,temperature_deviation_k\n")
    with pytest.raises(MetError, match="lacks column.*qnh_hpa"):
        read_met(tmp_path / "bad.csv")


def test_field_estimators_share_one_height_pass_and_publish_its_offsets(pressure_network, dask_client):
    """Both field estimators place the plots at the same fitted heights: the first fits every
    encounter's heights and keeps them (stage table encounter_heights), the second fits none and
    takes exactly those; each version publishes them as height_offsets rows, one per encounter it
    used, near the 150-600 m the day's weather gives (as the parametric ones are)."""
    wh, cfg = pressure_network["warehouse"], pressure_network["config"]
    cfg = cfg.override(heights__prior_slope_m_per_km=49.0)  # settings no other test used: nothing kept yet
    first = run_estimate(wh, cfg, "nonparametric", client=dask_client)
    second = run_estimate(wh, cfg, "time-robust", client=dask_client)
    n_encounters = wh.query("SELECT count(DISTINCT encounter_id) AS n FROM encounter_plots")["n"][0]
    assert first.estimator.n_heights_fitted_ == n_encounters and second.estimator.n_heights_fitted_ == 0
    a, b = first.estimator.fitted_heights_, second.estimator.fitted_heights_
    assert a.keys() == b.keys() and all(np.array_equal(a[k].values, b[k].values) for k in a)
    for outcome in (first, second):
        rows = wh.query("SELECT * FROM height_offsets WHERE version = ?", params=[outcome.version])
        assert sorted(rows["encounter_id"]) == sorted(outcome.estimator.used_encounters_)
        assert rows["algorithm"].unique().to_list() == [outcome.estimator.name]
        assert 150 < rows["offset_m"].median() < 600 and (rows["offset_sd_m"] > 0).all()
    # other settings (a different prior, another weather table, other site sigmas, a site whose
    # altitudes are geometric) are other heights: not taken from these
    from pipeline.estimators.encounter_heights import field_height_settings, settings_key
    from pipeline.warehouse.cluster import WarehouseParts

    geom = WarehouseParts(wh, cfg, None).geometry
    keys = {settings_key(field_height_settings(c), geom) for c in (
        cfg, cfg.override(heights__prior_slope_m_per_km=48.0),
        cfg.override(heights__met_file=str(pressure_network["files"]["weather"])))}
    settings = field_height_settings(cfg)
    keys |= {settings_key(settings, dataclasses.replace(geom, sigma_range_m=geom.sigma_range_m * 2)),
             settings_key(settings, dataclasses.replace(geom, geometric_heights=~geom.geometric_heights))}
    assert len(keys) == 5


def test_a_weather_table_out_of_reach_is_counted_in_the_version(pressure_network, dask_client, tmp_path):
    """The day's weather moved 20 degrees north lies beyond every encounter's reach: the version
    says that all the encounters it used kept the standard-atmosphere prior; where it is, no line."""
    wh, cfg = pressure_network["warehouse"], pressure_network["config"]
    weather = pl.read_csv(pressure_network["files"]["weather"])
    far = tmp_path / "far.csv"
    weather.with_columns(pl.col("lat_deg") + 20.0).write_csv(far)
    outcome = run_estimate(wh, cfg.override(heights__met_file=str(far)), "parametric", ("range", "azimuth"),
                           "linearized", client=dask_client)
    n = outcome.fields["n_encounters"]
    assert any(w.startswith(f"{n} of {n} encounter(s) lay beyond the reach of weather table") for w in outcome.warnings)
    near = run_estimate(wh, cfg.override(heights__met_file=str(pressure_network["files"]["weather"])), "parametric",
                        ("range", "azimuth"), "linearized", client=dask_client)
    assert not any("beyond the reach" in w for w in near.warnings)
