r"""Realize a leader strategy, check it and grade it: the pipeline every backend shares.

A backend computes the leader's strategy only (:class:`Strategy`): an
open-loop plan or feedback gains, the follower response it anticipated (under
its belief) and the residuals of the leader's own optimality conditions
against that belief.  :func:`realize` turns it into the :class:`~stackopt.Result`
the same way for every backend:

1. **The play.**  The TRUE follower's response to the announced strategy,
   the states and both costs, in a numerically stable form: the follower's
   Riccati closed-loop law for a quadratic follower (never an open-loop
   re-roll of the plans, which multiplies rounding by :math:`|A|^T` on
   unstable dynamics), the shooting states of a convex solve otherwise.
2. **The checks**, one set of residuals with one scaling (:func:`relative`):

   .. math::

       r = \frac{\max_i |e_i|}{\max(\max_j \max_i |a^{(j)}_i|,\ \mathrm{tiny})}

   for an equation :math:`e = \sum_j a^{(j)}` whose terms are :math:`a^{(j)}`
   (maxima over all stages), so that :math:`r \approx 10^{-16}` means exact to
   rounding, whatever the units.  They are the leader's conditions against
   its belief (from the backend), the TRUE follower's optimality at the
   realized play, every player's constraint violation and the dynamics.
3. **The grade** (:func:`grade`): ``optimal`` iff every residual is at most
   ``tol`` (:data:`DEFAULT_TOL`, the ``tol`` option of every backend);
   a residual above ``tol`` gives ``optimal_inaccurate``, above
   :data:`GROSS_TOL` ``infeasible`` (a constraint) or ``solver_error``
   (anything else but the :data:`OUTCOMES`); each with an
   :class:`~stackopt.InaccurateSolutionWarning` naming the residual and its
   value.  Non-finite numbers are ``solver_error``.  Only ``ok`` results
   carry numbers; the others carry NaN (the rejected play is kept in
   ``stats.extra["rejected"]``).

Non-unique follower responses follow the optimistic convention of bilevel
programming: among its optimal responses the follower plays the one the
leader planned for.  So when the anticipated response is optimal for the TRUE
follower (feasible, and as good as its best response to tolerance) it is the
reported play, and ``Result.follower_unique`` says whether another optimal
response exists (with a warning when it does).  The reported ``leader_cost``
is always the cost of the reported play.
"""

from __future__ import annotations

import math
import sys
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import lqcore
from .exceptions import GameError, InaccurateSolutionWarning
from .game import LQGame, QuadraticCost
from .lqcore import closed_loop
from .result import Result, SolverStats, Status

FloatArray = NDArray[np.float64]

OPEN_LOOP = "open_loop"
FEEDBACK = "feedback"

#: Default of the ``tol`` option: the largest relative residual of an ``optimal`` result.
DEFAULT_TOL = 1e-7

#: A relative residual beyond this is not an inaccuracy but a failed solve.
GROSS_TOL = 1e-3

_TINY = float(np.finfo(float).tiny)
_EPS = float(np.finfo(float).eps)
_RANK = {s: i for i, s in enumerate(Status)}

#: Residual names that measure constraint violation (graded ``infeasible`` when gross).
FEASIBILITY = ("leader_feasibility", "follower_feasibility")

#: Residuals that measure an outcome of the game rather than the solve (the leader's
#: constraints on the REALIZED play, which a wrong belief can break): at worst
#: ``optimal_inaccurate``, so that the play is reported.
OUTCOMES = ("leader_realized_feasibility",)


_MAX = np.maximum.reduce


def relative(error: Any, *terms: Any) -> float:
    r"""The shared residual scaling: :math:`\max|e| / \max(\max_j \max|a^{(j)}|, \mathrm{tiny})`.

    Parameters
    ----------
    error : array_like, or tuple of ndarray
        The equation's residual :math:`e` (any shape; all stages at once), or
        its pieces (e.g. the stages and the terminal condition).
    *terms : array_like
        The terms :math:`a^{(j)}` the equation sums (any shapes).

    Returns
    -------
    float
        The relative residual; ``inf`` if anything is non-finite, 0 for an
        empty ``error``.
    """
    pieces = error if isinstance(error, tuple) else (error,)
    worst, size = 0.0, 0
    for piece in pieces:
        err = piece if isinstance(piece, np.ndarray) else np.asarray(piece, dtype=float)
        if err.size:
            # The reductions are called directly: on the small arrays of a single game
            # the wrappers of ndarray.max cost more than the arithmetic.
            largest = float(_MAX(np.abs(err), axis=None))
            if not math.isfinite(largest):
                return float("inf")
            worst = max(worst, largest)
            size += err.size
    if size == 0:
        return 0.0
    # The scale is the largest entry of all the terms: one reduction over them together.
    flat = [(term if isinstance(term, np.ndarray) else np.asarray(term, dtype=float)).ravel()
            for term in terms]
    joined = np.concatenate(flat) if len(flat) > 1 else flat[0] if flat else flat
    scale = float(_MAX(np.abs(joined), axis=None)) if len(joined) else 0.0
    if not (math.isfinite(scale) and math.isfinite(worst)):
        return float("inf")
    return worst / max(scale, _TINY)


def check_tol(tol: Any) -> float:
    """Return ``tol`` as a float in (0, 1), or raise a GameError naming it."""
    if isinstance(tol, bool) or not isinstance(tol, (int, float, np.floating)) \
            or not math.isfinite(tol) or not 0 < tol < 1:
        raise GameError(f"tol (the largest relative residual of an optimal result) must be "
                        f"a number in (0, 1), got {tol!r}")
    return float(tol)


@dataclass
class Strategy:
    r"""What a backend computes: the leader's announced strategy and what it anticipated.

    Attributes
    ----------
    info : {"open_loop", "feedback"}
    u_leader : ndarray or None, shape (T, m_L)
        The announced open-loop plan.
    K_leader : ndarray or None, shape (T, m_L, n)
        The announced feedback gains, :math:`u^L_t = -K^L_t x_t`.
    x, u_follower : ndarray or None, shapes (T+1, n) and (T, m_F)
        The play the leader planned on: its belief's response (states from the
        backend's stable solve, e.g. its shooting states).
    costate : ndarray or None, shape (T+1, n)
        The anticipated follower's costates :math:`p_t` (quadratic followers:
        :math:`R u^F_t + B^{F\top} p_{t+1} = 0`), when the backend has them.
    K_follower, V_follower : ndarray or None
        Feedback: the believed follower's gains (T, m_F, n) and value matrices
        (T+1, n, n).  With k followers the follower fields stack them:
        ``u_follower`` (T, sum m_j), ``costate`` (T+1, k n), ``K_follower``
        (T, sum m_j, n), ``V_follower`` (T+1, k, n, n)
        (:func:`realize_lq_followers`).
    closed_loop : tuple of ndarray or None
        Feedback: :func:`~stackopt.lqcore.closed_loop` of ``K_leader`` and
        ``K_follower``, when the backend has it.
    V_leader : ndarray or None, shape (T+1, n, n)
        Feedback on an LQ game: the leader's value matrices, for the pipeline
        to check the leader's conditions (:func:`leader_feedback_residuals`)
        in one pass with the follower's (:func:`feedback_residuals`); None
        when ``leader_residuals`` holds them.
    leader_residuals : dict of str to float
        The leader's optimality conditions against its belief, each scaled by
        :func:`relative`.
    affine : FSESolution or None
        Feedback with linear or cross cost terms: the affine policies (the
        leader's announced one and the believed follower's, with values).
    status : Status
        The numerical solver's own outcome (through the backend's
        ``STATUS_MAP``); :func:`realize` grades on top of it.
    stats : SolverStats
        The solver report.
    realization : Realization or None
        How the pipeline realizes it (:meth:`realized_by`).
    failure : str or None
        Why the backend could not compute it (:meth:`failed_on`); None if it did.
    planned_leader_cost : float
        The leader's anticipated cost, when the backend computed it (NaN:
        :func:`planned_leader_cost` computes it from the anticipated play).
    follower_unique : bool or None
        The backend's own proof that the follower's response is unique (e.g.
        a positive-definite reduced Hessian), which the realized result then
        reports; None: the pipeline's finding stands.
    """

    info: str
    stats: SolverStats
    u_leader: FloatArray | None = None
    K_leader: FloatArray | None = None
    x: FloatArray | None = None
    u_follower: FloatArray | None = None
    costate: FloatArray | None = None
    K_follower: FloatArray | None = None
    V_follower: FloatArray | None = None
    closed_loop: tuple[FloatArray, FloatArray] | None = None
    V_leader: FloatArray | None = None
    leader_residuals: dict[str, float] = field(default_factory=dict)
    status: Status = Status.OPTIMAL
    affine: lqcore.FSESolution | None = None
    realization: Realization | None = None
    failure: str | None = None
    planned_leader_cost: float = float("nan")
    follower_unique: bool | None = None

    def realized_by(self, kind: str, game: Any, x0: FloatArray, **arguments: Any) -> Strategy:
        """Mark this strategy to be realized by the pipeline's ``kind`` realizer (:func:`realize`).

        Parameters
        ----------
        kind : str
            A key of :data:`REALIZERS`.
        game : object
            The game the realizer plays (the backend's own form of it, e.g.
            the ConvexGame of an LQGame).
        x0 : ndarray, shape (n,)
            The checked initial state.
        **arguments
            The realizer's other keyword arguments: the backend's responders
            (the TRUE follower's solve) and what it knows of the belief.

        Returns
        -------
        Strategy
            ``self``.
        """
        self.realization = Realization(kind, game, x0, arguments)
        return self

    def failed_on(self, game: Any, why: str) -> Strategy:
        """Mark this strategy as not computed (the pipeline returns a failed Result).

        Parameters
        ----------
        game : object
            The game, for the shapes of the NaN result.
        why : str
            What went wrong, for the warning and ``stats.extra["accuracy"]``.

        Returns
        -------
        Strategy
            ``self``.
        """
        self.failure = why
        self.realization = Realization("failed", game, np.zeros(0), {})
        return self


@dataclass
class Realization:
    """How the pipeline realizes a strategy: the realizer and the backend's callbacks.

    Attributes
    ----------
    kind : str
        A key of :data:`REALIZERS`, or ``"failed"``.
    game : object
        The game the realizer plays.
    x0 : ndarray
        The checked initial state.
    arguments : dict
        The realizer's keyword arguments besides ``tol``.
    """

    kind: str
    game: Any
    x0: FloatArray
    arguments: dict[str, Any]


# --------------------------------------------------------------------------
# Residuals of LQ optimality conditions (batched over the stages)
# --------------------------------------------------------------------------

def follower_open_loop_residuals(A: FloatArray, B_follower: FloatArray, cost: QuadraticCost,
                                 x: FloatArray, u_follower: FloatArray,
                                 costate: FloatArray) -> dict[str, float]:
    r"""The OL follower's KKT conditions (strictly convex: they certify its BR).

    .. math::

        R u_t + S^\top x_t + r + B^\top p_{t+1} = 0 \ (t = 0..T-1), \\
        p_t = Q x_t + S u_t + q + A^\top p_{t+1} \ (t = 1..T-1), \quad
        p_T = Q_T x_T + q_T

    (:math:`S, q, r, q_T` the cost's linear and cross terms, zero for the paper's costs).

    Parameters
    ----------
    A, B_follower : ndarray
        Dynamics, shapes (n, n) and (n, m_F).
    cost : QuadraticCost
        The follower cost checked (the TRUE one).
    x : ndarray, shape (T+1, n)
    u_follower : ndarray, shape (T, m_F)
    costate : ndarray, shape (T+1, n)
        :math:`p_t` (``costate[0]`` is not used).

    Returns
    -------
    dict
        ``follower_stationarity`` and ``follower_costate``, each :func:`relative`.
    """
    Ru = u_follower @ cost.R.T
    Bp = costate[1:] @ B_follower
    # Q x_t + A' p_{t+1} for t = 1..T-1, and Q_T x_T as the row t = T (p_{T+1} = 0)
    rhs = np.empty_like(costate[1:])
    np.matmul(x[1:-1], cost.Q.T, out=rhs[:-1])
    Ap = costate[2:] @ A
    rhs[:-1] += Ap
    rhs[-1] = cost.Q_terminal @ x[-1]
    if cost.is_plain:
        return {"follower_stationarity": relative(Ru + Bp, Ru, Bp),
                "follower_costate": relative(costate[1:] - rhs, costate[1:], rhs)}
    Sx = x[:-1] @ cost.S + cost.r
    Su = np.vstack([u_follower[1:] @ cost.S.T + cost.q, cost.q_terminal[None]])
    rhs += Su
    return {"follower_stationarity": relative(Ru + Sx + Bp, Ru, Sx, Bp),
            "follower_costate": relative(costate[1:] - rhs, costate[1:], rhs, Su)}


class _Equations:
    r"""The relative residuals of several equations, from one buffer in one pass.

    Each equation gets two blocks of one flat buffer (:meth:`equation`): one
    for its error, one for its terms, stacked along the first axis.  After
    they are written, :meth:`residuals` takes one in-place :math:`|\cdot|`
    and one ``maximum.reduceat`` over all blocks and forms every equation's
    :func:`relative` from the two maxima: the same numbers as :func:`relative`
    per equation, where on the small arrays of one game the reductions per
    array cost more than the arithmetic.

    Parameters
    ----------
    size : int
        Floats all the blocks take (see :func:`_feedback_size`).
    """

    def __init__(self, size: int) -> None:
        self._buffer = np.empty(size)
        self._used = 0
        self._starts: list[int] = []
        self._names: list[str] = []

    def equation(self, name: str, error_shape: tuple[int, ...],
                 terms_shape: tuple[int, ...]) -> tuple[FloatArray, FloatArray]:
        """The blocks to write equation ``name``'s error and its stacked terms into.

        Neither may be empty (an LQ game has T, n, m >= 1): reduceat would read
        the next block's first entry as an empty block's maximum.
        """
        start = self._used
        middle = start + math.prod(error_shape)
        end = middle + math.prod(terms_shape)
        buffer = self._buffer
        self._starts += (start, middle)
        self._used = end
        self._names.append(name)
        # a buffer too small makes the slice short, which reshape refuses
        return buffer[start:middle].reshape(error_shape), buffer[middle:end].reshape(terms_shape)

    def residuals(self) -> dict[str, float]:
        """Every equation's :func:`relative` (``inf`` if anything is non-finite)."""
        used = self._buffer[:self._used]
        np.abs(used, out=used)
        maxima = np.maximum.reduceat(used, self._starts).tolist()
        out = {}
        for name, error, scale in zip(self._names, maxima[::2], maxima[1::2]):
            finite = math.isfinite(error) and math.isfinite(scale)
            out[name] = error / max(scale, _TINY) if finite else math.inf
        return out


def _feedback_size(T: int, n: int, m: int) -> int:
    """Floats one player's FB conditions take in :class:`_Equations` (m its inputs)."""
    return 3 * T * m * n + (4 * T + 3) * n * n


def _value_conditions(eqs: _Equations, name: str, V: FloatArray, cost: QuadraticCost,
                      P: FloatArray, G: FloatArray) -> None:
    r"""The value recursion of a player under played gains, as equation ``name``.

    :math:`V_t = Q + P_t^\top V_{t+1} P_t + G_t^\top R G_t`, :math:`V_T = Q_T`;
    ``G`` is the player's own gain (:math:`U_t` for the follower, :math:`K^L_t`
    for the leader).  Its terms: :math:`V`, :math:`Q`, :math:`P^\top V P`,
    :math:`G^\top R G`.
    """
    T, n = P.shape[0], P.shape[-1]
    error, terms = eqs.equation(name, (T + 1, n, n), (3 * T + 2, n, n))
    PVP, GRG = terms[:T], terms[T:2 * T]
    np.matmul(P.swapaxes(1, 2), np.matmul(V[1:], P), out=PVP)
    np.matmul(G.swapaxes(1, 2), np.matmul(cost.R, G), out=GRG)
    terms[2 * T:-1] = V
    terms[-1] = cost.Q
    stages = error[:T]
    np.subtract(V[:-1], PVP, out=stages)
    stages -= GRG
    stages -= cost.Q
    np.subtract(V[-1], cost.Q_terminal, out=error[T])


def _follower_conditions(eqs: _Equations, B_follower: FloatArray, cost: QuadraticCost,
                         K_follower: FloatArray, V: FloatArray,
                         maps: tuple[FloatArray, FloatArray]) -> None:
    """The equations of :func:`follower_feedback_residuals`, into ``eqs``."""
    T, m, n = K_follower.shape
    error, terms = eqs.equation("follower_stationarity", (T, m, n), (2 * T, m, n))
    BtV, MK = terms[:T], terms[T:]
    np.matmul(B_follower.T, V[1:], out=BtV)
    np.matmul(cost.R + np.matmul(BtV, B_follower), K_follower, out=MK)
    np.subtract(MK, BtV, out=error)
    P, U = maps
    _value_conditions(eqs, "follower_value", V, cost, P, U)


def _leader_conditions(eqs: _Equations, game: LQGame, K_leader: FloatArray,
                       B_follower: FloatArray, K_follower: FloatArray, V: FloatArray,
                       P: FloatArray) -> None:
    """The equations of :func:`leader_feedback_residuals`, into ``eqs``."""
    A, BL, L = game.A, game.B_leader, game.leader
    T, m, n = K_leader.shape
    # W_t = y^T V E with y = E B^L, in products of m x n blocks: W = y^T V - (y^T V B^F) K^F
    y = BL - np.matmul(B_follower, np.matmul(K_follower, BL))
    yV = np.matmul(y.swapaxes(1, 2), V[1:])
    W = yV - np.matmul(np.matmul(yV, B_follower), K_follower)
    error, terms = eqs.equation("leader_stationarity", (T, m, n), (2 * T, m, n))
    lhs, WA = terms[:T], terms[T:]
    np.matmul(np.matmul(W, BL) + L.R, K_leader, out=lhs)
    np.matmul(W, A, out=WA)
    np.subtract(lhs, WA, out=error)
    _value_conditions(eqs, "leader_value", V, L, P, K_leader)


def feedback_residuals(game: LQGame, K_leader: FloatArray, *,
                       leader: tuple[FloatArray, FloatArray, FloatArray] | None = None,
                       follower: tuple[QuadraticCost, FloatArray, FloatArray,
                                       tuple[FloatArray, FloatArray]] | None = None
                       ) -> dict[str, float]:
    r"""Both players' FB conditions in one pass (one buffer, one reduction).

    The equations and numbers of :func:`leader_feedback_residuals` and
    :func:`follower_feedback_residuals`, each scaled as by :func:`relative`.

    Parameters
    ----------
    game : LQGame
    K_leader : ndarray, shape (T, m_L, n)
    leader : tuple, optional
        ``(K_believed, V_leader, P_believed)``: the believed follower's gains,
        the leader's value matrices and the closed loop :math:`P_t` of the two
        (:func:`~stackopt.lqcore.closed_loop`).
    follower : tuple, optional
        ``(cost, K_follower, V_follower, (P, U))``: the follower cost checked,
        its gains and values, and their closed loop.

    Returns
    -------
    dict
        The residuals of the players given.
    """
    T, _, n = K_leader.shape
    size = _feedback_size(T, n, game.m_leader) if leader else 0
    if follower:
        size += _feedback_size(T, n, game.m_follower)
    eqs = _Equations(size)
    if leader:
        K_believed, V_leader, P_believed = leader
        _leader_conditions(eqs, game, K_leader, game.B_follower, K_believed, V_leader,
                           P_believed)
    if follower:
        cost, K_follower, V_follower, maps = follower
        _follower_conditions(eqs, game.B_follower, cost, K_follower, V_follower, maps)
    return eqs.residuals()


def follower_feedback_residuals(game: LQGame, cost: QuadraticCost, K_leader: FloatArray,
                                K_follower: FloatArray, V: FloatArray,
                                maps: tuple[FloatArray, FloatArray] | None = None
                                ) -> dict[str, float]:
    r"""The FB follower's optimality (its dynamic-programming equations) under given gains.

    .. math::

        (R + B^{F\top} V_{t+1} B^F) K^F_t = B^{F\top} V_{t+1}, \quad
        V_t = Q + P_t^\top V_{t+1} P_t + U_t^\top R U_t, \quad V_T = Q_T,

    with :math:`P_t, U_t` of the played gains.  The first is the stage-wise
    minimization of the follower's cost-to-go (strictly convex), the second
    says :math:`V` is that cost-to-go: together they certify the gains as its
    best response to ``K_leader``.

    Parameters
    ----------
    game : LQGame
        The dynamics.
    cost : QuadraticCost
        The follower cost checked.
    K_leader, K_follower : ndarray, shapes (T, m_L, n) and (T, m_F, n)
    V : ndarray, shape (T+1, n, n)
    maps : tuple of ndarray, optional
        :func:`~stackopt.lqcore.closed_loop` of the gains, when the caller has it.

    Returns
    -------
    dict
        ``follower_stationarity`` and ``follower_value``, each :func:`relative`.
    """
    if maps is None:
        maps = closed_loop(game.A, game.B_leader, game.B_follower, K_leader, K_follower)
    return feedback_residuals(game, K_leader, follower=(cost, K_follower, V, maps))


def leader_feedback_residuals(game: LQGame, K_leader: FloatArray, K_follower: FloatArray,
                              V: FloatArray,
                              maps: tuple[FloatArray, FloatArray] | None = None, *,
                              B_follower: FloatArray | None = None) -> dict[str, float]:
    r"""The FSE leader's conditions against the believed follower's gains.

    .. math::

        (W_t B^L + R^L) K^L_t = W_t A, \quad W_t = B^{L\top} E_t^\top V^L_{t+1} E_t,
        \quad E_t = I - B^F K^F_t, \\
        V^L_t = Q^L + P_t^\top V^L_{t+1} P_t + K^{L\top}_t R^L K^L_t, \quad V^L_T = Q^L_T.

    Parameters
    ----------
    game : LQGame
    K_leader : ndarray, shape (T, m_L, n)
    K_follower : ndarray, shape (T, m_F, n)
        The BELIEVED follower's gains (the ones the leader optimized against).
    V : ndarray, shape (T+1, n, n)
        The leader's value matrices.
    maps : tuple of ndarray, optional
        :func:`~stackopt.lqcore.closed_loop` of the gains, when the caller has it.
    B_follower : ndarray, shape (n, sum m_j), optional
        With k followers: their stacked input matrices :math:`[B^1, \dots, B^k]`
        (``K_follower`` then stacks their gains, :math:`E_t = I - \sum_j B^j K^j_t`);
        default ``game.B_follower``.

    Returns
    -------
    dict
        ``leader_stationarity`` and ``leader_value``, each :func:`relative`.
    """
    BF = game.B_follower if B_follower is None else B_follower
    P, _ = maps if maps is not None else closed_loop(game.A, game.B_leader, BF, K_leader,
                                                       K_follower)
    T, m, n = K_leader.shape
    eqs = _Equations(_feedback_size(T, n, m))
    _leader_conditions(eqs, game, K_leader, BF, K_follower, V, P)
    return eqs.residuals()


def _affine_loop(game: LQGame, sol: lqcore.FSESolution
                 ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    r"""Closed loop of affine FB policies: :math:`x_{t+1} = P_t x_t + c_t`.

    The follower's control is :math:`u^F_t = \bar u_t - U_t x_t`; returns ``(P, c, U, ubar)``.
    """
    A, BL, BF = game.A, game.B_leader, game.B_follower
    KL, KF = sol.K_leader, sol.K_follower
    kL, kF, D = sol.k_leader, sol.k_follower, sol.D_follower
    assert kL is not None and kF is not None and D is not None
    pre = A - np.matmul(BL, KL)
    U = np.matmul(KF, pre) + D
    ubar = kF - np.einsum("tmn,tn->tm", KF, kL @ BL.T)
    return pre - np.matmul(BF, U), kL @ BL.T + ubar @ BF.T, U, ubar


def _affine_value_residual(V: FloatArray, s: FloatArray, cost: QuadraticCost, P: FloatArray,
                           c: FloatArray, G: FloatArray, g: FloatArray) -> float:
    r"""The value recursion of a player whose own control is :math:`u_t = g_t - G_t x_t`.

    .. math::

        V_t = Q + G_t^\top R G_t - S G_t - G_t^\top S^\top + P_t^\top V_{t+1} P_t, \quad
        V_T = Q_T, \\
        s_t = q + S g_t - G_t^\top (R g_t + r) + P_t^\top (V_{t+1} c_t + s_{t+1}), \quad
        s_T = q_T,

    the quadratic and linear parts of the cost-to-go :math:`x^\top V x + 2 s^\top x`
    under :math:`x_{t+1} = P_t x_t + c_t`.
    """
    GT = np.swapaxes(G, 1, 2)
    SG = np.matmul(cost.S, G)
    PVP = np.matmul(np.swapaxes(P, 1, 2), np.matmul(V[1:], P))
    GRG = np.matmul(GT, np.matmul(cost.R, G))
    V_error = V[:-1] - cost.Q - GRG + SG + np.swapaxes(SG, 1, 2) - PVP
    own = np.einsum("tmn,tm->tn", G, g @ cost.R.T + cost.r)
    ahead = np.einsum("tnk,tn->tk", P, np.einsum("tij,tj->ti", V[1:], c) + s[1:])
    Sg = g @ cost.S.T
    s_error = s[:-1] - cost.q - Sg + own - ahead
    return max(relative(np.concatenate([V_error.ravel(), (V[-1] - cost.Q_terminal).ravel()]),
                        V, cost.Q, GRG, SG, PVP),
               relative(np.concatenate([s_error.ravel(), s[-1] - cost.q_terminal]),
                        s, cost.q, Sg, own, ahead))


def follower_feedback_residuals_affine(game: LQGame, cost: QuadraticCost,
                                       sol: lqcore.FSESolution) -> dict[str, float]:
    r"""The FB follower's DP equations with linear and cross terms, under affine policies.

    With :math:`M_t = R + B^{F\top} V_{t+1} B^F`, the stage minimization over
    :math:`u^F` for every :math:`(x, u^L)` holds iff

    .. math::

        M_t K^F_t = B^{F\top} V_{t+1}, \quad M_t D^F_t = S^\top, \quad
        M_t k^F_t = -(r + B^{F\top} s_{t+1}),

    and the values are the cost-to-go (:func:`_affine_value_residual`).

    Returns
    -------
    dict
        ``follower_stationarity`` and ``follower_value``, each :func:`relative`.
    """
    V, s = sol.V_follower, sol.s_follower
    KF, kF, D = sol.K_follower, sol.k_follower, sol.D_follower
    assert s is not None and kF is not None and D is not None
    BF = game.B_follower
    BtV = np.matmul(BF.T, V[1:])
    M = cost.R + np.matmul(BtV, BF)
    MK, MD = np.matmul(M, KF), np.matmul(M, D)
    Mk = np.einsum("tij,tj->ti", M, kF)
    Bs = s[1:] @ BF
    P, c, U, ubar = _affine_loop(game, sol)
    stat = max(relative(MK - BtV, MK, BtV), relative(MD - cost.S.T, MD, cost.S),
               relative(Mk + cost.r + Bs, Mk, cost.r, Bs))
    return {"follower_stationarity": stat,
            "follower_value": _affine_value_residual(V, s, cost, P, c, U, ubar)}


def leader_feedback_residuals_affine(game: LQGame, sol: lqcore.FSESolution
                                     ) -> dict[str, float]:
    r"""The FSE leader's conditions with linear and cross terms, against the believed follower.

    With :math:`E_t = I - B^F K^F_t`, :math:`w_t = E_t B^L`,
    :math:`\bar A_t = E_t A - B^F D^F_t`, :math:`N_t = R^L + w_t^\top V^L_{t+1} w_t`:

    .. math::

        N_t K^L_t = S^{L\top} + w_t^\top V^L_{t+1} \bar A_t, \quad
        N_t k^L_t = -(r^L + w_t^\top (V^L_{t+1} B^F k^F_t + s^L_{t+1})),

    and the leader's values are its cost-to-go (:func:`_affine_value_residual`).

    Returns
    -------
    dict
        ``leader_stationarity`` and ``leader_value``, each :func:`relative`.
    """
    A, BL, BF, L = game.A, game.B_leader, game.B_follower, game.leader
    V, s = sol.V_leader, sol.s_leader
    KL, kL, KF, kF, D = sol.K_leader, sol.k_leader, sol.K_follower, sol.k_follower, \
        sol.D_follower
    assert s is not None and kL is not None and kF is not None and D is not None
    E = np.eye(game.n) - np.matmul(BF, KF)
    w = np.matmul(E, BL)
    wT = np.swapaxes(w, 1, 2)
    wV = np.matmul(wT, V[1:])
    N = L.R + np.matmul(wV, w)
    NK = np.matmul(N, KL)
    target = np.matmul(wV, np.matmul(E, A) - np.matmul(BF, D))
    Nk = np.einsum("tij,tj->ti", N, kL)
    ahead = np.einsum("tmn,tn->tm", wT, np.einsum("tij,tj->ti", V[1:], kF @ BF.T) + s[1:])
    stat = max(relative(NK - L.S.T - target, NK, L.S, target),
               relative(Nk + L.r + ahead, Nk, L.r, ahead))
    P, c, _, _ = _affine_loop(game, sol)
    return {"leader_stationarity": stat,
            "leader_value": _affine_value_residual(V, s, L, P, c, KL, kL)}


class PlayCheck:
    r"""A realized play of an LQGame checked and costed in one product (costs without terms).

    The rows :math:`y_t = [u^L_t;\ x_t;\ x_t;\ u^F_t;\ x_{t+1};\ p_{t+1};\ p_t]`
    (:math:`t = 0..T-1`; the costates only for an open-loop check) times
    one matrix :math:`M` of the game give, per stage, the terms and the
    errors of the equations :func:`dynamics_residual` and
    :func:`follower_open_loop_residuals` check (with the TRUE follower cost):

    .. math::

        y_t^\top M = \big[R^L u^L_t,\ Q^L x_t,\ Q^F x_t,\ R^F u^F_t,\
        f_t,\ x_{t+1} - f_t,\ x_{t+1} \mid B^{F\top} p_{t+1},\
        R^F u^F_t + B^{F\top} p_{t+1},\ Q^F x_t + A^\top p_{t+1},\
        p_t - Q^F x_t - A^\top p_{t+1},\ p_{t+1}\big]

    with :math:`f_t = A x_t + B^L u^L_t + B^F u^F_t`.  The stage costs are
    the products of the first blocks of :math:`y_t` and :math:`y_t^\top M`,
    the costate equations hold from :math:`t = 1`, and the terminal terms
    (:math:`x_T^\top Q_T x_T`, :math:`p_T = Q^F_T x_T`) come from one product
    with :math:`x_T`.  The residuals are those equations with their terms
    and the scaling of :func:`relative`; one product instead of a few dozen
    small ones is what keeps the pipeline's cost near the recursion's on
    short horizons.

    Parameters
    ----------
    game : LQGame
        One follower, costs without linear or cross terms.
    costate : bool
        Whether the check has the follower's open-loop KKT conditions
        (else: the dynamics and the costs only, for a feedback play).
    """

    def __init__(self, game: LQGame, costate: bool) -> None:
        A, BL, BF, L, F = game.A, game.B_leader, game.B_follower, game.leader, game.follower
        n, mL, mF = game.n, game.m_leader, game.m_follower
        sizes = [mL, n, n, mF, n] + ([n, n] if costate else [])
        rows = np.cumsum([0] + sizes)                # uL, x, x, uF, x_next, p_next, p
        widths = [mL, n, n, mF, n, n, n] + ([mF, mF, n, n, n] if costate else [])
        cols = np.cumsum([0] + widths)
        M = np.zeros((rows[-1], cols[-1]))

        def put(row: int, col: int, block: FloatArray) -> None:
            M[rows[row]:rows[row + 1], cols[col]:cols[col + 1]] += block

        put(0, 0, L.R.T)
        put(1, 1, L.Q.T)
        put(2, 2, F.Q.T)
        put(3, 3, F.R.T)
        for row, block in ((1, A.T), (0, BL.T), (3, BF.T)):    # f_t, and x_{t+1} - f_t
            put(row, 4, block)
            put(row, 5, -block)
        put(4, 5, np.eye(n))
        put(4, 6, np.eye(n))            # x_{t+1} itself: a term of the dynamics
        if costate:
            put(5, 7, BF)
            put(3, 8, F.R.T)
            put(5, 8, BF)
            put(2, 9, F.Q.T)
            put(5, 9, A)
            put(6, 10, np.eye(n))
            put(2, 10, -F.Q.T)
            put(5, 10, -A)
            put(5, 11, np.eye(n))       # p_{t+1} itself: a term of the costate equations
        self.M = M
        self.cols = cols.tolist()
        self.starts = cols[:-1]
        self.terminal = np.hstack([L.Q_terminal.T, F.Q_terminal.T])
        self.costate = costate
        self.n = n
        self.costed = mL + 2 * n + mF               # the cost blocks: the leader's, the follower's
        self.players = np.array([0, mL + n])        # where each player's cost blocks start

    def __call__(self, x: FloatArray, u_leader: FloatArray, u_follower: FloatArray,
                 costate: FloatArray | None = None
                 ) -> tuple[dict[str, float], tuple[float, float]]:
        """The residuals of the dynamics (and of the follower's KKT conditions), the costs.

        Parameters
        ----------
        x : ndarray, shape (T+1, n)
        u_leader, u_follower : ndarray, shapes (T, m_L) and (T, m_F)
        costate : ndarray, shape (T+1, n), optional
            The TRUE follower's :math:`p_t` (``costate[0]`` is not used);
            required by an open-loop check.

        Returns
        -------
        residuals : dict
            ``dynamics``; open loop also ``follower_stationarity`` and
            ``follower_costate``.
        costs : tuple of float
            :math:`(J^L, J^F)` of the play.
        """
        c, n = self.cols, self.n
        xs = x[:-1]
        parts = [u_leader, xs, xs, u_follower, x[1:]]
        if self.costate:
            assert costate is not None
            parts += [costate[1:], costate[:-1]]
        Y = np.concatenate(parts, axis=1)
        W = Y @ self.M
        if self.costate:
            # the costate equations hold from t = 1: row 0 of theirs is not an equation
            W[0, c[9]:c[11]] = 0.0
        # the maxima of |.| over the stages, block by block
        whole = np.maximum.reduceat(_MAX(np.abs(W), axis=0), self.starts).tolist()
        xT, k = x[-1], self.costed
        ends = xT @ self.terminal                   # Q^L_T x_T, then Q^F_T x_T
        # each player's stage costs (its blocks of y_t times y_t' M), then x_T' Q_T x_T
        stage = np.add.reduceat((Y[:, :k] * W[:, :k]).sum(axis=0), self.players)
        a, b = (stage + ends.reshape(2, n) @ xT).tolist()
        costs = (a, b)
        checks = {"dynamics": _ratio((whole[5],), (whole[6], whole[4]))}
        if self.costate:
            assert costate is not None
            # and p_T = Q^F_T x_T apart
            end_rhs = [abs(v) for v in ends[n:].tolist()]
            end_error = [abs(p - v) for p, v in zip(costate[-1].tolist(), ends[n:].tolist())]
            checks["follower_stationarity"] = _ratio((whole[8],), (whole[3], whole[7]))
            checks["follower_costate"] = _ratio([whole[10]] + end_error,
                                                [whole[11], whole[9]] + end_rhs)
        return checks, costs


def play_check(game: LQGame, costate: bool) -> PlayCheck | _SeparateChecks:
    """The game's :class:`PlayCheck` (built once per game and kind), or the separate checks.

    Costs with linear or cross terms are checked by :func:`follower_open_loop_residuals`
    and :func:`dynamics_residual` and costed by the game's cost methods
    (:class:`_SeparateChecks`).
    """
    if not (game.leader.is_plain and game.follower.is_plain):
        return _SeparateChecks(game, costate)
    # An LQGame is immutable: its checks are kept with it (and go with it).
    checks = game.__dict__.setdefault("_play_checks", {})
    check = checks.get(costate)
    if check is None:
        check = checks[costate] = PlayCheck(game, costate)
    return check


class _SeparateChecks:
    """The checks of :class:`PlayCheck` by the separate functions (any costs)."""

    def __init__(self, game: LQGame, costate: bool) -> None:
        self.game, self.costate = game, costate

    def __call__(self, x: FloatArray, u_leader: FloatArray, u_follower: FloatArray,
                 costate: FloatArray | None = None) -> tuple[dict[str, float], None]:
        game = self.game
        checks: dict[str, float] = {}
        if self.costate:
            assert costate is not None
            checks = follower_open_loop_residuals(game.A, game.B_follower, game.follower, x,
                                                  u_follower, costate)
        checks["dynamics"] = dynamics_residual(game.A, game.B_leader, game.B_follower, x,
                                               u_leader, u_follower)
        return checks, None


def _ratio(errors: Sequence[float], terms: Sequence[float]) -> float:
    """:func:`relative` from the maxima of an equation's error and of its terms."""
    if not all(map(math.isfinite, errors)) or not all(map(math.isfinite, terms)):
        return float("inf")
    return max(errors) / max(max(terms), _TINY)


def dynamics_residual(A: FloatArray, B_leader: FloatArray, B_follower: FloatArray,
                      x: FloatArray, u_leader: FloatArray, u_follower: FloatArray) -> float:
    r"""Relative residual of :math:`x_{t+1} = A_t x_t + B^L_t u^L_t + B^F_t u^F_t`.

    Its terms are the two sides, :math:`x_{t+1}` and
    :math:`A_t x_t + B^L_t u^L_t + B^F_t u^F_t`.

    Parameters
    ----------
    A, B_leader, B_follower : ndarray
        Time-invariant (2-D) or per-step (T, rows, cols) matrices.
    x : ndarray, shape (T+1, n)
    u_leader, u_follower : ndarray, shapes (T, m_L) and (T, m_F)

    Returns
    -------
    float
        :func:`relative` of the equation over all stages.
    """
    def times(M: FloatArray, v: FloatArray) -> FloatArray:
        return np.einsum("tij,tj->ti", M, v) if M.ndim == 3 else v @ M.T

    Ax = times(A, x[:-1])
    drive = times(B_leader, u_leader)
    drive += times(B_follower, u_follower)
    rhs = Ax
    rhs += drive
    return relative(x[1:] - rhs, x[1:], rhs)


# --------------------------------------------------------------------------
# Grading
# --------------------------------------------------------------------------

def warn(message: str, category: type[Warning] = InaccurateSolutionWarning) -> None:
    """Warn with the location of the first caller outside stackopt (the user's call)."""
    level, frame = 2, sys._getframe(1)
    while frame is not None and frame.f_globals.get("__name__", "").startswith("stackopt"):
        frame = frame.f_back  # type: ignore[assignment]
        level += 1
    warnings.warn(message, category, stacklevel=level)


def worst(*statuses: Status) -> Status:
    """The worst of some statuses, in :class:`~stackopt.Status` order."""
    return max(statuses, key=lambda s: _RANK[s])


def grade(residuals: Mapping[str, float], tol: float,
          claimed: Status = Status.OPTIMAL) -> tuple[Status, str]:
    """Map residuals to a status: the one grading function of every backend.

    Parameters
    ----------
    residuals : mapping of str to float
        Relative residuals (:func:`relative`).
    tol : float
        The largest residual of an ``optimal`` result.
    claimed : Status
        The solver's own outcome.  A non-ok one stands; an ok one is replaced
        by what the residuals say (the checks are what "optimal" promises).

    Returns
    -------
    status : Status
    message : str
        Which residuals failed and by how much ("" when optimal).
    """
    if not claimed.ok:
        return claimed, f"the solver reported {claimed.value}"
    bad = {k: v for k, v in residuals.items() if not v <= tol}
    if not bad:
        return Status.OPTIMAL, ""
    status = Status.OPTIMAL_INACCURATE
    for key, value in bad.items():
        if key not in OUTCOMES and not value <= GROSS_TOL:
            status = worst(status, Status.INFEASIBLE if key in FEASIBILITY
                           else Status.SOLVER_ERROR)
    text = ", ".join(f"{k} = {v:.3g}" for k, v in sorted(bad.items(), key=lambda kv: -kv[1]))
    return status, f"{text} > tol = {tol:g}"


def _costs(game: Any, x: FloatArray, u_leader: FloatArray, u_follower: Any,
           many: bool) -> tuple[float, Any]:
    """:math:`(J^L, J^F)` of a play by the game's cost methods (inf on overflow)."""
    with np.errstate(all="ignore"):
        try:
            follower = game.follower_cost(x, u_leader, u_follower)
            return (float(game.leader_cost(x, u_leader, u_follower)),
                    [float(c) for c in follower] if many else float(follower))
        except (FloatingPointError, OverflowError):
            return float("inf"), [float("inf")] * len(u_follower) if many else float("inf")


def finish(game: Any, info: str, strategy: Strategy, x: FloatArray, u_leader: FloatArray,
           u_follower: FloatArray | list[FloatArray], residuals: dict[str, float], tol: float,
           *, K_leader: FloatArray | None = None,
           K_follower: FloatArray | list[FloatArray] | None = None,
           follower_unique: bool | None = True,
           policy_dynamics: tuple[FloatArray, FloatArray] | None = None,
           k_leader: FloatArray | None = None, k_follower: FloatArray | None = None,
           follower_cross: tuple[FloatArray, FloatArray] | None = None,
           costs: tuple[float, Any] | None = None) -> Result:
    """Costs, grade and the Result of a realized play (numbers NaN unless ok).

    Parameters
    ----------
    game : LQGame or ConvexGame
        Provides ``leader_cost`` and ``follower_cost`` (TRUE costs).
    info : str
    strategy : Strategy
        Its ``status`` is the solver's claim and its ``stats`` the report.
    x, u_leader, u_follower : ndarray
        The realized play; with k followers ``u_follower`` is a list, one
        array per follower (and so are the costs and ``K_follower``).
    residuals : dict
        Every check but the costs' finiteness (added here).
    tol : float
    K_leader, K_follower : ndarray (or list of ndarray), optional
        Feedback gains (the TRUE follower's).
    follower_unique : bool or None
        Whether the follower's best response is unique (None: unknown).
    policy_dynamics : tuple of ndarray, optional
        Feedback: :math:`(A_t, B^L_t)`, the map of the follower's policy
        (:meth:`~stackopt.Result.follower_policy`).
    k_leader, k_follower, follower_cross : ndarray, optional
        Feedback policies of a general game: the affine offsets and the
        follower's direct reaction :math:`(D^x_t, D^L_t)` (see
        :class:`AffinePolicies`).
    costs : tuple, optional
        :math:`(J^L, J^F)` of the play when the caller computed them with its
        checks (:class:`PlayCheck`); default: from the game's cost methods.

    Returns
    -------
    Result
    """
    many = isinstance(u_follower, (list, tuple))
    if costs is None:
        costs = _costs(game, x, u_leader, u_follower, many)
    # A non-finite play makes the dynamics residual non-finite, which grade() rejects;
    # the costs can still overflow on their own.
    finite = math.isfinite(costs[0]) and all(map(math.isfinite,
                                                  costs[1] if many else (costs[1],)))
    status, message = grade(residuals, tol, strategy.status)
    if not finite and status.ok:
        status, message = Status.SOLVER_ERROR, "the play has non-finite numbers (overflow)"
    stats = strategy.stats
    stats.extra["accuracy"] = message or "ok"
    if follower_unique is False and status.ok:
        warn(f"{stats.backend} backend: the follower's best response is not unique; "
             "reporting the one the leader planned for (optimistic convention)")
    if status is not Status.OPTIMAL:
        warn(f"{stats.backend} backend: status {status.value}: {message}")
    if not status.ok:
        stats.extra["rejected"] = {"x": x, "u_leader": u_leader, "u_follower": u_follower,
                                   "K_leader": K_leader, "K_follower": K_follower}
        x, u_leader, u_follower = (_nan_like(a) for a in (x, u_leader, u_follower))
        K_leader, K_follower = _nan_like(K_leader), _nan_like(K_follower)
        costs = (float("nan"), [float("nan")] * len(u_follower) if many else float("nan"))
    return Result(x=x, u_leader=u_leader, u_follower=u_follower,  # type: ignore[arg-type]
                  leader_cost=costs[0],
                  follower_cost=costs[1], status=status, info=info,  # type: ignore[arg-type]
                  K_leader=K_leader, K_follower=K_follower,  # type: ignore[arg-type]
                  residuals=residuals, stats=stats,
                  follower_unique=follower_unique, tol=tol,
                  policy_dynamics=policy_dynamics if status.ok else None,
                  k_leader=k_leader if status.ok else None,
                  k_follower=k_follower if status.ok else None,
                  follower_cross=follower_cross if status.ok else None)


def _nan_like(a: Any) -> Any:
    """NaN arrays of the shapes of ``a`` (an array, a list of them, or None)."""
    if a is None:
        return None
    if isinstance(a, (list, tuple)):
        return [np.full_like(item, np.nan) for item in a]
    return np.full_like(a, np.nan)


def failed(game: Any, info: str, strategy: Strategy, why: str) -> Result:
    """The Result of a strategy the backend could not compute (status non-ok, NaN numbers)."""
    status = strategy.status if not strategy.status.ok else Status.SOLVER_ERROR
    warn(f"{strategy.stats.backend} backend: status {status.value}: {why}")
    T, n = game.horizon, game.n
    nan = float("nan")
    strategy.stats.extra["accuracy"] = why
    K = np.full((T, game.m_leader, n), nan) if info == FEEDBACK else None
    if getattr(game, "has_follower_sequence", False):
        ms = game.m_followers
        KFs = [np.full((T, m, n), nan) for m in ms] if info == FEEDBACK else None
        return Result(x=np.full((T + 1, n), nan), u_leader=np.full((T, game.m_leader), nan),
                      u_follower=[np.full((T, m), nan) for m in ms],  # type: ignore[arg-type]
                      leader_cost=nan, follower_cost=[nan] * len(ms),  # type: ignore[arg-type]
                      status=status, info=info, K_leader=K,
                      K_follower=KFs, stats=strategy.stats,  # type: ignore[arg-type]
                      follower_unique=None)
    KF = np.full((T, game.m_follower, n), nan) if info == FEEDBACK else None
    return Result(x=np.full((T + 1, n), nan), u_leader=np.full((T, game.m_leader), nan),
                  u_follower=np.full((T, game.m_follower), nan), leader_cost=nan,
                  follower_cost=nan, status=status, info=info, K_leader=K, K_follower=KF,
                  stats=strategy.stats, follower_unique=None)


# --------------------------------------------------------------------------
# LQ games: the play in closed-loop form
# --------------------------------------------------------------------------

def realize_lq(game: LQGame, x0: FloatArray, strategy: Strategy, *, belief_is_truth: bool,
               tol: float = DEFAULT_TOL) -> Result:
    """Realize a strategy on an :class:`~stackopt.LQGame` (the TRUE follower responds).

    Open loop: when the leader planned against the truth and the anticipated
    play passes the TRUE follower's KKT check, it is the play (it IS the
    unique best response); otherwise the follower's Riccati closed-loop law
    (:func:`stackopt.lqcore.follower_play_open_loop`) gives the response and
    the states.  Feedback: the same with the follower's DP equations and
    :func:`stackopt.lqcore.follower_feedback`, rolled out in closed loop; a
    strategy with ``V_leader`` has the leader's conditions checked here too,
    in the same pass (:func:`feedback_residuals`).

    Parameters
    ----------
    game : LQGame
    x0 : ndarray, shape (n,)
    strategy : Strategy
    belief_is_truth : bool
        Whether the leader planned against the TRUE follower.
    tol : float

    Returns
    -------
    Result
    """
    A, BL, BF, truth = game.A, game.B_leader, game.B_follower, game.follower
    residuals = dict(strategy.leader_residuals)
    with np.errstate(all="ignore"):
        if strategy.info == OPEN_LOOP:
            uL = strategy.u_leader
            assert uL is not None
            x, uF, p = strategy.x, strategy.u_follower, strategy.costate
            check = play_check(game, costate=True)
            checked: dict[str, float] = {}
            costs = None
            if belief_is_truth and x is not None and uF is not None and p is not None:
                checked, costs = check(x, uL, uF, p)
            if not checked or not max(checked["follower_stationarity"],
                                      checked["follower_costate"]) <= tol:
                play = lqcore.follower_play_open_loop(A, BL, BF, truth, uL, x0)
                x, uF = play.x, play.u
                checked, costs = check(x, uL, uF, play.p)
            assert x is not None and uF is not None
            residuals.update(checked)
            return finish(game, OPEN_LOOP, strategy, x, uL, uF, residuals, tol, costs=costs)
        KL = strategy.K_leader
        assert KL is not None
        if strategy.affine is not None or not truth.is_plain:
            return _realize_lq_feedback_affine(game, x0, strategy, residuals,
                                               belief_is_truth, tol)
        KF, V, maps = strategy.K_follower, strategy.V_follower, strategy.closed_loop
        if KF is not None and maps is None:
            maps = closed_loop(A, BL, BF, KL, KF)
        # The leader's conditions (against the believed gains) are checked in one pass
        # with the follower's (feedback_residuals).
        leader = None
        if strategy.V_leader is not None:
            assert KF is not None and maps is not None
            leader = (KF, strategy.V_leader, maps[0])
        checked = {}
        if belief_is_truth and KF is not None and V is not None and maps is not None:
            checked = feedback_residuals(game, KL, leader=leader,
                                         follower=(truth, KF, V, maps))
            leader = None
        if not checked or not max(checked["follower_stationarity"],
                                  checked["follower_value"]) <= tol:
            KF, V = lqcore.follower_feedback(game, KL)
            maps = closed_loop(A, BL, BF, KL, KF)
            checked.update(feedback_residuals(game, KL, leader=leader,
                                              follower=(truth, KF, V, maps)))
        assert KF is not None
        residuals.update(checked)
        x, uL, uF = lqcore.feedback_rollout(game, x0, KL, KF, maps)
        played, costs = play_check(game, costate=False)(x, uL, uF)
        residuals.update(played)
    return finish(game, FEEDBACK, strategy, x, uL, uF, residuals, tol, K_leader=KL,
                  K_follower=KF, policy_dynamics=(A, BL), costs=costs)


def _realize_lq_feedback_affine(game: LQGame, x0: FloatArray, strategy: Strategy,
                                residuals: dict[str, float], belief_is_truth: bool,
                                tol: float) -> Result:
    """:func:`realize_lq` under feedback with affine policies (linear or cross cost terms)."""
    truth = game.follower
    KL = strategy.K_leader
    assert KL is not None
    planned = strategy.affine
    checked: dict[str, float] = {}
    with np.errstate(all="ignore"):
        if belief_is_truth and planned is not None:
            checked = follower_feedback_residuals_affine(game, truth, planned)
        if planned is not None and checked and max(checked.values()) <= tol:
            sol = planned
        else:
            sol = lqcore.follower_feedback_affine(
                game, KL, None if planned is None else planned.k_leader, truth)
            checked = follower_feedback_residuals_affine(game, truth, sol)
        residuals.update(checked)
        x, uL, uF = lqcore.affine_feedback_rollout(game, x0, sol)
        residuals["dynamics"] = dynamics_residual(game.A, game.B_leader, game.B_follower,
                                                  x, uL, uF)
    assert sol.D_follower is not None
    return finish(game, FEEDBACK, strategy, x, uL, uF, residuals, tol, K_leader=KL,
                  K_follower=sol.K_follower, policy_dynamics=(game.A, game.B_leader),
                  k_leader=sol.k_leader, k_follower=sol.k_follower,
                  follower_cross=(sol.D_follower,
                                  np.zeros(sol.D_follower.shape[:2] + (game.m_leader,))))


# --------------------------------------------------------------------------
# LQ games with k followers in Nash among themselves
# --------------------------------------------------------------------------

def follower_key(j: int, name: str) -> str:
    """Follower j's residual name: ``follower_stationarity`` -> ``follower[j]_stationarity``."""
    return name.replace("follower", f"follower[{j}]", 1)


def followers_feedback_residuals(game: LQGame, costs: tuple[QuadraticCost, ...],
                                 K_followers: FloatArray, V: FloatArray,
                                 maps: tuple[FloatArray, FloatArray]) -> dict[str, float]:
    r"""Every follower's FB optimality against the others' gains (their stage-wise Nash).

    .. math::

        (R^j + B^{j\top} V^j_{t+1} B^j) K^j_t
            = B^{j\top} V^j_{t+1} \Big(I - \sum_{i \ne j} B^i K^i_t\Big), \quad
        V^j_t = Q^j + P_t^\top V^j_{t+1} P_t + U^{j\top}_t R^j U^j_t, \quad V^j_T = Q^j_T:

    follower j's stage-wise minimization given the others' gains (strictly
    convex) and its cost-to-go under the played gains.  Together, for every
    j, they certify the gains as a stage-wise Nash response.

    Parameters
    ----------
    game : LQGame
        With a sequence of followers.
    costs : tuple of QuadraticCost
        The followers' costs checked (the TRUE ones).
    K_followers : ndarray, shape (T, sum m_j, n)
        The stacked gains.
    V : ndarray, shape (T+1, k, n, n)
        The followers' value matrices.
    maps : tuple of ndarray
        :func:`~stackopt.lqcore.closed_loop` with the stacked input matrices.

    Returns
    -------
    dict
        ``follower[j]_stationarity`` and ``follower[j]_value`` for every j.
    """
    from .lqfollowers import split_rows

    Bs, n = game.B_followers, game.n
    BF = np.hstack(Bs)
    E = np.eye(n) - np.matmul(BF, K_followers)            # I - sum_i B^i K^i_t
    P, U = maps
    T = K_followers.shape[0]
    eqs = _Equations(sum(_feedback_size(T, n, m) for m in game.m_followers))
    for j, (B, cost, K, Uj) in enumerate(zip(Bs, costs, split_rows(K_followers, game.m_followers),
                                              split_rows(U, game.m_followers))):
        m = B.shape[1]
        error, terms = eqs.equation(f"follower[{j}]_stationarity", (T, m, n), (2 * T, m, n))
        lhs, rhs = terms[:T], terms[T:]
        BtV = np.matmul(B.T, V[1:, j])
        np.matmul(cost.R + np.matmul(BtV, B), K, out=lhs)
        np.matmul(BtV, E + np.matmul(B, K), out=rhs)      # the others' part of E only
        np.subtract(lhs, rhs, out=error)
        _value_conditions(eqs, f"follower[{j}]_value", V[:, j], cost, P, Uj)
    return eqs.residuals()


def realize_lq_followers(game: LQGame, x0: FloatArray, strategy: Strategy, *,
                         belief_is_truth: bool, tol: float = DEFAULT_TOL,
                         nash_rcond: float | None = None,
                         beliefs: tuple[QuadraticCost, ...] | None = None,
                         riccati: Any = None, believed_riccati: Any = None,
                         plan_tangent: tuple[float, FloatArray] | None = None) -> Result:
    r"""Realize a strategy on an LQ game with k followers (the TRUE followers' Nash responds).

    The strategy's follower fields stack the followers: ``u_follower``
    (T, sum m_j), ``costate`` (T+1, k n), ``K_follower`` (T, sum m_j, n),
    ``V_follower`` (T+1, k, n, n).  Open loop: when the leader planned
    against the TRUE followers and the anticipated play passes every
    follower's KKT check (:func:`follower_open_loop_residuals`, each
    follower's problem given the others' controls), it is the play; otherwise
    the TRUE followers' Nash response of
    :func:`stackopt.lqfollowers.nash_open_loop`.  Feedback: the same with
    :func:`followers_feedback_residuals` and
    :func:`stackopt.lqfollowers.feedback_sweep` given the announced gains,
    rolled out in closed loop.  Either way the TRUE followers' response is
    checked to be unique (their stacked stationarity systems nonsingular).
    Residuals are reported per follower (``follower[j]_stationarity``, ...).

    Parameters
    ----------
    game : LQGame
        With a sequence of followers.
    x0 : ndarray, shape (n,)
    strategy : Strategy
    belief_is_truth : bool
        Whether the leader planned against every TRUE follower.
    tol : float
    beliefs : tuple of QuadraticCost, optional
        Open loop: the followers the leader planned against; with them and
        the anticipated controls, ``followers_anticipation`` is the anticipated
        controls' relative distance to those followers' Nash response to the plan.
    riccati : NashRiccati, optional
        Open loop: :func:`~stackopt.lqfollowers.nash_riccati` of the TRUE
        followers, when the caller has it (it planned against them).
    believed_riccati : NashRiccati, optional
        Open loop: that of the followers in ``beliefs``, when the caller has it.
    nash_rcond : float, optional
        Feedback with ``belief_is_truth``: the smallest reciprocal condition
        of the followers' stage systems the backend found while planning
        against them, which spares computing them again; None: computed here.
    plan_tangent : tuple (float, ndarray), optional
        Feedback: the plan's sensitivity and leader-gain derivative
        (``sensitivity``, ``dK_leader`` of
        :func:`stackopt.lqfollowers.feedback_sweep` with ``tangent``), which
        spares the response's sweep when the planned followers are the TRUE
        ones and carries the plan's sensitivity into the response's
        otherwise; None: the response's alone (the announced gains held fixed).

    Returns
    -------
    Result
        ``u_follower``, ``follower_cost`` and (feedback) ``K_follower`` are
        lists, one entry per follower.  Both information structures carry
        ``followers_sensitivity`` :math:`= \kappa\,\varepsilon`
        (:math:`\varepsilon` the unit roundoff), graded like every residual:
        OL :math:`\kappa` the gain of the plan -> play map (:func:`_sensitivity`),
        FB the relative condition of the gains with respect to :math:`A`
        (``sensitivity`` of :func:`stackopt.lqfollowers.feedback_sweep`),
        so that gains a rounding error of the data would move by more than
        ``tol`` are not ``optimal``.

    Raises
    ------
    stackopt.NashNotUnique
        If the TRUE followers' Nash response is not unique.
    """
    from . import lqfollowers

    A, BL, Bs, truth = game.A, game.B_leader, game.B_followers, game.followers
    residuals = dict(strategy.leader_residuals)
    with np.errstate(all="ignore"):
        if strategy.info == OPEN_LOOP:
            uL = strategy.u_leader
            assert uL is not None
            # Always the sweep's stable closed-loop response, never the anticipated play:
            # with unstable dynamics the followers' whole-horizon KKT system is badly
            # conditioned (rcond ~ rho^-2T), so an anticipated play can pass every KKT
            # check to 1e-13 and still be off by 10% (seen with three followers, n = 5,
            # rho = 2, T = 20), while the sweep, whose pivots are well conditioned, agrees
            # with the sparse KKT solve.
            ric = riccati if riccati is not None else lqfollowers.followers_riccati(game, truth)
            # the plan and a probe plan (see _sensitivity) as two columns of one solve
            plans = np.empty(uL.shape + (2,))
            plans[..., 0] = uL
            np.add(uL, _probe(uL), out=plans[..., 1])
            both = lqfollowers.nash_open_loop(A, BL, Bs, truth, plans,
                                              np.repeat(x0[:, None], 2, axis=1), riccati=ric)
            x, uF = both.x[..., 0], both.u_stacked[..., 0]
            checked = followers_open_loop_residuals(ric.blocks, x, uF, both.p_stacked[..., 0])
            residuals["followers_sensitivity"] = _sensitivity(
                both.x[..., 1], both.u_stacked[..., 1], x, uF)
            if strategy.u_follower is not None and beliefs is not None:
                # The leader's plan against its belief, checked on the believed
                # followers' own response to it: where that response map is badly
                # conditioned (a gain of 1e13 seen, with pivots fine) a plan accurate
                # to 1e-9 yields another play than the one planned for.
                got, got_x = uF, x
                if not belief_is_truth:
                    believed = lqfollowers.nash_open_loop(A, BL, Bs, beliefs, uL, x0,
                                                          riccati=believed_riccati,
                                                          who="believed")
                    got, got_x = believed.u_stacked, believed.x
                # scaled by the whole play (states too): followers that barely act
                # would make a relative difference of their controls alone noise
                residuals["followers_anticipation"] = relative(
                    got - strategy.u_follower, strategy.u_follower, got,
                    got_x if strategy.x is None else strategy.x)
            residuals.update(checked)
            residuals["dynamics"] = dynamics_residual(A, BL, ric.blocks.BF, x, uL, uF)
            return finish(game, OPEN_LOOP, strategy, x, uL,
                          lqfollowers.control_columns(uF, ric.blocks), residuals, tol)
        KL = strategy.K_leader
        assert KL is not None
        BF, ms = np.hstack(Bs), game.m_followers
        KF, V = strategy.K_follower, strategy.V_follower
        checked = {}
        maps = strategy.closed_loop
        kappa = None if plan_tangent is None else plan_tangent[0]
        if belief_is_truth and KF is not None and V is not None and maps is not None:
            checked = followers_feedback_residuals(game, truth, KF, V, maps)
            if max(checked.values()) <= tol and (
                    nash_rcond is None or not nash_rcond >= lqfollowers.NASH_RCOND):
                rcond, stage = lqfollowers.stage_rcond(Bs, truth, V)
                if not rcond >= lqfollowers.NASH_RCOND:
                    raise lqfollowers.not_unique("TRUE", f"at stage {stage} (feedback)", rcond)
        if not checked or not max(checked.values()) <= tol or kappa is None:
            # The TRUE followers' response to the announced gains, with the derivative
            # of the plan (when given) carried on: kappa then covers plan and response.
            sol = lqfollowers.feedback_sweep(
                A, BL, Bs, game.leader, truth, KL.shape[0], K_leader=KL, who="TRUE",
                tangent=True, dK_leader=None if plan_tangent is None else plan_tangent[1])
            KF, kappa = sol.K_followers, sol.sensitivity
            maps = closed_loop(A, BL, BF, KL, KF)
            checked = followers_feedback_residuals(game, truth, KF, sol.V_followers, maps)
        assert KF is not None and maps is not None and kappa is not None
        residuals.update(checked)
        # The stage residuals cannot see an expanding backward recursion (they hold to
        # rounding on gains that a 1e-14 change of A moves by O(1)): its condition can.
        residuals["followers_sensitivity"] = kappa * _EPS
        x, uL, uFs = lqcore.feedback_rollout(game, x0, KL, KF, maps)
        residuals["dynamics"] = dynamics_residual(A, BL, BF, x, uL, uFs)
    return finish(game, FEEDBACK, strategy, x, uL, lqfollowers.split_rows(uFs, ms, axis=1),
                  residuals, tol, K_leader=KL,
                  K_follower=lqfollowers.split_rows(KF, ms),
                  policy_dynamics=(A, BL))


#: Relative size of the plan perturbation that measures the OL response's sensitivity.
_PROBE = 1e-6


def _probe(u_leader: FloatArray) -> FloatArray:
    """A fixed plan perturbation of relative size :data:`_PROBE`."""
    scale = max(float(_MAX(np.abs(u_leader), axis=None, initial=0.0)), _TINY)
    return _PROBE * scale * np.cos(np.arange(u_leader.size) + 0.5).reshape(u_leader.shape)


def _sensitivity(x_moved: FloatArray, u_moved: FloatArray, x: FloatArray,
                 u_followers: FloatArray) -> float:
    r"""How far the followers' OL Nash play moves when the plan moves by a rounding error.

    :math:`\kappa\,\varepsilon` with :math:`\kappa` the relative gain of the
    response map measured along the perturbation :func:`_probe` (``x_moved``,
    ``u_moved``: the play against the perturbed plan; the map is affine, so
    the difference is exact up to rounding), the change of the states and
    the followers' controls over the size of the play (:func:`relative`), and
    :math:`\varepsilon` the unit roundoff.  With
    k >= 2 followers the map can amplify by :math:`10^{10}` to :math:`10^{54}`
    (measured on random games, mostly unstable ones; the sparse KKT solve of
    :mod:`stackopt.lqreference` sees the same gains), and then no computed
    play is determined to ``tol``: this residual says so.
    """
    change = np.concatenate([(x_moved - x).ravel(), (u_moved - u_followers).ravel()])
    gain = relative(change, x, u_followers) / _PROBE
    return gain * _EPS if math.isfinite(gain) else float("inf")


def followers_open_loop_residuals(blocks: Any, x: FloatArray, u: FloatArray,
                                  p: FloatArray) -> dict[str, float]:
    r"""Every follower's OL KKT residuals at a play, from stacked controls and costates.

    Follower j's conditions of :func:`follower_open_loop_residuals` (its cost
    plain, as every cost of a game with several followers):

    .. math::

        R^j u^j_t + B^{j\top} p^j_{t+1} = 0, \quad
        p^j_t = Q^j x_t + A^\top p^j_{t+1} \ (t = 1..T-1), \quad p^j_T = Q^j_T x_T,

    all followers in one product each (the block-diagonal weights of
    :class:`~stackopt.lqfollowers.NashBlocks`), each follower scaled on its
    own as by :func:`relative`.

    Parameters
    ----------
    blocks : NashBlocks
        The checked (TRUE) followers' blocks.
    x : ndarray, shape (T+1, n)
    u : ndarray, shape (T, sum m_j)
        The followers' controls side by side.
    p : ndarray, shape (T+1, k n)
        Their costates side by side (``p[0]`` is not used).

    Returns
    -------
    dict
        ``follower[j]_stationarity`` and ``follower[j]_costate`` for every j.
    """
    Ru = u @ blocks.R.T
    Bp = p[1:] @ blocks.B
    # Q x_t + A' p_{t+1} for t = 1..T-1, and Q_T x_T as the row t = T (p_{T+1} = 0)
    rhs = np.empty_like(p[1:])
    np.matmul(x[1:-1], blocks.Q.T, out=rhs[:-1])
    rhs[:-1] += p[2:] @ blocks.AkT.T
    rhs[-1] = blocks.Q_terminal @ x[-1]
    # one reduction for all: the columns' maxima, then each follower's block of each array
    peaks = np.maximum.reduceat(_MAX(np.abs(np.concatenate(
        [Ru + Bp, Ru, Bp, p[1:] - rhs, p[1:], rhs], axis=1)), axis=0), blocks.check_starts)
    k = len(blocks.bounds) - 1
    peaks = peaks.reshape(2, 3, k)                     # (condition, error or term, follower)
    worst = peaks[:, 0]
    scale = _MAX(peaks[:, 1:], axis=1)                 # NaN-propagating, as relative() is
    ratio = worst / np.maximum(scale, _TINY)
    ratio[~(np.isfinite(worst) & np.isfinite(scale))] = np.inf
    out: dict[str, float] = {}
    for j, (stat, cost) in enumerate(ratio.T.tolist()):
        out[f"follower[{j}]_stationarity"] = stat
        out[f"follower[{j}]_costate"] = cost
    return out


def follower_lists(result: Result) -> Result:
    """The result of a two-player game as that of its one-element follower sequence.

    ``u_follower``, ``follower_cost`` and ``K_follower`` become one-element
    lists and the follower's residuals are named ``follower[0]_*``; every
    number is the same.
    """
    residuals = {(follower_key(0, k) if k.startswith("follower") else k): v
                 for k, v in result.residuals.items()}
    result.u_follower = [result.u_follower]  # type: ignore[assignment]
    result.follower_cost = [result.follower_cost]  # type: ignore[assignment]
    if result.K_follower is not None:
        result.K_follower = [result.K_follower]  # type: ignore[assignment]
    result.residuals = residuals
    return result


# --------------------------------------------------------------------------
# Convex games: the TRUE follower's response, the optimistic convention
# --------------------------------------------------------------------------

#: ``respond(u_leader, x0, initial_guess) -> (x, u_follower, status, residuals, report)``:
#: a backend's convex solve of the TRUE follower's problem at a fixed plan.
Responder = Callable[[FloatArray, FloatArray, "FloatArray | None"],
                     tuple[FloatArray, FloatArray, Status, dict[str, float], dict[str, Any]]]


def violation(model: Any, x: FloatArray, u_own: FloatArray, time_offset: int = 0, *,
              u_leader: FloatArray | None = None, u_follower: FloatArray | None = None) -> float:
    r"""A player's constraint violation relative to :math:`\max(1, |x|, |u|)`.

    Constraints are in the user's units, so their violation is measured
    against the size of the play with a floor of 1 (an absolute violation for
    plays of size below 1).  ``u_leader`` and ``u_follower`` (the whole play)
    are needed by a model with joint constraints.
    """
    scale = max(1.0, float(np.max(np.abs(x))), float(np.max(np.abs(u_own), initial=0.0)))
    return float(model.violation(x, u_own, time_offset, u_leader=u_leader,
                                 u_follower=u_follower)) / scale


def lq_reducible(game: Any, belief: Any) -> bool:
    """Whether the leader's problem against ``belief`` is an unconstrained LQ OLSE."""
    return (not game.time_varying and game.leader.quadratic is not None
            and not game.leader.has_constraints and belief.quadratic is not None
            and not belief.has_constraints)


#: Extra starts of the TRUE follower's solve that check a non-quadratic follower's
#: response (its convexity is checked only at sampled points).
VERIFY_STARTS = 6


def verification_starts(u_follower: FloatArray, lower: FloatArray, upper: FloatArray
                        ) -> list[FloatArray]:
    r"""The :data:`VERIFY_STARTS` seeded starts of a follower's re-solves (:func:`_global_gap`).

    Spread over scales :math:`10^{0..3} \max(1, |u^F|)` around the response,
    uniform inside the bounds where both are finite, clipped to them elsewhere.
    """
    rng = np.random.default_rng(0)
    base = max(1.0, float(np.max(np.abs(u_follower))))
    finite = np.isfinite(lower) & np.isfinite(upper)
    starts = []
    for k in range(VERIFY_STARTS):
        spread = base * 10.0 ** (3.0 * k / max(VERIFY_STARTS - 1, 1))
        guess = u_follower + spread * rng.standard_normal(u_follower.shape)
        box = lower + (upper - lower) * rng.uniform(size=u_follower.shape)
        starts.append(np.where(finite, box, np.clip(guess, lower, upper)))
    return starts


def _global_gap(game: Any, respond: Responder, u_leader: FloatArray, x0: FloatArray,
                x: FloatArray, u_follower: FloatArray) -> float:
    r"""How much better than the reported response the follower does from other starts.

    The follower's problem is re-solved from :data:`VERIFY_STARTS` seeded
    starting points spread over scales :math:`10^{0..3} \max(1, |u^F|)` (inside
    finite bounds); the gap is :math:`(J^F - \min_k J^F_k)^+ / \max(|J^F|, 1)`.
    A convex follower has gap 0 up to the solver's accuracy; a non-convex one
    whose reported response is only a local minimum has a positive gap.
    """
    m = game.m_follower
    lo, hi = game.follower.bounds_over(m, game.horizon, game.time_offset)
    J = float(game.follower_cost(x, u_leader, u_follower))
    best = J
    for guess in verification_starts(u_follower, lo, hi):
        xk, uk, status, _, _ = respond(u_leader, x0, guess)
        if status.ok:
            best = min(best, float(game.follower_cost(xk, u_leader, uk)))
    return max(J - best, 0.0) / max(abs(J), 1.0)


def realize_convex(game: Any, x0: FloatArray, strategy: Strategy, belief: Any,
                   respond: Responder, tol: float = DEFAULT_TOL) -> Result:
    r"""Realize an open-loop plan on a :class:`~stackopt.ConvexGame` (the TRUE follower responds).

    The TRUE follower's response: for an unconstrained quadratic follower on
    time-invariant dynamics, the anticipated play when the leader planned
    against the truth and that play passes the follower's KKT check (it is
    then THE best response), else its Riccati closed-loop law (stable, exact);
    otherwise ``respond``, the backend's convex solve of the follower's own
    problem (its shooting states are the play).  A quadratic follower's
    response is unique (:math:`R^F \succ 0`).  For any other follower the
    optimistic convention applies: when the anticipated response is feasible
    for the TRUE follower and its TRUE cost is within ``tol`` of the solved
    response's, the anticipated one is played; ``follower_unique`` is False
    when the two differ (and None when they agree: not determined).

    On a :class:`~stackopt.NonlinearGame` the follower's problem is not convex:
    ``respond`` (started from the anticipated response) finds a local minimum
    and its second-order check (``follower_second_order``) is graded; the
    response is not unique in general, so the optimistic convention applies,
    and there is no global check.

    Checks added to the backend's leader residuals: ``leader_plan`` (when the
    leader's problem is an unconstrained LQ OLSE: the plan's distance to the
    closed form of :func:`stackopt.lqcore.olse_controls`), the follower's
    optimality (its KKT residuals, and
    ``follower_optimality_gap`` when the anticipated response is played,
    ``follower_global_gap`` for a non-quadratic follower: see
    :func:`_global_gap`),
    ``leader_feasibility`` (the plan on the anticipated states),
    ``leader_realized_feasibility`` (on the realized states; see
    :data:`OUTCOMES`), ``follower_feasibility`` (:func:`violation`) and
    ``dynamics``.

    Parameters
    ----------
    game : ConvexGame or NonlinearGame
    x0 : ndarray, shape (n,)
    strategy : Strategy
        Open-loop, with the anticipated play when the backend has it.
    belief : PlayerModel
        The follower model the leader planned against.
    respond : Responder
        The TRUE follower's convex solve, for followers that are not
        unconstrained quadratic.
    tol : float

    Returns
    -------
    Result
    """
    from .nonlinear import NonlinearGame

    uL = strategy.u_leader
    assert uL is not None
    truth = game.follower
    residuals = dict(strategy.leader_residuals)
    unique: bool | None = True
    # Nonlinear dynamics: the follower's problem is not convex, its response is local.
    local = isinstance(game, NonlinearGame)
    with np.errstate(all="ignore"):
        if not local and lq_reducible(game, belief):
            lqg = LQGame(game.A, game.B_leader, game.B_follower, game.leader.quadratic,
                         belief.quadratic, game.horizon)
            with warnings.catch_warnings():  # an internal check: its fallback is silent
                warnings.simplefilter("ignore", lqcore.ConditioningWarning)
                exact, _ = lqcore.olse_controls(lqg, x0)
            residuals["leader_plan"] = relative(uL - exact, exact)
        if not local and truth.quadratic is not None and not truth.has_constraints \
                and not game.time_varying:
            checked: dict[str, float] = {}
            x, uF, p = strategy.x, strategy.u_follower, strategy.costate
            if belief is truth and x is not None and uF is not None and p is not None:
                checked = follower_open_loop_residuals(game.A, game.B_follower,
                                                       truth.quadratic, x, uF, p)
            if not checked or not max(checked.values()) <= tol:
                play = lqcore.follower_play_open_loop(game.A, game.B_leader, game.B_follower,
                                                      truth.quadratic, uL, x0)
                x, uF = play.x, play.u
                checked = follower_open_loop_residuals(game.A, game.B_follower,
                                                       truth.quadratic, x, uF, play.p)
            assert x is not None and uF is not None
            residuals.update(checked)
        else:
            guess = strategy.u_follower
            x, uF, status, checked, report = respond(uL, x0, guess)
            strategy.stats.extra["follower_response"] = report
            if not status.ok:
                strategy.status = worst(strategy.status, status)
                return failed(game, OPEN_LOOP, strategy,
                              f"the TRUE follower's response failed ({report.get('raw_status')})")
            residuals.update(checked)
            if truth.quadratic is None and not local:
                residuals["follower_global_gap"] = _global_gap(game, respond, uL, x0, x, uF)
            # A quadratic follower (R positive definite) has one best response: it is
            # played.  Otherwise the anticipated response is played when it is optimal too.
            strict = truth.quadratic is not None and not local
            unique = True if strict else None
            xa, ua = strategy.x, strategy.u_follower
            if not strict and xa is not None and ua is not None:
                Ja = float(game.follower_cost(xa, uL, ua))
                Jr = float(game.follower_cost(x, uL, uF))
                gap = (Ja - Jr) / max(1.0, abs(Jr))
                if violation(truth, xa, ua, game.time_offset, u_leader=uL,
                             u_follower=ua) <= tol and gap <= tol:
                    if relative(ua - uF, ua, uF) > np.sqrt(tol):
                        unique = False
                    x, uF = xa, ua
                    residuals["follower_optimality_gap"] = max(gap, 0.0)
        xa = strategy.x if strategy.x is not None else x
        ua = strategy.u_follower if strategy.u_follower is not None else uF
        residuals["leader_feasibility"] = violation(game.leader, xa, uL, game.time_offset,
                                                    u_leader=uL, u_follower=ua)
        if xa is not x or ua is not uF:
            # The plan can hold on the anticipated play and fail on the real one when
            # the belief is wrong: a real outcome of the game, not a failed solve.
            residuals["leader_realized_feasibility"] = violation(
                game.leader, x, uL, game.time_offset, u_leader=uL, u_follower=uF)
        residuals["follower_feasibility"] = max(
            residuals.get("follower_feasibility", 0.0),
            violation(truth, x, uF, game.time_offset, u_leader=uL, u_follower=uF))
        residuals["dynamics"] = (nonlinear_dynamics_residual(game, x, uL, uF) if local else
                                 dynamics_residual(game.A, game.B_leader, game.B_follower,
                                                   x, uL, uF))
    return finish(game, OPEN_LOOP, strategy, x, uL, uF, residuals, tol, follower_unique=unique)


#: ``nash(u_leader, x0) -> (x, [u^1, ..., u^k], status, residuals, report)``: the TRUE
#: followers' Nash response to a fixed plan (a backend's solve of their stacked KKT system).
NashResponder = Callable[[FloatArray, FloatArray],
                         tuple[FloatArray, list[FloatArray], Status, dict[str, float],
                               dict[str, Any]]]
#: ``best(j, u_leader, controls, x0) -> (cost, status)``: follower j's optimal cost given
#: the plan and the others' controls, from its own problem (not its KKT system).
BestResponseCost = Callable[[int, FloatArray, list[FloatArray], FloatArray],
                            tuple[float, Status]]


def projected_gradient(A: FloatArray, B: FloatArray, model: Any, x: FloatArray,
                       u: FloatArray) -> float:
    r"""A box-bounded quadratic follower's first-order optimality at its controls, relative.

    With :math:`g_t = \partial J / \partial u_t` (the adjoint of
    :func:`stackopt.lqcore.follower_gradient`), optimality is :math:`g = 0`
    off the bounds, :math:`g \le 0` at an upper bound and :math:`g \ge 0`
    at a lower one; the residual is the largest violation relative to the
    gradient's terms :math:`2 R u_t` and :math:`2 B^\top p_{t+1}`.  A control
    counts as at a bound within ``BOUND_RTOL`` of the bound's scale.
    """
    cost = model.quadratic
    m = u.shape[1]
    grad = lqcore.follower_gradient(A, B, cost, x, u)
    lower, upper = model.lower(m), model.upper(m)
    near = BOUND_RTOL * np.maximum(1.0, np.abs(np.concatenate([lower, upper])))
    at_upper = np.isfinite(upper) & (u >= upper - near[m:])
    at_lower = np.isfinite(lower) & (u <= lower + near[:m])
    violation_ = np.where(at_upper, np.maximum(grad, 0.0),
                          np.where(at_lower, np.maximum(-grad, 0.0), np.abs(grad)))
    own = 2.0 * u @ cost.R
    return relative(violation_, own, grad - own)


#: A bounded control counts as at its bound within this, relative to max(1, |bound|).
BOUND_RTOL = 1e-9


def realize_convex_followers(game: Any, x0: FloatArray, strategy: Strategy,
                             nash: NashResponder, best: BestResponseCost,
                             tol: float = DEFAULT_TOL) -> Result:
    r"""Realize an open-loop plan on a ConvexGame with k followers (the TRUE followers respond).

    The play is the TRUE followers' Nash response to the plan from ``nash``
    (their stacked KKT system at the fixed plan, with the leader's cost as
    the objective, so that a non-unique response is the one best for the
    leader: the optimistic convention; ``follower_unique`` is None, not
    determined).  Each follower's optimality is then checked on its own
    problem given the plan and the others' realized controls:
    ``follower[j]_stationarity`` (:func:`projected_gradient` for a bounded
    quadratic follower on fixed matrices, else ``nash``'s own, with its other
    per-follower KKT residuals),
    ``follower[j]_optimality_gap`` is :math:`(J^j - J^{j*}) / \max(1, |J^{j*}|)`
    with :math:`J^{j*}` from ``best`` (infinite if that solve fails), and
    ``follower[j]_feasibility`` its constraint violation; plus
    ``leader_feasibility`` on the realized play and ``dynamics``.

    Parameters
    ----------
    game : ConvexGame or NonlinearGame
        With a sequence of followers (on a NonlinearGame each check is local:
        ``best`` is a local solve from the realized play).
    x0 : ndarray, shape (n,)
    strategy : Strategy
        Open loop, follower fields stacked.
    nash : NashResponder
    best : BestResponseCost
    tol : float

    Returns
    -------
    Result
        ``u_follower`` and ``follower_cost`` lists, one entry per follower.
    """
    from .nonlinear import NonlinearGame

    uL = strategy.u_leader
    assert uL is not None
    residuals = dict(strategy.leader_residuals)
    with np.errstate(all="ignore"):
        x, us, status, checked, report = nash(uL, x0)
        strategy.stats.extra["followers_response"] = report
        if not status.ok:
            strategy.status = worst(strategy.status, status)
            return failed(game, OPEN_LOOP, strategy, f"the TRUE followers' Nash response "
                                                     f"failed ({report.get('raw_status')})")
        residuals.update(checked)
        for j, (model, u) in enumerate(zip(game.followers, us)):
            key = follower_key(j, "follower_stationarity")
            if key not in checked:  # a bounded quadratic follower on fixed matrices
                residuals[key] = projected_gradient(game.A, game.B_followers[j], model, x, u)
            own = float(model.segment(x, uL, u, 0, None, game.time_offset))
            optimal, br_status = best(j, uL, us, x0)
            gap = (own - optimal) / max(1.0, abs(optimal)) if br_status.ok else float("inf")
            residuals[follower_key(j, "follower_optimality_gap")] = max(gap, 0.0)
            residuals[follower_key(j, "follower_feasibility")] = violation(
                model, x, u, game.time_offset, u_leader=uL, u_follower=u)
        stacked = np.hstack(us)
        residuals["leader_feasibility"] = violation(game.leader, x, uL, game.time_offset,
                                                    u_leader=uL, u_follower=stacked)
        residuals["dynamics"] = (nonlinear_dynamics_residual(game, x, uL, stacked)
                                 if isinstance(game, NonlinearGame)
                                 else game.dynamics_residual(x, uL, stacked))
    return finish(game, OPEN_LOOP, strategy, x, uL, us, residuals, tol, follower_unique=None)


# --------------------------------------------------------------------------
# General games under feedback information: affine policies, fixed-point checks
# --------------------------------------------------------------------------

@dataclass
class AffinePolicies:
    r"""Feedback policies of a general game, in absolute form.

    .. math::

        u^L_t = k^L_t - K^L_t x, \qquad
        u^F_t = k^F_t - K^F_t (A_t x + B^L_t u^L) - D^x_t x - D^L_t u^L,

    with :math:`(A_t, B^L_t)` the dynamics' linearization at the nominal
    trajectory: :math:`K^F_t` acts on the post-leader state as in the paper,
    :math:`D` is the direct reaction to cross terms of the follower's stage
    cost (zero on the paper's games), and the offsets absorb the nominal point.

    Attributes
    ----------
    K_leader, k_leader : ndarray, shapes (T, m_L, n) and (T, m_L)
    K_follower, D_state, D_leader, k_follower : ndarray
        Shapes (T, m_F, n), (T, m_F, n), (T, m_F, m_L), (T, m_F).
    A, B_leader : ndarray, shapes (T, n, n) and (T, n, m_L)
    """

    K_leader: FloatArray
    k_leader: FloatArray
    K_follower: FloatArray
    D_state: FloatArray
    D_leader: FloatArray
    k_follower: FloatArray
    A: FloatArray
    B_leader: FloatArray


#: ``approximate(x, u_leader, u_follower, which)``: the LQ approximation of the
#: game around a trajectory, with the believed follower (``which="belief"``) or the
#: TRUE one (``"truth"``), constraints entered as the solver's augmented Lagrangian.
Approximator = Callable[[FloatArray, FloatArray, FloatArray, str], Any]

#: ``respond(policies) -> (x, u_leader, u_follower, follower policies, status, report)``:
#: the TRUE follower's feedback best response to the announced leader policy, rolled out.
FeedbackResponder = Callable[[AffinePolicies], tuple[Any, ...]]


def nonlinear_dynamics_residual(game: Any, x: FloatArray, u_leader: FloatArray,
                                u_follower: FloatArray) -> float:
    r""":math:`x_{t+1} = f_t(x_t, u^L_t, u^F_t)` on a NonlinearGame's play (:func:`relative`)."""
    f = np.array([game.step(x[t], u_leader[t], u_follower[t], t) for t in range(game.horizon)])
    return relative(x[1:] - f, x[1:], f)


def _times(M: FloatArray, v: FloatArray) -> FloatArray:
    return np.einsum("tij,tj->ti", M, v)


def fixed_point_residuals(approx: Any, x: FloatArray, u_leader: FloatArray,
                          u_follower: FloatArray, policies: AffinePolicies, *,
                          leader: bool, sizes: tuple[int, ...] | None = None
                          ) -> dict[str, float]:
    r"""How far policies are from the LQ feedback Stackelberg solution around a trajectory.

    The LQ game ``approx`` (of :mod:`stackopt.lqaffine`, around
    :math:`(x, u^L, u^F)`) is solved without regularization: its FSE when
    ``leader`` (``leader_fixed_point``), else the follower's best response
    to ``policies``' leader part (``follower_fixed_point``).  Its policies in
    absolute form (offsets :math:`\bar u + K \bar x + k`) are compared with
    ``policies``, gains and offsets each by :func:`relative`.  A stage
    problem that is not strictly convex gives ``inf``.  With k followers
    (``approx`` with one model per follower, follower fields stacked) and
    their control ``sizes``, the followers' part is checked per follower on
    its own rows: ``follower[j]_fixed_point``.

    Returns
    -------
    dict
        ``leader_fixed_point`` or ``follower_fixed_point`` (per follower with ``sizes``).
    """
    from .lqaffine import NotConvexError, fse_affine

    xs = x[:-1]
    key = "leader_fixed_point" if leader else "follower_fixed_point"
    try:
        if leader:
            sol = fse_affine(approx)
        else:
            K = policies.K_leader
            sol = fse_affine(approx, K_leader=K,
                             k_leader=policies.k_leader - _times(K, xs) - u_leader)
    except NotConvexError:
        if sizes is not None and not leader:
            return {follower_key(j, key): float("inf") for j in range(len(sizes))}
        return {key: float("inf")}
    if leader:
        KLx = _times(sol.K_leader, xs)
        offset = u_leader + sol.k_leader + KLx
        return {key: max(relative(policies.K_leader - sol.K_leader, sol.K_leader),
                         relative(policies.k_leader - offset, offset, u_leader, KLx))}
    reaction = _times(sol.P_state, xs) + _times(sol.P_leader, u_leader)
    offset = u_follower + sol.k_follower + reaction
    if sizes is None:
        return {key: _follower_gap(policies, sol, offset, u_follower, reaction, slice(None))}
    cuts = np.cumsum((0, *sizes))
    return {follower_key(j, key): _follower_gap(policies, sol, offset, u_follower, reaction,
                                                slice(int(cuts[j]), int(cuts[j + 1])))
            for j in range(len(sizes))}


def _follower_gap(policies: AffinePolicies, sol: Any, offset: FloatArray,
                  u_follower: FloatArray, reaction: FloatArray, rows: slice) -> float:
    """The follower fixed-point gap of :func:`fixed_point_residuals` on some rows."""
    K = sol.K_follower[:, rows]
    return max(relative(policies.K_follower[:, rows] - K, K),
               relative(policies.D_state[:, rows] - sol.D_state[:, rows], sol.D_state[:, rows],
                        K),
               relative(policies.D_leader[:, rows] - sol.D_leader[:, rows],
                        sol.D_leader[:, rows], K),
               relative(policies.k_follower[:, rows] - offset[:, rows], offset[:, rows],
                        u_follower[:, rows], reaction[:, rows]))


def _feedback_plan_gap(game: Any, belief: Any, x0: FloatArray, policies: AffinePolicies,
                       u_leader: FloatArray) -> float:
    r"""A feedback plan's distance to the LQ closed form, on a game that is exactly LQ.

    :math:`\max(\mathrm{rel}(K^L - K^{L\star}), \mathrm{rel}(u^L - u^{L\star}))`
    with the FSE of :func:`stackopt.lqcore.fse` against ``belief`` and its
    anticipated play from ``x0`` (the offsets enter through the play).
    """
    A, BL, BF = game.linear
    lqg = LQGame(A, BL, BF, game.leader.quadratic, belief.quadratic, game.horizon)
    sol = lqcore.fse(lqg)
    if sol.k_leader is None:
        _, uL, _ = lqcore.feedback_rollout(lqg, x0, sol.K_leader, sol.K_follower)
    else:
        _, uL, _ = lqcore.affine_feedback_rollout(lqg, x0, sol)
    return max(relative(policies.K_leader - sol.K_leader, sol.K_leader),
               relative(u_leader - uL, uL))


def _unplayable(game: Any, strategy: Strategy,
                policies: AffinePolicies | None) -> Result | None:
    """The failed Result of feedback policies that cannot be realized, else None."""
    if policies is None or strategy.x is None or strategy.u_leader is None \
            or strategy.u_follower is None:
        return failed(game, FEEDBACK, strategy, "the solver computed no policy")
    if not strategy.status.ok:
        why = f"the iteration ended with {strategy.stats.raw_status}"
        reg = float(strategy.stats.extra.get("regularization", 0.0))
        if reg > 0.0:
            # the stage problems of the last iterate were not convex: name the likely cause
            why += (f": its stage problems needed regularization {reg:.3g} to be convex, so "
                    f"a player's cost is not convex in its own controls along the iterates")
        return failed(game, FEEDBACK, strategy, why)
    return None


def realize_feedback(game: Any, x0: FloatArray, strategy: Strategy,
                     policies: AffinePolicies | None, belief: Any, approximate: Approximator,
                     respond: FeedbackResponder, *, belief_is_truth: bool,
                     tol: float = DEFAULT_TOL) -> Result:
    r"""Realize affine feedback policies on a general game (the TRUE follower responds).

    The leader's policy was computed against ``belief`` around the
    anticipated play (``strategy.x``, ``u_leader``, ``u_follower``).  When
    ``belief_is_truth`` the anticipated play and follower policy are the
    realized ones; otherwise ``respond`` computes the TRUE follower's
    feedback best response to the announced leader policy and its play.

    Checks: ``leader_fixed_point`` (the leader's policy against the LQ FSE
    of the belief game's approximation around the anticipated play),
    ``follower_fixed_point`` (the follower's policy against the TRUE
    follower's LQ best response to the leader's policy around the realized
    play; see :func:`fixed_point_residuals`), ``leader_feasibility`` (on
    the anticipated play), ``leader_realized_feasibility`` (on the realized
    one, when they differ), ``follower_feasibility`` (:func:`violation`) and
    ``dynamics`` (:math:`x_{t+1} = f_t(x_t, u^L_t, u^F_t)`).
    On a game that is exactly LQ (:attr:`~stackopt.nonlinear.NonlinearGame.is_lq`)
    with a quadratic unconstrained belief, also ``leader_plan``: the leader's
    gains and anticipated controls against the closed form
    (:func:`_feedback_plan_gap`), which does not trust the backend's
    approximation.

    Parameters
    ----------
    game : NonlinearGame
    x0 : ndarray, shape (n,)
    strategy : Strategy
        With the anticipated play; its status is the iteration's outcome.
    policies : AffinePolicies or None
        The leader's policy and the believed follower's (None: none computed).
    belief : PlayerModel
    approximate : Approximator
    respond : FeedbackResponder
    belief_is_truth : bool
    tol : float

    Returns
    -------
    Result
    """
    if (refused := _unplayable(game, strategy, policies)) is not None:
        return refused
    xa, uLa, uFa = strategy.x, strategy.u_leader, strategy.u_follower
    assert policies is not None and xa is not None and uLa is not None and uFa is not None
    residuals = dict(strategy.leader_residuals)
    with np.errstate(all="ignore"):
        residuals.update(fixed_point_residuals(approximate(xa, uLa, uFa, "belief"), xa, uLa,
                                               uFa, policies, leader=True))
        if game.is_lq and belief.quadratic is not None and not belief.has_constraints:
            # The fixed point is graded on the backend's own approximation; on an LQ game
            # the closed form is a second path that catches a wrong approximation too.
            residuals["leader_plan"] = _feedback_plan_gap(game, belief, x0, policies, uLa)
        x, uL, uF, follower = xa, uLa, uFa, policies
        if not belief_is_truth:
            x, uL, uF, response, status, report = respond(policies)
            strategy.stats.extra["follower_response"] = report
            if not status.ok or response is None:
                strategy.status = worst(strategy.status, status)
                return failed(game, FEEDBACK, strategy,
                              f"the TRUE follower's response failed ({report.get('raw_status')})")
            follower = response
        residuals.update(fixed_point_residuals(approximate(x, uL, uF, "truth"), x, uL, uF,
                                               AffinePolicies(
                                                   policies.K_leader, policies.k_leader,
                                                   follower.K_follower, follower.D_state,
                                                   follower.D_leader, follower.k_follower,
                                                   follower.A, follower.B_leader),
                                               leader=False))
        offset = game.time_offset
        residuals["leader_feasibility"] = violation(game.leader, xa, uLa, offset)
        if x is not xa:
            residuals["leader_realized_feasibility"] = violation(game.leader, x, uL, offset)
        residuals["follower_feasibility"] = violation(game.follower, x, uF, offset)
        residuals["dynamics"] = nonlinear_dynamics_residual(game, x, uL, uF)
    return finish(game, FEEDBACK, strategy, x, uL, uF, residuals, tol,
                  K_leader=policies.K_leader, K_follower=follower.K_follower,
                  policy_dynamics=(follower.A, follower.B_leader), k_leader=policies.k_leader,
                  k_follower=follower.k_follower,
                  follower_cross=(follower.D_state, follower.D_leader))


def _feedback_plan_gap_followers(game: Any, beliefs: tuple[Any, ...], x0: FloatArray,
                                 policies: AffinePolicies, u_leader: FloatArray) -> float:
    r"""A feedback plan's distance to the k-follower FSE closed form, on an exactly LQ game.

    As :func:`_feedback_plan_gap` with
    :func:`stackopt.lqfollowers.feedback_sweep` against the believed followers.
    """
    from .lqfollowers import feedback_sweep

    A, BL, BF = game.linear
    Bs = tuple(np.split(BF, np.cumsum(game.m_followers)[:-1], axis=1))
    costs = tuple(b.quadratic for b in beliefs)
    sol = feedback_sweep(A, BL, Bs, game.leader.quadratic, costs, game.horizon)
    followers: Any = list(costs)  # sequences where the annotations say one follower
    lqg = LQGame(A, BL, list(Bs), game.leader.quadratic, followers,  # type: ignore[arg-type]
                 game.horizon)
    _, uL, _ = lqcore.feedback_rollout(lqg, x0, sol.K_leader, sol.K_followers,
                                       closed_loop(A, BL, BF, sol.K_leader, sol.K_followers))
    return max(relative(policies.K_leader - sol.K_leader, sol.K_leader),
               relative(u_leader - uL, uL))


def realize_feedback_followers(game: Any, x0: FloatArray, strategy: Strategy,
                               policies: AffinePolicies | None, beliefs: tuple[Any, ...],
                               approximate: Approximator, respond: FeedbackResponder, *,
                               belief_is_truth: bool, tol: float = DEFAULT_TOL) -> Result:
    r"""Realize affine feedback policies on a general game with k followers (TRUE ones respond).

    :func:`realize_feedback` with the followers' fields stacked
    (:math:`u^F = (u^1, \dots, u^k)`, the policies' follower rows in that
    order): the leader's policy was computed against ``beliefs`` around the
    anticipated play; unless ``belief_is_truth``, ``respond`` computes the
    TRUE followers' stage-wise feedback Nash response to the announced leader
    policy and its play.  Checks: ``leader_fixed_point`` (against the LQ FSE
    with k followers of the belief game's approximation around the
    anticipated play), ``follower[j]_fixed_point`` (each TRUE follower's
    policy against the TRUE followers' LQ Nash response to the leader's
    policy around the realized play, :func:`fixed_point_residuals`),
    ``leader_feasibility`` (anticipated play), ``leader_realized_feasibility``
    (realized play, when they differ), ``follower[j]_feasibility`` and
    ``dynamics``; on an exactly LQ game with quadratic unconstrained beliefs
    also ``leader_plan`` against :func:`stackopt.lqfollowers.feedback_sweep`.

    Parameters
    ----------
    game : NonlinearGame
        With a sequence of followers.
    x0 : ndarray, shape (n,)
    strategy : Strategy
        Follower fields stacked.
    policies : AffinePolicies or None
        Follower fields stacked.
    beliefs : tuple of PlayerModel
        One per follower.
    approximate : Approximator
        With one quadratic model per follower.
    respond : FeedbackResponder
    belief_is_truth : bool
    tol : float

    Returns
    -------
    Result
        ``u_follower``, ``follower_cost`` and ``K_follower`` lists, one entry
        per follower; ``k_follower`` and ``follower_cross`` stacked (read
        through :meth:`~stackopt.Result.follower_policy` with the follower's index).
    """
    from .lqfollowers import split_rows

    if (refused := _unplayable(game, strategy, policies)) is not None:
        return refused
    xa, uLa, uFa = strategy.x, strategy.u_leader, strategy.u_follower
    assert policies is not None and xa is not None and uLa is not None and uFa is not None
    ms = game.m_followers
    residuals = dict(strategy.leader_residuals)
    with np.errstate(all="ignore"):
        residuals.update(fixed_point_residuals(approximate(xa, uLa, uFa, "belief"), xa, uLa,
                                               uFa, policies, leader=True))
        if game.is_lq and all(b.quadratic is not None and not b.has_constraints
                              for b in beliefs):
            # the closed form: a second path that catches a wrong approximation too
            residuals["leader_plan"] = _feedback_plan_gap_followers(game, beliefs, x0,
                                                                    policies, uLa)
        x, uL, uF, follower = xa, uLa, uFa, policies
        if not belief_is_truth:
            x, uL, uF, response, status, report = respond(policies)
            strategy.stats.extra["follower_response"] = report
            if not status.ok or response is None:
                strategy.status = worst(strategy.status, status)
                return failed(game, FEEDBACK, strategy, f"the TRUE followers' response failed "
                                                        f"({report.get('raw_status')})")
            follower = response
        played = AffinePolicies(policies.K_leader, policies.k_leader, follower.K_follower,
                                follower.D_state, follower.D_leader, follower.k_follower,
                                follower.A, follower.B_leader)
        residuals.update(fixed_point_residuals(approximate(x, uL, uF, "truth"), x, uL, uF,
                                               played, leader=False, sizes=ms))
        offset = game.time_offset
        residuals["leader_feasibility"] = violation(game.leader, xa, uLa, offset)
        if x is not xa:
            residuals["leader_realized_feasibility"] = violation(game.leader, x, uL, offset)
        us = split_rows(uF, ms, axis=1)
        for j, (model, u) in enumerate(zip(game.followers, us)):
            residuals[follower_key(j, "follower_feasibility")] = violation(model, x, u, offset)
        residuals["dynamics"] = nonlinear_dynamics_residual(game, x, uL, uF)
    return finish(game, FEEDBACK, strategy, x, uL, us, residuals, tol,
                  K_leader=policies.K_leader, K_follower=split_rows(follower.K_follower, ms),
                  policy_dynamics=(follower.A, follower.B_leader), k_leader=policies.k_leader,
                  k_follower=follower.k_follower,
                  follower_cross=(follower.D_state, follower.D_leader))


__all__ = ["DEFAULT_TOL", "GROSS_TOL", "AffinePolicies", "Strategy", "check_tol",
           "dynamics_residual", "failed", "feedback_residuals", "finish",
           "fixed_point_residuals",
           "follower_feedback_residuals", "follower_feedback_residuals_affine",
           "follower_key", "follower_lists", "follower_open_loop_residuals",
           "followers_open_loop_residuals",
           "followers_feedback_residuals", "grade", "leader_feedback_residuals",
           "leader_feedback_residuals_affine", "lq_reducible", "nonlinear_dynamics_residual",
           "realize_convex", "realize_convex_followers", "realize_feedback",
           "realize_feedback_followers", "realize_lq",
           "realize_lq_followers",
           "relative", "violation", "worst"]


# --------------------------------------------------------------------------
# The one entry point: a strategy in, a graded Result out
# --------------------------------------------------------------------------

#: The realizers, by the ``kind`` a backend names in :meth:`Strategy.realized_by`.
REALIZERS: dict[str, Callable[..., Result]] = {
    "lq": realize_lq, "lq_followers": realize_lq_followers, "convex": realize_convex,
    "convex_followers": realize_convex_followers, "feedback": realize_feedback,
    "feedback_followers": realize_feedback_followers}


def realize(strategy: Strategy, tol: float) -> Result:
    r"""Realize a backend's strategy against the TRUE follower(s), check and grade it.

    Parameters
    ----------
    strategy : Strategy
        A backend's :meth:`~stackopt.backends.base.Backend.plan`, with its
        :class:`Realization` (or its failure).
    tol : float
        The largest relative residual of an ``optimal`` result.

    Returns
    -------
    Result
        The realized play; ``planned_leader_cost`` the leader's cost on the
        play it anticipated (:func:`planned_leader_cost`).
    """
    how = strategy.realization
    if how is None:
        raise GameError("a backend's plan must name its realization (Strategy.realized_by)")
    if how.kind == "failed":
        return failed(how.game, strategy.info, strategy, strategy.failure or "not computed")
    result = REALIZERS[how.kind](how.game, how.x0, strategy, tol=tol, **how.arguments)
    if result.status.ok:
        anticipated = (strategy.x, strategy.u_leader, strategy.u_follower)
        played = (result.x, result.u_leader, result.u_follower)
        if all(isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and np.array_equal(a, b)
               for a, b in zip(anticipated, played)):
            # the play the leader anticipated is the one realized (the truth as belief)
            result.planned_leader_cost = result.leader_cost
        else:
            result.planned_leader_cost = planned_leader_cost(how.game, how.x0, strategy)
        if strategy.follower_unique is not None:
            result.follower_unique = strategy.follower_unique
    return result


def anticipated_feedback_play(game: Any, x0: FloatArray, strategy: Strategy
                              ) -> tuple[FloatArray, FloatArray, FloatArray]:
    r"""The play an LQ feedback strategy anticipated: its policies against the believed follower.

    .. math::

        u^L_t = k^L_t - K^L_t x_t, \qquad
        u^F_t = k^F_t - K^F_t (A x_t + B^L u^L_t) - D^F_t x_t, \qquad
        x_{t+1} = A x_t + B^L u^L_t + B^F u^F_t

    (offsets and :math:`D^F` zero without linear or cross terms; with k
    followers :math:`B^F` and :math:`u^F` stack theirs).
    """
    A, BL = game.A, game.B_leader
    BF = np.hstack(game.B_followers) if getattr(game, "has_follower_sequence", False) \
        else game.B_follower
    KL, KF = strategy.K_leader, strategy.K_follower
    assert KL is not None and KF is not None
    aff = strategy.affine
    T = KL.shape[0]
    x = np.empty((T + 1, A.shape[0]))
    uL = np.empty((T, KL.shape[1]))
    uF = np.empty((T, KF.shape[1]))
    x[0] = x0
    for t in range(T):
        uL[t] = -KL[t] @ x[t]
        if aff is not None and aff.k_leader is not None:
            uL[t] += aff.k_leader[t]
        seen = A @ x[t] + BL @ uL[t]
        uF[t] = -KF[t] @ seen
        if aff is not None and aff.k_follower is not None:
            uF[t] += aff.k_follower[t]
        if aff is not None and aff.D_follower is not None:
            uF[t] -= aff.D_follower[t] @ x[t]
        x[t + 1] = seen + BF @ uF[t]
    return x, uL, uF


def planned_leader_cost(game: Any, x0: FloatArray, strategy: Strategy) -> float:
    r"""The leader's ANTICIPATED cost of a strategy: its own cost on the play it planned for.

    The backend's ``strategy.planned_leader_cost`` when it set one, else the
    leader's cost :math:`J^L_{0:T}` on the anticipated play (``strategy.x``,
    ``u_leader``, ``u_follower``); an LQ feedback strategy without one is
    rolled out against the believed follower (:func:`anticipated_feedback_play`).
    NaN when nothing was anticipated.
    """
    if math.isfinite(strategy.planned_leader_cost):
        return strategy.planned_leader_cost
    x, uL, uF = strategy.x, strategy.u_leader, strategy.u_follower
    if strategy.info == FEEDBACK and x is None and strategy.K_follower is not None:
        with np.errstate(all="ignore"):
            x, uL, uF = anticipated_feedback_play(game, x0, strategy)
    if x is None or uL is None or uF is None or len(x) != len(uL) + 1:
        return float("nan")
    with np.errstate(all="ignore"):
        try:
            return float(game.leader_cost(x, uL, uF))
        except (FloatingPointError, OverflowError):
            return float("inf")
