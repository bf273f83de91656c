"""The change alarm: the step search on series with a known truth, its false-alarm rate, a daily
drift that is not a step; and one small nightly run with a step (bias_changes, bias_history,
the exit code and the run record)."""

from __future__ import annotations

import dataclasses
import json
import shutil
from datetime import datetime, timedelta, timezone

import numpy as np
import polars as pl
import pytest

from pipeline.config import load_config
from pipeline.products.changes import find_changes, is_known, step_search, threshold_z

DAY = 86_400.0
CHANGES = load_config().changes


def series(rng, n=240, days=3, hours=2.0, duration_s=1800.0, level=0.15, sd=(0.004, 0.012)):
    """n encounters over ``days`` days of ``hours`` of traffic from 08:00, each ``duration_s`` long."""
    day = rng.integers(0, days, n)
    start = day * DAY + 8 * 3600 + rng.uniform(0, hours * 3600 - duration_s, n)
    end = start + duration_s
    s = rng.uniform(*sd, n)
    return start, end, level + rng.normal(0, s), s


def test_a_step_is_found_at_its_time_with_its_size():
    rng = np.random.default_rng(3)
    t0, t1, y, s = series(rng)
    at = 2 * DAY + 9 * 3600  # night 3, the middle of its traffic
    u = np.clip((t1 - at) / (t1 - t0), 0, 1)  # the part of each encounter after the step
    fit = step_search(t0, t1, y + 0.08 * u, s, min_side=10)
    # 80 encounters a night at sd ~0.008, the null's daily cycle free: delta to about 0.004
    assert abs(fit.delta - 0.08) < 4 * fit.delta_sd and fit.delta_sd < 0.005
    assert abs(fit.change_time_s - at) <= max(3 * fit.change_time_sd_s, 120)
    assert fit.z > threshold_z(CHANGES, 6, fit.n_candidates)
    assert abs(fit.before - 0.15) < 0.005


def test_false_alarms_stay_below_the_stated_rate():
    """Null series (no step): with the rate set so that each series may alarm with probability 5 %,
    at most 5 % (plus binomial slack: 3 sd of 200 draws is 4.6 %) of 200 series alarm."""
    rng = np.random.default_rng(11)
    config = dataclasses.replace(CHANGES, false_alarm_rate=0.05, design_nights=1, min_delta_azimuth_deg=0.0)
    alarms = 0
    for k in range(200):
        t0, t1, y, s = series(rng, n=100, days=2)
        frame = pl.DataFrame({"radar": "R", "term": "azimuth", "start_s": t0, "end_s": t1, "value": y, "sd": s})
        alarms += len(find_changes(frame, config, n_series_network=1))
    assert alarms <= 0.05 * 200 + 3 * np.sqrt(200 * 0.05 * 0.95)


def test_a_daily_drift_is_not_a_step_and_a_small_step_is_not_reported():
    rng = np.random.default_rng(5)
    t0, t1, y, s = series(rng, n=400, days=3, hours=6.0)
    mid = 0.5 * (t0 + t1)
    drift = 0.02 * np.cos(2 * np.pi * (mid - 14 * 3600) / DAY)  # 10x the encounters' noise
    frame = pl.DataFrame({"radar": "R", "term": "azimuth", "start_s": t0, "end_s": t1, "value": y + drift, "sd": s})
    assert find_changes(frame, CHANGES) == []
    # without the daily cycle in the null the same drift is "found" as a step: the cycle is what protects
    assert find_changes(frame, dataclasses.replace(CHANGES, drift_period_s=0.0)) != []
    at = 1.5 * DAY
    small = frame.with_columns(pl.col("value") + pl.when(pl.col("start_s") > at).then(0.006).otherwise(0.0))
    fit = step_search(t0, t1, small["value"].to_numpy(), s)
    assert fit.z > threshold_z(CHANGES, 1, fit.n_candidates)  # significant, but below min_delta_azimuth_deg
    assert find_changes(small, CHANGES) == []


def test_a_change_found_again_is_known():
    at = datetime(2026, 3, 6, 9, 0, tzinfo=timezone.utc)
    known = pl.DataFrame({"radar": ["KOLT"], "term": ["azimuth"], "change_time": [at], "change_time_sd_s": [60.0],
                          "delta": [0.08]})
    again = {"radar": "KOLT", "term": "azimuth", "change_time_s": at.timestamp() + 600, "change_time_sd_s": 90.0,
             "delta": 0.079}
    assert is_known(again, known, 3600.0)
    assert not is_known({**again, "change_time_s": at.timestamp() + 5 * 3600}, known, 3600.0)
    assert not is_known({**again, "delta": -0.08}, known, 3600.0)
    assert not is_known({**again, "term": "range"}, known, 3600.0)


@pytest.mark.slow
def test_two_nights_with_a_step_in_the_second(tmp_path, config, dask_client):
    """The one whole-nightly test of the alarm: two short nights, KOLT's azimuth +0.08 deg from the
    middle of night 2: one bias_changes row, exit 4, the record's changes; bias_history."""
    from pipeline.jobs.nightly import EXIT_CHANGED, EXIT_OK, run_nightly
    from pipeline.simulation.files import write_simulation
    from pipeline.simulation.simulate import SCENARIOS, BiasStep, simulate, with_movements
    from pipeline.warehouse import Warehouse

    first = datetime(2026, 3, 1, 8, 0, tzinfo=timezone.utc)
    step_at = first + timedelta(days=1, minutes=30)
    archive = tmp_path / "archive"
    cfg = config.override(warehouse__path=str(tmp_path / "wh"))
    warehouse = Warehouse.from_config(cfg, create=True)
    codes = []
    for night in (1, 2):
        scenario = dataclasses.replace(SCENARIOS["tiny"], hours=1.0, n_flights=90, start=first + timedelta(days=night - 1))
        scenario = with_movements(scenario, steps={"KOLT": [BiasStep("azimuth", step_at, 0.08)]})
        files = write_simulation(simulate(scenario, 20 + night), tmp_path / f"sim{night}", truth_tables=False)
        shutil.copytree(files["logs"], archive / f"day{night}")
        result = run_nightly(archive, files["sites"], warehouse, cfg, window_days=3, algorithms=("parametric",),
                             client=dask_client, say=lambda *_: None, report=False)
        codes.append(result.exit_code)
    assert codes == [EXIT_OK, EXIT_CHANGED]
    changes = warehouse.query("SELECT * FROM bias_changes")
    assert changes.select("radar", "term", "detected_in_version", "unit").rows() == [("KOLT", "azimuth", 2, "deg")]
    row = changes.row(0, named=True)
    assert abs((row["change_time"] - step_at).total_seconds()) <= 1200
    assert abs(row["delta"] - 0.08) <= 0.01 and row["significance"] > row["threshold"]
    assert abs(row["after"] - row["before"] - row["delta"]) < 1e-12
    record = json.loads((tmp_path / "wh" / "nightly.jsonl").read_text().splitlines()[-1])
    assert [(c["radar"], c["term"]) for c in record["changes"]] == [("KOLT", "azimuth")]
    history = warehouse.query("SELECT * FROM bias_history WHERE radar = 'KOLT' AND term = 'azimuth' ORDER BY time_from")
    assert history["version"].to_list() == [1, 2] and history["unit"].to_list() == ["deg", "deg"]
    rb = warehouse.query("SELECT version, azimuth_bias_deg, azimuth_bias_sd_deg FROM radar_bias WHERE radar = 'KOLT' ORDER BY version")
    assert history.select("estimate", "sd").rows() == rb.select("azimuth_bias_deg", "azimuth_bias_sd_deg").rows()
    # every radar and estimated term, every version: 2 versions x 3 radars x (range, azimuth)
    assert warehouse.query("SELECT count(*) AS n FROM bias_history")["n"].item() == 12
