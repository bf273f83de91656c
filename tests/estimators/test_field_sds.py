"""The field's sandwich sds by encounter: scores as the gradient of the misfit, honest sds against
repetition where an encounter's samples are correlated, the probe estimate against the exact one."""

from __future__ import annotations

import numpy as np

import pipeline.estimators.field_solve as field_solve
from pipeline.estimators.cell_sets import accumulate_cell, tuple_scores
from pipeline.estimators.cross_track import accumulate_pairs, pair_scores
from pipeline.estimators.field_solve import CellSet, solve_field, unknown_positions

CELLS = [(c, r) for c in range(2) for r in range(2)]


def test_tuple_scores_are_the_gradient_of_the_cell_quadratic():
    rng = np.random.default_rng(1)
    n_tuples, m = 7, 3
    radar = np.tile(np.arange(m), n_tuples)
    tid = np.repeat(np.arange(n_tuples), m)
    z = rng.normal(0, 30, (radar.size, 2))
    L = rng.normal(0, 1, (radar.size, 2, 2))
    W = np.einsum("nij,nkj->nik", L, L) / 100 + np.eye(2) / 400
    A, b, _, _ = accumulate_cell(z, W, radar, tid, m)
    shift = rng.normal(0, 10, (m, 2))
    cluster = tid % 3  # three encounters' scores: their sum is the whole gradient
    g = tuple_scores(z, W, radar, tid, shift, cluster, 3).toarray()
    np.testing.assert_allclose(g.sum(axis=1), b - A @ shift.ravel(), rtol=1e-10, atol=1e-10)
    assert np.all(np.abs(g).sum(axis=0) > 0)


def test_pair_scores_are_the_gradient_of_the_pair_misfit():
    rng = np.random.default_rng(4)
    n, m = 9, 3
    ra = rng.integers(0, 2, n)
    rb = ra + 1
    vec = rng.normal(size=(n, 2))
    vec /= np.linalg.norm(vec, axis=1, keepdims=True)
    value, var = rng.normal(0, 10, n), rng.uniform(1, 4, n)
    shift = rng.normal(0, 5, (m, 2))
    A, b, _, _ = accumulate_pairs(ra, rb, vec, value, var, m)
    g = pair_scores(ra, rb, vec, value, var, shift, np.arange(n) % 2, 2).toarray()
    np.testing.assert_allclose(g.sum(axis=1), b - A @ shift.ravel(), rtol=1e-10, atol=1e-10)


def _correlated_tuples(rng, truth, n_enc=100, per_enc=8, noise=5.0, shared=15.0):
    """Tuples of 3 radars in 2 x 2 cells; each encounter's errors share a per-radar offset (sd
    ``shared``, 3x the white noise) over all its tuples, in whichever cells they fall: the
    correlation one smoothed track gives."""
    rows = []
    for e in range(n_enc):
        offset = rng.normal(0, shared, (3, 2))
        for j in range(per_enc):
            cell = CELLS[rng.integers(len(CELLS))]
            x = rng.uniform(-1e3, 1e3, 2)
            for i in range(3):
                rows.append((e, e * per_enc + j, cell[0], cell[1], i, *(x + truth[cell][i] + offset[i] + rng.normal(0, noise, 2))))
    a = np.array(rows)
    return (a[:, 0].astype(int), a[:, 1].astype(int), a[:, 2].astype(int), a[:, 3].astype(int), a[:, 4].astype(int),
            a[:, 5:7])


def _fit(rng, truth, noise=5.0, n_probes=8, shared=15.0, lam=1e-6):
    enc, tid, col, row, radar, z = _correlated_tuples(rng, truth, noise=noise, shared=shared)
    W = np.broadcast_to(np.eye(2) / noise**2, (radar.size, 2, 2)).copy()
    sets = []
    for c, r in CELLS:
        sel = (col == c) & (row == r)
        A, b, cc, dof = accumulate_cell(z[sel], W[sel], radar[sel], tid[sel], 3)
        sets.append(CellSet(f"{c}_{r}", c, r, (0, 1, 2), A, b, cc, (int(sel.sum()) // 3,) * 3, dof))

    def scores(shift, index):
        return tuple_scores(z, W, unknown_positions(index, col, row, radar), tid, shift, enc, int(enc.max()) + 1)

    kwargs = dict(gauge="mean", reference=None, method="fixed", fallback=lam, n_probes=n_probes)
    model = solve_field(sets, **kwargs)
    sandwich = solve_field(sets, **kwargs, scores=scores)
    true = np.array([truth[CELLS[k]][i] - truth[CELLS[k]].mean(axis=0) for k, i in model.keys])  # the mean gauge
    return model, sandwich, true


TRUTH = {cell: np.array([[30.0, 4.0 * k], [-2.0 * k, 20.0], [-10.0, 5.0]]) for k, cell in enumerate(CELLS)}


def test_sandwich_sds_are_honest_where_an_encounters_samples_are_correlated():
    rng = np.random.default_rng(3)
    z_model, z_sandwich = [], []
    for _ in range(12):
        model, sandwich, true = _fit(rng, TRUTH)
        np.testing.assert_array_equal(model.shift, sandwich.shift)  # the sds change, not the field
        assert sandwich.sd_method.startswith("sandwich by encounter (100 encounters)")
        z_model.append((model.shift - true) / model.sd)
        z_sandwich.append((sandwich.shift - true) / sandwich.sd)
    rms_model = np.sqrt(np.mean(np.concatenate(z_model) ** 2))
    rms_sandwich = np.sqrt(np.mean(np.concatenate(z_sandwich) ** 2))
    # the 8 tuples of an encounter share an offset 3x their noise, about 2 of them per cell: sds
    # from independent tuples are about sqrt(1 + 9 * 8 / 4) = 4.4x too small; the sandwich over 100
    # encounters (24 unknowns) is right within its small-sample bias (up to sqrt(100 / 76) = 1.15)
    # and the scatter of its variances (14% each from 100 encounters, over 12 repetitions) and
    # of 288 error / sd terms (4%); measured 4.6 and 0.92
    assert rms_model > 3.0
    assert 0.8 < rms_sandwich < 1.3


def test_sandwich_with_the_prior_is_the_inverse_where_samples_are_independent():
    # no shared offset: the encounters' scores scatter as the model says, so the sandwich with the
    # smoothing prior's part comes back to the posterior covariance M^-1, at a smoothing weight
    # where the prior matters (lambda = 2 on each of an unknown's two edges, against its data
    # information of 5.6 /m^2)
    ratios = []
    for k in range(6):
        model, sandwich, _ = _fit(np.random.default_rng(10 + k), TRUTH, shared=0.0, lam=2.0)
        ratios.append(sandwich.sd / model.sd)
    ratio = np.concatenate(ratios)
    # each variance from 100 encounters scatters by about sqrt(2 / 100) = 14%, its sd by 7%;
    # averaged over 6 repetitions and 24 unknowns, the mean ratio within a few % (measured 1.014),
    # each within 5 of those sds
    assert 0.9 < float(np.mean(ratio)) < 1.1
    assert np.all((ratio > 0.6) & (ratio < 1.4))


def test_probe_sandwich_agrees_with_the_exact_one(monkeypatch):
    exact = _fit(np.random.default_rng(5), TRUTH, n_probes=400)[1]
    monkeypatch.setattr(field_solve, "EXACT_DIAGONAL_MAX", 10)  # 24 unknowns: the probe estimates
    probed = _fit(np.random.default_rng(5), TRUTH, n_probes=400)[1]
    np.testing.assert_array_equal(exact.shift, probed.shift)
    # each variance from 400 +-1 probes: relative sd at most sqrt(2 / 400) = 7%, so the sds within
    # 4 of those (halved by the square root) over 24 entries
    np.testing.assert_allclose(probed.sd, exact.sd, rtol=0.15)


def test_the_estimators_scores_sum_to_the_gradient_of_the_assembled_system():
    """The nonparametric and time-robust score builders map each sample to its (cell, radar)
    unknown: summed over the encounters, their scores are b - D s of the assembled stage 2."""
    import polars as pl

    from pipeline.estimators.field_solve import _assemble
    from pipeline.estimators.nonparametric import _tuple_scores, cells_part
    from pipeline.estimators.time_robust import _pair_scores, cross_sets_part

    rng = np.random.default_rng(8)
    radars = ("A", "B", "C")
    rows = []
    for e in range(12):
        for epoch in range(6):
            col, row = CELLS[rng.integers(len(CELLS))]
            for i in rng.permutation(3)[: rng.integers(2, 4)]:
                w = rng.uniform(0.5, 2.0, 2)
                rows.append({"encounter_id": f"e{e}", "epoch_s": float(epoch), "radar": radars[i], "radar_idx": int(i),
                             "cell_col": col, "cell_row": row, "cell": f"c{col}_{row}", "height_m": 9000.0,
                             "east_m": rng.normal(0, 30), "north_m": rng.normal(0, 30),
                             "w_ee": w[0], "w_en": 0.1, "w_nn": w[1]})
    tuples = pl.DataFrame(rows)
    pairs = pl.DataFrame([{
        "encounter_id": f"e{k % 7}", "segment_a": k, "segment_b": 100 + k, "radar_a": radars[k % 2],
        "radar_b": radars[k % 2 + 1], "normal_east": np.cos(k), "normal_north": np.sin(k), "cross_m": rng.normal(0, 20),
        "cross_var_m2": rng.uniform(1, 4), "along_m": rng.normal(0, 20), "along_var_m2": rng.uniform(1, 4),
        "direction_east": -np.sin(k), "direction_north": np.cos(k), "speed_mps": 200.0, "height_m": 9000.0,
        "cell_col": CELLS[k % 4][0], "cell_row": CELLS[k % 4][1], "cell": f"c{CELLS[k % 4][0]}_{CELLS[k % 4][1]}",
    } for k in range(40)])
    tau, tau_sd = np.array([0.5, -0.2, 0.0]), np.full(3, 0.01)
    # within-cell gradients of the shift differences (per metre, on 1 km cells): the tuples and
    # pieces moved to their cells' centres, in the quadratics and in the scores alike
    gradients = {((c, r), a, b): rng.normal(0, 0.05, (2, 2)) for c, r in CELLS for a in range(3) for b in range(a + 1, 3)}
    pairs = pairs.with_columns(middle_east_m=pl.Series(rng.uniform(0, 2000, 40)),
                               middle_north_m=pl.Series(rng.uniform(0, 2000, 40)))
    for cell_rows, scores in (
        (cells_part(tuples.to_arrow(), 3), _tuple_scores(tuples, radars)),
        (cells_part(tuples.to_arrow(), 3, gradients, 1000.0), _tuple_scores(tuples, radars, gradients, 1000.0)),
        (cross_sets_part(pairs.to_arrow(), radars, tau, tau_sd), _pair_scores(pairs, radars, tau, tau_sd)),
        (cross_sets_part(pairs.to_arrow(), radars, tau, tau_sd, gradients, 1000.0),
         _pair_scores(pairs, radars, tau, tau_sd, gradients, 1000.0)),
    ):
        sets = [CellSet(r["cell"], r["cell_col"], r["cell_row"], tuple(r["radar_idx"]),
                        np.array(r["a"]).reshape(2 * len(r["radar_idx"]), -1), np.array(r["b"]), r["c"],
                        tuple(r["n_by_radar"]), r["dof"]) for r in cell_rows]
        keys, data, _, _, rhs, _, _ = _assemble(sets, "mean", None)
        shift = rng.normal(0, 10, (len(keys), 2))
        index = {(sets[k].col, sets[k].row, r): i for i, (k, r) in enumerate(keys)}
        g = scores(shift, index)
        assert g.shape[1] > 1  # more than one encounter
        np.testing.assert_allclose(np.asarray(g.sum(axis=1)).ravel(), rhs - data @ shift.ravel(), rtol=1e-9, atol=1e-9)
