"""The simulator flies large traffic in chunks of flights, regenerated from each flight's random
state: the plots are those of flying it all at once, and the trajectories file holds every sample."""

from __future__ import annotations

import dataclasses

import numpy as np
import polars as pl

from pipeline.simulation.files import write_simulation
from pipeline.simulation.simulate import SCENARIOS, Traffic, simulate


def test_chunked_traffic_gives_the_plots_of_the_whole(tmp_path, monkeypatch):
    scenario = dataclasses.replace(SCENARIOS["tiny"], hours=0.5, n_flights=30)
    whole = simulate(scenario, seed=5)
    assert len(whole.traffic.held) == 1  # small: one chunk, held
    monkeypatch.setattr(Traffic, "HELD_SAMPLES", 0)
    monkeypatch.setattr(Traffic, "CHUNK_SAMPLES", 5_000)
    chunked = simulate(scenario, seed=5)
    assert chunked.traffic.held == () and len(list(chunked.traffic.chunks())) >= 4
    # the same plots, the same identities, the random stream unchanged after the traffic
    a, b = whole.plots, chunked.plots
    assert a.select("radar", "flight", "address", "mode3a", "sensor", "outlier").equals(
        b.select("radar", "flight", "address", "mode3a", "sensor", "outlier"))
    # a chunk's azimuths are unwrapped from its own first flight: 360-degree turns differ in the
    # last bits, so the crossing instants (and what is measured then) agree to rounding, not bits
    for column, tol in (("time_s", 1e-9), ("range_m", 1e-6), ("azimuth_deg", 1e-9), ("true_height_m", 1e-6)):
        np.testing.assert_allclose(b[column].to_numpy(), a[column].to_numpy(), rtol=0, atol=tol, err_msg=column)
    # the trajectories file, written chunk by chunk, holds every sample once, in flight order
    write_simulation(chunked, tmp_path / "sim")
    tr = pl.read_parquet(tmp_path / "sim" / "trajectories.parquet")
    assert tr.height == chunked.traffic.n_samples == whole.traffic.n_samples
    assert tr["flight"].is_sorted() and tr.select(pl.struct("flight", "time_s").n_unique()).item() == tr.height
    e_min, e_max, n_min, n_max = chunked.traffic.bounds
    assert (tr["east_m"].min(), tr["east_m"].max(), tr["north_m"].min(), tr["north_m"].max()) == (e_min, e_max, n_min, n_max)
