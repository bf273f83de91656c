"""Columns of a sparse matrix's inverse from its LU factors, as compiled loops (numba).

Stage 2's exact standard deviations (``field_solve``) need every column of ``M^-1``: as many
solves as unknowns; its lambda search solves for a few dozen random probes per lambda.
SuperLU's own solve (``SuperLU.solve``) takes the right-hand sides one column at a time
through its triangular factors (~15 ms a column for the network-day's 7,374 unknowns); here
a block of columns goes through ``L`` and ``U`` (``scipy.sparse.linalg.splu``'s factors,
compressed columns) together, each factor entry updating one row of the block (contiguous
in memory): ``solve_block``. For the inverse's columns (``inverse_diagonal_and_squares``) the
blocks are unit vectors taken in pivot order, so the forward pass starts at the block's first
pivot (the rows above it are zero); each block's ``sum((H' x)^2)`` (the sandwich) is made in
one pass over H's entries, and the blocks are shared among the cores. The same arithmetic as a triangular solve, summed in another order:
the columns agree with SuperLU's to rounding (~1e-15 relative).

Compiled on first use and cached on disk (``cache=True``), as ``encounter_kernels``.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange


@njit(cache=True, error_model="numpy")
def _unit_block(l_ptr, l_idx, l_val, u_ptr, u_idx, u_val, first, m, n):
    """Z = U^-1 L^-1 [e_first, ..., e_first+m-1] (n x m, row-major), in the factors' own (pivot)
    order: the forward pass from column ``first`` (rows above it stay zero), then the backward pass."""
    z = np.zeros((n, m))
    for r in range(m):
        z[first + r, r] = 1.0
    _solve_in_place(l_ptr, l_idx, l_val, u_ptr, u_idx, u_val, z, first)
    return z


@njit(cache=True, error_model="numpy")
def _solve_in_place(l_ptr, l_idx, l_val, u_ptr, u_idx, u_val, z, first):
    """z <- U^-1 L^-1 z for z (n x m, row-major) whose rows above ``first`` are zero."""
    n, m = z.shape
    for c in range(first, n):  # L: unit diagonal, stored
        for p in range(l_ptr[c], l_ptr[c + 1]):
            i = l_idx[p]
            if i > c:
                v = l_val[p]
                for r in range(m):
                    z[i, r] -= v * z[c, r]
    for c in range(n - 1, -1, -1):  # U: diagonal last in its column's entries or anywhere: found first
        d = 0.0
        for p in range(u_ptr[c], u_ptr[c + 1]):
            if u_idx[p] == c:
                d = u_val[p]
        inv = 1.0 / d
        for r in range(m):
            z[c, r] *= inv
        for p in range(u_ptr[c], u_ptr[c + 1]):
            i = u_idx[p]
            if i < c:
                v = u_val[p]
                for r in range(m):
                    z[i, r] -= v * z[c, r]


def factor_arrays(lu):
    """SuperLU's L and U as the kernels take them (compressed columns, scipy's own index arrays: no
    copy, ~0.3 s for the 25.6M entries of the 600 km grid's factors)."""
    L, U = lu.L.tocsc(), lu.U.tocsc()
    return L.indptr, L.indices, L.data, U.indptr, U.indices, U.data


def solve_block(lu, b: np.ndarray, factors=None) -> np.ndarray:
    """``A^-1 b`` for ``lu = splu(A)`` and a block of right-hand sides ``b`` (n x m), all the columns
    through the factors together (``factors``: ``factor_arrays(lu)``, kept by a caller solving again)."""
    f = factor_arrays(lu) if factors is None else factors
    z = np.zeros((b.shape[0], b.shape[1]))
    z[lu.perm_r] = b  # Pr b
    _solve_in_place(*f, z, 0)
    return z[lu.perm_c]


@njit(cache=True, error_model="numpy")
def _squared_norms(h_ptr, h_idx, h_val, x):
    """Per column r of x (n x m, row-major): sum over H's columns k of (H[:, k]' x[:, r])^2, for H
    (n x K) in compressed columns."""
    m = x.shape[1]
    out = np.zeros(m)
    acc = np.empty(m)
    for k in range(h_ptr.size - 1):
        for r in range(m):
            acc[r] = 0.0
        for p in range(h_ptr[k], h_ptr[k + 1]):
            i = h_idx[p]
            v = h_val[p]
            for r in range(m):
                acc[r] += v * x[i, r]
        for r in range(m):
            out[r] += acc[r] * acc[r]
    return out


@njit(parallel=True, cache=True, error_model="numpy")
def _inverse_sums(l_ptr, l_idx, l_val, u_ptr, u_idx, u_val, perm_c, row_of_pivot, h_ptr, h_idx, h_val, block):
    """For every column j of A^-1 (by its pivot position k: j = row_of_pivot[k]): its diagonal entry
    and, for an H with columns (``h_ptr`` of size > 1), ``sum((H' A^-1[:, j])^2)``; the blocks of
    ``block`` unit vectors in parallel (each block's arithmetic is its own: the same bits on any
    number of threads)."""
    n = l_ptr.size - 1
    n_blocks = (n + block - 1) // block
    diag = np.zeros(n)
    squares = np.zeros(n)
    for b in prange(n_blocks):
        first = b * block
        m = min(block, n - first)
        z = _unit_block(l_ptr, l_idx, l_val, u_ptr, u_idx, u_val, first, m, n)
        x = np.empty((n, m))
        for i in range(n):
            pi = perm_c[i]
            for r in range(m):
                x[i, r] = z[pi, r]
        for r in range(m):
            diag[first + r] = x[row_of_pivot[first + r], r]
        if h_ptr.size > 1:
            q = _squared_norms(h_ptr, h_idx, h_val, x)
            for r in range(m):
                squares[first + r] = q[r]
    return diag, squares


def inverse_diagonal_and_squares(lu, h=None, block: int = 64) -> tuple[np.ndarray, np.ndarray | None]:
    """diag(A^-1) and, with a sparse H (n x K), diag(A^-1 H H' A^-1) = ``sum((H' A^-1)^2, axis=0)``
    (A symmetric), for ``lu = splu(A)``: every block of unit vectors through the factors and its squares
    in one compiled call, the blocks shared among the cores (numba's threads)."""
    import scipy.sparse as sp

    n = lu.shape[0]
    row_of_pivot = np.empty(n, np.int64)
    row_of_pivot[lu.perm_r] = np.arange(n)
    if h is None:
        h_ptr, h_idx, h_val = np.zeros(1, np.int64), np.zeros(0, np.int64), np.zeros(0)
    else:
        h = sp.csc_matrix(h)
        h_ptr, h_idx, h_val = np.asarray(h.indptr, np.int64), np.asarray(h.indices, np.int64), h.data
    by_pivot_diag, by_pivot_squares = _inverse_sums(*factor_arrays(lu), np.asarray(lu.perm_c, np.int64), row_of_pivot,
                                                    h_ptr, h_idx, h_val, block)
    diag = np.empty(n)
    diag[row_of_pivot] = by_pivot_diag
    if h is None:
        return diag, None
    squares = np.empty(n)
    squares[row_of_pivot] = by_pivot_squares
    return diag, squares
