r"""Dense factorizations the LQ sweeps share: an LU with its reciprocal condition.

The followers' stacked stationarity systems (open-loop pivots, feedback stage
systems: :mod:`stackopt.lq.response`, :mod:`stackopt.lq.fse`,
:mod:`stackopt.lq.affine`) are solved by
one LU each, and refused as singular (their Nash response not unique) below
:data:`NASH_RCOND`.
"""

from __future__ import annotations

from functools import cache
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

#: Reciprocal condition number (1-norm; of the FB stage systems after row
#: equilibration, of the OL pivots exactly) below which
#: the followers' stacked stationarity system is taken as singular: their Nash
#: response is then not unique (or does not exist), and a solve refuses it.
NASH_RCOND = 1e-11


@cache
def lapack(name: str) -> Any:
    """The float64 LAPACK routine ``name`` of scipy (e.g. ``"gesv"``), imported at first use.

    Importing scipy.linalg costs about a fifth of a second, and the batched
    recursions (the Monte Carlo study's kernel) call no LAPACK routine: the LQ
    modules ask for the routines where they solve single systems.
    """
    import scipy.linalg.lapack

    return scipy.linalg.lapack.get_lapack_funcs(name, dtype=np.float64)


@cache
def blas(name: str) -> Any:
    """The float64 BLAS routine ``name`` of scipy (e.g. ``"gemm"``), imported as :func:`lapack`."""
    import scipy.linalg.blas

    return scipy.linalg.blas.get_blas_funcs(name, dtype=np.float64)


class LUFactor(NamedTuple):
    """An LU factorization of a (row-scaled) matrix and its reciprocal condition."""

    lu: FloatArray
    piv: NDArray[np.int32]
    scale: FloatArray | None
    rcond: float

    def solve(self, Y: FloatArray) -> FloatArray:
        """The solution of ``M X = Y``."""
        rhs = Y if self.scale is None else self.scale[:, None] * Y
        x, _ = lapack("getrs")(self.lu, self.piv, rhs)
        return np.asarray(x)


def factor_with_rcond(M: FloatArray, *, equilibrate: bool = False) -> LUFactor:
    r"""LU-factor ``M`` (rows scaled to unit maxima with ``equilibrate``); its rcond estimate.

    The 1-norm reciprocal condition of LAPACK ``gecon``.  Scaling the rows
    (one follower's conditions in its own units) changes neither the solution
    nor the singularity, only the estimate; the OL pivots :math:`I + S \Pi`
    need none.
    """
    scale = None
    if equilibrate:
        rows = np.abs(M).max(axis=1)
        scale = 1.0 / np.where(rows > 0, rows, 1.0)
        M = scale[:, None] * M
    lu, piv, info = lapack("getrf")(M)
    if info != 0:
        return LUFactor(lu, piv, scale, 0.0)
    rcond, _ = lapack("gecon")(lu, float(np.abs(M).sum(axis=0).max()), norm="1")
    return LUFactor(lu, piv, scale, float(rcond) if np.isfinite(rcond) else 0.0)


__all__ = ["NASH_RCOND", "LUFactor", "blas", "factor_with_rcond", "lapack"]
