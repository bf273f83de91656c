"""Nonparametric maths against brute force: polyline covariance, eliminated tuples, the field solve."""

from __future__ import annotations

import numpy as np

from pipeline.estimators.cell_sets import accumulate_cell, set_dimension
from pipeline.estimators.trajectory import smooth_polyline, smooth_spline
from pipeline.estimators.field_solve import CellSet, solve_field


def test_polyline_recovers_a_line_and_its_covariance_matches_dense():
    rng = np.random.default_rng(0)
    t = np.sort(rng.uniform(0, 300, 60))
    truth = np.stack([100 + 200 * t, -50 + 150 * t], axis=1)
    sd = 30.0
    info = np.broadcast_to(np.eye(2) / sd**2, (t.size, 2, 2)).copy()
    xy = truth + rng.normal(0, sd, truth.shape)
    epochs = np.array([20.0, 150.0, 280.0])
    z, W = smooth_polyline(t, xy, info, epochs, knot_s=30.0, sigma_acc=3.0)
    # dense reference: the same hat basis and penalty, normal matrix inverted in full
    k = int(np.ceil((t.max() - t.min()) / 30.0))
    h = (t.max() - t.min()) / k
    def basis(tt):
        u = (tt - t.min()) / h
        i = np.clip(np.floor(u), 0, k - 1).astype(int)
        f = np.clip(u - i, 0, 1)
        B = np.zeros((tt.size, k + 1))
        B[np.arange(tt.size), i] = 1 - f
        B[np.arange(tt.size), i + 1] += f
        return B
    B = basis(t)
    D = np.zeros((k - 1, k + 1))
    for j in range(k - 1):
        D[j, j : j + 3] = [1, -2, 1]
    N = B.T @ B / sd**2 + D.T @ D / (h * h * 3.0) ** 2
    N_inv = np.linalg.inv(N)
    Be = basis(epochs)
    cov_dense = Be @ N_inv @ Be.T  # per coordinate (east and north are independent here)
    np.testing.assert_allclose(np.linalg.inv(W)[:, 0, 0], np.diag(cov_dense), rtol=1e-6)
    np.testing.assert_allclose(np.linalg.inv(W)[:, 1, 1], np.diag(cov_dense), rtol=1e-6)
    coef = N_inv @ (B.T @ xy / sd**2)
    np.testing.assert_allclose(z, Be @ coef, atol=1e-6)
    # and it is near the truth: within 4 of its own sd
    true_e = np.stack([100 + 200 * epochs, -50 + 150 * epochs], axis=1)
    assert np.all(np.abs(z - true_e) < 4 * np.sqrt(np.diag(cov_dense))[:, None])


def test_tuple_elimination_matches_brute_force_minimisation():
    rng = np.random.default_rng(1)
    m = 3
    z = rng.normal(0, 100, (6, 2))
    L = rng.normal(0, 1, (6, 2, 2))
    W = np.einsum("nij,nkj->nik", L, L) + 0.1 * np.eye(2)
    radar = np.array([0, 1, 2, 0, 2, 1])
    tuple_id = np.array([0, 0, 0, 1, 1, 1])
    A, b, c, dof = accumulate_cell(z, W, radar, tuple_id, m)
    assert dof == 8.0
    s = rng.normal(0, 10, 2 * m)
    q = s @ A @ s - 2 * b @ s + c
    brute = 0.0
    for t in (0, 1):
        rows = np.nonzero(tuple_id == t)[0]
        # min over x of sum (z - x - s)' W (z - x - s): x = (sum W)^-1 sum W (z - s)
        u = [z[r] - s[2 * radar[r] : 2 * radar[r] + 2] for r in rows]
        x = np.linalg.solve(W[rows].sum(0), sum(W[r] @ ui for r, ui in zip(rows, u)))
        brute += sum((ui - x) @ W[r] @ (ui - x) for r, ui in zip(rows, u))
    assert np.isclose(q, brute, rtol=1e-10)
    # a common shift of all radars changes nothing: the uncertainty set has dimension 2
    common = np.tile([5.0, -3.0], m)
    assert np.isclose((s + common) @ A @ (s + common) - 2 * b @ (s + common), s @ A @ s - 2 * b @ s)
    assert set_dimension(A) == 2


def _grid_sets(true_shift, n=6, tuples=30, seed=2):
    """Cells whose tuples are exact measurements (truth + shift + noise) of 3 radars."""
    rng = np.random.default_rng(seed)
    sets = []
    for col in range(n):
        for row in range(n):
            radar = np.tile(np.arange(3), tuples)
            tid = np.repeat(np.arange(tuples), 3)
            x = rng.uniform(0, 1000, (tuples, 2))
            W = np.broadcast_to(np.eye(2) / 20.0**2, (radar.size, 2, 2)).copy()
            z = x[tid] + true_shift(col, row)[radar] + rng.normal(0, 20.0, (radar.size, 2))
            A, b, c, dof = accumulate_cell(z, W, radar, tid, 3)
            sets.append(CellSet(f"{col}_{row}", col, row, (0, 1, 2), A, b, c, (tuples,) * 3, dof))
    return sets


def test_field_solve_recovers_relative_shifts_and_keeps_the_gauge():
    base = np.array([[100.0, -40.0], [-30.0, 80.0], [10.0, 10.0]])
    sets = _grid_sets(lambda col, row: base + np.array([[2.0 * col, 0.0], [0.0, -1.0 * row], [0.0, 0.0]]))
    sol = solve_field(sets, gauge="mean", reference=None, method="discrepancy", fallback=1e-3, n_probes=64)
    assert sol.method.startswith("discrepancy principle")
    shift = sol.shift.reshape(len(sets), 3, 2)
    np.testing.assert_allclose(shift.sum(axis=1), 0.0, atol=1e-3)  # the mean gauge in every cell
    for k, cs in enumerate(sets):
        true = base + np.array([[2.0 * cs.col, 0.0], [0.0, -1.0 * cs.row], [0.0, 0.0]])
        rel_true = true - true.mean(axis=0)
        # noise per cell: 20 m over 30 tuples -> ~4 m; smoothing bias of a 2 m/cell gradient is small
        assert np.max(np.abs(shift[k] - rel_true)) < 15.0
    sd = sol.sd.reshape(len(sets), 3, 2)
    assert np.all((sd > 0.5) & (sd < 10.0))
    ref = solve_field(sets, gauge="reference", reference=2, method="fixed", fallback=sol.lam, n_probes=8)
    np.testing.assert_allclose(ref.shift.reshape(len(sets), 3, 2)[:, 2], 0.0, atol=1e-3)
    np.testing.assert_allclose(ref.shift.reshape(len(sets), 3, 2)[:, 0] - ref.shift.reshape(len(sets), 3, 2)[:, 1],
                               shift[:, 0] - shift[:, 1], atol=0.05)


def test_cubic_smoother_matches_dense_and_follows_a_turn():

    rng = np.random.default_rng(4)
    t = np.sort(rng.uniform(0, 240, 60))
    omega, radius = np.radians(2.0), 6000.0  # a 2 deg/s turn at 209 m/s
    truth = lambda tt: np.stack([radius * np.sin(omega * tt), radius * (1 - np.cos(omega * tt))], axis=1)  # noqa: E731
    sd = 5.0
    A = rng.normal(size=(t.size, 2, 2))
    info = np.einsum("pij,pkj->pik", A, A) / sd**2 + np.eye(2) / sd**2
    xy = truth(t)
    epochs = np.array([30.0, 120.0, 210.0])
    z_cubic, W_cubic = smooth_spline(t, xy, info, epochs, 24.0, 3.0)
    z_poly, _ = smooth_polyline(t, xy, info, epochs, 24.0, 3.0)
    err_cubic = np.abs(z_cubic - truth(epochs)).max()
    err_poly = np.abs(z_poly - truth(epochs)).max()
    # noise-free, so only the approximation error: for a cubic spline about h^4 |x4| / 384 = h^4 v w^3 / 384
    bound = 24.0**4 * radius * omega * omega**3 / 384
    assert err_cubic < bound and err_poly > 5 * err_cubic, (err_cubic, err_poly, bound)
    # covariance: positive definite, and no larger than one plot's alone
    cov = np.linalg.inv(W_cubic)
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    assert np.all(np.diagonal(cov, axis1=1, axis2=2) < np.diagonal(np.linalg.inv(info), axis1=1, axis2=2).max())


def test_compiled_cubic_smoother_equals_the_numpy_one():
    """encounter_kernels.smooth_spline (the nonparametric tuples' and the report's smoother) against
    the numpy code it replaces: the same sums in another order, so 1e-9 relative is far above
    their ~1e-14 difference and far below what a wrong index or term would give."""
    rng = np.random.default_rng(11)
    for n in (8, 60, 400):
        t = np.sort(rng.uniform(0, 1200, n))
        xy = np.c_[200 * t + rng.normal(0, 50, n), 3e4 + 20 * t + 0.01 * t**2 + rng.normal(0, 50, n)]
        A = rng.normal(size=(n, 2, 2))
        info = np.einsum("pij,pkj->pik", A, A) / 2500 + np.eye(2) * 1e-4
        epochs = np.sort(rng.uniform(t.min(), t.max(), 25))
        z0, W0 = smooth_spline(t, xy, info, epochs, 60.0, 0.5, compiled=False)
        z1, W1 = smooth_spline(t, xy, info, epochs, 60.0, 0.5, compiled=True)
        assert np.abs(z1 - z0).max() <= 1e-9 * np.abs(z0).max()
        assert np.abs(W1 - W0).max() <= 1e-9 * np.abs(W0).max()


def test_assembled_data_and_gauge_terms_are_the_cells_quadratics():
    """``_assemble`` (cells placed together by their number of radars) against the plain sum, cell by
    cell, of each quadratic and gauge clique, on cells with 1 to 4 of 5 radars: exactly equal (no two
    cells share an entry, so no sum is reordered)."""
    from pipeline.estimators.field_solve import _assemble

    rng = np.random.default_rng(11)
    sets = []
    for col in range(4):
        for row in range(3):
            radars = tuple(sorted(rng.choice(5, size=rng.integers(1, 5), replace=False).tolist()))
            q = 2 * len(radars)
            a = rng.normal(size=(q, q))
            sets.append(CellSet(f"{col}_{row}", col, row, radars, a @ a.T + np.eye(q), rng.normal(size=q), 1.0,
                                (3,) * len(radars), float(q)))
    for gauge, reference in (("mean", None), ("reference", 2)):
        keys, data, _, fixed, rhs, scale, _ = _assemble(sets, gauge, reference)
        n = 2 * len(keys)
        pair = {key: i for i, key in enumerate(keys)}
        d_expected, g_expected, r_expected = np.zeros((n, n)), np.zeros((n, n)), np.zeros(n)
        for k, cs in enumerate(sets):
            idx = np.array([2 * pair[(k, r)] + d for r in cs.radars for d in (0, 1)])
            d_expected[np.ix_(idx, idx)] += cs.A
            r_expected[idx] += cs.b
            members = [reference] if gauge == "reference" and reference in cs.radars else list(cs.radars)
            for d in (0, 1):
                m = np.array([2 * pair[(k, r)] + d for r in members])
                g_expected[np.ix_(m, m)] += 1.0
        assert scale == np.median(np.concatenate([np.diag(cs.A) for cs in sets]))
        np.testing.assert_array_equal(data.toarray(), d_expected)
        np.testing.assert_array_equal(rhs, r_expected)
        np.testing.assert_array_equal(fixed.toarray(), g_expected * (1e4 * scale) + np.eye(n) * (1e-9 * scale))
        if gauge == "reference":  # the reference's cells hold one unknown pair per coordinate, the others all
            assert g_expected.sum() < sum(2 * len(cs.radars) ** 2 for cs in sets)
