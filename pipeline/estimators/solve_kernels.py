"""Columns of a sparse matrix's inverse from its LU factors, as compiled loops (numba).

Stage 2's exact standard deviations (``field_solve``) need every column of ``M^-1``: as many
solves as unknowns; its lambda search solves for a few dozen random probes per lambda.
SuperLU's own solve (``SuperLU.solve``) takes the right-hand sides one column at a time
through its triangular factors (~15 ms a column for the network-day's 7,374 unknowns); here
a block of columns goes through ``L`` and ``U`` (``scipy.sparse.linalg.splu``'s factors,
compressed columns) together, each factor entry updating one row of the block (contiguous
in memory): ``solve_block``. For the inverse's columns (``inverse_columns``) the forward pass
starts at the block's first pivot (the unit vectors are taken in pivot order, so the rows
above it are zero). The same arithmetic as a triangular solve, summed in another order:
the columns agree with SuperLU's to rounding (~1e-15 relative).

Compiled on first use and cached on disk (``cache=True``), as ``encounter_kernels``.
"""

from __future__ import annotations

import numpy as np
from numba import njit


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
    """SuperLU's L and U as the kernels take them (compressed columns, 64-bit indices)."""
    L, U = lu.L.tocsc(), lu.U.tocsc()
    return (L.indptr.astype(np.int64), L.indices.astype(np.int64), L.data,
            U.indptr.astype(np.int64), U.indices.astype(np.int64), U.data)


def solve_block(lu, b: np.ndarray, factors=None) -> np.ndarray:
    """``A^-1 b`` for ``lu = splu(A)`` and a block of right-hand sides ``b`` (n x m), all the columns
    through the factors together (``factors``: ``factor_arrays(lu)``, kept by a caller solving again)."""
    f = factor_arrays(lu) if factors is None else factors
    z = np.zeros((b.shape[0], b.shape[1]))
    z[lu.perm_r] = b  # Pr b
    _solve_in_place(*f, z, 0)
    return z[lu.perm_c]


def inverse_columns(lu, block: int = 64):
    """The columns of ``A^-1`` for ``lu = splu(A)``, a block at a time: yields (columns, X) with
    ``X = A^-1[:, columns]`` (n x len(columns)). The blocks follow the factorisation's row
    pivots (each block's unit vectors are consecutive pivots), so ``columns`` are not in order;
    together they are every column once."""
    n = lu.shape[0]
    l_ptr, l_idx, l_val, u_ptr, u_idx, u_val = factor_arrays(lu)
    # Pr A Pc = L U: A^-1 e_j = Pc U^-1 L^-1 Pr e_j, and Pr e_j = e_{perm_r[j]}
    row_of_pivot = np.empty(n, np.int64)
    row_of_pivot[lu.perm_r] = np.arange(n)  # the column j of A^-1 whose unit vector lands at pivot k
    for first in range(0, n, block):
        m = min(block, n - first)
        z = _unit_block(l_ptr, l_idx, l_val, u_ptr, u_idx, u_val, first, m, n)
        yield row_of_pivot[first:first + m], z[lu.perm_c]
