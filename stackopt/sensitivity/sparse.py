r"""Sparse linear algebra of the casadi differentiator: one LU, its condition, least squares.

The KKT system of an open-loop equilibrium (:mod:`stackopt.sensitivity.casadi`)
has a few dozen nonzeros per row whatever the horizon, and its size grows
as T: a dense SVD (for the condition) or a dense least-squares solve grows
as :math:`T^3`.  Here the system is factored once by a sparse LU
(SuperLU, :func:`scipy.sparse.linalg.splu`), the factor solves every
parameter column, and the condition is estimated from the factor:

.. math::

    \kappa_1(M) = \|M\|_1\,\|M^{-1}\|_1,

with :math:`\|M^{-1}\|_1` by Higham's block 1-norm estimator
(:func:`scipy.sparse.linalg.onenormest`) on solves with the factor and its
transpose, the estimate LAPACK's ``gecon`` makes of a dense factor
(:func:`stackopt.lq.algebra.factor_with_rcond`).  The rows are equilibrated
first (each to unit maximum: every equation in its own units), which
changes neither the solution nor the singularity.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse
import scipy.sparse.linalg
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

#: Below this reciprocal condition of the normal equations' matrix :math:`A^\top A`
#: (:math:`\kappa(A)^2`) its columns are taken as dependent: minimum-norm LSMR instead.
NORMAL_RCOND = 1e-15
#: Iterative refinement steps of a least-squares solve by its normal equations.
REFINEMENT_STEPS = 3


def csc(value: Any) -> scipy.sparse.csc_matrix:
    """A CasADi ``DM`` (or a NumPy array) as a SciPy CSC matrix, its structural zeros kept out."""
    if isinstance(value, np.ndarray):
        return scipy.sparse.csc_matrix(np.atleast_2d(value))
    colind, row = value.sparsity().get_ccs()
    data = np.asarray(value.nonzeros(), dtype=float)
    out = scipy.sparse.csc_matrix((data, np.asarray(row, dtype=np.int64),
                                   np.asarray(colind, dtype=np.int64)),
                                  shape=(value.size1(), value.size2()))
    out.eliminate_zeros()
    return out


class SparseFactor:
    r"""The sparse LU of a row-equilibrated square matrix, and its reciprocal condition.

    ``rcond`` estimates :math:`1/\kappa_1(DM)` with :math:`D` the row scaling
    (0.0 for a matrix SuperLU finds exactly singular, or a non-finite one;
    NaN, not estimated, with ``condition=False``);
    ``solve`` returns :math:`M^{-1} Y` for a vector or a block of columns.
    """

    def __init__(self, M: Any, condition: bool = True) -> None:
        A = csc(M) if not scipy.sparse.issparse(M) else scipy.sparse.csc_matrix(M)
        self.shape = A.shape
        rows = np.asarray(abs(A).max(axis=1).todense()).ravel() if A.nnz else np.zeros(A.shape[0])
        self.scale = 1.0 / np.where(rows > 0, rows, 1.0)
        A = scipy.sparse.csc_matrix(scipy.sparse.diags(self.scale) @ A)
        self.lu: Any = None
        self.rcond = 0.0
        if A.shape[0] != A.shape[1] or not np.all(np.isfinite(A.data)):
            return
        if A.shape[0] == 0:
            self.rcond = 1.0
            return
        try:
            self.lu = scipy.sparse.linalg.splu(A)
        except RuntimeError:  # "Factor is exactly singular"
            return
        if not condition:  # a Newton step's factor: its condition is not asked
            self.rcond = np.nan
            return
        norm = float(abs(A).sum(axis=0).max())
        n = A.shape[0]
        inverse = scipy.sparse.linalg.LinearOperator(
            (n, n), matvec=self.lu.solve, rmatvec=lambda v: self.lu.solve(v, trans="T"),
            matmat=self.lu.solve, rmatmat=lambda V: self.lu.solve(V, trans="T"), dtype=float)
        # onenormest needs n >= its block size t = 2 (a 1-by-1 inverse is its own norm)
        est = abs(float(self.lu.solve(np.ones(1))[0])) if n == 1 else \
            float(scipy.sparse.linalg.onenormest(inverse))
        rcond = 1.0 / (norm * est) if norm * est > 0 else 0.0
        self.rcond = rcond if np.isfinite(rcond) else 0.0

    def solve(self, Y: Any) -> FloatArray:
        """The solution of ``M X = Y`` (Y dense, a vector or columns)."""
        Y = np.asarray(Y, dtype=float)
        rhs = self.scale.reshape((-1,) + (1,) * (Y.ndim - 1)) * Y
        if rhs.size == 0:
            return np.zeros(rhs.shape)
        return np.asarray(self.lu.solve(np.ascontiguousarray(rhs)), dtype=float)


def lstsq(A: Any, b: FloatArray) -> FloatArray:
    r"""A least-squares solution of :math:`A v = b`, A sparse (empty v when A has no column).

    A square A of reciprocal condition above :data:`NORMAL_RCOND` by its own
    sparse LU (the solution).  Otherwise by the normal equations
    :math:`A^\top A\, v = A^\top b`: one sparse LU of :math:`A^\top A` and
    :data:`REFINEMENT_STEPS` steps of refinement on the least-squares residual
    (:math:`r = b - Av`, :math:`A^\top A\,\delta = A^\top r`), which recover
    most of the accuracy the squared condition costs.  Where :math:`A^\top A`
    is singular (reciprocal condition below :data:`NORMAL_RCOND`: dependent
    columns, the multipliers are not unique) the minimum-norm solution, by
    LSMR (:func:`scipy.sparse.linalg.lsmr`) to round-off tolerances.
    """
    A = csc(A) if not scipy.sparse.issparse(A) else scipy.sparse.csc_matrix(A)
    b = np.asarray(b, dtype=float).ravel()
    if A.shape[1] == 0:
        return np.zeros(0)
    if A.shape[0] == A.shape[1]:
        own = SparseFactor(A)
        if own.rcond > NORMAL_RCOND:
            return own.solve(b)
    factor = SparseFactor(A.T @ A)
    if factor.rcond > NORMAL_RCOND:
        v = factor.solve(A.T @ b)
        for _ in range(REFINEMENT_STEPS):
            v = v + factor.solve(A.T @ (b - A @ v))
        if np.all(np.isfinite(v)):
            return v
    return np.asarray(scipy.sparse.linalg.lsmr(A, b, atol=1e-15, btol=1e-15, conlim=1e18,
                                               maxiter=20 * max(A.shape))[0], dtype=float)


__all__ = ["NORMAL_RCOND", "REFINEMENT_STEPS", "SparseFactor", "csc", "lstsq"]
