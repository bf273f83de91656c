"""Plots without identity: a primary-only radar's tracks linked to the right aircraft, its plots
placed and estimated with the others; a PSR + SSR radar's PSR constants apart from its SSR ones;
every estimate's account of what was left out."""

from __future__ import annotations

import dataclasses

import numpy as np
import polars as pl
import pytest

from conftest import build_network
from pipeline.estimators import plot_account
from pipeline.run import run_estimate
from pipeline.simulation.simulate import SCENARIOS

REASONS = ("used", "encounter_left_out", "no_partner", "ambiguous_link", "no_position")


@pytest.fixture(scope="module")
def primary_network(tmp_path_factory, config):
    """3 radars, 30 minutes: KOLT primary-only (120 m, 0.15 deg); BERZ PSR + SSR (SSR -60 m, -0.08
    deg; PSR -25 m, -0.05 deg); 3% of the flights without a transponder."""
    base = SCENARIOS["primary-tiny"]
    radars = (base.radars[0], dataclasses.replace(base.radars[1], sensor="psr+ssr", psr_range_bias_m=-25.0,
                                                  psr_azimuth_bias_deg=-0.05), base.radars[2])
    scenario = dataclasses.replace(base, radars=radars, hours=0.5, n_flights=50)
    return build_network(tmp_path_factory, "primary", scenario, 2, config)


def _truth_flights(network) -> pl.DataFrame:
    """plot_id -> simulated flight, by the plot's radar, time and range (unique in a simulation)."""
    sim = network["sim"].plots.select("radar", (pl.col("time_s") * 1e6).round().cast(pl.Int64).alias("t_us"),
                                      "range_m", "flight")
    plots = network["warehouse"].query("SELECT plot_id, radar, epoch_us(time) AS t_us, range_m FROM plots")
    joined = plots.join(sim, on=["radar", "t_us", "range_m"], how="inner")
    assert joined.height == plots.height
    return joined.select("plot_id", "flight")


def test_primary_tracks_link_to_the_right_aircraft(primary_network):
    """Most primary plots are linked, and every link is to the same simulated flight: the partner
    track's plots are of the flight the primary plot is of (a wrong link would be a gross error)."""
    wh = primary_network["warehouse"]
    links = wh.query("SELECT plot_id, track_id, status, partner_track_id FROM primary_plots")
    psr_plots = wh.query("SELECT count(*) AS n FROM plots WHERE report_type = 'PSR'").item()
    assert links.height == psr_plots  # every plot without identity has its row, and only those
    linked = links.filter(pl.col("status") == "linked")
    assert linked.height > 0.7 * links.height
    flights = _truth_flights(primary_network)
    partner_flight = (wh.query("SELECT track_id AS partner_track_id, plot_id FROM track_plots")
                      .join(flights, on="plot_id").group_by("partner_track_id")
                      .agg(pl.col("flight").mode().first().alias("partner_flight")))
    check = linked.join(flights, on="plot_id").join(partner_flight, on="partner_track_id")
    assert check.height == linked.height
    assert (check["flight"] == check["partner_flight"]).all()
    # the linked plots are placed: they reach the encounters, and from there every estimator
    in_encounters = wh.query("SELECT count(*) AS n FROM encounter_plots WHERE sensor = 'psr'").item()
    assert in_encounters > 0.6 * links.height


def test_the_primary_radar_is_estimated_and_every_plot_is_accounted_for(primary_network, dask_client):
    """KOLT's constants from its linked plots, and BERZ's PSR constants apart from its SSR ones:
    within 4 of their sds of the truth; the account balances for every radar (plots = used + each
    reason), and no radar is left out."""
    net = primary_network
    out = run_estimate(net["warehouse"], net["config"], "parametric", variant="linearized", client=dask_client)
    truth = {r["radar"]: r for r in net["truth"]["radars"]}
    kolt = out.radar_bias.filter(pl.col("radar") == "KOLT").row(0, named=True)
    assert abs(kolt["range_bias_m"] - truth["KOLT"]["range_bias_m"]) < 4 * kolt["range_bias_sd_m"]
    assert abs(kolt["azimuth_bias_deg"] - truth["KOLT"]["azimuth_bias_deg"]) < 4 * kolt["azimuth_bias_sd_deg"]
    assert kolt["psr_range_bias_m"] is None  # a primary-only radar: its constants are the columns above
    berz = out.radar_bias.filter(pl.col("radar") == "BERZ").row(0, named=True)
    for col, sd in (("range_bias_m", "range_bias_sd_m"), ("azimuth_bias_deg", "azimuth_bias_sd_deg")):
        assert abs(berz[col] - truth["BERZ"][col]) < 4 * berz[sd]
        assert abs(berz[f"psr_{col}"] - truth["BERZ"][f"psr_{col}"]) < 4 * berz[f"psr_{sd}"]
    # the PSR and SSR biases differ by 35 m and 0.03 deg: told apart, not averaged
    assert abs(berz["psr_range_bias_m"] - berz["range_bias_m"] - 35.0) < 4 * np.hypot(berz["range_bias_sd_m"], berz["psr_range_bias_sd_m"])
    account = pl.read_json(bytes(out.fields["plot_account"], "utf8"))
    tracked = net["warehouse"].query("SELECT radar, sum(n_plots) AS n FROM tracks GROUP BY radar")
    for radar, n in tracked.iter_rows():
        row = account[radar][0]
        assert row["plots"] == n == sum(row[r] for r in REASONS)
        assert row["used"] == out.radar_bias.filter(pl.col("radar") == radar)["n_plots"].item()
    assert account["KOLT"][0]["no_partner"] > 0  # the flights without a transponder, at least
    assert not [w for w in out.warnings if "no estimate" in w]


def test_a_radar_left_out_is_a_warning_with_its_reasons(primary_network):
    """The account over the network's own stage tables, as an estimate that used no encounter with
    KOLT would make it (the query and the warning of ``Estimator.fit``): KOLT's plots all took no
    part, for the reasons the association and the stages gave, and the warning says so."""
    wh = primary_network["warehouse"]
    used = wh.query("SELECT DISTINCT encounter_id FROM encounters EXCEPT "
                    "SELECT encounter_id FROM encounters WHERE radar = 'KOLT'")
    with wh.connection() as con:
        con.register("used_encounters", used.to_arrow())
        account = con.sql(plot_account.ACCOUNT_SQL).pl()
    kolt = account.filter(pl.col("radar") == "KOLT").row(0, named=True)
    n = wh.query("SELECT count(*) FROM plots WHERE radar = 'KOLT'").item()
    assert kolt["plots"] == n and kolt["used"] == 0 and sum(kolt[r] for r in REASONS) == n
    assert kolt["encounter_left_out"] > 0 and kolt["no_partner"] > 0 and kolt["no_position"] > 0
    why = ", ".join(f"{kolt[r]:,} {r.replace('_', ' ')}" for r in plot_account.REASONS if kolt[r])
    assert plot_account.left_out_warnings(account) == [
        f"radar KOLT: {n:,} plots and no estimate; they took no part: {why}"]
