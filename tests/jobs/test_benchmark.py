"""The benchmark's simulated days: written once, reused by a later run in the same workdir."""

import dataclasses

from pipeline.config import load_config
from pipeline.jobs.benchmark import _Run
from pipeline.simulation.simulate import scenario_by_name


def test_a_day_simulated_in_the_workdir_is_reused_and_another_scenario_is_not(tmp_path):
    scenario = dataclasses.replace(scenario_by_name("constant", 0.25), n_flights=4)
    first = _Run(load_config(None), tmp_path)
    logs, sites = first.simulate(scenario, 1)
    written = {p: p.stat().st_mtime_ns for p in logs}
    again = _Run(load_config(None), tmp_path)
    assert again.simulate(scenario, 1) == (logs, sites) and again.n == first.n > 0
    assert {p: p.stat().st_mtime_ns for p in logs} == written  # not written again
    other = _Run(load_config(None), tmp_path)
    other.simulate(dataclasses.replace(scenario, n_flights=5), 1)  # another scenario: simulated anew
    assert other.n != first.n and any(p.stat().st_mtime_ns != t for p, t in written.items())
