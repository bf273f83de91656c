"""Simulated ADS-B: GNSS noise at the NACp's bound, correlated in time; the latency; flight level
and geometric height; written as CAT021 and read back; the radar plots unchanged by it."""

from __future__ import annotations

import dataclasses

import numpy as np
import polars as pl
import pytest

from pipeline import geometry
from pipeline.formats import asterix, captures
from pipeline.simulation.adsb import EPU_M, R95_PER_SIGMA, AdsbTruth, gauss_markov, horizontal_sd_m
from pipeline.simulation.files import write_simulation
from pipeline.simulation.simulate import SCENARIOS, simulate


def test_gauss_markov_noise_has_its_sd_and_correlation():
    """200 groups of 600 samples 1 s apart, correlation 30 s: about 200 * 600 / (2 * 30) = 2,000
    independent pieces, so the sample sd is within a few percent of 1 (sd of it ~1.6 %)."""
    rng = np.random.default_rng(3)
    group = np.repeat(np.arange(200), 600)
    x = gauss_markov(rng, group, 2.0, 1.0, 30.0)
    assert abs(x.std() / 2.0 - 1) < 0.06
    lag1 = np.corrcoef(x.reshape(200, 600)[:, :-1].ravel(), x.reshape(200, 600)[:, 1:].ravel())[0, 1]
    assert abs(lag1 - np.exp(-1 / 30)) < 0.005
    first = x.reshape(200, 600)[:, 0]  # each group starts from the stationary distribution, independently
    assert 0.8 < first.std() / 2.0 < 1.2 and abs(np.corrcoef(first[:-1], first[1:])[0, 1]) < 0.2


def test_nacp_bound_holds_95_percent():
    assert horizontal_sd_m([9]).tolist() == [30.0 / R95_PER_SIGMA]
    rng = np.random.default_rng(1)
    e, n = rng.normal(0, horizontal_sd_m([8])[0], (2, 200_000))
    assert abs(np.mean(np.hypot(e, n) <= EPU_M[8]) - 0.95) < 0.003


@pytest.fixture(scope="module")
def small():
    """12 flights over 9 minutes on a warm day, ADS-B with nearly white noise (correlation 2 s) so
    that a few thousand reports measure its sd to a few percent."""
    adsb = AdsbTruth(correlation_s=2.0, degraded_fraction=0.3)
    scenario = dataclasses.replace(SCENARIOS["pressure-tiny"], hours=0.15, n_flights=12, adsb=adsb)
    return simulate(scenario, 4), scenario


def test_simulated_reports_against_their_truth(small):
    sim, scenario = small
    a = sim.adsb
    assert a.height > 2000 and set(a["nacp"].unique().to_list()) == {9, 6}
    # positions: in the network frame, the error per axis has the NACp's sd (each axis, each NACp)
    ecef = geometry.geodetic_to_ecef(a["lat_deg"].to_numpy(), a["lon_deg"].to_numpy(), a["true_height_m"].to_numpy())
    enu = sim.frame.to_enu(ecef)
    for nacp in (9, 6):
        sel = (a["nacp"] == nacp).to_numpy()
        for k, col in ((0, "true_east_m"), (1, "true_north_m")):
            err = enu[sel, k] - a[col].to_numpy()[sel]
            n_eff = sel.sum() / 2  # correlation 2 s at 1 s steps: about half as many independent samples
            assert abs(err.std() / horizontal_sd_m([nacp])[0] - 1) < 4 / np.sqrt(2 * n_eff), (nacp, col)
            assert abs(err.mean()) < 4 * horizontal_sd_m([nacp])[0] * np.sqrt(3 / n_eff)  # mean ~0 (sd inflated for groups)
    # latency: the time stamped is after the position's instant, by each aircraft's own constant
    lag = (a["time_s"] - a["true_time_s"]).to_numpy()
    per_flight = a.with_columns(pl.Series("lag", lag)).group_by("flight").agg(pl.col("lag").min(), pl.col("lag").max().alias("hi"))
    assert (per_flight["lag"] >= 0).all() and np.allclose(per_flight["lag"], per_flight["hi"], atol=1e-9)
    assert abs(per_flight["lag"].mean() - scenario.adsb.latency_s) < 4 * scenario.adsb.latency_sd_s / np.sqrt(per_flight.height)
    # flight level: the pressure altitude in 25 ft steps; geometric height: the true height plus its noise
    pressure_ft = (a["true_height_m"] - a["true_height_offset_m"]).to_numpy() / geometry.FT_TO_M
    assert np.all(np.abs(a["flight_level"].to_numpy() * 100 - pressure_ft) <= 12.5 + 1e-6)
    dh = a["geometric_height_ft"].to_numpy() * geometry.FT_TO_M - a["true_height_m"].to_numpy()
    assert abs(dh.std() / scenario.adsb.sigma_geometric_height_m - 1) < 0.15
    assert (a["true_height_offset_m"] > 50).mean() > 0.9  # the warm day: true heights well above the pressure altitudes
    # only Mode S aircraft broadcast, with their own addresses
    seen = sim.plots.select("flight", pl.col("address").alias("plot_address")).unique()
    both = a.select("flight", "address").unique().join(seen, on="flight")
    assert both.height > 5 and (both["address"] == both["plot_address"]).all()


def test_written_as_cat021_and_read_back(small, tmp_path):
    sim, scenario = small
    files = write_simulation(sim, tmp_path, "asterix", truth_tables=False)
    data = (files["logs"] / "adsb_2026-03-01.ast").read_bytes()
    d = asterix.decode(data)
    f = asterix.cat021_fields(data, d)
    a = sim.adsb
    assert not d.rejects and len(f["address"]) == a.height
    assert [f"{x:06X}" for x in f["address"]] == a["address"].to_list()
    assert set(f["sac"].tolist()) == {scenario.adsb.sac} and set(f["edition"].tolist()) == {"2"}
    np.testing.assert_allclose(f["tod_s"], a["time_s"].to_numpy() % 86400, atol=1 / 256 + 1e-9)
    np.testing.assert_allclose(f["lat_deg"], a["lat_deg"], atol=180 / 2**31 + 1e-12)
    np.testing.assert_allclose(f["lon_deg"], a["lon_deg"], atol=180 / 2**31 + 1e-12)
    np.testing.assert_array_equal(f["fl"], a["flight_level"])
    np.testing.assert_array_equal(f["geometric_height_ft"], a["geometric_height_ft"])
    assert f["nacp"].tolist() == a["nacp"].to_list() and f["nucp_nic"].tolist() == a["nic"].to_list()


def test_in_the_capture_beside_the_radars(small, tmp_path):
    sim, scenario = small
    files = write_simulation(sim, tmp_path, "pcap", truth_tables=False)
    data = (files["logs"] / "network_2026-03-01.pcap").read_bytes()
    cap = captures.read_capture(data)
    d = asterix.decode(data, cap.payloads())
    assert not cap.rejects and not d.rejects
    assert len(d.records[21]["offset"]) == 2 * sim.adsb.height and len(d.records[48]["offset"]) == 2 * sim.plots.height


def test_the_radar_plots_do_not_change_with_adsb(small):
    sim, scenario = small
    without = simulate(dataclasses.replace(scenario, adsb=None), 4)
    assert without.adsb is None and without.plots.equals(sim.plots)
