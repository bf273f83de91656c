"""Nonparametric stage 1: artificial simultaneous measurements and per-cell uncertainty sets.

Each radar's track in an encounter is smoothed in time by the trajectory model
(``trajectory.smooth_track``: weighted least squares, each plot weighted by the inverse of
its position covariance from the radar's range and azimuth sigmas). The smoothed tracks
of the radars are evaluated at the encounter's common epochs (``sql/epochs.sql``), with the
covariance of each smoothed position. A tuple ``{z_i}`` of one epoch falls into the cell of
its mean.

For a tuple, the true position ``x`` is free; eliminating it from
``sum_i (z_i - x - s_i)' W_i (z_i - x - s_i)`` leaves ``(z - s)' P (z - s)`` with
``P = blockdiag(W_i) - [W_i]' (sum W)^-1 [W_j]``. Summed over the tuples of a cell:
``q(s) = s' A s - 2 b' s + c`` with ``A = sum P``, ``b = sum P z``, ``c = sum z' P z``.
The tuples of one encounter are correlated (one smoothed track per radar, and it crosses
several cells); ``tuple_scores`` gives each encounter's score for the sandwich sds.
"""

from __future__ import annotations

import numpy as np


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


def tuple_scores(z: np.ndarray, W: np.ndarray, unknown: np.ndarray, tuple_id: np.ndarray, shift: np.ndarray,
                 cluster: np.ndarray, n_clusters: int):
    """Per cluster (encounter), the score ``sum P (z - s)`` of its tuples at the field ``shift``
    (n_unknown_pairs, 2), as a sparse (2 n_unknown_pairs, n_clusters) matrix: the part of the
    gradient ``b - A s`` (``accumulate_cell``) that the cluster's tuples contribute, whose outer
    products the sandwich estimate of the field's covariance sums (``field_solve.solve_field``).

    Rows: z (n, 2), W (n, 2, 2), ``unknown`` (n,) the unknown pair of the row's (cell, radar),
    ``tuple_id`` (n,) one id per tuple (cell, encounter, epoch), ``cluster`` (n,) the row's
    encounter index. ``P r`` without forming P: ``W_i r_i - W_i (sum W)^-1 sum_j W_j r_j``
    (zero for a tuple of one radar)."""
    import scipy.sparse as sp

    n = 2 * shift.shape[0]
    if z.shape[0] == 0:
        return sp.csr_matrix((n, n_clusters))
    _, t = np.unique(tuple_id, return_inverse=True)
    t = t.ravel()
    r = z - shift[unknown]
    Wr = np.einsum("nab,nb->na", W, r)
    S = np.stack([np.bincount(t, weights=W[:, a, b]) for a in (0, 1) for b in (0, 1)], axis=1).reshape(-1, 2, 2)
    sum_wr = np.stack([np.bincount(t, weights=Wr[:, a]) for a in (0, 1)], axis=1)
    u = np.linalg.solve(S, sum_wr[:, :, None])[:, :, 0]  # the tuple's eliminated position's residual
    Pr = Wr - np.einsum("nab,nb->na", W, u[t])
    rows = (2 * unknown[:, None] + np.arange(2)).ravel()
    cols = np.repeat(cluster, 2)
    return sp.csr_matrix((Pr.ravel(), (rows, cols)), shape=(n, n_clusters))


def set_dimension(A: np.ndarray) -> int:
    """Dimension of the minimisers of s'As - 2b's: the null space of A (2 = the common shift only)."""
    if A.size == 0:
        return 0
    lam = np.linalg.eigvalsh(A)
    return int(np.sum(lam <= 1e-9 * max(lam.max(), 1e-300)))
