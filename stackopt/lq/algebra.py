r"""Dense factorizations the LQ sweeps share: an LU with its reciprocal condition.

The followers' stacked stationarity systems (open-loop pivots, feedback stage
systems: :mod:`stackopt.lq.response`, :mod:`stackopt.lq.fse`,
:mod:`stackopt.lq.affine`) are solved by
one LU each, and refused as singular (their Nash response not unique) below
:data:`NASH_RCOND`.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.linalg.lapack
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

#: Reciprocal condition number (1-norm; of the FB stage systems after row
#: equilibration, of the OL pivots exactly) below which
#: the followers' stacked stationarity system is taken as singular: their Nash
#: response is then not unique (or does not exist), and a solve refuses it.
NASH_RCOND = 1e-11

_getrf, _getrs, _gecon = scipy.linalg.lapack.get_lapack_funcs(
    ("getrf", "getrs", "gecon"), dtype=np.float64)


class LUFactor(NamedTuple):
    """An LU factorization of a (row-scaled) matrix and its reciprocal condition."""

    lu: FloatArray
    piv: NDArray[np.int32]
    scale: FloatArray | None
    rcond: float

    def solve(self, Y: FloatArray) -> FloatArray:
        """The solution of ``M X = Y``."""
        rhs = Y if self.scale is None else self.scale[:, None] * Y
        x, _ = _getrs(self.lu, self.piv, rhs)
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
    lu, piv, info = _getrf(M)
    if info != 0:
        return LUFactor(lu, piv, scale, 0.0)
    rcond, _ = _gecon(lu, float(np.abs(M).sum(axis=0).max()), norm="1")
    return LUFactor(lu, piv, scale, float(rcond) if np.isfinite(rcond) else 0.0)


__all__ = ["NASH_RCOND", "LUFactor", "factor_with_rcond"]
