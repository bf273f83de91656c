"""The split stage 2 (radars' constants plus a smooth residual): the constants' map against the exact
geometry, thin cells that keep the constant part, and sandwich sds coherent with the new unknowns."""

from __future__ import annotations

import numpy as np

from pipeline import geometry
from pipeline.estimators.cell_sets import accumulate_cell, tuple_scores
from pipeline.estimators.field_solve import CellSet, solve_field, unknown_positions
from pipeline.estimators.measurement import NetworkGeometry, constant_shift_map, local_view
from pipeline.sites import Site


def test_constant_shift_map_moves_the_position_by_the_bias_seen_from_the_radar():
    frame = geometry.Frame(57.0, 60.0, 0.0)
    sites = [Site("A", 56.9, 59.3, 310.0, 6.0, 40.0, 0.05), Site("B", 57.7, 60.9, 250.0, 4.8, 55.0, 0.07)]
    geom = NetworkGeometry.from_sites(sites, frame)
    rng = np.random.default_rng(3)
    east, north = rng.uniform(-120e3, 120e3, (2, 12))
    height = rng.uniform(3000, 11000, 12)
    radar = rng.integers(0, 2, 12)
    view = local_view(geom, frame, radar, east, north, height)
    P = constant_shift_map(view, ("range", "gain", "azimuth"))
    # each constant alone, moved along its column at the same height: the exact geometry's range and
    # azimuth change by the bias (10 m; 500 ppm of the range; 0.05 deg), up to second order (a move
    # of at most ~150 m at >= 20 km: below 0.6 m in range and 5e-4 deg in azimuth)
    for j, bias in enumerate((10.0, 500.0, 0.05)):
        moved_e, moved_n = east + bias * P[:, 0, j], north + bias * P[:, 1, j]
        for k, site in enumerate(sites):
            sel = radar == k
            r0, a0, _ = geometry.ecef_to_plot(site.frame.origin_ecef, site.frame.rotation,
                                              geometry.horizontal_to_ecef(frame, east[sel], north[sel], height[sel]))
            r1, a1, _ = geometry.ecef_to_plot(site.frame.origin_ecef, site.frame.rotation,
                                              geometry.horizontal_to_ecef(frame, moved_e[sel], moved_n[sel], height[sel]))
            want_r = {0: 10.0, 1: view.range_m[sel] * 500e-6, 2: 0.0}[j]
            want_a = 0.05 if j == 2 else 0.0
            np.testing.assert_allclose(r1 - r0, want_r, atol=0.6)
            np.testing.assert_allclose(geometry.wrap_difference_deg(a1 - a0), want_a, atol=5e-4)


CELL_M = 20e3
SITES = np.array([[-30e3, -20e3], [170e3, 10e3], [70e3, 170e3]])
RANGE_BIAS = np.array([120.0, -80.0, 40.0])
AZIMUTH_BIAS = np.array([0.10, -0.06, 0.04])
THIN = {(0, 0), (6, 6), (0, 6), (6, 0), (3, 3), (2, 5), (5, 2), (1, 3)}


def _planar_map(col: int, row: int, radar: int) -> np.ndarray:
    """(2, 2): a flat-earth radar's view of a cell centre: a metre of range bias moves the position a
    metre away from the radar, a degree of azimuth bias range x pi / 180 clockwise."""
    d = (np.array([col, row]) + 0.5) * CELL_M - SITES[radar]
    rho = np.hypot(*d)
    az = np.arctan2(d[0], d[1])
    return np.stack([[np.sin(az), np.cos(az)], rho * np.pi / 180 * np.array([np.cos(az), -np.sin(az)])], axis=1)


def _constant_bias_sets(seed: int, n: int = 7):
    """Cells of constant range and azimuth biases, their quadratics from tuples of white noise (15 m):
    40 tuples per cell, but in the THIN cells 3 tuples that see east to 15 m and north to 3 km
    only; radar 2 absent from the bottom row (the mean over a cell's radars jumps there)."""
    rng = np.random.default_rng(seed)
    sets, truth = [], {}
    for col in range(n):
        for row in range(n):
            radars = (0, 1) if row == 0 else (0, 1, 2)
            maps = np.stack([_planar_map(col, row, i) for i in radars])
            shift = np.einsum("ijt,it->ij", maps, np.stack([RANGE_BIAS, AZIMUTH_BIAS], axis=1)[list(radars)])
            thin = (col, row) in THIN
            tuples, sd = (3, np.array([15.0, 3000.0])) if thin else (40, np.array([15.0, 15.0]))
            local = np.tile(np.arange(len(radars)), tuples)
            tid = np.repeat(np.arange(tuples), len(radars))
            x = rng.uniform(-1e4, 1e4, (tuples, 2))
            W = np.broadcast_to(np.diag(1.0 / sd**2), (local.size, 2, 2)).copy()
            z = x[tid] + shift[local] + rng.normal(0.0, 1.0, (local.size, 2)) * sd
            A, b, c, dof = accumulate_cell(z, W, local, tid, len(radars))
            sets.append(CellSet(f"{col}_{row}", col, row, radars, A, b, c, (tuples,) * len(radars), dof, maps))
            truth[(col, row)] = shift - shift.mean(axis=0)  # in the mean gauge
    return sets, truth


def test_split_solve_keeps_the_constant_shift_in_thin_cells_where_the_plain_solve_is_pulled_away():
    sets, truth = _constant_bias_sets(seed=4)
    kwargs = dict(gauge="mean", reference=None, method="discrepancy", fallback=1e-3, n_probes=8)
    split = solve_field(sets, **kwargs, common_constants=(1,))  # a common azimuth bias: a rotation, unseen
    plain = solve_field([CellSet(*(getattr(cs, f) for f in ("cell", "col", "row", "radars", "A", "b", "c", "n_by_radar",
                                                            "dof"))) for cs in sets], **kwargs)
    assert plain.constants is None and split.constants.shape == (3, 2)
    errors = {}
    for name, sol in (("split", split), ("plain", plain)):
        err, sd, thin = [], [], []
        for (k, i), s, d in zip(sol.keys, sol.shift, sol.sd):
            cs = sets[k]
            err.append(s - truth[(cs.col, cs.row)][cs.radars.index(i)])
            sd.append(d)
            thin.append((cs.col, cs.row) in THIN)
        errors[name] = (np.array(err), np.array(sd), np.array(thin))
        # the gauge holds: the shifts of every cell's radars sum to zero (the plain solve's stiff
        # penalty leaves ~1e-3 m; the split's common shifts take what it would resist)
        by_cell = {}
        for (k, _), s in zip(sol.keys, sol.shift):
            by_cell[k] = by_cell.get(k, 0.0) + s
        assert max(np.abs(v).max() for v in by_cell.values()) < (1e-6 if name == "split" else 1e-2)
    err, sd, thin = errors["split"]
    plain_err = errors["plain"][0]
    rms = lambda e: float(np.sqrt(np.mean(e**2)))  # noqa: E731
    # north in the thin cells: 3 tuples at 3 km see nothing of it, so the plain solve takes it from
    # the neighbours (a field rotating by metres per cell, pulled toward its neighbours' mean, and
    # toward the inside at the edges), the split one from the constants of 41 well-supported cells
    # (their sds ~1 m). Honest sds in the thin cells: within 4 of them.
    assert rms(err[thin, 1]) < 3.0, rms(err[thin, 1])
    assert rms(plain_err[thin, 1]) > 3 * rms(err[thin, 1]), (rms(plain_err[thin, 1]), rms(err[thin, 1]))
    assert np.all(np.abs(err[thin]) < 4 * sd[thin])
    # and no worse than the plain solve where support is good (each cell's ~2.4 m of noise)
    assert rms(err[~thin]) < 1.1 * rms(plain_err[~thin]) and rms(err[~thin]) < 4.0
    # the constants themselves, within 4 of their sds, which are small: the range biases absolute
    # (seen from three sites), the azimuth biases relative to their mean (the gauge)
    truth_c = np.stack([RANGE_BIAS, AZIMUTH_BIAS - AZIMUTH_BIAS.mean()], axis=1)
    np.testing.assert_allclose(split.constants[:, 1].sum(), 0.0, atol=1e-6)
    assert np.all(np.abs(split.constants - truth_c) < 4 * split.constants_sd), (split.constants, split.constants_sd)
    assert np.all(split.constants_sd < [3.0, 0.003]), split.constants_sd
    # without that gauge, the common azimuth bias is held by the ridge alone (its sd is the ridge's
    # prior, degrees), and the shifts are the same
    free = solve_field(sets, gauge="mean", reference=None, method="fixed", fallback=split.lam, n_probes=8)
    assert np.all(free.constants_sd[:, 1] > 0.1)
    np.testing.assert_allclose(free.shift, split.shift, atol=1e-3)


def _correlated_split_sets(rng, shared: float, noise: float = 5.0):
    """2 x 2 cells of 3 radars with random shift maps; 100 encounters of 8 tuples each, every
    encounter's errors sharing a per-radar offset of sd ``shared`` (the correlation one smoothed
    track gives), and scores by encounter for the sandwich."""
    cells = [(c, r) for c in range(2) for r in range(2)]
    maps = {cell: rng.normal(0, 1, (3, 2, 2)) * [1.0, 300.0] for cell in cells}
    const = np.array([[20.0, 0.05], [-10.0, -0.02], [5.0, 0.03]])
    rows = []
    for e in range(100):
        offset = rng.normal(0, shared, (3, 2))
        for j in range(8):
            cell = cells[rng.integers(4)]
            x = rng.uniform(-1e3, 1e3, 2)
            shift = np.einsum("ijt,it->ij", maps[cell], const) + 3.0 * cell[0]
            for i in range(3):
                rows.append((e, e * 8 + j, *cell, i, *(x + shift[i] + offset[i] + rng.normal(0, noise, 2))))
    a = np.array(rows)
    enc, tid, col, row, radar = (a[:, k].astype(int) for k in range(5))
    z = a[:, 5:7]
    W = np.broadcast_to(np.eye(2) / noise**2, (radar.size, 2, 2)).copy()
    sets = []
    for c, r in cells:
        sel = (col == c) & (row == r)
        A, b, cc, dof = accumulate_cell(z[sel], W[sel], radar[sel], tid[sel], 3)
        sets.append(CellSet(f"{c}_{r}", c, r, (0, 1, 2), A, b, cc, (int(sel.sum()) // 3,) * 3, dof, maps[(c, r)]))

    def scores(shift, index):
        return tuple_scores(z, W, unknown_positions(index, col, row, radar), tid, shift, enc, int(enc.max()) + 1)

    return sets, scores


def test_split_sandwich_with_the_prior_is_the_inverse_where_samples_are_independent():
    # with the split, the sandwich's prior part is lambda E' L E over the shifts, the cells' common
    # shifts and the constants: where the encounters' samples are independent it comes back to the
    # posterior covariance M^-1 (as the plain one does, test_field_sds), at a weight where the prior
    # matters; a prior part on the wrong unknowns would not
    ratios = []
    for k in range(4):
        sets, scores = _correlated_split_sets(np.random.default_rng(20 + k), shared=0.0)
        kwargs = dict(gauge="mean", reference=None, method="fixed", fallback=2.0, n_probes=8)
        # the prior's part at lambda itself (not the scale the residual shows: a test of its own, below)
        model, sandwich = solve_field(sets, **kwargs), solve_field(sets, **kwargs, scores=scores, prior_scale=False)
        assert np.all(np.isfinite(sandwich.constants_sd))
        np.testing.assert_array_equal(model.shift, sandwich.shift)
        assert "split" in sandwich.sd_method
        ratios.append(sandwich.sd / model.sd)
    ratio = np.concatenate(ratios)
    # each variance from 100 encounters scatters by ~14%, its sd by 7%: the mean of 96 within a few %
    assert 0.9 < float(np.mean(ratio)) < 1.1
    assert np.all((ratio > 0.6) & (ratio < 1.4))


def _rough_residual_sets(seed: int, lam_prior: float, n: int = 12, tuples: int = 20, noise: float = 15.0):
    """Cells of the planar radars' constant biases plus a residual per radar and coordinate drawn from
    the roughness prior of precision ``lam_prior`` (``lam_prior |u_k - u_l|^2`` over neighbouring
    cells, a Gaussian Markov field on the grid's Laplacian, its constant mode left out), seen by
    ``tuples`` independent tuples of white noise per cell (each its own encounter); truth in the mean
    gauge and the scores for the sandwich."""
    rng = np.random.default_rng(seed)
    cells = [(c, r) for c in range(n) for r in range(n)]
    lap = np.zeros((len(cells), len(cells)))
    for k, (c, r) in enumerate(cells):
        for l, (c2, r2) in enumerate(cells):
            if abs(c - c2) + abs(r - r2) == 1:
                lap[k, l], lap[k, k] = -1.0, lap[k, k] + 1.0
    w, v = np.linalg.eigh(lam_prior * lap)
    draw = v[:, 1:] @ (rng.normal(size=(len(cells) - 1, 6)) / np.sqrt(w[1:, None]))  # (cells, radar x coordinate)
    residual = draw.reshape(len(cells), 3, 2)
    rows, sets, truth = [], [], {}
    for k, (col, row) in enumerate(cells):
        maps = np.stack([_planar_map(col, row, i) for i in range(3)])
        shift = np.einsum("ijt,it->ij", maps, np.stack([RANGE_BIAS, AZIMUTH_BIAS], axis=1)) + residual[k]
        local = np.tile(np.arange(3), tuples)
        tid = np.repeat(np.arange(tuples), 3) + k * tuples
        x = rng.uniform(-1e4, 1e4, (tuples, 2))
        z = x[tid - k * tuples] + shift[local] + rng.normal(0.0, noise, (local.size, 2))
        W = np.broadcast_to(np.eye(2) / noise**2, (local.size, 2, 2)).copy()
        A, b, c, dof = accumulate_cell(z, W, local, tid - k * tuples, 3)
        sets.append(CellSet(f"{col}_{row}", col, row, (0, 1, 2), A, b, c, (tuples,) * 3, dof, maps))
        truth[(col, row)] = shift - shift.mean(axis=0)
        rows.append((z, W, np.full(local.size, col), np.full(local.size, row), local, tid))
    z, W, col, row, radar, tid = (np.concatenate(x) for x in zip(*rows))

    def scores(shift, index):
        return tuple_scores(z, W, unknown_positions(index, col, row, radar), tid, shift, tid, int(tid.max()) + 1)

    return sets, truth, scores


def test_split_sds_take_the_prior_scale_the_residual_shows_where_lambda_oversmooths():
    # a residual of edge differences ~1/sqrt(lam_p) = 3 m against cells seen to ~2 m each, solved at
    # 10 lam_p (as GCV's weight for the split was 3-8 times what the field's roughness shows): the
    # bias of the over-smoothed residual is in the sds only through the prior's part, which at the
    # solve's lambda says the residual is 10 times smoother than it is. The scale estimated by EM's
    # fixed point (the marginal likelihood's lam_p, from ~400 visible roughness directions: a
    # precision within ~10 %, the EM step's trace by 48 probes within a few % more) puts it back:
    # RMS of error / sd within 0.8-1.25 over the 432 keys x 2 coordinates (the RMS of 864 unit
    # normals scatters by ~2.4 %, the cells' errors being correlated by the smoothing, several times
    # that), where the prior's part at lambda alone leaves it above 1.3.
    lam_p = 1.0 / 9.0
    for seed in (1, 2):
        sets, truth, scores = _rough_residual_sets(seed, lam_p)
        kwargs = dict(gauge="mean", reference=None, method="fixed", fallback=10 * lam_p, n_probes=48, scores=scores,
                      common_constants=(1,))
        scaled, fixed = solve_field(sets, **kwargs), solve_field(sets, **kwargs, prior_scale=False)
        np.testing.assert_array_equal(scaled.shift, fixed.shift)
        assert fixed.prior_scale == 1.0 and "prior's part scaled" in scaled.sd_method
        assert 5.0 < scaled.prior_scale < 20.0, scaled.prior_scale
        err = np.array([s - truth[(sets[k].col, sets[k].row)][sets[k].radars.index(i)]
                        for (k, i), s in zip(scaled.keys, scaled.shift)])
        z_scaled = float(np.sqrt(np.mean((err / scaled.sd) ** 2)))
        z_fixed = float(np.sqrt(np.mean((err / fixed.sd) ** 2)))
        assert 0.8 < z_scaled < 1.25 and z_fixed > 1.3, (seed, z_scaled, z_fixed, scaled.prior_scale)


def test_split_factor_in_the_residual_is_the_split_system_and_costs_the_plain_factorisation():
    # the split's system is factorised in (u, t, c), the cells' common shifts eliminated first
    # (``_Reparametrised``): its solve must be M_y^-1 of the (s, t, c) system to rounding (against a
    # direct sparse solve of M_y; the stiff gauge costs some digits, so 1e-8 of the largest), and the
    # sparse block's factors must have exactly the plain system's entries (the same pattern: the
    # common shifts fill nothing outside the cells' cliques).
    import scipy.sparse as sp
    from scipy.sparse.linalg import spsolve

    from pipeline.estimators import field_solve as fs

    sets, _, _ = _rough_residual_sets(1, 1.0 / 9.0)
    lam = 1.0
    keys, data, lap, gauge_m, ridge, rhs, scale, edges = fs._assemble_parts(sets, "mean", None)
    incidence = fs._edge_incidence(edges, 2 * len(keys))
    data_y, lap_diagonal, fixed_diagonal, rhs_y, incidence_y, columns, E, common_m = fs._split_system(
        sets, keys, data, gauge_m + ridge, rhs, scale, incidence, (1,))
    # the (s, t, c) system by its definition (``_split_system``)
    n_s, n = E.shape
    pad = sp.csr_matrix((n - n_s, n - n_s))
    lap_y = incidence_y @ incidence_y.T
    ridge_rest = E.T @ E - sp.block_diag([sp.identity(n_s), pad])
    fixed_y = sp.block_diag([gauge_m + ridge, pad]) + ridge_rest * (1e-9 * scale) + common_m
    np.testing.assert_allclose(lap_diagonal, lap_y.diagonal(), rtol=1e-12)
    np.testing.assert_allclose(fixed_diagonal, fixed_y.diagonal(), rtol=1e-12)
    data_z, lap_z, fixed_z, S = fs._split_reparametrised(E, data, lap, gauge_m, ridge, common_m)
    t_cols = np.arange(2 * len(keys), 2 * len(keys) + 2 * len(sets))
    factor = fs._Reparametrised(data_z + lap_z * lam + fixed_z, S, t_cols, len(columns))
    # right-hand sides as the estimator's: its own, the roughness probes B_y w, scores on the shifts
    rng = np.random.default_rng(0)
    on_shifts = np.zeros((rhs_y.size, 2))
    on_shifts[:n_s] = rng.normal(size=(n_s, 2))
    b = np.column_stack([rhs_y, incidence_y @ rng.choice([-1.0, 1.0], size=(incidence_y.shape[1], 2)), on_shifts])
    direct = spsolve(sp.csc_matrix(data_y + lap_y * lam + fixed_y), b)
    # the shifts and the constants (the cells' common shifts are not published: their mean over all the
    # cells is the direction the ridge holds, rounding-amplified in either solve)
    x = factor.solve(b)
    rows = np.r_[0:n_s, n_s + 2 * len(sets):rhs_y.size]
    err, size = np.abs(x[rows] - direct[rows]).max(axis=0), np.abs(direct[rows]).max(axis=0)
    assert np.all(err <= 1e-8 * size), err / size
    plain = fs._factorise(data + lap * lam + gauge_m + ridge, 0)
    reduced = factor.lu.lu.lu
    assert reduced.L.nnz + reduced.U.nnz == plain.lu.L.nnz + plain.lu.U.nnz


def test_split_prior_scale_by_lanczos_is_the_factorised_fixed_point(monkeypatch):
    # kappa from the factor at lambda alone (Lanczos on K = M^-1 L, Gauss quadrature for every lambda_p)
    # is the fixed point the secant finds by factorising at each lambda_p, with the same probes: within
    # the secant's own tolerance (0.01 decades, 2.3 %), at a solve's lambda 10x and 0.1x lambda_p
    # (kappa near 10 and near 0.1); the shifts identical.
    from pipeline.estimators import field_solve as fs

    lam_p = 1.0 / 9.0
    sets, _, scores = _rough_residual_sets(1, lam_p)
    for lam in (10 * lam_p, 0.1 * lam_p):
        kwargs = dict(gauge="mean", reference=None, method="fixed", fallback=lam, n_probes=48, scores=scores,
                      common_constants=(1,))
        by_lanczos = solve_field(sets, **kwargs)
        with monkeypatch.context() as m:
            m.setattr(fs, "_prior_precision_lanczos", lambda *a, **k: None)
            by_secant = solve_field(sets, **kwargs)
        np.testing.assert_array_equal(by_lanczos.shift, by_secant.shift)
        assert abs(np.log10(by_lanczos.prior_scale / by_secant.prior_scale)) < 0.01, (
            lam, by_lanczos.prior_scale, by_secant.prior_scale)
