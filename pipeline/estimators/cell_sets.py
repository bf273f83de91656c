"""Nonparametric stage 1: artificial simultaneous measurements and per-cell uncertainty sets.

Each radar's track in an encounter is smoothed by a polyline in time (piecewise-linear
weighted least squares, each plot weighted by the inverse of its position covariance
from the radar's range and azimuth sigmas). The polylines of the radars are evaluated
at the encounter's common epochs (``sql/epochs.sql``), with the covariance of each
smoothed position. A tuple ``{z_i}`` of one epoch falls into the cell of its mean.

For a tuple, the true position ``x`` is free; eliminating it from
``sum_i (z_i - x - s_i)' W_i (z_i - x - s_i)`` leaves ``(z - s)' P (z - s)`` with
``P = blockdiag(W_i) - [W_i]' (sum W)^-1 [W_j]``. Summed over the tuples of a cell:
``q(s) = s' A s - 2 b' s + c`` with ``A = sum P``, ``b = sum P z``, ``c = sum z' P z``.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import solveh_banded

from pipeline.estimators.measurement import NetworkGeometry, PlotPoints, predict

POLY_BAND = 4  # interleaved east/north: second differences span 3 knots, 4 unknowns apart


def position_information(geom: NetworkGeometry, pts: PlotPoints) -> np.ndarray:
    """Per plot, the 2x2 information (inverse covariance) of its measured horizontal position."""
    _, _, d_rho, d_az = predict(geom, pts, pts.measured_xy)
    J = np.stack([d_rho, d_az], axis=1)  # d(range, azimuth)/d(east, north)
    r_inv = np.stack([1.0 / geom.sigma_range_m[pts.radar] ** 2, 1.0 / geom.sigma_azimuth_deg[pts.radar] ** 2], axis=1)
    return np.einsum("pki,pk,pkj->pij", J, r_inv, J)


def _hat(t: np.ndarray, t0: float, h: float, k: int):
    u = (t - t0) / h
    i = np.clip(np.floor(u), 0, k - 1).astype(np.int64)
    f = np.clip(u - i, 0.0, 1.0)
    return i, np.stack([1.0 - f, f], axis=1)


def smooth_and_evaluate(
    t: np.ndarray, xy: np.ndarray, info: np.ndarray, epochs: np.ndarray, knot_s: float, sigma_acc: float
) -> tuple[np.ndarray, np.ndarray]:
    """Polyline through the plots (t, xy) with 2x2 weights ``info``; positions (n_e, 2) and
    information matrices (n_e, 2, 2) of the polyline at ``epochs``."""
    t0, t1 = float(t.min()), float(t.max())
    k = max(1, int(np.ceil((t1 - t0) / knot_s)))
    h = (t1 - t0) / k if t1 > t0 else knot_s
    n = 2 * (k + 1)
    idx, w = _hat(t, t0, h, k)
    # plot p touches unknowns 2i .. 2i+3: local Jacobian (2 x 4) = [w0 I, w1 I]
    jac = np.zeros((t.size, 2, 4))
    jac[:, 0, 0] = jac[:, 1, 1] = w[:, 0]
    jac[:, 0, 2] = jac[:, 1, 3] = w[:, 1]
    local = np.einsum("pra,prs,psb->pab", jac, info, jac)
    rhs_local = np.einsum("pra,prs,ps->pa", jac, info, xy)
    base = 2 * idx
    ab = np.zeros((POLY_BAND + 1, n))
    rhs = np.zeros(n)
    for a in range(4):
        np.add.at(rhs, base + a, rhs_local[:, a])
        for b in range(a, 4):
            np.add.at(ab, (POLY_BAND + a - b, base + b), local[:, a, b])
    # roughness: second differences of the knot positions, per coordinate (acceleration prior)
    scale2 = 1.0 / (h * h * sigma_acc) ** 2
    weights = np.array([1.0, -2.0, 1.0])
    j = np.arange(k - 1)
    for d in (0, 1):
        for u in range(3):
            for v in range(u, 3):
                np.add.at(ab, (POLY_BAND - 2 * (v - u), 2 * (j + v) + d), scale2 * weights[u] * weights[v])
    ab[POLY_BAND] += 1e-12 * ab[POLY_BAND].max()
    coef_xy = solveh_banded(ab, rhs, lower=False)
    e_idx, e_w = _hat(epochs, t0, h, k)
    n_e = epochs.size
    cols = 2 * e_idx[:, None] + np.arange(4)[None, :]  # (n_e, 4)
    B = np.zeros((n_e, 2, 4))
    B[:, 0, 0] = B[:, 1, 1] = e_w[:, 0]
    B[:, 0, 2] = B[:, 1, 3] = e_w[:, 1]
    z = np.einsum("era,ea->er", B, coef_xy[cols])
    # covariance at the epochs: B N^-1 B', from N^-1 applied to the epochs' basis columns
    rhs_e = np.zeros((n, 2 * n_e))
    out_cols = 2 * np.arange(n_e)[:, None, None] + np.arange(2)[None, :, None]  # (n_e, 2, 1)
    rhs_e[np.broadcast_to(cols[:, None, :], (n_e, 2, 4)), np.broadcast_to(out_cols, (n_e, 2, 4))] = B
    X = solveh_banded(ab, rhs_e, lower=False)
    gathered = X[cols[:, :, None], 2 * np.arange(n_e)[:, None, None] + np.arange(2)[None, None, :]]  # (n_e, 4, 2)
    cov = np.einsum("era,eas->ers", B, gathered)
    return z, np.linalg.inv(cov)


def smooth_and_evaluate_cubic(
    t: np.ndarray, xy: np.ndarray, info: np.ndarray, epochs: np.ndarray, knot_s: float, sigma_acc: float
) -> tuple[np.ndarray, np.ndarray]:
    """As ``smooth_and_evaluate``, with a uniform cubic B-spline instead of a polyline: it follows
    a turn to metres where a polyline with the same knots cuts the corner by tens of metres."""
    from pipeline.estimators.encounter_fit import Spline, _band_accumulate, _scatter_rows

    spline = Spline(float(t.min()), float(t.max()), knot_s, 0.0)
    nc = 2 * spline.n_coef
    idx, basis, _ = spline.basis(t)
    L = np.linalg.cholesky(info)  # info = L L'; whitened residual L' (xy - x(t))
    jac = np.einsum("pdr,pk->prkd", L, basis).reshape(t.size, 2, 8)  # column 2k + d
    ab = _band_accumulate(nc, 2 * idx, jac, np.ones((t.size, 2))) + spline.penalty_band(
        1.0 / (knot_s**2 * sigma_acc)
    )
    ab[-1] += 1e-12 * ab[-1].max()
    white = np.einsum("pdr,pd->pr", L, xy)
    rhs = _scatter_rows(nc, 2 * idx, np.einsum("pra,pr->pa", jac, white))
    coef = solveh_banded(ab, rhs, lower=False).reshape(-1, 2)
    e_idx, e_b, _ = spline.basis(epochs)
    n_e = epochs.size
    z = np.einsum("ek,ekd->ed", e_b, coef[e_idx[:, None] + np.arange(4)[None, :]])
    cols = (2 * (e_idx[:, None] + np.arange(4)[None, :]))[:, :, None] + np.arange(2)[None, None, :]  # (n_e, 4, 2)
    rhs_e = np.zeros((nc, 2 * n_e))
    for d in (0, 1):
        rhs_e[cols[:, :, d], (2 * np.arange(n_e) + d)[:, None]] = e_b
    X = solveh_banded(ab, rhs_e, lower=False)
    out = 2 * np.arange(n_e)[:, None, None] + np.arange(2)[None, None, :]  # (n_e, 1, 2)
    cov = np.empty((n_e, 2, 2))
    for d in (0, 1):
        cov[:, d, :] = np.einsum("ek,eko->eo", e_b, X[cols[:, :, d][:, :, None], out])
    return z, np.linalg.inv(0.5 * (cov + cov.transpose(0, 2, 1)))


def accumulate_cell(z: np.ndarray, W: np.ndarray, radar_local: np.ndarray, tuple_id: np.ndarray, m: int):
    """A, b, c and dof of one cell from its tuples' rows (z (n, 2), W (n, 2, 2), local radar, tuple id).

    Vectorised over the tuples of each size k: P_ij = delta_ij W_i - W_i (sum W)^-1 W_j.
    """
    A = np.zeros((2 * m, 2 * m))
    b = np.zeros(2 * m)
    c = 0.0
    dof = 0.0
    order = np.lexsort((radar_local, tuple_id))
    ids = tuple_id[order]
    bounds = np.concatenate([[0], np.flatnonzero(ids[1:] != ids[:-1]) + 1, [ids.size]])
    sizes = np.diff(bounds)
    for k in np.unique(sizes):
        if k < 2:
            continue
        starts = bounds[:-1][sizes == k]
        rows = order[starts[:, None] + np.arange(k)[None, :]]  # (T, k)
        Wt, zt, rt = W[rows], z[rows], radar_local[rows]  # (T,k,2,2), (T,k,2), (T,k)
        S_inv = np.linalg.inv(Wt.sum(axis=1))  # (T, 2, 2)
        M = np.einsum("tiab,tbc->tiac", Wt, S_inv)
        P = -np.einsum("tiab,tjbc->tijac", M, Wt)  # (T, k, k, 2, 2)
        diag = np.arange(k)
        P[:, diag, diag] += Wt
        Pz = np.einsum("tijab,tjb->tia", P, zt)  # (T, k, 2)
        gi = 2 * rt[:, :, None] + np.arange(2)[None, None, :]  # (T, k, 2) global unknown index
        rows_idx = np.broadcast_to(gi[:, :, None, :, None], P.shape)
        cols_idx = np.broadcast_to(gi[:, None, :, None, :], P.shape)
        np.add.at(A, (rows_idx.ravel(), cols_idx.ravel()), P.ravel())
        np.add.at(b, gi.ravel(), Pz.ravel())
        c += float(np.einsum("tia,tia->", zt, Pz))
        dof += 2.0 * (k - 1) * starts.size
    return 0.5 * (A + A.T), b, c, dof


def set_dimension(A: np.ndarray) -> int:
    """Dimension of the minimisers of s'As - 2b's: the null space of A (2 = the common shift only)."""
    if A.size == 0:
        return 0
    lam = np.linalg.eigvalsh(A)
    return int(np.sum(lam <= 1e-9 * max(lam.max(), 1e-300)))
