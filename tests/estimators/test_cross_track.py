"""Time-robust maths on synthetic straight flights with known shifts and time biases."""

from __future__ import annotations

import numpy as np

from pipeline.estimators.cross_track import accumulate_pairs, pair_lines, time_biases
from pipeline.estimators.within_cell import difference_gradients, to_cell_centre
from pipeline.estimators.trajectory import segment_line


def _flight(radar, shift, tau, heading_deg=30.0, speed=220.0, dt=5.0, n=80, noise=15.0, seed=0, t0=0.0):
    """Plots of one radar: true position at true time t - tau, plus the radar's shift and noise."""
    rng = np.random.default_rng(seed)
    t = t0 + dt * np.arange(n)
    h = np.radians(heading_deg)
    d = np.array([np.sin(h), np.cos(h)])
    true = np.array([1000.0, -2000.0]) + np.outer(speed * (t - tau), d)
    xy = true + shift + rng.normal(0, noise, true.shape)
    return segment_line(f"seg{radar}", radar, t, xy, np.full(n, 9000.0)), d


def test_cross_track_offsets_ignore_time_biases_and_along_track_offsets_see_them():
    s_a, s_b = np.array([120.0, -40.0]), np.array([-60.0, 90.0])
    tau_a, tau_b = 1.5, -2.0
    a, d = _flight(0, s_a, tau_a, seed=1)
    b, _ = _flight(1, s_b, tau_b, seed=2, t0=2.5)
    pieces = pair_lines(a, b, max_heading_deg=3.0, min_overlap_m=5000.0, max_cross_m=3000.0, piece_m=10000.0)
    assert len(pieces) == 9  # ~86 km of common track (80 plots 5 s apart at 220 m/s), pieces of at most 10 km
    normal = np.array([-d[1], d[0]])
    for p in pieces:
        # cross: n . (s_b - s_a) whatever the time biases, within 4 sd of the line fits
        assert abs(p["cross_m"] - normal @ (s_b - s_a)) < 4 * np.sqrt(p["cross_var_m2"])
        # along: d . (s_b - s_a) - v (tau_b - tau_a)
        expected = d @ (s_b - s_a) - 220.0 * (tau_b - tau_a)
        assert abs(p["along_m"] - expected) < 4 * np.sqrt(p["along_var_m2"])


def test_lines_of_different_headings_or_radars_do_not_pair():
    a, _ = _flight(0, np.zeros(2), 0.0, heading_deg=30.0)
    b, _ = _flight(1, np.zeros(2), 0.0, heading_deg=40.0)
    same, _ = _flight(0, np.zeros(2), 0.0, seed=5)
    assert pair_lines(a, b, 3.0, 5000.0, 3000.0, 10000.0) == []
    assert pair_lines(a, same, 3.0, 5000.0, 3000.0, 10000.0) == []


def test_pair_quadratic_and_time_bias_solve():
    normal = np.array([[0.6, 0.8], [1.0, 0.0]])
    A, b, c, dof = accumulate_pairs(np.array([0, 0]), np.array([1, 2]), normal, np.array([10.0, -5.0]), np.array([4.0, 1.0]), 3)
    s = np.array([1.0, 2.0, -3.0, 4.0, 0.5, -1.0])
    g1 = np.concatenate([-normal[0], normal[0], [0, 0]])
    g2 = np.concatenate([-normal[1], [0, 0], normal[1]])
    brute = (10.0 - g1 @ s) ** 2 / 4.0 + (-5.0 - g2 @ s) ** 2 / 1.0
    assert np.isclose(s @ A @ s - 2 * b @ s + c, brute) and dof == 2.0
    # three radars, differences tau_b - tau_a measured exactly: recovered in the zero-mean gauge
    tau_true = np.array([1.5, -2.0, 0.0])
    ra, rb = np.array([0, 0, 1, 1]), np.array([1, 2, 2, 2])
    diff = tau_true[rb] - tau_true[ra]
    tau, sd, _ = time_biases(ra, rb, diff + np.array([1e-3, -1e-3, 0.0, 1e-3]), np.full(4, 1e-4), 3, "mean", None)
    np.testing.assert_allclose(tau, tau_true - tau_true.mean(), atol=3e-3)
    assert abs(tau.sum()) < 1e-12
    tau_ref, _, _ = time_biases(ra, rb, diff, np.full(4, 1e-4), 3, "reference", 2)
    np.testing.assert_allclose(tau_ref, tau_true, atol=1e-9)


def test_a_piece_is_never_less_noisy_than_its_plots():
    """A line refitted on a few plots estimates its own scatter with a couple of degrees of
    freedom; with the plots' covariances given, a piece's cross-track variance is at least theirs
    across the line (here plots without noise: the floor alone, sigma^2 (1/n + offset^2 / S))."""
    a, d = _flight(0, np.zeros(2), 0.0, noise=0.0, n=40)
    b, _ = _flight(1, np.zeros(2), 0.0, noise=0.0, n=40, t0=2.5)
    sigma = 30.0
    cov_a = np.broadcast_to(np.eye(2) * sigma**2, (a.n, 2, 2))
    cov_b = np.broadcast_to(np.eye(2) * sigma**2, (b.n, 2, 2))
    bare = pair_lines(a, b, 3.0, 5000.0, 3000.0, 10000.0)
    floored = pair_lines(a, b, 3.0, 5000.0, 3000.0, 10000.0, cov_a, cov_b)
    assert len(bare) == len(floored) >= 3
    for p, q in zip(bare, floored):
        assert p["cross_var_m2"] < 1e-6 and p["cross_m"] == q["cross_m"]  # the same offsets, other weights
        # each line's variance at the middle lies between sigma^2 / n (at its centre) and 2 sigma^2 / n
        n = min(a.n, b.n)
        assert 2 * sigma**2 / (4 * n) < q["cross_var_m2"] < 2 * 2 * sigma**2 / 4
        assert q["along_var_m2"] > 2 * sigma**2 / (4 * n)


def test_the_gradient_of_shift_differences_is_the_plane_through_the_cells_around():
    """A field whose shift difference is linear in position: the plane through the cells around
    gives its gradient exactly (a different common shift in every cell, the per-cell gauge, cancels);
    a cell whose neighbours lie on one line gets none; moving an offset to the centre is J @ offset."""
    size = 20_000.0
    J = np.array([[2e-4, -1e-4], [5e-5, 3e-4]])  # d(s_b - s_a)/d(east, north), per metre
    rng = np.random.default_rng(3)
    cells, radars, shifts = [], [], []
    for col in range(4):
        for row in range(3):
            centre = np.array([(col + 0.5) * size, (row + 0.5) * size])
            common = rng.normal(0.0, 50.0, 2)  # the gauge of this cell
            s_a = np.array([10.0, -5.0]) + common
            for r, s in ((0, s_a), (2, s_a + np.array([30.0, 40.0]) + J @ centre)):
                cells.append((col, row))
                radars.append(r)
                shifts.append(s)
    cells.append((10, 0))  # a lone column of cells: no plane
    cells.append((10, 0))
    cells.append((10, 1))
    cells.append((10, 1))
    radars += [0, 2, 0, 2]
    shifts += [np.zeros(2), np.ones(2), np.zeros(2), np.ones(2)]
    grads = difference_gradients(cells, radars, np.array(shifts), size, radius_cells=1)
    for col in range(4):
        for row in range(3):
            np.testing.assert_allclose(grads[((col, row), 0, 2)], J, atol=1e-12)
    assert ((10, 0), 0, 2) not in grads and ((10, 1), 0, 2) not in grads
    offset = np.array([[3000.0, -4000.0]])
    np.testing.assert_allclose(to_cell_centre(grads[((1, 1), 0, 2)][None], offset)[0], J @ offset[0], atol=1e-9)
