"""Pairing by identity, gating on residuals: a genuinely wrong pairing is still caught."""

from __future__ import annotations

import dataclasses

import polars as pl

from pipeline.estimators.parametric import ParametricEstimator
from pipeline.run import run_ingest
from pipeline.simulation.files import write_simulation
from pipeline.simulation.simulate import SCENARIOS, simulate
from pipeline.warehouse import Warehouse
from pipeline.warehouse.cluster import WarehouseParts


def test_an_aircraft_5_km_off_under_the_same_address_is_left_out(tmp_path, config):
    """One flight's KOLT plots moved 5 km out in range (another aircraft under its address, inside
    the 20 km identity gate): the encounter is paired, then left out by its residuals at the first
    estimate, and the biases come out as without it (within their sds)."""
    scenario = dataclasses.replace(SCENARIOS["tiny"], hours=0.5, n_flights=50)
    sim = simulate(scenario, 12)
    plots = sim.plots
    mode_s = plots.filter(pl.col("address").is_not_null() & (pl.col("radar") == "KOLT"))
    flight = mode_s.group_by("flight").len().sort("len", descending=True)["flight"][0]
    moved = (pl.col("radar") == "KOLT") & (pl.col("flight") == flight)
    sim = dataclasses.replace(sim, plots=plots.with_columns(pl.when(moved).then(pl.col("range_m") + 5000.0)
                                                            .otherwise(pl.col("range_m")).alias("range_m")))
    files = write_simulation(sim, tmp_path / "sim", truth_tables=False)
    cfg = config.override(warehouse__path=str(tmp_path / "wh"))
    wh = Warehouse.from_config(cfg, create=True)
    run_ingest([files["logs"]], files["sites"], wh, cfg)
    address = plots.filter(pl.col("flight") == flight)["address"][0]
    wrong = wh.query("SELECT DISTINCT encounter_id FROM encounters WHERE aircraft_key = ?", params=[f"S:{address}"])
    assert wrong.height >= 1  # paired by its identity despite the 5 km
    est = ParametricEstimator.from_config(cfg).fit(WarehouseParts(wh, cfg, None))
    assert set(wrong["encounter_id"]) <= set(est.gated_out_)
    assert len(est.gated_out_) <= 3  # the rest fit
    assert any("left out: normalised residual RMS" in w for w in est.warnings_)
    truth = {r.site.id: r for r in scenario.radars}
    for i, radar in enumerate(est.geometry_.radars):
        assert abs(est.bias_[i, 0] - truth[radar].range_bias_m) < 4 * est.sd_[i, 0] + 1.0
        assert abs(est.bias_[i, 1] - truth[radar].azimuth_bias_deg) < 4 * est.sd_[i, 1]
