r"""QP backend, the polish: a QP's interior-point solution made exact on its active set.

The sparse KKT solves of a :class:`~stackopt.backends.qp.system.QPSystem`:
the equality-constrained QP of an active set (one sparse LU per active set,
or a Schur complement on the active rows of a re-used system,
:class:`SchurPolish`), the primal active-set corrections from the slacks of
an interior-point solution (:func:`polish_system`) or from the last
verified active set (:func:`warm_polish`), and the QP without inequality
rows (:func:`equality_solve`).  numpy/scipy only.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ...residuals import relative
from .system import QPSystem

FloatArray = NDArray[np.float64]

#: LU factors (active sets) kept per system: bounded, since the factors of a long
#: horizon take megabytes.
FACTORS_PER_SYSTEM = 2

#: Polish of a re-used system by the Schur complement on its active rows (see
#: :class:`SchurPolish`) only while the cached columns
#: :math:`K_0^{-1} [G^\top; 0]` (restricted to z) have at most this many entries
#: (8 MB; at most :data:`~stackopt.backends.qp.system.SYSTEM_CACHE_SIZE` systems are
#: kept); larger systems keep one sparse LU per active set.
SCHUR_MAX_ENTRIES = 2**20

#: Below this ratio of Cholesky pivots of the Schur complement (condition about
#: 1e12 or worse) the active set is solved by the direct LU instead.
SCHUR_MIN_PIVOT = 1e-6

#: Polish: a row is guessed active when its slack at the interior-point
#: solution is below this, relative to the row's scale.
POLISH_ACTIVE_RTOL = 1e-7

#: Polish: at most this many active-set corrections of the initial guess.
POLISH_ITERATIONS = 8


class SchurPolish:
    r"""Equality-constrained solves of one system by a Schur complement on the active rows.

    With :math:`K_0 = [[P, E^\top], [E, 0]]` (factorized once) and
    :math:`\hat G = [G, 0]`, the KKT system of the active set :math:`\mathcal A`,
    :math:`[[K_0, \hat G_{\mathcal A}^\top], [\hat G_{\mathcal A}, 0]]`, is solved as

    .. math::

        w_0 = K_0^{-1} [0; e],\quad W = K_0^{-1} \hat G^\top,\quad
        (\hat G_{\mathcal A} W_{\mathcal A})\, \mu = \hat G_{\mathcal A} w_0 - h_{\mathcal A},
        \quad z = w_0 - W_{\mathcal A} \mu,

    a dense :math:`|\mathcal A| \times |\mathcal A|` solve (the Schur
    complement is symmetric positive definite for independent active rows).
    The columns of W (their z part) are computed on first use and kept, so a
    re-solve from a new :math:`x_0` with a new active set costs one
    back-substitution plus the columns of rows never active before, instead of a
    new sparse LU of the whole KKT matrix.  Exact linear algebra: the same
    solution as the direct LU of ``_equality_qp`` up to rounding.
    """

    def __init__(self, system: QPSystem, lu: Any) -> None:
        self.lu = lu
        self.nz = system.P.shape[0]
        self.size = self.nz + system.E.shape[0]
        self.G = system.G.tocsr()
        self.columns = np.empty((self.nz, self.G.shape[0]))
        self.known = np.zeros(self.G.shape[0], dtype=bool)

    @classmethod
    def of(cls, system: QPSystem) -> SchurPolish | None:
        """Factorize :math:`K_0` of ``system``; None if too large or singular."""
        import scipy.sparse
        import scipy.sparse.linalg

        if system.P.shape[0] * system.G.shape[0] > SCHUR_MAX_ENTRIES:
            return None
        K0 = scipy.sparse.bmat([[system.P, system.E.T], [system.E, None]], format="csc")
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", scipy.sparse.linalg.MatrixRankWarning)
                return cls(system, scipy.sparse.linalg.splu(K0))
        except RuntimeError:  # singular K0 (dependent equality rows): keep the direct LU
            return None

    def solve(self, system: QPSystem, active: NDArray[np.bool_]
              ) -> tuple[FloatArray, FloatArray] | None:
        """(z, multipliers of the active rows), or None for a doubtful Schur complement.

        None when it is singular or ill-conditioned (Cholesky pivot ratio below
        :data:`SCHUR_MIN_PIVOT`); the caller then factorizes the KKT matrix directly.
        """
        import scipy.linalg

        if system.base_solution is None:
            w0 = self.lu.solve(np.concatenate([np.zeros(self.nz), system.e]))
            system.base_solution = w0[:self.nz]
        z0 = system.base_solution
        rows = np.flatnonzero(active)
        if rows.size == 0:
            return z0.copy(), np.zeros(0)
        new = rows[~self.known[rows]]
        if new.size:
            rhs = np.zeros((self.size, new.size))
            rhs[:self.nz] = self.G[new].T.toarray()
            self.columns[:, new] = self.lu.solve(rhs)[:self.nz]
            self.known[new] = True
        W = self.columns[:, rows]
        GA = self.G[rows]
        S = GA @ W
        try:
            factor = scipy.linalg.cho_factor(0.5 * (S + S.T))
        except np.linalg.LinAlgError:  # dependent active rows: a degenerate active set
            return None
        pivots = np.abs(np.diag(factor[0]))
        if pivots.min() <= SCHUR_MIN_PIVOT * pivots.max():
            return None  # nearly dependent rows: leave it to the direct LU
        mu = scipy.linalg.cho_solve(factor, GA @ z0 - system.h[rows])
        z = z0 - W @ mu
        if not (np.all(np.isfinite(z)) and np.all(np.isfinite(mu))):
            return None
        return z, mu


def _schur_polish(system: QPSystem) -> SchurPolish | None:
    """The system's :class:`SchurPolish`, built once it is re-used (one LU met before).

    A system polished only once keeps the single direct LU of its active set
    (what a first solve costs); from the second active set on, factorizing
    :math:`K_0` once is cheaper than one LU per active set.
    """
    if "polish" not in system.schur and system.factors:
        system.schur["polish"] = SchurPolish.of(system)
    return system.schur.get("polish")


def _equality_qp(system: QPSystem, active: NDArray[np.bool_]
                 ) -> tuple[FloatArray, FloatArray] | None:
    """Solve the QP with the rows ``active`` of G as equalities: (z, their multipliers)."""
    import scipy.sparse
    import scipy.sparse.linalg

    nE, nz = system.E.shape[0], system.P.shape[0]
    key = np.packbits(active).tobytes() + active.size.to_bytes(8, "little")
    if key not in system.factors:
        schur = _schur_polish(system)
        solved = None if schur is None else schur.solve(system, active)
        if solved is not None:
            return solved
        # The direct LU: a system's first active set, or a doubtful Schur complement.
        GA = system.G[np.flatnonzero(active)]
        K = scipy.sparse.bmat([[system.P, system.E.T, GA.T], [system.E, None, None],
                               [GA, None, None]], format="csc")
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", scipy.sparse.linalg.MatrixRankWarning)
                factor = scipy.sparse.linalg.splu(K)
        except RuntimeError:  # singular KKT matrix: a degenerate active set
            factor = None
        if len(system.factors) >= FACTORS_PER_SYSTEM:
            system.factors.pop(next(iter(system.factors)))
        system.factors[key] = factor
    factor = system.factors[key]
    if factor is None:
        return None
    sol = factor.solve(np.concatenate([np.zeros(nz), system.e, system.h[active]]))
    if not np.all(np.isfinite(sol)):
        return None
    return sol[:nz], sol[nz + nE:]


def equality_solve(system: QPSystem
                   ) -> tuple[FloatArray, FloatArray, dict[str, float]] | None:
    r"""A QP without inequality rows by its KKT system: (z, multipliers of E, residual).

    .. math::

        \begin{bmatrix} P & E^\top \\ E & 0 \end{bmatrix}
        \begin{bmatrix} z \\ \nu \end{bmatrix} = \begin{bmatrix} 0 \\ e \end{bmatrix},

    one sparse LU kept in ``system.factors`` (re-solves from another
    :math:`x_0` are one back-substitution).  The residuals: ``leader_stationarity``
    :math:`P z + E^\top \nu` relative to its terms, ``leader_constraints``
    :math:`E z - e` relative to :math:`\max(1, |z|)`.  None when
    the KKT matrix is singular (for the system of
    :func:`~stackopt.backends.qp.system.leader_system`:
    the believed followers' response is not unique) or the solve not finite.
    """
    import scipy.sparse
    import scipy.sparse.linalg

    if system.G.shape[0]:
        raise ValueError("equality_solve: the system has inequality rows")
    nz = system.P.shape[0]
    if b"equality" not in system.factors:
        K = scipy.sparse.bmat([[system.P, system.E.T], [system.E, None]], format="csc")
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", scipy.sparse.linalg.MatrixRankWarning)
                system.factors[b"equality"] = scipy.sparse.linalg.splu(K)
        except RuntimeError:  # exactly singular
            system.factors[b"equality"] = None
    factor = system.factors[b"equality"]
    if factor is None:
        return None
    sol = factor.solve(np.concatenate([np.zeros(nz), system.e]))
    if not np.all(np.isfinite(sol)):
        return None
    z, nu = sol[:nz], sol[nz:]
    Pz, Etnu = system.P @ z, system.E.T @ nu
    scale = max(1.0, float(np.max(np.abs(z), initial=0.0)))
    stat = relative(Pz + Etnu, Pz, Etnu)
    feas = float(np.max(np.abs(system.E @ z - system.e), initial=0.0)) / scale
    return z, nu, {"leader_stationarity": float(stat), "leader_constraints": feas}


def _active_set_loop(system: QPSystem, active: NDArray[np.bool_],
                     tol: FloatArray) -> FloatArray | None:
    r"""Primal active-set corrections from ``active``: the verified solution, or None.

    ``tol``: the violation each row of :math:`G z \le h` may show, per row.
    """
    for _ in range(POLISH_ITERATIONS):
        solved = _equality_qp(system, active)
        if solved is None:
            return None
        zp, mu = solved
        violated = system.G @ zp - system.h > tol
        negative = np.zeros_like(active)
        negative[np.flatnonzero(active)] = mu < -1e-8 * (1.0 + float(np.abs(mu).max(initial=0)))
        if not violated.any() and not negative.any():
            return zp
        active = (active | violated) & ~negative
    return None


def polish_system(system: QPSystem, z: FloatArray) -> FloatArray | None:
    r"""Active-set refinement of an interior-point solution ``z`` (as OSQP's polish).

    The rows of :math:`G z \le h` whose slack is below :data:`POLISH_ACTIVE_RTOL`
    (relative) are taken as active and the equality-constrained QP is solved
    exactly by a sparse LU of its KKT matrix
    :math:`[[P, E^\top, G_A^\top], [E, 0, 0], [G_A, 0, 0]]`.  A few primal
    active-set corrections follow when the guess is off (violated rows join the
    set, rows with negative multipliers leave it; :data:`POLISH_ITERATIONS` at
    most), so that even an interior-point solution that could not resolve a
    tiny bound is corrected.  The result is kept only if it is feasible, the
    multipliers of the active rows are :math:`\ge 0` and the objective is not
    worse than at ``z``.

    Returns
    -------
    ndarray or None
        The polished ``z``, or None when no verified active set was found.
    """
    if system.G.shape[0] == 0:
        return None
    row_scale = np.abs(system.h) + abs(system.G) @ np.abs(z)
    scale = 1.0 + row_scale
    tol = 1e-9 * float(scale.max())
    # Violations are judged per row, relative to the row's own size (with a
    # floor of 1e-15 of the largest): one absolute tolerance would accept a
    # point outside a box much smaller than it (bounds ~1e-10 on the controls of
    # a unit-scale state).
    row_tol = 1e-9 * row_scale + 1e-15 * float(scale.max())
    guess = system.h - system.G @ z <= POLISH_ACTIVE_RTOL * scale
    # From the slack-based guess, else (a degenerate guess, e.g. both sides of a
    # tiny box) from the empty set.
    for start in (guess, np.zeros_like(guess)):
        found = _active_set_loop(system, start, row_tol)
        if found is not None:
            break
    else:
        return None
    zp = found
    if np.max(np.abs(system.E @ zp - system.e), initial=0.0) > tol:
        return None
    before, after = float(z @ (system.P @ z)), float(zp @ (system.P @ zp))
    if after > before * (1.0 + 1e-9) + 1e-12 * tol:
        return None
    system.warm["active"] = system.h - system.G @ zp <= POLISH_ACTIVE_RTOL * scale
    return zp


def warm_polish(system: QPSystem) -> FloatArray | None:
    r"""The QP solved from the active set of the system's last verified polish, no interior point.

    A re-solve (another :math:`x_0`) mostly keeps the active set.  From it,
    the same primal active-set corrections as :func:`polish_system`; the
    result is kept only if it is feasible (:math:`E z = e`, :math:`G z \le h`
    per row) with multipliers :math:`\ge 0` on the active rows: the KKT
    conditions of the convex QP, so it is its solution.  None when there is
    no previous active set or it does not verify (the caller then runs
    Clarabel and :func:`polish_system`).
    """
    active = system.warm.get("active")
    if active is None or system.G.shape[0] == 0:
        return None
    first = _equality_qp(system, active)
    if first is None:
        return None
    row_scale = np.abs(system.h) + abs(system.G) @ np.abs(first[0])
    scale = 1.0 + row_scale
    row_tol = 1e-9 * row_scale + 1e-15 * float(scale.max())
    zp = _active_set_loop(system, active, row_tol)
    if zp is None or np.max(np.abs(system.E @ zp - system.e), initial=0.0) \
            > 1e-9 * float(scale.max()):
        return None
    system.warm["active"] = system.h - system.G @ zp <= POLISH_ACTIVE_RTOL * scale
    return zp


__all__ = ["FACTORS_PER_SYSTEM", "POLISH_ACTIVE_RTOL", "POLISH_ITERATIONS",
           "SCHUR_MAX_ENTRIES", "SCHUR_MIN_PIVOT", "SchurPolish", "equality_solve",
           "polish_system", "warm_polish"]
