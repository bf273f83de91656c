"""The compiled segment pairs (segment_kernels) against the numpy reference, piece by piece."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.config import load_config
from pipeline.estimators import segment_kernels
from pipeline.estimators.segment_kernels import _pairwise_sum
from pipeline.estimators.time_robust import _pieces_compiled, _pieces_numpy


def _encounter(seed: int):
    """One encounter's segments in the layout pairs_part gives the kernel: three radars on one
    heading, a fourth leg over the same stretch 20 minutes later (no common time: no along-track
    offset), a leg after a 60 degree turn, and a 3-plot stub; epoch-second times, positions
    ~100 km out, plot covariances of ~30-60 m."""
    rng = np.random.default_rng(seed)
    legs = [  # radar, heading, first time, plots, spacing, cross offset, time of the stretch's start
        (0, 75.0, 0.0, 120, 4.0, 0.0, 0.0), (1, 75.3, 2.0, 90, 5.0, 150.0, 0.0), (2, 74.8, 1.0, 60, 6.0, -80.0, 0.0),
        (1, 75.1, 1200.0, 40, 5.0, 140.0, 1200.0), (2, 135.0, 700.0, 50, 6.0, 0.0, 0.0), (0, 75.0, 100.0, 3, 4.0, 0.0, 0.0),
    ]
    t, x, y, cov, radar, start = [], [], [], [], [], [0]
    for r, heading, t0, n, dt, cross, origin in legs:
        ts = 1.77e9 + t0 + dt * np.arange(n) + rng.uniform(-0.1, 0.1, n)
        d = np.array([np.sin(np.radians(heading)), np.cos(np.radians(heading))])
        p = np.array([90e3, 40e3]) + np.outer(230.0 * (ts - 1.77e9 - origin), d) + cross * np.array([-d[1], d[0]])
        p += rng.normal(0, 40.0, p.shape)
        sd = rng.uniform(30.0, 60.0, (n, 2))
        t.append(ts), x.append(p[:, 0]), y.append(p[:, 1])
        cov.append(np.einsum("pi,ij->pij", sd**2, np.eye(2)) + 200.0 * np.array([[0, 1], [1, 0]]))
        radar.append(r)
        start.append(start[-1] + n)
    t, x, y = (np.concatenate(v) for v in (t, x, y))
    h = 9000.0 + rng.normal(0, 5.0, t.size)
    return t, x, y, h, np.concatenate(cov), np.array(radar, np.int64), np.array(start, np.int64)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_compiled_pieces_equal_the_numpy_reference(seed):
    cfg = load_config(None).time_robust
    args = _encounter(seed)
    fast, slow = _pieces_compiled(*args, cfg), _pieces_numpy(*args, cfg)
    assert fast.shape == slow.shape and fast.shape[0] >= 10  # pairs of three radars, pieces of each
    np.testing.assert_array_equal(fast[:, :2], slow[:, :2])  # the same segment pairs, in the same order
    assert set(map(tuple, fast[:, :2].astype(int))) >= {(0, 1), (0, 2), (1, 2), (0, 3)}  # the lower radar's segment first
    assert not np.any(fast[:, :2] == 5)  # the stub (3 plots) has no line
    assert not np.any(fast[:, :2] == 4)  # the leg after the turn pairs with no other heading
    assert np.isnan(fast[:, 6]).any()  # a pair sharing no time has no along-track offset
    np.testing.assert_array_equal(np.isnan(fast), np.isnan(slow))
    # only the sums' order and the closed-form principal axis differ: ~1e-12 of each column's scale
    scale = np.nanmax(np.abs(slow), axis=0)
    assert np.nanmax(np.abs(fast - slow) / scale) < 1e-10


def test_pairwise_sum_is_numpys_to_the_bit():
    rng = np.random.default_rng(0)
    for n in [1, 7, 8, 9, 127, 128, 129, 200, 256, 1000, 4099]:
        t = 1.77e9 + np.cumsum(rng.uniform(3.0, 6.0, n))
        assert _pairwise_sum(t, 0, n) == t.sum()
    assert len(segment_kernels.PIECE_COLUMNS) == 14
