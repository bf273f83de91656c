"""The simulator's sensors: primary-only radars, PSR + SSR radars with their own PSR biases,
aircraft without a transponder (seen by primary radars only)."""

from __future__ import annotations

import dataclasses

import numpy as np
import polars as pl
import pytest

from pipeline import geometry
from pipeline.simulation.files import asterix_blocks, raw_log
from pipeline.simulation.simulate import SCENARIOS, simulate


@pytest.fixture(scope="module")
def primary_sim():
    return simulate(dataclasses.replace(SCENARIOS["primary-tiny"], hours=0.5, n_flights=60), 3)


@pytest.fixture(scope="module")
def psr_ssr_sim():
    return simulate(dataclasses.replace(SCENARIOS["psr-ssr"], hours=0.5, n_flights=60), 3)


def test_a_primary_radar_reports_range_azimuth_time_and_its_own_track_numbers_only(primary_sim):
    plots = primary_sim.plots
    kolt = plots.filter(pl.col("radar") == "KOLT")
    assert kolt.height > 1000 and (kolt["sensor"] == "psr").all()
    assert kolt["altitude_ft"].null_count() == kolt["address"].null_count() == kolt["mode3a"].null_count() == kolt.height
    assert kolt["track_number"].null_count() == 0
    ssr = plots.filter(pl.col("radar") != "KOLT")
    assert (ssr["sensor"] == "ssr").all() and ssr["altitude_ft"].null_count() == 0 and ssr["mode3a"].null_count() == 0
    # the raw log says which sensor made each plot, and an empty altitude for the primary's
    log = raw_log(kolt)
    assert log["sensor"].unique().to_list() == ["psr"] and log["altitude_ft"].null_count() == kolt.height


def test_aircraft_without_a_transponder_are_seen_by_the_primary_radar_only(primary_sim):
    plots = primary_sim.plots
    by_flight = plots.group_by("flight").agg(pl.col("radar").unique().alias("radars"))
    primary_only_flights = set(by_flight.filter(pl.col("radars").list.len() == 1)
                               .filter(pl.col("radars").list.first() == "KOLT")["flight"].to_list())
    # flights without a transponder: every one seen is seen by KOLT alone
    dark = set(range(60)) - set(plots.filter(pl.col("radar") != "KOLT")["flight"].to_list())
    dark &= set(plots["flight"].to_list())
    assert dark and dark <= primary_only_flights
    # 3% of 60 flights: this seed gives at least one without a transponder that KOLT saw for long
    kolt_counts = plots.filter(pl.col("flight").is_in(list(primary_only_flights))).group_by("flight").len()
    assert kolt_counts["len"].max() > 50


def test_psr_plots_of_a_psr_ssr_radar_carry_its_psr_biases(psr_ssr_sim):
    """Measured minus true range (and azimuth) of BERZ's PSR plots average to its PSR biases, of its
    combined plots to its SSR biases: within 4 sd of the mean of the noise."""
    berz_truth = next(r for r in psr_ssr_sim.scenario.radars if r.site.id == "BERZ")
    berz = psr_ssr_sim.plots.filter(pl.col("radar") == "BERZ")
    for sensor, rb, ab in (("psr", berz_truth.psr_range_bias_m, berz_truth.psr_azimuth_bias_deg),
                           ("combined", berz_truth.range_bias_m, berz_truth.azimuth_bias_deg)):
        part = berz.filter(pl.col("sensor") == sensor)
        n = part.height
        assert n > 500
        dr = (part["range_m"] - part["true_range_m"]).to_numpy()
        da = geometry.wrap_difference_deg((part["azimuth_deg"] - part["true_azimuth_deg"]).to_numpy())
        assert abs(dr.mean() - rb) < 4 * berz_truth.site.sigma_range_m / np.sqrt(n)
        assert abs(da.mean() - ab) < 4 * berz_truth.site.sigma_azimuth_deg / np.sqrt(n)
        if sensor == "psr":
            assert part["altitude_ft"].null_count() == n and part["address"].null_count() == n
    # PSR plots have the PSR tracker's own track numbers, never one of the aircraft's SSR track
    psr_tn = set(berz.filter(pl.col("sensor") == "psr")["track_number"].to_list())
    ssr_tn = set(berz.filter(pl.col("sensor") == "combined")["track_number"].to_list())
    assert not psr_tn & ssr_tn


def test_asterix_carries_the_sensor_as_i048_020_typ(psr_ssr_sim):
    """PSR plots are TYP 1 without I048/090 and I048/070; combined ones TYP 3 (7 with an address)."""
    from pipeline.formats import asterix

    berz = psr_ssr_sim.plots.filter(pl.col("radar") == "BERZ").sort("time_s").head(400)
    site = next(r.site for r in psr_ssr_sim.scenario.radars if r.site.id == "BERZ")
    data = b"".join(b for _, b in asterix_blocks(berz, site))
    fields = asterix.cat048_fields(data, asterix.decode(data))
    sensor = berz["sensor"].to_numpy()
    has_address = berz["address"].is_not_null().to_numpy()
    expected = np.where(sensor == "psr", 1, np.where(has_address, 7, 3))
    assert fields["typ"].tolist() == expected.tolist()
    assert np.isnan(fields["fl"][sensor == "psr"]).all() and (fields["mode3a_code"][sensor == "psr"] == -1).all()
