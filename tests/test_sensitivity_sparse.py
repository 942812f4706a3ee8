"""The sparse algebra of the casadi differentiator against dense LAPACK (a second path).

:class:`stackopt.sensitivity.sparse.SparseFactor` (a SuperLU factor, its 1-norm
condition estimated by Higham's estimator) against the exact 1-norm condition
of the same row-equilibrated matrix from its dense inverse, and
:func:`stackopt.sensitivity.sparse.lstsq` against :func:`numpy.linalg.lstsq`
(an SVD: the minimum-norm least-squares solution).
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse

from stackopt.sensitivity.sparse import SparseFactor, lstsq


def random_sparse(rng: np.random.Generator, rows: int, cols: int, density: float
                  ) -> np.ndarray:
    M = scipy.sparse.random(rows, cols, density=density, random_state=rng).toarray()
    return M + np.eye(rows, cols) * rng.uniform(0.5, 2.0, min(rows, cols))


@pytest.mark.parametrize("seed", range(5))
def test_factor_solves_and_estimates_the_condition(seed: int) -> None:
    rng = np.random.default_rng(seed)
    M = random_sparse(rng, 60, 60, 0.05)
    M[3] *= 1e6  # a row in other units: equilibrated away
    lu = SparseFactor(scipy.sparse.csc_matrix(M))
    Y = rng.standard_normal((60, 4))
    np.testing.assert_allclose(M @ lu.solve(Y), Y, atol=1e-9 * np.abs(Y).max())
    np.testing.assert_allclose(M @ lu.solve(Y[:, 0]), Y[:, 0], atol=1e-9)
    D = M / np.abs(M).max(axis=1, keepdims=True)
    exact = np.linalg.norm(D, 1) * np.linalg.norm(np.linalg.inv(D), 1)
    # the estimator's norm of the inverse is a lower bound, in practice within a small factor
    assert exact / 3 <= 1 / lu.rcond <= exact * (1 + 1e-8)


def test_singular_and_nearly_singular_matrices() -> None:
    rng = np.random.default_rng(7)
    M = random_sparse(rng, 30, 30, 0.1)
    M[5] = 0.0
    assert SparseFactor(scipy.sparse.csc_matrix(M)).rcond == 0.0  # exactly singular
    U, _, Vt = np.linalg.svd(rng.standard_normal((30, 30)))
    s = np.logspace(0, -14, 30)
    near = SparseFactor(scipy.sparse.csc_matrix(U @ np.diag(s) @ Vt))
    assert near.rcond < 1e-12  # refused by the differentiator's MAX_CONDITION = 1e12
    assert SparseFactor(np.zeros((0, 0))).rcond == 1.0
    assert SparseFactor(np.ones((2, 3))).rcond == 0.0  # not square


@pytest.mark.parametrize("rows, cols, rank", [(40, 40, 40), (50, 30, 30), (50, 30, 20)])
def test_lstsq_is_the_minimum_norm_least_squares_solution(rows: int, cols: int,
                                                         rank: int) -> None:
    rng = np.random.default_rng(rows + cols + rank)
    A = random_sparse(rng, rows, cols, 0.1)
    if rank < cols:  # dependent columns: the solution set is a subspace
        A = A[:, :rank] @ rng.standard_normal((rank, cols))
    b = rng.standard_normal(rows)
    expected = np.linalg.lstsq(A, b, rcond=None)[0]
    got = lstsq(scipy.sparse.csc_matrix(A), b)
    np.testing.assert_allclose(got, expected, rtol=1e-7, atol=1e-8 * np.abs(expected).max())
    assert lstsq(scipy.sparse.csc_matrix((5, 0)), np.ones(5)).shape == (0,)
