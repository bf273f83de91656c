"""Nonparametric stage 2: one field out of the uncertainty sets, by one sparse solve.

Unknowns: the shift (east, north) of every radar in every cell where it has tuples.
Minimise ``sum_k q_k(s_k) + lambda * sum_{k~l} sum_i |s_ki - s_li|^2 + gauge`` where
``k~l`` are cells sharing an edge and the gauge is a stiff penalty on what radar data
cannot see: the shift averaged over the radars of a cell (default), or the reference
radar's shift. The normal equations are one sparse symmetric positive definite system
(scipy.sparse, factorised once per lambda by SuperLU, ``_Factor``).

``lambda`` is chosen by the discrepancy principle: the data misfit ``sum_k q_k`` at the
solution equals its expected value at the true shifts (the tuples' degrees of freedom),
found by bisection on log(lambda); if the misfit cannot reach it, the configured
fallback is used and the choice is recorded as such.
Standard deviations. With ``M = D + lambda L + gauge`` (D the data's normal matrix, L the
roughness Laplacian), the posterior covariance when the weights are right and the samples
independent is ``M^-1 = M^-1 (D + lambda L) M^-1`` (up to the stiff gauge's negligible part):
the data's part and the smoothing prior's, which is what holds a thinly supported cell's sd
up. But the samples of one encounter are correlated (one smoothed track per radar, one line
per segment, crossing several cells), which D treats as independent. So with the
per-encounter scores ``g_e`` (the encounter's part of ``r - D s`` at the solution, r the
right-hand side) D is replaced by the sandwich by encounter ``sum_e g_e g_e'``: the
covariance is ``M^-1 (sum_e g_e g_e' + lambda L) M^-1``, floored at the model's variance (a
sandwich from a cell's few encounters can come out small by chance). Exact up to 8000 unknowns
(from the rows of M^-1, floored at its diagonal; M^-1's columns by compiled triangular solves
through SuperLU's factors, ``solve_kernels``, 64 unit vectors at a time), above that a stochastic estimate
``mean((M^-1 (G w + sqrt(lambda) B u))^2)`` over random +-1 weights w of the encounters and u of
the roughness edges (``L = B B'``), floored at ``1 / diag(M)`` (a lower bound of diag(M^-1)): the
same number of solves as the plain ``mean(v * M^-1 v)`` without scores.

The split (sets with a ``shift_map``: ``nonparametric.constant_terms``). Each radar's field is its
constants plus a smooth residual: ``s_ki = P_ki c_i + t_k + u_ki``, with ``P_ki`` how radar i's
constants c_i (range bias, azimuth bias, range gain) move its shift at cell k's centre, ``t_k`` a
common shift of the cell (what the data cannot see: it only moves the gauge) and ``u`` the residual.
The data and the gauge act on s as before; the roughness and the ridge act on ``u`` only, so the
constants are unpenalised and a direction no sample of a thin cell sees takes the constants' value
(plus the residual smoothed from the neighbours), not a value pulled toward the neighbours' shifts.
The common shifts keep the roughness from penalising the gauge: the mean over a cell's radars
jumps where the set of radars changes, and with constants that differ between radars it varies
from cell to cell even where it does not. Unknowns ``y = (s, t, c)``: one sparse SPD system, the
constants a few dense columns per radar (``_split_system``). What the constants and the common
shifts add to the null space: a shift common to every residual and cell (``u + a``, ``t - a``: s
unchanged), held by the weak ridge on u (the residual averaging to zero); an azimuth bias common to
all radars (a rotation of the network: ``delta R (x - p_i)``, a part common to the cell plus a
constant per radar, which t and u take) and a common gain (a scaling, likewise), null on a flat
network and nearly so on the spheroid, gauged by a stiff penalty on their mean over the radars
(``common_constants``; the shifts do not depend on it). A radar's own range, azimuth and gain are
seen wherever its cells see it from more than one bearing, as the parametric fit's are
(elsewhere the ridge holds them too). The misfit, its expected value and the discrepancy's
rank are those of s, unchanged; the sds are those of the shifts within the whole inverse, the
sandwich's prior part ``lambda E' L E`` (E the map from y to u). The system is factorised in
``z = (u, t, c)`` (``y = S z``, ``_split_reparametrised``), where a cell's common shift meets only
its own cell: t's 2 x 2 blocks eliminated first, the rest has the plain system's pattern plus the
constants' dense border, so the split factorises at the plain cost (``_Reparametrised``; in y, t
sits in the roughness between cells and fills across them: 32.1M factor entries against 25.6M at
600 km).

The split's sds take the prior's scale the residual shows. The prior part ``lambda M^-1 L M^-1`` is the
expected square of the smoothing's bias ``-M^-1 lambda L u`` only when u is as rough as the prior says,
``u ~ N(0, (lambda L)^+)``; if it is a draw of precision lambda_p instead, that expectation is
``(lambda^2 / lambda_p) M^-1 L M^-1``. GCV picks lambda for the estimate's error, and for the split 3-8x
larger than for the plain field (the residual is smoother than the field), which as a prior says the
residual is smoother than it is: its bias was in no sd (RMS error / sd 1.46-1.92 on the
position-dependent scenarios). So the estimate keeps GCV's lambda and the prior part is scaled by
``kappa = lambda / lambda_p``, lambda_p the marginal likelihood's (EM's fixed point, ``_prior_precision``:
``lambda_p = (rank L - m) / (lambda_p (u' L u + tr(L M^-1)) - m)`` at lambda_p's own solution, m the
directions the data cannot see that the residual's roughness takes, ``_unseen_directions``); the floor
at the model's variance is scaled by min(1, kappa) with it. Only with the scores' sandwich (the
estimators' case), on by default with the split (``prior_scale``). The fixed point comes from the
factor at lambda alone, by Lanczos on ``M^-1 L`` (``_prior_precision_lanczos``: ``M + (lambda_p -
lambda) L`` for every lambda_p at once), a block solve of the probes per step (5 at 600 km); the
factorising secant (``_prior_precision``) only where Lanczos does not settle.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.linalg import cho_factor, cho_solve
from scipy.sparse.linalg import splu


@dataclass(frozen=True)
class CellSet:
    """One cell's uncertainty set: the quadratic q(s) = s'As - 2b's + c over the shifts of the
    radars present, with its support."""
    cell: str
    col: int
    row: int
    radars: tuple[int, ...]  # global radar indices
    A: np.ndarray
    b: np.ndarray
    c: float
    n_by_radar: tuple[int, ...]
    dof: float
    # per radar of ``radars``, (2, n_terms): how its constants move its shift at the cell's centre
    # (``measurement.constant_shift_map``); given on every set: the split solve (module docstring)
    shift_map: np.ndarray | None = None


@dataclass(frozen=True)
class FieldSolution:
    """Stage 2's field: a shift and its sd per (cell index, radar) key, the smoothing weight and how
    it was chosen, the misfit and its expected value, the final solve's time."""
    shift: np.ndarray  # (n_unknown_pairs, 2)
    sd: np.ndarray  # (n_unknown_pairs, 2)
    keys: list[tuple[int, int]]  # (cell index, radar) per pair
    lam: float
    method: str
    misfit: float
    expected_misfit: float
    solve_s: float
    sd_method: str = "inverse diagonal"
    # the split solve's constants per radar and term of the sets' ``shift_map`` (n_radars, n_terms),
    # and their sds (NaN: a radar without cells, or no sds); None without the split
    constants: np.ndarray | None = None
    constants_sd: np.ndarray | None = None
    # the smoothing prior's part of the sandwich sds scaled by this (``_prior_scale``; 1: not estimated)
    prior_scale: float = 1.0


def _assemble(sets: list[CellSet], gauge: str, reference: int | None):
    """The pieces of the normal equations: unknown keys, the data matrix, the neighbour
    Laplacian, the gauge penalty plus a ridge, the right-hand side, and the data's scale."""
    keys, data, lap, gauge_m, ridge, rhs, scale, edges = _assemble_parts(sets, gauge, reference)
    return keys, data, lap, gauge_m + ridge, rhs, scale, edges


def _assemble_parts(sets: list[CellSet], gauge: str, reference: int | None):
    """As ``_assemble``, the stiff gauge penalty and the ridge apart (the split's reparametrised
    system puts the ridge on the residual, ``_split_factor_system``)."""
    keys: list[tuple[int, int]] = []
    index: dict[tuple[int, int], int] = {}
    for k, cs in enumerate(sets):
        for r in cs.radars:
            index[(k, r)] = len(keys)
            keys.append((k, r))
    n = 2 * len(keys)
    data, rhs, scale = _data_term(sets, index, n)
    edges = _neighbour_edges(sets, index)
    lap = _neighbour_laplacian(edges, n)
    gauge_m = _gauge_penalty(sets, index, n, gauge, reference)
    ridge = sp.identity(n, format="csr") * (1e-9 * scale)
    return keys, data, lap, gauge_m * (1e4 * scale), ridge, rhs, scale, edges


def _split_system(sets: list[CellSet], keys: list[tuple[int, int]], data, fixed, rhs: np.ndarray, scale: float,
                  incidence, common: tuple[int, ...]):
    """The split solve's system from the plain one (``_assemble``; ``incidence``: B of its Laplacian
    B B'): over all the unknowns ``y = (s, t, c)`` of ``_split_unknowns``, the data and the gauge on
    the shifts s as before, the roughness and the ridge on the residual ``u = E y`` in place of s
    (Laplacian E' L E = B_y B_y' with the incidence B_y = E' B, ridge E' E), and for each term in
    ``common`` a gauge as stiff as the cells' on the mean of its constants over the radars
    (``solve_field``). It is factorised in other unknowns (``_split_reparametrised``), so of its matrix
    only what the rest uses: the data matrix, the diagonals of the Laplacian and of the gauge plus
    ridge (the sds' floor), the right-hand side, the incidence, the constants' columns, E and the
    constants' gauge (the whole of the gauge plus ridge: ``fixed`` padded, plus 1e-9 scale (E' E - the
    shifts' identity), plus that gauge)."""
    E, columns = _split_unknowns(sets, keys)
    n_s, n = E.shape
    pad = sp.csr_matrix((n - n_s, n - n_s))
    first = n - len(columns)
    common_m = sp.csr_matrix((n, n))
    for j in common:  # the sum of term j's constants (in their units), a unit row over the scaled unknowns
        at = np.array([first + i for i, (_, term, _) in enumerate(columns) if term == j], dtype=np.int64)
        w = np.array([1.0 / c_scale for _, term, c_scale in columns if term == j])
        w /= np.linalg.norm(w)
        common_m = common_m + sp.csr_matrix((np.outer(w, w).ravel() * (1e4 * scale),
                                             (np.repeat(at, at.size), np.tile(at, at.size))), shape=(n, n))
    incidence_y = sp.csr_matrix(sp.csr_matrix(E.T) @ incidence)
    lap_diagonal = np.asarray(incidence_y.multiply(incidence_y).sum(axis=1)).ravel()
    # the plain ridge (1e-9 scale on s) is the s-block of E' E's: add the rest
    ridge_rest = np.asarray(E.multiply(E).sum(axis=0)).ravel() - np.r_[np.ones(n_s), np.zeros(n - n_s)]
    fixed_diagonal = np.r_[fixed.diagonal(), np.zeros(n - n_s)] + ridge_rest * (1e-9 * scale) + common_m.diagonal()
    return (sp.block_diag([data, pad], format="csr"), lap_diagonal, fixed_diagonal, np.r_[rhs, np.zeros(n - n_s)],
            incidence_y, columns, E, common_m)


def _split_reparametrised(E, data, lap, gauge_m, ridge, common_m):
    """The split's system (``_split_system``, unknowns ``y = (s, t, c)``) in the unknowns ``z = (u, t, c)``,
    the residual in place of the shifts: ``y = S z`` with ``s = u + t_cell + P c`` (``S = [[I, -E_tc],
    [0, I]]``, E_tc E's columns of t and c, so that ``E S = [I, 0]``), the matrix ``S' M_y S``. There the
    roughness and the ridge act on u alone (``blockdiag(lambda L + ridge, 0)``, L the plain Laplacian),
    and the data and the gauge on ``s = F z`` (F: S's shift rows) couple a cell's u, t and the constants
    only: a cell's common shift t meets no other cell, so its elimination fills nothing outside the
    cell's clique and the sparse block factorises at the plain system's cost (in y, t sits in the
    roughness between neighbouring cells, which fills across them: 1.25x the plain factor's entries at
    600 km). The constants stay the few dense last columns (``_BorderedLU``). ``M_y^-1 = S M_z^-1 S'``
    (``_Reparametrised``). Given the plain pieces (``_assemble_parts``), E and the constants' gauge
    (``_split_system``); returns the data matrix, the Laplacian and the gauge plus ridge in z (M_z =
    data + lambda lap + fixed) and S."""
    n_s, n = E.shape
    F = sp.hstack([sp.identity(n_s, format="csr"), -E[:, n_s:]], format="csr")
    S = sp.vstack([F, sp.hstack([sp.csr_matrix((n - n_s, n_s)), sp.identity(n - n_s, format="csr")])], format="csr")
    Ft = sp.csr_matrix(F.T)
    pad = sp.csr_matrix((n - n_s, n - n_s))
    fixed = sp.csr_matrix(Ft @ gauge_m @ F) + sp.block_diag([ridge, pad], format="csr") + common_m
    return (sp.csr_matrix(Ft @ data @ F), sp.block_diag([lap, pad], format="csr"), sp.csr_matrix(fixed), S)


class _Reparametrised:
    """``M_y^-1`` through the factorisation of ``M_z = S' M_y S`` (``_split_reparametrised``), the cells'
    common shifts t (``t_cols``) eliminated first and exactly: t's block is 2 x 2 per cell (a cell's t
    meets only its own cell), so its Schur complement fills nothing outside the cells' cliques and
    the rest, (u, c), has the plain system's pattern with the constants' dense border
    (``_BorderedLU``; SuperLU's ordering left to itself on (u, t, c) fills more than the plain
    factorisation). ``solve(b) = S M_z^-1 S' b``, so every use of the factor (the lambda search, the
    sds, the prior's scale) sees the split's system in y unchanged."""

    def __init__(self, matrix_z, S, t_cols: np.ndarray, n_dense: int):
        M = sp.csr_matrix(matrix_z)
        n = M.shape[0]
        self.t = t_cols
        self.keep = np.setdiff1d(np.arange(n), t_cols)
        self.t_inv = _pair_block_inverse(M[t_cols][:, t_cols])
        self.kt = sp.csr_matrix(M[self.keep][:, t_cols])
        self.tk = sp.csr_matrix(self.kt.T)
        self.lu = _factorise(M[self.keep][:, self.keep] - self.kt @ self.t_inv @ self.tk, n_dense)
        self.S, self.St = S, sp.csr_matrix(S.T)

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        b = self.St @ rhs
        b_t = b[self.t]
        x_keep = self.lu.solve(np.ascontiguousarray(b[self.keep] - self.kt @ (self.t_inv @ b_t)))
        z = np.empty_like(b)
        z[self.keep] = x_keep
        z[self.t] = self.t_inv @ (b_t - self.tk @ x_keep)
        return self.S @ z

    def inverse_sums(self, h=None) -> tuple[np.ndarray, np.ndarray | None]:
        """As ``_Factor.inverse_sums``, by block solves (``_inverse_sums_by_blocks``)."""
        return _inverse_sums_by_blocks(self.solve, self.S.shape[0], h)


def _pair_block_inverse(block) -> sp.csr_matrix:
    """The inverse of a sparse matrix that is block diagonal in 2 x 2 blocks of consecutive unknowns
    (an entry outside them is an error), as a sparse matrix."""
    coo = sp.coo_matrix(block)
    if np.any(coo.row // 2 != coo.col // 2):
        raise ValueError("not block diagonal in pairs")
    blocks = np.zeros((block.shape[0] // 2, 2, 2))
    np.add.at(blocks, (coo.row // 2, coo.row % 2, coo.col % 2), coo.data)
    inv = np.linalg.inv(blocks)
    m = blocks.shape[0]
    return sp.bsr_matrix((inv, np.arange(m), np.arange(m + 1)), shape=block.shape).tocsr()


def _split_unknowns(sets: list[CellSet], keys: list[tuple[int, int]]):
    """The split solve's unknowns ``y = (s, t, c)``: the shifts s (2 per key), a common shift t per
    cell (2 per set) and the constants c (the sets' ``shift_map`` terms of every radar present), and
    the residual the roughness and the ridge act on, ``u = E y = s - t_cell - P c`` (P the keys'
    shift maps). The constants' columns are scaled to unit RMS over their radar's cells (a degree of
    azimuth moves a shift by kilometres, a ppm of gain by a decimetre), so the unknown is the
    constant times that scale. Returns E (sparse, 2 keys x all unknowns) and the columns as
    (radar, term, scale) per constant."""
    n_s, n_t = 2 * len(keys), 2 * len(sets)
    n_terms = sets[0].shift_map.shape[2]
    radars = sorted({r for cs in sets for r in cs.radars})
    where = {r: i for i, r in enumerate(radars)}
    maps = np.stack([sets[k].shift_map[sets[k].radars.index(r)] for k, r in keys]) if keys else np.zeros((0, 2, n_terms))
    radar = np.array([where[r] for _, r in keys], dtype=np.int64)
    cell = np.array([k for k, _ in keys], dtype=np.int64)
    power = np.zeros((len(radars), n_terms))
    np.add.at(power, radar, np.sum(maps**2, axis=1))
    scale = np.sqrt(power / np.maximum(np.bincount(radar, minlength=len(radars)), 1)[:, None])
    scale = np.where(scale > 0, scale, 1.0)
    pairs = np.arange(len(keys))
    rows = [np.arange(n_s)]
    cols = [np.arange(n_s)]
    vals = [np.ones(n_s)]
    for d in (0, 1):
        rows.append(2 * pairs + d)
        cols.append(n_s + 2 * cell + d)
        vals.append(-np.ones(pairs.size))
        for j in range(n_terms):
            rows.append(2 * pairs + d)
            cols.append(n_s + n_t + radar * n_terms + j)
            vals.append(-maps[:, d, j] / scale[radar, j])
    n = n_s + n_t + len(radars) * n_terms
    E = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n_s, n))
    columns = [(r, j, float(scale[i, j])) for i, r in enumerate(radars) for j in range(n_terms)]
    return E, columns


def _data_term(sets: list[CellSet], index: dict, n: int):
    """sum_k q_k as a sparse matrix and right-hand side, and the median diagonal (the data's scale).
    A cell's unknowns are consecutive (``_assemble`` numbers them cell by cell), so the cells with
    as many radars are placed together (``_cliques``); no two cells share an entry."""
    first = _first_unknowns(sets, index)
    rows, cols, vals, diag_scale = [], [], [], []
    rhs = np.zeros(n)
    for ks, base in _cliques(first, [2 * len(cs.radars) for cs in sets], step=1):
        a = np.stack([sets[k].A for k in ks])  # (cells, q, q), row by row as the (row, col) pairs
        r, c = _clique_entries(base)
        rows.append(r)
        cols.append(c)
        vals.append(a.ravel())
        rhs[base.ravel()] = np.concatenate([sets[k].b for k in ks])
        diag_scale.append(np.diagonal(a, axis1=1, axis2=2).ravel())
    data = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))
    return data, rhs, float(np.median(np.concatenate(diag_scale))) or 1.0


def _first_unknowns(sets: list[CellSet], index: dict) -> np.ndarray:
    """Each cell's first unknown (2 x its first radar's pair index)."""
    return np.array([2 * index[(k, cs.radars[0])] for k, cs in enumerate(sets)], dtype=np.int64)


def _cliques(first: np.ndarray, sizes: list[int], step: int):
    """The cells grouped by their clique's size q: per size, the cells (indices) and their unknowns
    ``first + step * arange(q)`` (cells x q)."""
    sizes = np.asarray(sizes, dtype=np.int64)
    for q in np.unique(sizes):
        ks = np.flatnonzero(sizes == q)
        yield ks, first[ks, None] + step * np.arange(q)


def _clique_entries(base: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every (row, col) of each row of ``base``'s unknowns with each other, row-major per cell (as
    ``A.ravel()``): rows and cols, flat."""
    q = base.shape[1]
    return np.repeat(base, q, axis=1).ravel(), np.tile(base, (1, q)).ravel()


def _neighbour_edges(sets: list[CellSet], index: dict) -> tuple[np.ndarray, np.ndarray]:
    """The unknown pairs (k, l) of one radar in two cells sharing an edge, as two index arrays."""
    where = {(cs.col, cs.row): k for k, cs in enumerate(sets)}
    r_l, c_l = [], []
    for k, cs in enumerate(sets):
        for dc, dr in ((1, 0), (0, 1)):
            l = where.get((cs.col + dc, cs.row + dr))
            if l is None:
                continue
            for r in cs.radars:
                if (l, r) in index:
                    r_l.append(index[(k, r)])
                    c_l.append(index[(l, r)])
    return np.array(r_l, dtype=np.int64), np.array(c_l, dtype=np.int64)


def _neighbour_laplacian(edges: tuple[np.ndarray, np.ndarray], n: int):
    """sum over the edges (``_neighbour_edges``), coordinate by coordinate, of |s_k - s_l|^2, as a sparse
    matrix: B B' with B the edges' incidence (``_edge_incidence``)."""
    ia, ib = edges
    lap_rows, lap_cols, lap_vals = [], [], []
    for d in (0, 1):
        a, b = 2 * ia + d, 2 * ib + d
        lap_rows += [a, b, a, b]
        lap_cols += [a, b, b, a]
        lap_vals += [np.ones(a.size), np.ones(a.size), -np.ones(a.size), -np.ones(a.size)]
    return sp.csr_matrix(
        (np.concatenate(lap_vals) if lap_vals else [], (np.concatenate(lap_rows) if lap_rows else [],
                                                        np.concatenate(lap_cols) if lap_cols else [])),
        shape=(n, n),
    )


def _edge_incidence(edges: tuple[np.ndarray, np.ndarray], n: int) -> sp.csr_matrix:
    """B (n x 2 edges): per edge and coordinate, +1 at the first unknown and -1 at the second, so that
    the roughness sum_edges |s_k - s_l|^2 is |B's|^2 and the Laplacian B B'."""
    ia, ib = edges
    rows = np.concatenate([2 * ia, 2 * ia + 1, 2 * ib, 2 * ib + 1])
    cols = np.concatenate([2 * np.arange(ia.size), 2 * np.arange(ia.size) + 1] * 2)
    vals = np.concatenate([np.ones(2 * ia.size), -np.ones(2 * ia.size)])
    return sp.csr_matrix((vals, (rows, cols)), shape=(n, 2 * ia.size))


def _gauge_penalty(sets: list[CellSet], index: dict, n: int, gauge: str, reference: int | None):
    """|sum_i s_ki|^2 per cell and coordinate (or |s_k,ref|^2 with a reference radar), unscaled."""
    first = _first_unknowns(sets, index)
    sizes = [len(cs.radars) for cs in sets]
    if gauge == "reference":
        for k, cs in enumerate(sets):
            if reference in cs.radars:
                first[k] += 2 * cs.radars.index(reference)
                sizes[k] = 1
    g_rows, g_cols = [], []
    for _, base in _cliques(first, sizes, step=2):
        for d in (0, 1):
            r, c = _clique_entries(base + d)
            g_rows.append(r)
            g_cols.append(c)
    g_r, g_c = np.concatenate(g_rows), np.concatenate(g_cols)
    return sp.csr_matrix((np.ones(g_r.size), (g_r, g_c)), shape=(n, n))


def unknown_positions(index: dict[tuple[int, int, int], int], col, row, radar) -> np.ndarray:
    """The unknown pair of each (cell col, cell row, radar), vectorised over the arrays, from the index
    ``solve_field`` gives its ``scores`` function; a key not in the index is an error (every sample's
    (cell, radar) has an unknown)."""
    keys = np.array(list(index), dtype=np.int64).reshape(-1, 3)
    pos = np.array(list(index.values()), dtype=np.int64)

    def code(c, r, i):
        return ((np.asarray(c, np.int64) + 2**20) * 2**21 + (np.asarray(r, np.int64) + 2**20)) * 2**12 + np.asarray(i, np.int64)

    known = code(keys[:, 0], keys[:, 1], keys[:, 2])
    order = np.argsort(known)
    wanted = code(col, row, radar)
    at = np.clip(np.searchsorted(known[order], wanted), 0, max(known.size - 1, 0))
    if known.size == 0 or np.any(known[order][at] != wanted):
        raise ValueError("a sample's (cell, radar) has no unknown in the field")
    return pos[order][at]


def supported_keys(keys: list[tuple[int, int]], cell_rows: list[dict], min_count: int) -> np.ndarray:
    """Per solved (cell index, radar) of ``keys``: whether it has at least ``min_count`` samples in its
    cell (``cell_rows``' ``n_by_radar``), i.e. whether the field is published there. What the field is
    used for beyond publishing (the time-robust time biases and gradients) uses it only there too: a
    thinly supported cell can have a direction no sample sees, held only by the solve's ridge, whose
    value is rounding noise amplified by the ridge's inverse."""
    return np.array([cell_rows[k]["n_by_radar"][cell_rows[k]["radar_idx"].index(r)] >= min_count for k, r in keys],
                    dtype=bool)


EXACT_DIAGONAL_MAX = 8000  # unknowns up to which the diagonal of the inverse is computed exactly


class _Factor:
    """M factorised by SuperLU: minimum-degree ordering on M + M' and no pivoting (M is symmetric
    positive definite). Vectors are solved by SuperLU, blocks of columns and M^-1's columns by
    compiled triangular solves through its factors (``solve_kernels``: SuperLU solves a block one
    column at a time, ~15 ms a column for the network-day's 7,374 unknowns).

    (Keeping the first lambda's ordering for the others, ``permc_spec="NATURAL"`` on the permuted
    matrix, was measured at 0.14 -> 0.15 s and 0.18 -> 0.14 s per factorisation on the network-day's
    two systems, within this shared VM's spread, and moves the field by rounding, ~5e-10 sd: not kept.)"""

    def __init__(self, matrix: sp.csc_matrix):
        self.lu = splu(matrix, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
        self._factors = None

    def solve(self, b: np.ndarray) -> np.ndarray:
        """M^-1 b: a vector by SuperLU, a block of columns (n x m) by ``solve_kernels.solve_block``."""
        if b.ndim == 1:
            return self.lu.solve(b)
        from pipeline.estimators.solve_kernels import factor_arrays, solve_block

        if self._factors is None:
            self._factors = factor_arrays(self.lu)
        return solve_block(self.lu, b, self._factors)

    def inverse_sums(self, h=None) -> tuple[np.ndarray, np.ndarray | None]:
        """diag(M^-1) and, with a sparse H, diag(M^-1 H H' M^-1), from every column of M^-1
        (``solve_kernels.inverse_diagonal_and_squares``)."""
        from pipeline.estimators.solve_kernels import inverse_diagonal_and_squares

        return inverse_diagonal_and_squares(self.lu, h)


def _inverse_diagonal(lu: _Factor, n: int, n_probes: int, seed: int) -> np.ndarray:
    """diag(M^-1): exactly, from M^-1's columns (``_Factor.inverse_sums``), up to EXACT_DIAGONAL_MAX
    unknowns; above, the stochastic estimate mean(v * M^-1 v) over +-1 probes (relative error
    about sqrt(2 / n_probes) where the inverse is nearly diagonal, worse where smoothing
    correlates the cells)."""
    if n <= EXACT_DIAGONAL_MAX:
        return lu.inverse_sums()[0]
    probes = np.random.default_rng(seed).choice([-1.0, 1.0], size=(n, n_probes))
    return np.mean(probes * lu.solve(probes), axis=1)


def _sandwich_diagonal(lu: _Factor, factors: sp.csr_matrix, n_probes: int, seed: int,
                       matrix_diagonal: np.ndarray, floor_factor: float = 1.0) -> np.ndarray:
    """diag(M^-1 H H' M^-1) for a sparse H (n x k), floored at the model's variance: exactly up to
    EXACT_DIAGONAL_MAX unknowns, from M^-1's rows (its columns, M being symmetric) times H, floored at
    diag(M^-1) from the same columns (``_Factor.inverse_sums``); above, mean((M^-1 H w)^2) over +-1 weights w of H's columns (relative error about
    sqrt(2 / n_probes)), floored at 1 / diag(M) (``matrix_diagonal``; a lower bound of diag(M^-1),
    which would cost as many solves again). The floor keeps a sandwich from few encounters, which
    can come out small by chance, from reporting less than the model."""
    n = factors.shape[0]
    if n <= EXACT_DIAGONAL_MAX:
        inverse, sandwich = lu.inverse_sums(factors)  # from M^-1's columns, its rows by symmetry
        return np.maximum(sandwich, floor_factor * inverse)
    w = np.random.default_rng(seed + 2).choice([-1.0, 1.0], size=(factors.shape[1], n_probes))
    return np.maximum(np.mean(lu.solve(np.asarray(factors @ w)) ** 2, axis=1), floor_factor / matrix_diagonal)


def solve_field(
    sets: list[CellSet], *, gauge: str, reference: int | None, method: str, fallback: float, n_probes: int, seed: int = 0,
    scores=None, sds: bool = True, common_constants: tuple[int, ...] = (), prior_scale: bool | None = None,
) -> FieldSolution:
    """The field minimising data misfit + lambda * roughness + gauge, lambda chosen by ``method``
    (``discrepancy``, ``gcv`` or ``fixed`` at ``fallback``).

    Standard deviations: without ``scores``, the square roots of the inverse's diagonal; with
    ``scores``, a function ``scores(shift, index)`` of the solution's shifts (n_unknown_pairs, 2)
    and the unknown pairs' index keyed (cell col, cell row, radar), returning the per-encounter
    scores G (sparse, 2 n_unknown_pairs x encounters), ``diag(M^-1 (G G' + lambda L) M^-1)``: the
    sandwich by encounter for the data, with the smoothing prior's part, floored at the model's
    variance (``_sandwich_diagonal``, module docstring). ``sds=False``: none (NaN; an intermediate
    solve whose field alone is used: the sds cost more than the lambda search).

    The split (the sets' ``shift_map``, module docstring): ``common_constants``, the terms (indices
    into the maps' last axis) whose mean over the radars is gauged to zero, those of which a value
    common to all radars moves each radar's shift by a part common to each cell (the cells' common
    shifts take it) plus a constant per radar (the residual takes it, unpenalised by the roughness):
    azimuth (a common rotation) and gain (a common scale) on a flat network, nearly so on the
    spheroid. The shifts do not depend on that gauge; only the split between constants and residual does.
    ``prior_scale``: whether the sandwich's prior part takes the scale the residual shows (module
    docstring; ``FieldSolution.prior_scale``); None: with the split."""
    import time

    keys, data, lap, gauge_m, ridge, rhs, scale, edges = _assemble_parts(sets, gauge, reference)
    fixed = gauge_m + ridge
    n_shift, incidence, columns = 2 * len(keys), _edge_incidence(edges, 2 * len(keys)), None
    lap_diagonal, fixed_diagonal = lap.diagonal(), fixed.diagonal()
    if sets and sets[0].shift_map is not None:  # the shifts stay the first unknowns, then t and c
        plain = (data, lap, gauge_m, ridge)
        data, lap_diagonal, fixed_diagonal, rhs, incidence, columns, E, common_m = _split_system(
            sets, keys, data, fixed, rhs, scale, incidence, common_constants)
        data_z, lap_z, fixed_z, S = _split_reparametrised(E, *plain, common_m)
        t_cols = np.arange(n_shift, n_shift + 2 * len(sets))

        def factorise(lam: float):  # the split's: factorised in z (``_split_reparametrised``)
            return _Reparametrised(data_z + lap_z * lam + fixed_z, S, t_cols, len(columns))
    else:
        def factorise(lam: float):
            return _factorise(data + lap * lam + fixed, 0)

    c_total = sum(cs.c for cs in sets)
    dof = sum(cs.dof for cs in sets)
    rank = sum(2 * len(cs.radars) - 2 for cs in sets)  # what free per-cell shifts absorb

    last: dict = {}  # the last lambda solved (the discrepancy search ends on the one it returns)

    def solve(lam: float):
        if last.get("lam") == lam:
            return last["solved"]
        lu = factorise(lam)
        s = lu.solve(rhs)
        misfit = float(s @ (data @ s) - 2 * rhs @ s + c_total)
        last.update(lam=lam, solved=(lu, s, misfit))
        return lu, s, misfit

    lam, used, expected = fallback, "fixed", dof
    if method == "gcv":
        lam, used = _gcv_lambda(solve, data, rhs.size, dof, scale, seed)
    if method == "discrepancy":
        lam, used, expected = _discrepancy_lambda(solve, dof, rank, scale, fallback)
    t1 = time.perf_counter()
    lu, s, misfit = solve(lam)
    solve_s = time.perf_counter() - t1
    kappa = 1.0
    if (columns is not None if prior_scale is None else prior_scale) and sds and scores is not None:
        unseen = 0 if columns is None else _unseen_directions(sets, len(columns), len(common_constants))
        kappa = _prior_precision_lanczos(lu, s, rhs, lam, incidence, keys, edges, n_probes, seed, unseen, scale)
        if kappa is None:
            kappa = _prior_precision(lambda lam_p: solve(lam_p)[:2], lu, s, lam, scale,
                                     lambda lu_p, y_p, lam_p: _prior_scale(lu_p, y_p, incidence, keys, edges, lam_p,
                                                                           n_probes, seed, unseen))
    if not sds:
        var, sd_method = np.full(s.size, np.nan), "not computed"
    elif scores is None:
        var, sd_method = _inverse_diagonal(lu, s.size, n_probes, seed), "inverse diagonal"
    else:
        g = scores(s[:n_shift].reshape(-1, 2), {(sets[k].col, sets[k].row, r): i for i, (k, r) in enumerate(keys)})
        g = sp.vstack([g, sp.csr_matrix((s.size - n_shift, g.shape[1]))]) if s.size > n_shift else g
        var = _sandwich_diagonal(lu, sp.hstack([g, incidence * np.sqrt(kappa * lam)], format="csr"),
                                 n_probes, seed, data.diagonal() + lam * lap_diagonal + fixed_diagonal,
                                 floor_factor=min(1.0, kappa))
        sd_method = (f"sandwich by encounter ({g.shape[1]} encounters) with the smoothing prior, floored at the model's "
                     + ("inverse diagonal" if s.size <= EXACT_DIAGONAL_MAX else "1 / diagonal"))
    sd = np.sqrt(np.maximum(var, 0.0)) if sds else var
    constants = constants_sd = None
    if columns is not None:
        constants, constants_sd = _constants(columns, s, sd, max(r for cs in sets for r in cs.radars) + 1)
        sd_method += ("; split: the radars' constants (unpenalised) plus a smooth residual, "
                      f"{len(columns)} constant unknowns")
    if kappa != 1.0:
        sd_method += f"; the prior's part scaled by {kappa:.3g} (the residual's roughness, EM's fixed point)"
    return FieldSolution(s[:n_shift].reshape(-1, 2), sd[:n_shift].reshape(-1, 2), keys, lam, used, misfit, expected,
                         solve_s, sd_method, constants, constants_sd, kappa)


class _BorderedLU:
    """The factorisation of a symmetric positive definite ``[[A, B], [B', C]]`` with a sparse A and a
    few dense last columns B (the split's constants): A by SuperLU, the rest by its Schur complement
    ``C - B' A^-1 B`` (Cholesky), so the dense columns do not fill A's factors. ``solve`` as SuperLU's."""

    def __init__(self, matrix, n_dense: int):
        m = matrix.shape[0] - n_dense
        matrix = sp.csc_matrix(matrix)
        self.m = m
        self.lu = _factorise(matrix[:m, :m], 0)
        self.B = matrix[:m, m:].toarray()
        self.AiB = self.lu.solve(self.B)
        with _one_blas_thread():
            schur = matrix[m:, m:].toarray() - self.B.T @ self.AiB
            self.chol = cho_factor(0.5 * (schur + schur.T))

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        top = self.lu.solve(np.ascontiguousarray(rhs[: self.m]))
        with _one_blas_thread():
            bottom = cho_solve(self.chol, rhs[self.m:] - self.B.T @ top)
            return np.concatenate([top - self.AiB @ bottom, bottom], axis=0)

    def inverse_sums(self, h=None) -> tuple[np.ndarray, np.ndarray | None]:
        """As ``_Factor.inverse_sums``, by block solves (``_inverse_sums_by_blocks``)."""
        return _inverse_sums_by_blocks(self.solve, self.m + self.B.shape[1], h)


def _one_blas_thread():
    """BLAS on one thread for the border's tall, thin products ((n x 16)' (n x 49)): on a thread pool
    they took 10x the CPU, 0.2-0.3 s a solve with the machine loaded, against 0.02 s on one thread."""
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=1, user_api="blas")


def _inverse_sums_by_blocks(solve, n: int, h=None, block: int = 256) -> tuple[np.ndarray, np.ndarray | None]:
    """As ``_Factor.inverse_sums``: diag(M^-1) and, with a sparse H, diag(M^-1 H H' M^-1), by
    ``solve`` (M^-1 on a block of columns) of the identity's and H's columns, ``block`` at a time."""
    diag = np.empty(n)
    for start in range(0, n, block):
        cols = np.arange(start, min(n, start + block))
        unit = np.zeros((n, cols.size))
        unit[cols, np.arange(cols.size)] = 1.0
        diag[cols] = solve(unit)[cols, np.arange(cols.size)]
    if h is None:
        return diag, None
    h = sp.csc_matrix(h)
    squares = np.zeros(n)
    for start in range(0, h.shape[1], block):
        squares += np.sum(solve(h[:, start:start + block].toarray()) ** 2, axis=1)
    return diag, squares


def _prior_precision(factor, lu, y: np.ndarray, lam: float, scale: float, step, tol: float = 0.01,
                     max_steps: int = 12) -> float:
    """kappa = lambda / lambda_p with lambda_p the fixed point of EM for the smoothing prior's precision
    (``step(lu, y, lambda_p)``: its one-step factor at lambda_p, ``_prior_scale``; 1 at the fixed point,
    the marginal likelihood's maximum over lambda_p), by the secant on log10 of both from lambda (the
    estimate's weight), within the lambda searches' range, to ``tol`` decades of lambda_p;
    ``factor(lambda_p)``: the factorisation and solution there. Where the data inform the roughness
    little, one EM step moves lambda_p by a few % however far it is from the fixed point (the
    posterior's trace gives back the prior's own roughness), so the first move is at least 0.3 decades
    and the slope comes from the secant."""
    lo, hi = np.log10(scale) - 8.0, np.log10(scale) + 3.0
    x0, f0 = np.log10(lam), np.log10(max(step(lu, y, lam), 1e-12))
    if f0 == 0.0:
        return 1.0
    x1 = float(np.clip(x0 - np.sign(f0) * max(abs(f0), 0.3), lo, hi))
    for _ in range(max_steps):
        f1 = np.log10(max(step(*factor(10**x1), 10**x1), 1e-12))
        slope = (f1 - f0) / (x1 - x0)
        x2 = x1 - f1 / slope if slope > 0 else x1 - np.sign(f1) * max(abs(f1), 0.3)  # no rise: an EM-like move
        x0, f0, x1 = x1, f1, float(np.clip(x2, max(lo, x1 - 2.0), min(hi, x1 + 2.0)))
        if abs(x1 - x0) < tol:
            break
    return lam / 10**x1


def _unseen_directions(sets: list[CellSet], n_constants: int, n_gauged: int) -> int:
    """The split's directions that move the residual but not the shifts, so the data do not see them
    (the cells' common shifts and the constants, ``_split_unknowns``), less those held otherwise: the
    gauged means of the constants ``common_constants`` and, per connected group of cells, the shift
    common to every residual (which moves no roughness)."""
    from scipy.sparse.csgraph import connected_components

    where = {(cs.col, cs.row): k for k, cs in enumerate(sets)}
    a, b = [], []
    for k, cs in enumerate(sets):
        for dc, dr in ((1, 0), (0, 1)):
            if (cs.col + dc, cs.row + dr) in where:
                a.append(k)
                b.append(where[(cs.col + dc, cs.row + dr)])
    groups = connected_components(sp.csr_matrix((np.ones(len(a)), (a, b)), shape=(len(sets), len(sets))),
                                  directed=False)[0]
    return 2 * len(sets) + n_constants - n_gauged - 2 * groups


def _prior_scale(lu, y: np.ndarray, incidence, keys: list, edges: tuple[np.ndarray, np.ndarray], lam: float,
                 n_probes: int, seed: int, unseen: int = 0) -> float:
    """The smoothing prior's scale the solution shows, kappa = lambda / lambda_p (module docstring, the
    sds): ``lambda_p = rank(L) / (u' L u + tr(L M^-1))``, the expectation step of EM for the prior's
    precision at the solution ``y`` (u' L u = |incidence' y|^2, the residual's roughness with the split),
    the trace by +-1 probes of the roughness edges (``tr(B' M^-1 B)``, max(n_probes, 48) solves), rank(L)
    twice the keys less the components of each radar's graph of neighbouring cells; ``unseen`` of those
    directions, which the data do not see (``_unseen_directions``: their posterior is the prior's, each
    adding about 1 to lambda_p times the expectation whatever lambda_p), taken out of both: kappa =
    (lambda (u' L u + tr) - unseen) / (rank - unseen)."""
    rank_l = _roughness_rank(keys, edges)
    roughness = float(np.sum(np.asarray(incidence.T @ y) ** 2))
    w = np.random.default_rng(seed + 3).choice([-1.0, 1.0], size=(incidence.shape[1], max(n_probes, 48)))
    z = np.asarray(incidence @ w)
    trace = float(np.mean(np.sum(z * lu.solve(z), axis=0)))
    return max(lam * (roughness + trace) - unseen, 0.0) / max(rank_l - unseen, 1)


def _roughness_rank(keys: list, edges: tuple[np.ndarray, np.ndarray]) -> int:
    """rank(L): twice the keys less the components of each radar's graph of neighbouring cells."""
    from scipy.sparse.csgraph import connected_components

    n_keys = len(keys)
    ia, ib = edges
    graph = sp.csr_matrix((np.ones(ia.size), (ia, ib)), shape=(n_keys, n_keys))
    return 2 * (n_keys - connected_components(graph, directed=False)[0])


def _prior_precision_lanczos(lu, y: np.ndarray, rhs: np.ndarray, lam: float, incidence, keys: list,
                             edges: tuple[np.ndarray, np.ndarray], n_probes: int, seed: int, unseen: int, scale: float,
                             tol: float = 0.01, max_steps: int = 40) -> float | None:
    """kappa = lambda / lambda_p as ``_prior_precision`` (EM's fixed point of ``_prior_scale``, the same
    probes), without a factorisation at lambda_p: ``M(mu) = M + (mu - lambda) L`` with ``L = B B'`` (B the
    ``incidence``), so ``(M + sigma L)^-1 b = (I + sigma K)^-1 M^-1 b`` with ``K = M^-1 L``, self-adjoint
    in the inner product of M. Lanczos on K from ``M^-1 b`` for the right-hand side (``M^-1 rhs = y``) and
    for each probe ``b = B w`` (one block solve by the factor at lambda, ``lu``, per step; the M-norms
    from the recurrence of ``M q``, no product with M) gives per column a tridiagonal T, and for every
    mu at once by Gauss quadrature ``b' M(mu)^-1 b = |b|^2_{M^-1} e1' (I + sigma T)^-1 e1`` (the trace's
    probes) and the roughness of ``y(mu)``, ``|b|^2_{M^-1} c' T c`` with ``c = (I + sigma T)^-1 e1``. The
    fixed point is then found on these (the root of log10 of the EM step nearest log10 lambda, within
    the lambda searches' range); Lanczos stops when two successive steps put it within ``tol``
    decades. None when it does not within ``max_steps`` (the caller factorises instead)."""
    rank_l = _roughness_rank(keys, edges)
    w = np.random.default_rng(seed + 3).choice([-1.0, 1.0], size=(incidence.shape[1], max(n_probes, 48)))
    Z = np.column_stack([rhs, np.asarray(incidence @ w)])
    X = np.column_stack([y, lu.solve(np.ascontiguousarray(Z[:, 1:]))])
    norm2 = np.sum(Z * X, axis=0)
    if np.any(norm2 <= 0):
        return None
    q, Mq = X / np.sqrt(norm2), Z / np.sqrt(norm2)
    q_prev = Mq_prev = np.zeros_like(q)
    alphas, betas = [], []
    beta_prev = np.zeros(q.shape[1])
    lo, hi = np.log10(scale) - 8.0, np.log10(scale) + 3.0
    grid = np.linspace(lo, hi, 221)
    x0, last = np.log10(lam), None

    def log_step(x: np.ndarray) -> np.ndarray:  # log10 of the EM step (``_prior_scale``) at lambda_p = 10**x
        k = len(alphas)
        T = np.zeros((q.shape[1], k, k))
        idx = np.arange(k)
        T[:, idx, idx] = np.array(alphas).T
        if k > 1:
            T[:, idx[1:], idx[:-1]] = T[:, idx[:-1], idx[1:]] = np.array(betas[:-1]).T
        theta, vec = np.linalg.eigh(T)  # Gauss quadrature: nodes theta, weights vec[0]^2
        weight = vec[:, 0, :] ** 2 * norm2[:, None]
        sigma = (10.0 ** np.asarray(x) - lam)[:, None, None]
        inverse = 1.0 / (1.0 + sigma * theta[None])  # (points, columns, nodes)
        roughness = np.sum(weight[0] * theta[0] * inverse[:, 0] ** 2, axis=1)
        trace = np.mean(np.sum(weight[1:] * inverse[:, 1:], axis=2), axis=1)
        step = (10.0 ** np.asarray(x) * (roughness + trace) - unseen) / max(rank_l - unseen, 1)
        return np.log10(np.maximum(step, 1e-12))

    for _ in range(max_steps):
        Lq = np.asarray(incidence @ np.asarray(incidence.T @ q))
        alpha = np.sum(q * Lq, axis=0)
        v = lu.solve(np.ascontiguousarray(Lq)) - alpha * q - beta_prev * q_prev
        Mv = Lq - alpha * Mq - beta_prev * Mq_prev
        beta = np.sqrt(np.maximum(np.sum(v * Mv, axis=0), 0.0))
        alphas.append(alpha)
        betas.append(beta)
        f = log_step(grid)
        near = None
        for a in np.flatnonzero(np.sign(f[:-1]) != np.sign(f[1:])):
            root = float(grid[a] - f[a] * (grid[a + 1] - grid[a]) / (f[a + 1] - f[a]))
            near = root if near is None or abs(root - x0) < abs(near - x0) else near
        if near is not None:
            for _ in range(30):  # the secant on the model from the grid's root
                f_near = log_step(np.array([near, near + 1e-4]))
                slope = (f_near[1] - f_near[0]) / 1e-4
                if slope == 0:
                    break
                step = float(np.clip(-f_near[0] / slope, -0.05, 0.05))
                near += step
                if abs(step) < 1e-6:
                    break
        if near is not None and last is not None and abs(near - last) < tol / 4 and len(alphas) >= 3:
            return lam / 10**near
        last = near
        if np.any(beta <= 1e-14 * np.maximum(np.abs(alpha), 1e-300)):
            break
        q_prev, Mq_prev, q, Mq, beta_prev = q, Mq, v / beta, Mv / beta, beta
    return None


def _factorise(matrix, n_dense: int):
    """The symmetric positive definite ``matrix`` factorised: ``_Factor``, or with ``n_dense`` dense
    last columns, ``_BorderedLU``; either has ``solve(rhs)`` and ``inverse_sums(h)``."""
    if n_dense:
        return _BorderedLU(matrix, n_dense)
    return _Factor(sp.csc_matrix(matrix))


def _constants(columns: list[tuple[int, int, float]], y: np.ndarray, sd: np.ndarray, n_radars: int):
    """The split's constants and their sds (n_radars, n_terms) from the last unknowns of the solution
    ``y`` and its sds (``_split_unknowns``: each divided by its column's scale); NaN where a radar
    has no cells."""
    n_terms = 1 + max(j for _, j, _ in columns)
    value, value_sd = np.full((n_radars, n_terms), np.nan), np.full((n_radars, n_terms), np.nan)
    start = y.size - len(columns)
    for i, (r, j, scale) in enumerate(columns):
        value[r, j], value_sd[r, j] = y[start + i] / scale, sd[start + i] / scale
    return value, value_sd


def _gcv_lambda(solve, data, n: int, dof: float, scale: float, seed: int) -> tuple[float, str]:
    """Generalised cross-validation: N misfit / (N - tr(M^-1 A))^2, the trace by fixed random probes;
    a decade grid, then a golden-section search around its best point."""
    probes = np.random.default_rng(seed + 1).choice([-1.0, 1.0], size=(n, 24))
    data_probes = data @ probes

    def gcv(log_lam: float) -> float:
        lu, _, misfit = solve(10**log_lam)
        trace = float(np.mean(np.sum(probes * lu.solve(data_probes), axis=0)))
        return dof * misfit / max(dof - trace, 1.0) ** 2

    grid = np.arange(np.log10(scale) - 8.0, np.log10(scale) + 3.01, 1.0)
    scores = [gcv(x) for x in grid]
    best = int(np.argmin(scores))
    lo, hi = grid[max(best - 1, 0)], grid[min(best + 1, grid.size - 1)]
    golden = (np.sqrt(5) - 1) / 2
    x1, x2 = hi - golden * (hi - lo), lo + golden * (hi - lo)
    f1, f2 = gcv(x1), gcv(x2)
    while hi - lo > 0.05:
        if f1 < f2:
            hi, x2, f2 = x2, x1, f1
            x1 = hi - golden * (hi - lo)
            f1 = gcv(x1)
        else:
            lo, x1, f1 = x1, x2, f2
            x2 = lo + golden * (hi - lo)
            f2 = gcv(x2)
    return 10 ** (0.5 * (lo + hi)), "generalised cross-validation"


def _discrepancy_lambda(solve, dof: float, rank: float, scale: float, fallback: float) -> tuple[float, str, float]:
    """The discrepancy principle: the lambda whose misfit equals its expected value (lambda, how
    it was chosen, the expected misfit), by Illinois regula falsi on log10(lambda)."""
    lo, hi = np.log10(scale) - 8.0, np.log10(scale) + 3.0
    _, _, m_lo = solve(10**lo)
    _, _, m_hi = solve(10**hi)
    # the noise level is estimated from the unsmoothed fit (the weights may be off by a factor)
    variance = m_lo / max(dof - rank, 1.0)
    expected = variance * dof
    if expected > m_hi:  # even the smoothest field fits within the noise: take the upper limit
        return 10**hi, f"discrepancy principle at its upper limit (noise variance factor {variance:.3f})", expected
    if not m_lo <= expected:
        return fallback, "fallback (discrepancy principle unreachable: misfit %.4g..%.4g, expected %.4g)" % (
            m_lo, m_hi, expected), expected
    # the misfit rises smoothly with lambda
    f_lo, f_hi, side, mid = m_lo - expected, m_hi - expected, 0, lo
    for _ in range(40):
        mid = (lo * f_hi - hi * f_lo) / (f_hi - f_lo)
        _, _, m_mid = solve(10**mid)
        f_mid = m_mid - expected
        if abs(f_mid) < 1e-3 * expected or hi - lo < 0.02:
            break
        if f_mid < 0:
            lo, f_lo = mid, f_mid
            f_hi = f_hi / 2 if side == -1 else f_hi
            side = -1
        else:
            hi, f_hi = mid, f_mid
            f_lo = f_lo / 2 if side == 1 else f_lo
            side = 1
    return 10**mid, f"discrepancy principle (noise variance factor {variance:.3f})", expected
