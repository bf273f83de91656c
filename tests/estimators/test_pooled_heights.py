"""The pooled height prior (``pooled_heights``, ``encounter_heights.pooled``): leave-one-out, the closed-form
second pass, and that it holds an offset toward its neighbours'.

The pooled mean is checked against a hand computation on four encounters; the second pass
(``replace_prior``) against a refit of real encounters with the other prior, which it must
equal to rounding (the linearised fit is linear least squares, and a prior centred on the same
mean keeps its linearisation point).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import polars as pl
import pyarrow.parquet as pq
import pytest

from pipeline.estimators.encounter_heights import FittedHeights, field_height_settings, pooled
from pipeline.estimators.height_batch import own_heights
from pipeline.estimators.partitions import encounters_from_table
from pipeline.estimators.pooled_heights import PoolSettings, pooled_offsets, replace_prior
from pipeline.estimators.trajectory import HeightProfile
from pipeline.warehouse.cluster import WarehouseParts

L, T = 150_000.0, 5400.0  # the default scales (heights.pooled_length_km, pooled_hours)


def four_encounters():
    """Offsets (m), variances (m^2), times (s), east, north (m): 0 and 1 together, 2 one length east
    of them, 3 far beyond three scales (and 90 minutes later)."""
    offset = np.array([800.0, 100.0, 200.0, -500.0])
    var = np.array([450.0, 300.0, 200.0, 400.0]) ** 2
    time = np.array([0.0, 0.0, 0.0, T])
    east = np.array([0.0, 0.0, L, 10 * L])
    north = np.zeros(4)
    return offset, var, time, east, north


def test_the_pooled_offset_is_the_leave_one_out_weighted_mean_of_the_neighbours():
    offset, var, time, east, north = four_encounters()
    mean, mean_var = pooled_offsets(offset, var, time, east, north, L, T)
    k = np.exp(-0.5)  # one length apart
    w = {(0, 1): 1 / var[1], (0, 2): k / var[2], (1, 0): 1 / var[0], (1, 2): k / var[2],
         (2, 0): k / var[0], (2, 1): k / var[1]}
    for i in range(3):
        pairs = {j: wij for (a, j), wij in w.items() if a == i}
        total = sum(pairs.values())
        assert mean[i] == pytest.approx(sum(wij * offset[j] for j, wij in pairs.items()) / total, rel=1e-12)
        assert mean_var[i] == pytest.approx(sum(wij**2 * var[j] for j, wij in pairs.items()) / total**2, rel=1e-12)
    assert np.isnan(mean[3]) and np.isnan(mean_var[3])  # no neighbour within three scales
    # its own offset is not its own prior: moving it moves the others' means, never its own
    moved = offset.copy()
    moved[0] += 1000.0
    again, _ = pooled_offsets(moved, var, time, east, north, L, T)
    assert again[0] == mean[0] and again[1] > mean[1] + 100 and again[2] > mean[2] + 100


def test_replacing_the_prior_is_the_fit_under_the_other_prior(tiny_network):
    """The closed form against real refits: the heights of a few encounters fitted with the default
    750 m offset prior, moved to a 150 m one (same mean, 0: the same linearisation point), equal the
    heights fitted with the 150 m prior, values and covariance."""
    source = WarehouseParts(tiny_network["warehouse"], tiny_network["config"], None)
    data = encounters_from_table(pq.read_table(source.part_files("encounter_plots")[0]), source.geometry, source.frame)
    assert len(data) >= 3
    settings = field_height_settings(tiny_network["config"])
    tight = dataclasses.replace(settings, prior_height_sd={**settings.prior_height_sd, "offset": 150.0})
    old_info = np.array([1 / settings.prior_height_sd[t] ** 2 for t in settings.height_terms])
    new_info = np.array([1 / tight.prior_height_sd[t] ** 2 for t in settings.height_terms])
    for wide, narrow in zip(own_heights(data, source.geometry, settings), own_heights(data, source.geometry, tight)):
        cov = lambda f: f.heights.cov + f.heights.gain @ f.own_cov @ f.heights.gain.T  # noqa: E731 (heights_row's)
        zero = np.zeros(old_info.size)
        values, new_cov = replace_prior(wide.heights.own, cov(wide), zero, old_info, zero, new_info)
        assert abs(narrow.heights.own[0] - wide.heights.own[0]) > 1.0  # the prior matters here
        np.testing.assert_allclose(values, narrow.heights.own, rtol=0, atol=1e-6)  # metres, m per km
        np.testing.assert_allclose(new_cov, cov(narrow), rtol=1e-6, atol=1e-9)


def test_the_second_pass_holds_an_offset_toward_its_neighbours(config):
    offset, var, time, east, north = four_encounters()
    ids = ["a", "b", "c", "far"]
    terms = ("offset", "slope")
    settings = field_height_settings(config)
    assert settings.height_terms == terms and settings.prior_height_sd == {"offset": 750.0, "slope": 50.0}
    heights = {}
    for e, o, v in zip(ids, offset, var):  # as a first pass fits them: the prior in the posterior
        heights[e] = FittedHeights(e, HeightProfile.of(terms, np.array([9000.0])), np.array([o, 10.0]),
                                   np.diag([v, 20.0**2]), np.zeros(2))
    spans = pl.DataFrame({"encounter_id": ids, "mean_time_s": time, "mean_east_m": east, "mean_north_m": north})
    pool = PoolSettings.from_config(config.heights)
    assert pool == PoolSettings(offset_sd_m=150.0, length_m=L, time_scale_s=T)  # the defaults
    out = pooled(heights, spans, settings, pool)
    mean, mean_var = pooled_offsets(offset, var, time, east, north, L, T)
    # "a" (800 m, weakly held) goes most of the way to its neighbours' ~150 m; its sd shrinks
    assert mean[0] < out["a"].values[0] < 800.0 - 0.6 * (800.0 - mean[0])
    assert out["a"].cov[0, 0] < var[0]
    # exactly the prior replaced: 1/sd^2 information 1/v - 1/750^2 from the data, plus the pooled prior
    data_info, data_vec = 1 / var[0] - 1 / 750.0**2, offset[0] / var[0]
    pool_info = 1 / (150.0**2 + mean_var[0])
    assert out["a"].values[0] == pytest.approx((data_vec + pool_info * mean[0]) / (data_info + pool_info), rel=1e-9)
    assert out["a"].values[1] == pytest.approx(10.0, rel=1e-9)  # the slope's prior unchanged (uncorrelated here)
    assert out["far"] is heights["far"]  # no neighbour: the first pass stays
