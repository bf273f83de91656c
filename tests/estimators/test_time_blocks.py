"""Time blocks and the joint step search (``pipeline.estimators.time_blocks``), on synthetic
encounters: each a reduced normal equation ``S_k``, ``g_k`` over two radars' azimuth constants
whose value is the plot-weighted mean of the true (moving) constants over its span, plus noise
drawn from ``S_k^-1``. The tolerances are the reported sds (4 of them) or exact where the data is
noise-free. The blocks of a real fit: test_parametric (the constants' test, blocks on); the
published table through SQL: test_cli (the end-to-end run).
"""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.estimators.encounter_fit import EncounterResult
from pipeline.estimators.time_blocks import parse_duration, search_steps, solve_blocks

HOUR = 3600.0
SD = 0.003  # deg: one encounter's own sd per radar


def _encounters(truth, n=160, hours=4.0, length_s=900.0, noise=True, seed=0, corr=0.3):
    """Encounters over ``hours`` from t = 10 h (in epoch seconds), both radars in each; ``truth(t)``
    (t array) -> (len(t), 2) the true constants. Returns results, spans (K, 2) and block shares."""
    rng = np.random.default_rng(seed)
    t0 = 10 * HOUR + rng.uniform(0, hours * HOUR - length_s, n)
    cov = SD**2 * np.array([[1.0, corr], [corr, 1.0]])
    S = np.linalg.inv(cov)
    results, spans = [], []
    for k, start in enumerate(np.sort(t0)):
        t = np.linspace(start, start + length_s, 31)
        mean = truth(t).mean(axis=0)  # plots at a steady rate: the mean over the span
        y = rng.multivariate_normal(mean, cov) if noise else mean
        results.append(EncounterResult(f"e{k}", np.array([0, 1]), np.array([0, 1]), S, S @ y, cov, 0.0, 62, 20))
        spans.append((start, start + length_s))
    return results, np.array(spans)


def _shares(spans, block_s):
    """Per encounter: block -> share of its span (plots at a steady rate)."""
    out = []
    for a, z in spans:
        share = {}
        for j in range(int(a // block_s), int(z // block_s) + 1):
            lo, hi = max(a, j * block_s), min(z, (j + 1) * block_s)
            if hi > lo:
                share[j] = (hi - lo) / (z - a)
        out.append(share)
    return out


def _solve(results, spans, block_s=HOUR, walk=0.02):
    shares = _shares(spans, block_s)
    first = min(min(s) for s in shares)
    last = max(max(s) for s in shares)
    b = np.zeros(2)
    plots = np.ones((last - first + 1, 2), np.int64)
    return solve_blocks(results, shares, b, b, np.zeros((0, 2)), first, last - first + 1, block_s,
                        np.array([walk, walk]), 1.0, plots)


def _step(at, size):
    return lambda t: np.stack([np.where(t >= at, size, 0.0) + 0.15, np.full_like(t, -0.08)], axis=1)


def test_duration_texts():
    assert [parse_duration(x) for x in ("1h", "30min", "900", "90s", "0", "off", "1.5h")] == \
        [3600.0, 1800.0, 900.0, 90.0, 0.0, 0.0, 5400.0]
    with pytest.raises(ValueError, match="1h, 30min"):
        parse_duration("an hour")


def test_constant_truth_without_noise_gives_the_constant_in_every_block():
    """The shares of each encounter sum to 1: constants equal in every block reproduce the data."""
    results, spans = _encounters(lambda t: np.stack([np.full_like(t, 0.15), np.full_like(t, -0.08)], axis=1), noise=False)
    blocks = _solve(results, spans)
    assert blocks.value.shape == (4, 2)
    np.testing.assert_allclose(blocks.value, np.tile([0.15, -0.08], (4, 1)), atol=1e-12)


def test_blocks_follow_a_step_within_their_sds():
    """A +0.08 deg step of radar 0 at a block boundary (12:00): every block within 4 sd of its truth,
    the step between the two blocks around it within 4 sd of 0.08, radar 1 unmoved."""
    at = 12 * HOUR
    results, spans = _encounters(_step(at, 0.08), seed=1)
    blocks = _solve(results, spans)
    truth = np.array([[0.15 + 0.08 * (s >= at), -0.08] for s in blocks.start_s])
    err = (blocks.value - truth) / blocks.sd
    assert np.all(np.abs(err) < 4), err
    assert np.all(blocks.sd < 2 * SD / np.sqrt(40 / 1.3))  # ~40 encounters a block, correlated neighbours
    j = int(np.nonzero(blocks.start_s == at)[0][0])
    jump = blocks.value[j, 0] - blocks.value[j - 1, 0]
    assert abs(jump - 0.08) < 4 * np.hypot(blocks.sd[j, 0], blocks.sd[j - 1, 0])


def _search(results, spans, z_limit=5.0):
    return search_steps(results, np.zeros(2), np.zeros(2), np.zeros((0, 2)), [0, 1], {0: spans, 1: spans}, 1.0,
                        {0: 1.0, 1: 1.0}, 86_400.0, 10, lambda p, fit: fit.z > z_limit and abs(fit.delta) > 0.01)


def test_joint_search_finds_the_step_time_and_size():
    """A step inside a block (11:40): found within 10 minutes, its size within 4 sd; radar 1, whose
    encounters' estimates are correlated at 0.9 with radar 0's, shows no step of its own (searched
    against a null without radar 0's step it would echo it, at z ~ 140)."""
    at = 11 * HOUR + 40 * 60
    results, spans = _encounters(_step(at, 0.08), seed=2, corr=0.9)
    steps = _search(results, spans)
    assert abs(steps[0].change_time_s - at) <= 600
    assert abs(steps[0].delta - 0.08) < 4 * steps[0].delta_sd
    assert steps[0].z > 10
    assert steps[1].z < 5.0


def test_a_daily_drift_is_not_a_step():
    """A daily cycle of 0.02 deg amplitude (largest at 14:00) on both radars over 10:00-14:00,
    nothing stepping: the null's cos and sin take it, no step is significant."""
    drift = lambda t: np.stack([0.15 + 0.02 * np.cos(2 * np.pi * (t - 14 * HOUR) / 86_400.0),  # noqa: E731
                                -0.08 + 0.02 * np.cos(2 * np.pi * (t - 14 * HOUR) / 86_400.0)], axis=1)
    results, spans = _encounters(drift, seed=3)
    steps = _search(results, spans)
    assert max(s.z for s in steps.values()) < 5.0, {p: s.z for p, s in steps.items()}
