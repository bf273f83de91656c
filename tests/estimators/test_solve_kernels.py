"""Stage 2's compiled triangular solves (``solve_kernels``) against the dense inverse."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from pipeline.estimators.field_solve import _Factor
from pipeline.estimators.solve_kernels import inverse_diagonal_and_squares, solve_block


def _spd(n: int, seed: int) -> sp.csc_matrix:
    """A sparse symmetric positive definite matrix with a grid Laplacian's pattern and random blocks."""
    rng = np.random.default_rng(seed)
    side = int(np.sqrt(n))
    grid = sp.diags([np.ones(side - 1), np.ones(side - 1)], [-1, 1])
    lap = sp.kron(sp.identity(side), grid) + sp.kron(grid, sp.identity(side))
    a = sp.csr_matrix(lap.multiply(rng.uniform(0.1, 1.0, lap.shape)))
    a = a + a.T
    return sp.csc_matrix(a + sp.diags(np.asarray(abs(a).sum(axis=1)).ravel() + rng.uniform(0.5, 2.0, side * side)))


def test_inverse_sums_and_block_solves_match_the_dense_inverse():
    m = _spd(144, 2)
    dense_inverse = np.linalg.inv(m.toarray())
    for lu in (splu(m), splu(m, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})):
        h = sp.random(m.shape[0], 30, density=0.05, random_state=4, format="csr")
        diag, squares = inverse_diagonal_and_squares(lu, h, block=10)  # 15 blocks, the last short
        np.testing.assert_allclose(diag, np.diag(dense_inverse), rtol=1e-12)
        np.testing.assert_allclose(squares, np.diag(dense_inverse @ (h @ h.T).toarray() @ dense_inverse), rtol=1e-11)
        assert inverse_diagonal_and_squares(lu)[1] is None
        b = np.random.default_rng(3).normal(size=(m.shape[0], 5))
        np.testing.assert_allclose(solve_block(lu, b), dense_inverse @ b, rtol=1e-11, atol=1e-13)


def test_the_factor_solves_vectors_blocks_and_gives_the_inverse():
    m = _spd(100, 5)
    factor = _Factor(m)
    b = np.random.default_rng(1).normal(size=(100, 3))
    dense_inverse = np.linalg.inv(m.toarray())
    np.testing.assert_allclose(factor.solve(b[:, 0]), dense_inverse @ b[:, 0], rtol=1e-11, atol=1e-13)
    np.testing.assert_allclose(factor.solve(b), dense_inverse @ b, rtol=1e-11, atol=1e-13)
    np.testing.assert_allclose(factor.inverse_sums()[0], np.diag(dense_inverse), rtol=1e-11)

