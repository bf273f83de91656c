"""The simulator's altitude reports: geometric without weather (bit for bit as before),
pressure altitude with it, recorded in the truth files and carried by ASTERIX."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from polars.testing import assert_frame_equal

from pipeline import geometry
from pipeline.simulation.files import raw_log, write_simulation
from pipeline.simulation.simulate import SCENARIOS, simulate

GOLDEN_INPUT = Path(__file__).parents[1] / "fixtures" / "golden" / "input"


@pytest.fixture(scope="module")
def pressure_sim():
    scenario = dataclasses.replace(SCENARIOS["pressure-tiny"], hours=0.25, n_flights=30)
    return simulate(scenario, 7)


def test_golden_input_is_still_simulated():
    """Without weather nothing changes: the pinned golden input (tests/test_golden.py,
    ``simulate_input``) comes out of the simulator again, every value; the floats to the last
    bits that numpy's CPU-dependent SIMD kernels of sin, cos and sqrt move (seen: 2.6e-10 m of
    range and 1.7e-13 deg of azimuth on an AMD EPYC without AVX-512, against an input pinned on
    another machine), nine orders of magnitude below the radars' noise."""
    base = SCENARIOS["time"]
    radars = tuple(dataclasses.replace(r, range_gain_ppm=g) for r, g in zip(base.radars, (400.0, -250.0, 150.0)))
    scenario = dataclasses.replace(base, name="golden", radars=radars, hours=0.5, n_flights=30)
    assert scenario.weather is None
    sim = simulate(scenario, 11)
    golden = pl.read_parquet(GOLDEN_INPUT / "plots.parquet")  # pinned before the sensor column (all SSR)
    assert_frame_equal(raw_log(sim.plots).select(golden.columns), golden, check_exact=False, rtol=1e-12, atol=1e-9)
    assert (sim.plots["sensor"] == "ssr").all()
    assert (sim.plots["true_height_offset_m"] == 0.0).all()


def test_which_scenarios_report_pressure_altitude():
    pressure = {name for name, s in SCENARIOS.items() if s.weather is not None}
    assert pressure == {"demo", "network", "pressure", "pressure-tiny"}
    w = SCENARIOS["pressure"].weather
    assert w.temperature_deviation_k == 10.0 and SCENARIOS["pressure"].radars == SCENARIOS["constant"].radars
    assert SCENARIOS["pressure"].hours == 4.0 and SCENARIOS["pressure-tiny"].hours == 1.0
    # QNH across the 360 km area: 1010-1034 hPa at the corners
    half = SCENARIOS["pressure"].area_half_size_m
    corners = w.qnh_at(np.array([-half, half]), np.array([-half, half]), 0.0)
    assert 1005 < corners[0] < 1012 and 1032 < corners[1] < 1040


def _plot_positions(sim):
    """Network-frame east and north of each plot, from its true range, azimuth and height."""
    plots = sim.plots
    sites = {r.site.id: r.site for r in sim.scenario.radars}
    east, north = np.empty(plots.height), np.empty(plots.height)
    radar = plots["radar"].to_numpy()
    for rid, site in sites.items():
        k = radar == rid
        ecef = geometry.plot_to_ecef(site.frame.origin_ecef, site.frame.rotation, plots["true_range_m"].to_numpy()[k],
                                     plots["true_azimuth_deg"].to_numpy()[k], plots["true_height_m"].to_numpy()[k])
        enu = sim.frame.to_enu(ecef)
        east[k], north[k] = enu[:, 0], enu[:, 1]
    return east, north


def test_reports_are_the_days_pressure_altitude(pressure_sim):
    """Each plot's altitude is the pressure altitude at its true height, position and time, in
    25 ft (Mode S) or 100 ft (Mode C) steps; the truth's offset is the true height minus it."""
    sim = pressure_sim
    plots = sim.plots
    east, north = _plot_positions(sim)
    t = plots["true_time_s"].to_numpy() - sim.scenario.start.timestamp()
    height = plots["true_height_m"].to_numpy()
    expected = sim.scenario.weather.pressure_altitude_m(height, east, north, t)
    offset = plots["true_height_offset_m"].to_numpy()
    assert np.abs(height - offset - expected).max() < 1e-3  # positions recovered to ~1e-5 m in height
    step_ft = np.where(plots["address"].is_null().to_numpy(), 100.0, 25.0)
    reported_ft = plots["altitude_ft"].to_numpy()
    assert np.array_equal(reported_ft, np.round((height - offset) / geometry.FT_TO_M / step_ft) * step_ft)
    # ISA+10 with QNH above 1010 hPa: every aircraft above 2 km is well above its report
    high = height > 2_000
    assert high.sum() > 0.9 * plots.height and offset[high].min() > 50.0
    assert 150.0 < np.median(offset) < 500.0 and offset.max() < 700.0


def test_truth_files_record_the_offsets_and_the_weather(pressure_sim, tmp_path):
    files = write_simulation(pressure_sim, tmp_path, "csv")
    truth = json.loads(files["truth"].read_text())
    assert truth["altitude_reference"] == "pressure"
    assert truth["weather"] == dataclasses.asdict(pressure_sim.scenario.weather)
    table = pl.read_parquet(tmp_path / "truth_plots.parquet")
    assert_frame_equal(table.select("true_height_m", "true_height_offset_m"),
                       pressure_sim.plots.select("true_height_m", "true_height_offset_m"))
    geometric = write_simulation(simulate(dataclasses.replace(SCENARIOS["tiny"], hours=0.1, n_flights=5), 2),
                                 tmp_path / "geo", "csv", truth_tables=False)
    truth = json.loads(geometric["truth"].read_text())
    assert truth["altitude_reference"] == "geometric" and truth["weather"] is None


def test_cli_simulates_pressure_with_flight_levels_in_asterix(tmp_path):
    """`radar-bias simulate pressure-tiny OUT --format asterix`: the CAT048 flight levels are the
    pressure altitudes of the plots."""
    from click.testing import CliRunner

    from pipeline.cli import main
    from pipeline.formats import asterix

    result = CliRunner().invoke(main, ["simulate", "pressure-tiny", str(tmp_path), "--hours", "0.1", "--flights", "20",
                                       "--format", "asterix", "--seed", "3"])
    assert result.exit_code == 0, result.output
    assert json.loads((tmp_path / "truth.json").read_text())["weather"]["temperature_deviation_k"] == 10.0
    truth = pl.read_parquet(tmp_path / "truth_plots.parquet")
    for ast in sorted((tmp_path / "logs").glob("*.ast")):
        data = ast.read_bytes()
        fields = asterix.cat048_fields(data, asterix.decode(data))
        radar = ast.name.split("_")[0]
        expected = truth.filter(pl.col("radar") == radar).sort("time_s")
        assert np.array_equal(fields["fl"] * 100.0, expected["altitude_ft"].to_numpy())
        below = expected["true_height_m"].to_numpy() - fields["fl"] * 100.0 * geometry.FT_TO_M
        assert np.median(below) > 100.0  # the flight levels are pressure altitudes, well below the heights
