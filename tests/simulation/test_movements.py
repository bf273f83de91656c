"""The simulator's constants that move in time: a step at an instant, a daily drift."""

from __future__ import annotations

import dataclasses
import json
from datetime import datetime, timezone

import numpy as np
import pytest

from pipeline.simulation.files import write_simulation
from pipeline.simulation.simulate import (SCENARIOS, BiasDrift, BiasStep, parse_drift, parse_step, simulate,
                                          with_movements)

START = datetime(2026, 3, 6, 10, 0, tzinfo=timezone.utc)


@pytest.fixture(scope="module")
def pair():
    """The same 20 minutes of traffic without and with a +0.08 deg azimuth step of KOLT at 10:10."""
    base = dataclasses.replace(SCENARIOS["tiny"], hours=1 / 3, n_flights=20, start=START)
    step = BiasStep("azimuth", datetime(2026, 3, 6, 10, 10, tzinfo=timezone.utc), 0.08)
    moved = with_movements(base, steps={"KOLT": [step]}, drifts={"*": [BiasDrift("range", 5.0, peak_utc_hour=10.0)]})
    return base, moved, simulate(base, 4), simulate(moved, 4)


def test_a_step_moves_only_its_radar_term_and_instant(pair):
    _, _, plain, moved = pair
    # the same draws: the measurements differ by exactly what moved
    d_az = (moved.plots["azimuth_deg"] - plain.plots["azimuth_deg"] + 180.0) % 360.0 - 180.0
    d_range = (moved.plots["range_m"] - plain.plots["range_m"]).to_numpy()
    t = moved.plots["true_time_s"].to_numpy()
    kolt = (moved.plots["radar"] == "KOLT").to_numpy()
    after = t >= datetime(2026, 3, 6, 10, 10, tzinfo=timezone.utc).timestamp()
    np.testing.assert_allclose(d_az.to_numpy()[kolt & after], 0.08, atol=1e-9)
    np.testing.assert_allclose(d_az.to_numpy()[~(kolt & after)], 0.0, atol=1e-9)
    assert 0 < (kolt & after).sum() < kolt.sum()  # both sides of the step have plots
    # the drift: 5 m cos(2 pi (t - 10:00) / 1 day), every radar: 5 m at 10:00, 4.98 m at 10:20
    expected = 5.0 * np.cos(2 * np.pi * (t - START.timestamp()) / 86400.0)
    np.testing.assert_allclose(d_range, expected, atol=1e-6)


def test_truth_records_steps_and_drifts(pair, tmp_path):
    _, moved_scenario, _, moved = pair
    files = write_simulation(moved, tmp_path, truth_tables=False)
    truth = {r["radar"]: r for r in json.loads(files["truth"].read_text())["radars"]}
    assert truth["KOLT"]["steps"] == [{"term": "azimuth", "at": "2026-03-06T10:10:00+00:00", "size": 0.08}]
    assert truth["BERZ"]["steps"] == [] and truth["BERZ"]["drifts"][0]["amplitude"] == 5.0


def test_parsing_and_clear_errors():
    rid, step = parse_step("KOLT,azimuth,2026-03-06T10:30:00,0.08")
    assert rid == "KOLT" and step == BiasStep("azimuth", datetime(2026, 3, 6, 10, 30, tzinfo=timezone.utc), 0.08)
    assert parse_drift("*,azimuth,0.02") == ("*", BiasDrift("azimuth", 0.02))
    with pytest.raises(KeyError, match="RADAR,TERM,WHEN,SIZE"):
        parse_step("KOLT,azimuth,0.08")
    with pytest.raises(KeyError, match="choose one of KOLT, BERZ, SYSE"):
        with_movements(SCENARIOS["tiny"], steps={"NOPE": [step]})
    with pytest.raises(KeyError, match="unknown term 'elevation'"):
        with_movements(SCENARIOS["tiny"], steps={"KOLT": [BiasStep("elevation", step.at, 1.0)]})
