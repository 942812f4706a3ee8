r"""The LQ feedback Stackelberg recursion with affine terms, cross terms and time-varying data.

This is the library's one FSE recursion, for one follower or k followers in
a stage-wise Nash: the LQ games' FSE (:func:`stackopt.lq.fse.fse`,
:func:`stackopt.lq.fse.feedback_sweep`, the paper's costs being the case
without offsets or cross terms) and the LQ step that the iterated-LQ solver of
general games (:mod:`stackopt.backends.ilq.backend`) solves at every
iteration.  Its one-follower case has two measured fast paths, the same
recursion in fewer array operations (the tests check that each agrees with
it): on the paper's costs with batch axes, :func:`stackopt.lq.fse.fse_sweep`
(the Monte Carlo kernel), and with affine and cross terms,
:func:`one_follower_fse` (the iterated-LQ step, at every iteration on small
matrices, where a numpy call costs more in dispatch than in arithmetic).

The LQ game (in deviations :math:`\delta x, \delta u^L, \delta u^F` from a
nominal trajectory, :math:`z = (\delta x, \delta u^L, \delta u^F)`):

.. math::

    \delta x_{t+1} = A_t \delta x_t + B^L_t \delta u^L_t + B^F_t \delta u^F_t + c_t, \\
    J^i = \tfrac12 \delta x_T^\top H^i_T \delta x_T + g^{i\top}_T \delta x_T
          + \sum_t \tfrac12 z_t^\top H^i_t z_t + g^{i\top}_t z_t ,

with the full Hessians :math:`H^i_t` (cross terms between the state and
both controls included).  Feedback information (the paper's pattern): the
leader's policy is affine in :math:`\delta x_t`, the follower's in
:math:`(\delta x_t, \delta u^L_t)`.  With the player's value
:math:`V^i_{t+1}(y) = \tfrac12 y^\top S^i_{t+1} y + s^{i\top}_{t+1} y`, the
follower minimizes its stage Q-function over :math:`\delta u^F` for every
:math:`(\delta x, \delta u^L)`:

.. math::

    M_t = H^F_{FF} + B^{F\top} S^F_{t+1} B^F, \qquad
    \delta u^F = k^F_t - K^F_t (A_t \delta x + B^L_t \delta u^L)
                 - D^x_t \delta x - D^L_t \delta u^L, \\
    K^F_t = M_t^{-1} B^{F\top} S^F_{t+1}, \quad
    D^x_t = M_t^{-1} H^F_{Fx}, \quad D^L_t = M_t^{-1} H^F_{FL}, \quad
    k^F_t = -M_t^{-1} (g^F_F + B^{F\top} (S^F_{t+1} c_t + s^F_{t+1})).

:math:`K^F_t` acts on the post-leader state as in the paper
(:math:`u^F = -K^F (A x + B^L u^L)`); :math:`D` is the direct reaction to the
stage cost's cross terms (zero on the paper's games).  The leader minimizes
its own stage Q-function with that affine response substituted
(:math:`w = (\delta x, \delta u^L)`, :math:`z = Z_t w + z^0_t`,
:math:`\delta x_{t+1} = Y_t w + y^0_t`):

.. math::

    G^i_t = Z_t^\top H^i_t Z_t + Y_t^\top S^i_{t+1} Y_t, \quad
    h^i_t = Z_t^\top (H^i_t z^0_t + g^i_t) + Y_t^\top (S^i_{t+1} y^0_t + s^i_{t+1}), \\
    \delta u^L = k^L_t - K^L_t \delta x, \quad K^L_t = (G^L_{LL})^{-1} G^L_{Lx}, \quad
    k^L_t = -(G^L_{LL})^{-1} h^L_L,

and each player's value follows with both policies substituted
(:math:`w = W_t \delta x + w^0_t`, so :math:`z = C_t \delta x + c^0_t`,
:math:`\delta x_{t+1} = P_t \delta x + p^0_t` with :math:`C_t = Z_t W_t`,
:math:`P_t = Y_t W_t`): :math:`S^i_t = C_t^\top H^i_t C_t + P_t^\top S^i_{t+1} P_t`
(equal to :math:`W_t^\top G^i_t W_t`, but a sum of semidefinite terms for a
convex cost, where :math:`W^\top G W` cancels terms of size
:math:`|K^L|^2 |G|`), :math:`s^i_t = C_t^\top (H^i_t c^0_t + g^i_t)
+ P_t^\top (S^i_{t+1} p^0_t + s^i_{t+1})`, from :math:`S^i_T = H^i_T`,
:math:`s^i_T = g^i_T`.  Given a leader policy instead of the leader's
minimization, the same recursion is the follower's feedback best response to it.

With k followers (:math:`\delta u^F = (\delta u^1, \dots, \delta u^k)` stacked,
each follower j with its own model :math:`(H^j_t, g^j_t)` in the same
:math:`z` and its own value :math:`(S^j, s^j)`), the followers play a
simultaneous Nash at each stage: follower j's stationarity in
:math:`\delta u^j` given the others' controls, stacked, is

.. math::

    M_t = \begin{bmatrix} H^1_{1F} + B^{1\top} S^1_{t+1} B^F \\ \vdots \\
          H^k_{kF} + B^{k\top} S^k_{t+1} B^F \end{bmatrix}, \qquad
    M_t \, [K^F_t, D^x_t, D^L_t, -k^F_t] = \begin{bmatrix}
    B^{j\top} S^j_{t+1}, & H^j_{jx}, & H^j_{jL}, &
    g^j_j + B^{j\top} (S^j_{t+1} c_t + s^j_{t+1}) \end{bmatrix}_{j=1..k}

(:math:`H^j_{jF}` the rows of follower j's own control, all followers'
columns): with k = 1 the single follower's formulas above.  Each follower's
own block :math:`H^j_{jj} + B^{j\top} S^j_{t+1} B^j` must be positive definite
(its stage problem strictly convex) and :math:`M_t`, no longer symmetric,
nonsingular (a unique stage Nash, the reciprocal condition of
:data:`stackopt.lq.algebra.NASH_RCOND`).  The leader's step and the values
are those above, with the stacked response and one value per player.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .algebra import NASH_RCOND, LUFactor, factor_with_rcond, lapack

FloatArray = NDArray[np.float64]


class NotConvexError(ValueError):
    """A stage minimization of the LQ approximation is not strictly convex."""

    def __init__(self, who: str, t: int) -> None:
        super().__init__(f"the {who}'s stage problem at t = {t} is not strictly convex")
        self.who = who
        self.t = t


class NashSingularError(NotConvexError):
    """The followers' stacked stage system is singular: their stage Nash is not unique."""

    def __init__(self, t: int, rcond: float) -> None:
        ValueError.__init__(self, f"the followers' stage Nash system at t = {t} is singular "
                                  f"(reciprocal condition {rcond:.2g})")
        self.who, self.t, self.rcond = "followers", t, rcond


@dataclass
class QuadraticModel:
    r"""A player's quadratic cost model :math:`\tfrac12 z^\top H z + g^\top z` per stage.

    Attributes
    ----------
    H : ndarray, shape (T, N, N)
        Stage Hessians in :math:`z = (x, u^L, u^F)`, :math:`N = n + m_L + m_F`.
    g : ndarray, shape (T, N)
        Stage gradients.
    H_terminal : ndarray, shape (n, n)
    g_terminal : ndarray, shape (n,)
    value : float
        The cost at the expansion point (NaN when not known).
    """

    H: FloatArray
    g: FloatArray
    H_terminal: FloatArray
    g_terminal: FloatArray
    value: float = float("nan")


@dataclass
class LQApproximation:
    r"""An LQ game with affine dynamics and quadratic-affine costs (module docstring).

    Attributes
    ----------
    A : ndarray, shape (T, n, n)
    B_leader : ndarray, shape (T, n, m_L)
    B_follower : ndarray, shape (T, n, m_F)
    c : ndarray, shape (T, n)
        Dynamics offsets (the defects of a nominal that is not a rollout).
    leader, follower : QuadraticModel
        The follower model is the one the equilibrium is computed against
        (with k followers: the first one's, ``followers[0]``).
    followers : tuple of QuadraticModel
        With k followers: every follower's model, in
        :math:`z = (x, u^L, u^1, \dots, u^k)`, ``B_follower`` their stacked
        input matrices (module docstring); empty for the two-player game.
    follower_sizes : tuple of int
        With k followers: their control sizes :math:`m_j`.
    """

    A: FloatArray
    B_leader: FloatArray
    B_follower: FloatArray
    c: FloatArray
    leader: QuadraticModel
    follower: QuadraticModel
    followers: tuple[QuadraticModel, ...] = ()
    follower_sizes: tuple[int, ...] = ()

    @property
    def horizon(self) -> int:
        """T."""
        return int(self.A.shape[0])

    @property
    def follower_models(self) -> tuple[QuadraticModel, ...]:
        """Every follower's model (``(follower,)`` for the two-player game)."""
        return self.followers if self.followers else (self.follower,)


@dataclass
class AffineFSE:
    r"""Policies and values of :func:`fse_affine` (module docstring for the symbols).

    Attributes
    ----------
    K_leader : ndarray, shape (T, m_L, n)
    k_leader : ndarray, shape (T, m_L)
        :math:`\delta u^L_t = k^L_t - K^L_t \delta x_t`.
    K_follower : ndarray, shape (T, m_F, n)
        The gain on the post-leader state :math:`A_t \delta x + B^L_t \delta u^L`.
    D_state, D_leader : ndarray, shapes (T, m_F, n) and (T, m_F, m_L)
        The direct reaction to the follower cost's cross terms.
    k_follower : ndarray, shape (T, m_F)
    S_leader, S_follower : ndarray, shape (T+1, n, n)
    s_leader, s_follower : ndarray, shape (T+1, n)
        The players' value functions :math:`\tfrac12 x^\top S x + s^\top x` (+ const).
    P_state, P_leader : ndarray, shapes (T, m_F, n) and (T, m_F, m_L)
        The follower's total reaction :math:`\delta u^F = k^F - P^x \delta x - P^L \delta u^L`:
        :math:`P^x = K^F A + D^x`, :math:`P^L = K^F B^L + D^L`.
    S_followers, s_followers : tuple of ndarray
        Every follower's value (``S_follower`` is the first one's); with k
        followers the follower fields above stack theirs, rows in order.
    rcond : float or None
        The smallest reciprocal condition of the followers' stage systems
        :math:`M_t` (k >= 2: of the equilibrated LU that solves them; one
        follower: of its Cholesky factor, with ``tangent`` only, else None).
    sensitivity : float or None
        With ``tangent``: the gains' relative condition :math:`\kappa` with
        respect to :math:`A` along :func:`probe_direction` (:func:`fse_affine`).
    dK_leader : ndarray or None, shape (T, m_L, n)
        With ``tangent``: the leader gains' derivative along that probe (to
        continue it into the followers' response to them).
    """

    K_leader: FloatArray
    k_leader: FloatArray
    K_follower: FloatArray
    D_state: FloatArray
    D_leader: FloatArray
    k_follower: FloatArray
    S_leader: FloatArray
    s_leader: FloatArray
    S_follower: FloatArray
    s_follower: FloatArray

    P_state: FloatArray
    P_leader: FloatArray
    S_followers: tuple[FloatArray, ...] = ()
    s_followers: tuple[FloatArray, ...] = ()
    rcond: float | None = None
    sensitivity: float | None = None
    dK_leader: FloatArray | None = None


def _solve_pd(M: FloatArray, rhs: FloatArray, who: str, t: int
              ) -> tuple[FloatArray, FloatArray]:
    """``M^{-1} rhs`` for a symmetric ``M`` that must be positive definite, and its factor.

    One LAPACK ``posv`` call factors and solves: its ``info > 0`` is the
    definiteness test.  numpy's ``cholesky`` + ``solve`` did the same work
    twice, each behind an error-state context, which dominated the iterated
    solver's stage loop at these sizes.  The returned Cholesky factor (upper)
    solves the tangent's systems with the same matrix (``potrs``).
    """
    if not math.isfinite(float(M.sum())):  # inf - inf is nan: one reduction catches both
        raise NotConvexError(who, t)
    # the wrapper's defaults (upper triangle, no overwrite): f2py parses keywords at
    # every call, a measurable part of a stage at these sizes
    factor, sol, info = lapack("posv")(M, rhs)
    if info != 0:
        raise NotConvexError(who, t)
    return factor, np.asarray(sol, dtype=float)


def _cholesky_solve(factor: FloatArray, rhs: FloatArray) -> FloatArray:
    """``M^{-1} rhs`` from the upper Cholesky factor of :func:`_solve_pd`."""
    sol, _ = lapack("potrs")(factor, rhs)     # upper, the default
    return np.asarray(sol, dtype=float)


def fse_affine(approx: LQApproximation, *, K_leader: FloatArray | None = None,
               k_leader: FloatArray | None = None, regularization: float = 0.0,
               tangent: bool = False, dK_leader: FloatArray | None = None) -> AffineFSE:
    r"""The feedback Stackelberg equilibrium of an affine LQ game (or the followers' BR).

    The one FSE recursion of the library (module docstring): one follower or
    k followers in a stage-wise Nash, the paper's LQ games being the case
    :math:`c = 0`, :math:`g = 0`, no cross terms
    (:func:`stackopt.lq.fse.quadratic_lq_approximation`).  The one-follower
    games without linear or cross terms also have the batched fast path
    :func:`stackopt.lq.fse.fse_sweep` (the Monte Carlo kernel's), its k = 1
    case written in the paper's variables.

    With ``tangent`` the recursion's derivative along the relative probe
    :math:`\dot A_t = A_t \circ \Delta` (:func:`probe_direction`) is carried
    with it, forward mode, reusing each stage's factorizations.  Only the
    quadratic part moves the gains, so only it is differentiated:

    .. math::

        M_t \, [\dot K^F_t, \dot D^x_t, \dot D^L_t] =
            [\dot\Gamma_t, 0, 0] - \dot\Gamma_t B^F_t [K^F_t, D^x_t, D^L_t], \quad
        \dot\Gamma_t = [B^{j\top} \dot S^j_{t+1}]_j, \\
        \dot P^x_t = \dot K^F_t A_t + K^F_t \dot A_t + \dot D^x_t, \quad
        \dot P^L_t = \dot K^F_t B^L_t + \dot D^L_t, \\
        \dot G^L_t = \dot Z_t^\top H^L_t Z_t + Z_t^\top H^L_t \dot Z_t
            + \dot Y_t^\top S^L_{t+1} Y_t + Y_t^\top S^L_{t+1} \dot Y_t
            + Y_t^\top \dot S^L_{t+1} Y_t, \quad
        G^L_{LL} \dot K^L_t = \dot G^L_{Lx} - \dot G^L_{LL} K^L_t, \\
        \dot S^i_t = \mathrm{sym}_2(\dot C_t^\top H^i_t C_t
            + \dot P_t^\top S^i_{t+1} P_t) + P_t^\top \dot S^i_{t+1} P_t,

    (:math:`\dot Z_t, \dot Y_t, \dot W_t` the derivatives of the substitutions
    above: :math:`-\dot P^x, -\dot P^L` in the followers' rows of :math:`Z`,
    :math:`\dot Y = [\dot A - B^F \dot P^x, -B^F \dot P^L]`,
    :math:`\dot W = [0; -\dot K^L]`; :math:`\dot C = \dot Z W + Z \dot W`,
    :math:`\dot P = \dot Y W + Y \dot W`; :math:`\mathrm{sym}_2(X) = X + X^\top`),
    :math:`\dot S_T = 0`, and

    .. math::

        \kappa = \max\left(\frac{\max|\dot K^L|}{\max|K^L|},
                  \frac{\max|\dot K^F|}{\max|K^F|}\right) \Big/
                  \frac{\max|\dot A|}{\max|A|},

    the relative change of the gains (all stages) per relative change of
    :math:`A`: a rounding error :math:`\varepsilon` in the data or in any
    stage moves the gains by about :math:`\kappa \varepsilon`.  The
    stage systems can all be well conditioned while :math:`\kappa` is
    :math:`10^{100}`: with k >= 2 followers the backward map
    :math:`S_{t+1} \mapsto S_t` of the coupled values is not a contraction
    (the followers' feedback Nash is not a minimization of one value, so the
    envelope argument that makes a Riccati step contract does not hold), and
    on some unstable games it expands at every stage, with bounded values:
    the computed gains then solve the stage equations to rounding and mean
    nothing.  The cost is one more pass of products per stage.

    Parameters
    ----------
    approx : LQApproximation
    K_leader, k_leader : ndarray, optional
        A given leader policy :math:`\delta u^L = k^L - K^L \delta x`: then the
        leader does not optimize and the result is the followers' feedback
        best response to it (and every player's values under the play).
    regularization : float
        Added to the diagonal of both stage Hessians that are inverted
        (:math:`M_t` and :math:`G^L_{LL}`), Levenberg-Marquardt style; the
        equilibrium of the approximation is the one with 0.
    tangent : bool
        Also the sensitivity :math:`\kappa` (above); default False.
    dK_leader : ndarray, shape (T, m_L, n), optional
        With ``tangent`` and ``K_leader``: the given gains' derivative along
        the same probe (a plan's ``dK_leader``), so that :math:`\kappa`
        measures the whole chain plan -> response; default zero.

    Returns
    -------
    AffineFSE

    Raises
    ------
    NotConvexError
        When a regularized stage Hessian is not positive definite (or not finite).
    NashSingularError
        With k >= 2 followers, when a stage's stacked system :math:`M_t` is
        singular (reciprocal condition below :data:`~stackopt.lq.algebra.NASH_RCOND`).

    Notes
    -----
    The recursion runs over tiny matrices (n = 12 on the collision problems),
    where each numpy call costs more in dispatch than in arithmetic.  In
    homogeneous coordinates (:math:`z = (\delta x, \delta u^L, \delta u^F, 1)`)
    the stage data are :math:`\bar H^i = [[H^i, g^i], [g^{i\top}, 0]]`, the
    dynamics :math:`\bar F = [[A, B^L, B^F, c], [0, 0, 0, 1]]` and the values
    :math:`\bar V^i = [[S^i, s^i], [s^{i\top}, *]]` (the constant never reaches a
    gain), so that every player's stage Q-function is one stacked (1 + k, ., .)
    product :math:`\bar H^i + \bar F^\top \bar V^i_{t+1} \bar F`: the
    followers' :math:`M_t` and right-hand side and the leader's
    :math:`[G^L, h^L]` are slices of it (:math:`G = Z^\top Q Z`), and the
    values :math:`\bar C^\top \bar H \bar C + \bar P^\top \bar V \bar P`
    with :math:`\bar P = \bar F \bar C` are one stacked product too.  The
    per-stage slices of the data are taken for all stages before the loop
    and the stage systems solved into preallocated arrays.
    """
    A, BL, BF, c = approx.A, approx.B_leader, approx.B_follower, approx.c
    T, n = A.shape[0], A.shape[1]
    mL, mF = BL.shape[2], BF.shape[2]
    N = n + mL + mF
    nw = n + mL
    iF = slice(nw, N)
    given = K_leader is not None
    KL = np.empty((T, mL, n)) if K_leader is None else np.asarray(K_leader, dtype=float)
    kL = np.empty((T, mL)) if k_leader is None else np.asarray(k_leader, dtype=float)
    if given and k_leader is None:
        kL = np.zeros((T, mL))
    followers = approx.follower_models
    k = len(followers)
    # the players stacked on one axis: 0 the leader, 1..k the followers
    models = (approx.leader, *followers)
    # one follower (a one-element sequence too): the symmetric positive definite solve
    several = k > 1
    cuts = np.cumsum((0, *approx.follower_sizes)) if several else np.array([0, mF])
    rows = [slice(int(a), int(b)) for a, b in zip(cuts[:-1], cuts[1:])]
    # Homogeneous coordinates fold every affine term into one matrix product: the
    # stage data [[H, g], [g', 0]] (Np = N + 1), the dynamics [[A, B^L, B^F, c], [0, 1]],
    # each value [[S, s], [s', *]] (the constant * never reaches a gain).  Then every
    # player's stage Q-function is one stacked product, Q = H + F' V F, the followers'
    # stage system M = Q^j[own_j, F] with right-hand side [B^j' S^j, H^j_(x,L), -Q^j[own_j, 1]].
    Np = N + 1
    Hh = np.zeros((T, 1 + k, Np, Np))
    for i, model in enumerate(models):
        Hh[:, i, :N, :N] = model.H
        Hh[:, i, :N, N] = model.g
        Hh[:, i, N, :N] = model.g
    Fh = np.zeros((T, n + 1, Np))
    Fh[:, :n, :n], Fh[:, :n, n:nw], Fh[:, :n, nw:N], Fh[:, :n, N] = A, BL, BF, c
    Fh[:, n, N] = 1.0
    FhT = np.ascontiguousarray(Fh.transpose(0, 2, 1))
    ABL = np.ascontiguousarray(Fh[:, :n, :nw])
    # the solutions [K^F, D^x, D^L, k^F] are written over their right-hand sides, whose
    # direct-reaction columns [H_Fx, H_FL] do not depend on the values: filled here
    rhs = np.empty((T, mF, n + nw + 1))
    for j, model in enumerate(followers):
        own = slice(nw + int(cuts[j]), nw + int(cuts[j + 1]))
        rhs[:, rows[j], n:n + nw] = model.H[:, own, :nw]
    # follower row i of the stacked system belongs to player 1 + j (its own control row nw + i)
    player = np.repeat(1 + np.arange(k), [r.stop - r.start for r in rows])
    own_row = nw + np.arange(mF)
    PxL = np.empty((T, mF, nw))
    V = np.zeros((T + 1, 1 + k, n + 1, n + 1))
    for i, model in enumerate(models):
        V[T, i, :n, :n] = 0.5 * (model.H_terminal + model.H_terminal.T)
        V[T, i, :n, n] = V[T, i, n, :n] = model.g_terminal
    reg_F = regularization * np.eye(mF) if regularization else None
    reg_L = regularization * np.eye(mL) if regularization else None
    # the substitutions with their offsets as a last column and the homogeneous row:
    # z = Zh w (w = (x, u^L, 1)) and w = Wa x (x homogeneous), so C = Zh Wa, P = F C
    Zh = np.zeros((Np, nw + 1))
    Zh[:nw, :nw] = np.eye(nw)
    Zh[N, nw] = 1.0
    ZhF, z0F, ZhL = Zh[iF, :nw], Zh[iF, nw], Zh[:, n:nw]
    Z = Zh[:N, :nw]
    Wa = np.zeros((nw + 1, n + 1))
    Wa[:n, :n] = np.eye(n)
    Wa[nw, n] = 1.0
    W, WL, w0L = Wa[:nw, :n], Wa[n:nw, :n], Wa[n:nw, n]
    rhs_L = np.empty((mL, n + 1))
    worst = 1.0     # the smallest reciprocal condition of the followers' stage systems
    if tangent:     # the derivatives along the probe; the values' start at S_T: zero
        probe = probe_direction((n, n))
        dA = A * probe
        dKL = (np.zeros_like(KL) if dK_leader is None or not given
               else np.asarray(dK_leader, dtype=float))
        dKF = np.empty((T, mF, n))
        dS = np.zeros((1 + k, n, n))
        dZ, dW, dY = np.zeros((N, nw)), np.zeros((nw, n)), np.empty((n, nw))
    # per-stage views as lists: a list index costs less than an array index in the loop
    stages = list(zip(A, BL, BF, Fh, FhT, ABL, Hh, rhs, PxL))
    for t in range(T - 1, -1, -1):
        At, BLt, BFt, Ft, FTt, ABLt, Ht, r, Pt = stages[t]
        Vn = V[t + 1]
        U = Vn @ Ft                 # V F: its columns B^F give S B^F
        Q = Ht + FTt @ U            # every player's stage Q-function in (x, u^L, u^F, 1)
        if several:
            Mf = Q[player, own_row]
            r[:, :n] = U[player, :n, own_row]
        else:
            Mf = Q[1, iF]
            r[:, :n] = U[1, :n, iF].T
        r[:, -1] = -Mf[:, N]
        M = Mf[:, iF] if reg_F is None else Mf[:, iF] + reg_F
        if several:
            lu, sol = _nash_stage(M, r, rows, t)
            worst = min(worst, lu.rcond)
        else:
            M = 0.5 * (M + M.T)
            factor, sol = _solve_pd(M, r, "follower", t)
            if tangent:
                worst = min(worst, _cholesky_rcond(factor, M))
        if tangent:     # the followers' columns [K^F, D^x, D^L] moved by dS_{t+1}
            dU = dS @ BFt   # dS B^F: follower row i of dGam is B^F_i' dS^(its player)
            dGam = dU[player, :, own_row - nw] if several else dU[1].T
            d_rhs = -dGam @ (BFt @ sol[:, :2 * n + mL])
            d_rhs[:, :n] += dGam
            dsol = lu.solve(d_rhs) if several else _cholesky_solve(factor, d_rhs)
            dKF[t] = dsol[:, :n]
            dPx = dsol[:, :n] @ At + sol[:, :n] @ dA[t] + dsol[:, n:2 * n]
            dPL = dsol[:, :n] @ BLt + dsol[:, 2 * n:]
        r[...] = sol  # the followers' solution replaces their right-hand side
        # the followers' total reaction [P^x, P^L] = K^F [A, B^L] + [D^x, D^L]
        np.add(r[:, :n] @ ABLt, r[:, n:n + nw], out=Pt)
        # z = Zh w with the followers' response substituted
        np.negative(Pt, out=ZhF)
        z0F[...] = r[:, -1]
        if tangent:
            np.negative(dPx, out=dZ[iF, :n])
            np.negative(dPL, out=dZ[iF, n:])
        if given:
            KLt, kLt = KL[t], kL[t]
        else:   # the leader's rows of its stage Q-function in w = (x, u^L, 1): [G_L, h_L]
            GLa = ZhL.T @ (Q[0] @ Zh)
            GLL = GLa[:, n:nw] if reg_L is None else GLa[:, n:nw] + reg_L
            rhs_L[:, :n] = GLa[:, :n]
            rhs_L[:, n] = -GLa[:, nw]
            factor_L, sol = _solve_pd(0.5 * (GLL + GLL.T), rhs_L, "leader", t)
            KLt, kLt = KL[t], kL[t] = sol[:, :n], sol[:, -1]
            if tangent:
                H0, S0 = Ht[0, :N, :N], Vn[0, :n, :n]
                Y, ZL = ABLt - BFt @ Pt, Z[:, n:]
                YL = Y[:, n:]
                np.subtract(dA[t], BFt @ dPx, out=dY[:, :n])
                np.negative(BFt @ dPL, out=dY[:, n:])
                dGL = (dZ[:, n:].T @ H0 @ Z + ZL.T @ H0 @ dZ + dY[:, n:].T @ S0 @ Y
                       + YL.T @ S0 @ dY + YL.T @ dS[0] @ Y)
                dKL[t] = _cholesky_solve(factor_L, dGL[:, :n] - dGL[:, n:] @ KLt)
        np.negative(KLt, out=WL)
        w0L[...] = kLt
        # every player's value in closed loop, z = C x + c0, x_{t+1} = P x + p0: a sum
        # of semidefinite forms for convex costs (W'GW would cancel O(|K|^2) terms)
        Ca = Zh @ Wa
        Pa = Ft @ Ca
        HC, VP = Ht @ Ca, Vn @ Pa
        Va = Ca.T @ HC + Pa.T @ VP
        np.multiply(0.5, Va + Va.transpose(0, 2, 1), out=V[t])
        if tangent:
            P = Pa[:n, :n]
            HC, SP = HC[:, :N, :n], VP[:, :n, :n]
            np.negative(dKL[t], out=dW[n:])
            # P = [A, B^L, B^F] C and C's state rows are the identity: dP = dA + F dC
            dC = dZ @ W + Z @ dW
            dP = dA[t] + Ft[:n, :N] @ dC
            # sym_2(dC' H C + dP' S P) + P' dS P, its two halves of one product each
            dSt = dC.T @ HC + dP.T @ SP + 0.5 * (P.T @ dS @ P)
            dS = dSt + dSt.transpose(0, 2, 1)
    KF = rhs[:, :, :n].copy()
    Dx = rhs[:, :, n:2 * n].copy()
    DL = rhs[:, :, 2 * n:2 * n + mL].copy()
    kF = rhs[:, :, -1].copy()
    Px, PL = PxL[:, :, :n].copy(), PxL[:, :, n:].copy()
    S, s = V[:, :, :n, :n], V[:, :, :n, n]
    Sf = tuple(S[:, 1 + j].copy() for j in range(k))
    sf = tuple(s[:, 1 + j].copy() for j in range(k))
    rcond = worst if several or tangent else None
    sensitivity, dK = None, None
    if tangent:
        moved = max(relative_change(dKL, KL), relative_change(dKF, KF))
        sensitivity = moved / relative_change(dA, A) if np.isfinite(moved) else float("inf")
        dK = dKL
    return AffineFSE(KL, kL, KF, Dx, DL, kF, S[:, 0].copy(), s[:, 0].copy(), Sf[0], sf[0],
                     Px, PL, Sf, sf, rcond, sensitivity, dK)


def _cholesky_rcond(factor: FloatArray, M: FloatArray) -> float:
    """The reciprocal condition (1-norm) of ``M`` from its Cholesky factor."""
    rc, _ = lapack("pocon")(factor, float(np.abs(M).sum(axis=0).max()), uplo="U")
    return float(rc)


def probe_direction(shape: tuple[int, ...]) -> FloatArray:
    r"""The fixed relative probe :math:`\Delta` of :func:`fse_affine`'s sensitivity.

    Entries :math:`\cos(i + 1/2)` in [-1, 1] (row-major i): deterministic,
    of no structure a game could be aligned with, and applied entrywise
    (:math:`\dot A = A \circ \Delta`) so that the zeros of a structured
    :math:`A` stay zero.
    """
    return np.cos(np.arange(int(np.prod(shape))) + 0.5).reshape(shape)


def relative_change(dX: FloatArray, X: FloatArray) -> float:
    r""":math:`\max|\dot X| / \max|X|` (0 for a zero ``X`` with a zero change)."""
    top = float(np.abs(X).max(initial=0.0))
    change = float(np.abs(dX).max(initial=0.0))
    if not np.isfinite(change):
        return float("inf")
    return change / top if top > 0 else (0.0 if change == 0 else float("inf"))


def _nash_stage(M: FloatArray, rhs: FloatArray, rows: list[slice], t: int
                ) -> tuple[LUFactor, FloatArray]:
    r"""The k followers' stage Nash :math:`M_t^{-1} [\dots]` of the module docstring.

    Returns the factored :math:`M_t` and the stacked solution
    ``[K^F, D^x, D^L, k^F]`` (columns as for one follower).  Raises
    :class:`NotConvexError` when a follower's own block is not positive
    definite, :class:`NashSingularError` when the stacked system is singular
    (the stage Nash not unique).
    """
    for j, own in enumerate(rows):
        # follower j's own stage problem must be strictly convex (its block PD)
        block = M[own, own]
        block = 0.5 * (block + block.T)
        if not math.isfinite(float(block.sum())) or lapack("potrf")(block)[1] != 0:
            raise NotConvexError(f"follower[{j}]", t)
    lu = factor_with_rcond(M, equilibrate=True)
    if not lu.rcond >= NASH_RCOND:
        raise NashSingularError(t, lu.rcond)
    return lu, lu.solve(rhs)


# --------------------------------------------------------------------------
# One follower in fewer array operations: the iterated-LQ step's fast path
# --------------------------------------------------------------------------

def one_follower_fse(approx: LQApproximation, K_leader: FloatArray | None,
                     k_leader: FloatArray | None, regularization: float) -> AffineFSE | None:
    r"""``fse_affine`` with one follower and no tangent, in fewer array operations.

    The same recursion (:func:`fse_affine`'s docstring and Notes), written
    for the iterated-LQ step, where a stage costs more in numpy calls than in
    arithmetic (n = 12: some fifty calls a stage in the general loop, twenty
    here, each a 2-D product or a LAPACK call).  What differs:

    * the follower's stage system is solved for the right-hand side
      :math:`Q^F_{F,\cdot}` (its own rows of its stage Q-function), which gives
      the total reaction :math:`[P^x, P^L]` and :math:`-k^F` at once
      (:math:`M^{-1} (H^F_{Fw} + B^{F\top} S^F [A, B^L]) = K^F [A, B^L] + [D^x, D^L]`);
      its split into :math:`K^F` and :math:`D` is solved for all stages at once
      after the loop, with the same matrices :math:`M_t`;
    * the leader's system is solved for its whole row block of
      :math:`[G^L, h^L]` (the columns of its own control give the identity);
    * each player's value :math:`\bar C^\top \bar H \bar C + \bar P^\top \bar V \bar P`
      is one form :math:`X^\top B X` with :math:`X = [\bar C; \bar P]
      = [I; \bar F] \bar C` and :math:`B = \mathrm{diag}(\bar H, \bar V_{t+1})`:
      the same sum of semidefinite terms;
    * the Cholesky ``posv`` reads the upper triangle of the (symmetric to
      rounding) stage matrices, which are not symmetrized, and their
      finiteness is checked once for all stages after the loop.

    The results agree with :func:`fse_affine`'s to rounding (not bit for bit:
    :func:`fse_affine` stays the library's one reference recursion, which the
    LQ paths and the pipeline's fixed-point checks call).  Returns None when a
    stage matrix is not positive definite or not finite: the caller then runs
    :func:`fse_affine`, which raises the error of the first stage that fails
    (or, at the margin of definiteness, solves the symmetrized matrices).

    Parameters
    ----------
    approx : LQApproximation
        With one follower model.
    K_leader, k_leader : ndarray or None
        A given leader policy (as for :func:`fse_affine`).
    regularization : float
        As for :func:`fse_affine`.

    Returns
    -------
    AffineFSE or None
        ``rcond``, ``sensitivity`` and ``dK_leader`` are None.
    """
    A, BL, BF, c = approx.A, approx.B_leader, approx.B_follower, approx.c
    T, n = A.shape[0], A.shape[1]
    mL, mF = BL.shape[2], BF.shape[2]
    N = n + mL + mF
    nw = n + mL
    Np, nv = N + 1, n + 1
    nb = Np + nv        # the block form's size: (z, 1) then (x_{t+1}, 1)
    iF = slice(nw, N)
    given = K_leader is not None
    KL = np.empty((T, mL, n)) if K_leader is None else np.asarray(K_leader, dtype=float)
    kL = np.zeros((T, mL)) if k_leader is None else np.asarray(k_leader, dtype=float)
    models = (approx.leader, approx.follower_models[0])
    Hh = np.zeros((T, 2, Np, Np))
    for i, model in enumerate(models):
        Hh[:, i, :N, :N] = model.H
        Hh[:, i, :N, N] = model.g
        Hh[:, i, N, :N] = model.g
    Fh = np.zeros((T, nv, Np))
    Fh[:, :n, :n], Fh[:, :n, n:nw], Fh[:, :n, nw:N], Fh[:, :n, N] = A, BL, BF, c
    Fh[:, n, N] = 1.0
    FhT = Fh.transpose(0, 2, 1)
    FhTF = np.ascontiguousarray(FhT[:, iF])
    FhTLF = np.ascontiguousarray(FhT[:, n:N])
    H0LF = np.ascontiguousarray(Hh[:, 0, n:N])
    H1F = np.ascontiguousarray(Hh[:, 1, iF])
    V = np.zeros((T + 1, 2, nv, nv))
    for i, model in enumerate(models):
        V[T, i, :n, :n] = 0.5 * (model.H_terminal + model.H_terminal.T)
        V[T, i, :n, n] = V[T, i, n, :n] = model.g_terminal
    Vflat = V.reshape(T + 1, 2 * nv, nv)
    Ms = np.empty((T, mF, mF))
    GLLs = np.zeros((T, mL, mL))
    reg_F = regularization * np.eye(mF) if regularization else None
    reg_L = regularization * np.eye(mL) if regularization else None
    # z = Zh w, w = (x, u^L, 1): the followers' rows [-P, k^F] written at each stage
    Zh = np.zeros((Np, nw + 1))
    Zh[:nw, :nw] = np.eye(nw)
    Zh[N, nw] = 1.0
    ZhF, z0F, ZLF = Zh[iF, :nw], Zh[iF, nw], Zh[n:N, n:nw].T
    # X = [Cbar; Pbar] (z and x_{t+1} as affine functions of x): the state rows of Cbar
    # are the identity and its last row the homogeneous one, both written once
    X = np.zeros((nb, nv))
    X[:n, :n] = np.eye(n)
    X[N, n] = 1.0
    C, CW, CL, kLrow, CF, CP = X[:Np], X[:nw], X[n:nw, :n], X[n:nw, n], X[iF], X[Np:]
    BX = np.empty((2, nb, nv))   # [Hbar Cbar; Vbar Pbar] per player
    reactions: list[Any] = [None] * T
    stages = list(zip(Fh, FhTF, FhTLF, Hh[:, 0], Hh[:, 1], H0LF, H1F, Ms, GLLs, KL, kL,
                      Vflat[1:], V[1:], V[:-1]))
    HC0, HC1, VP0, VP1 = BX[0, :Np], BX[1, :Np], BX[0, Np:], BX[1, Np:]
    posv, dot = lapack("posv"), np.dot
    for t in range(T - 1, -1, -1):
        (Ft, FTFt, FTLFt, H0t, H1t, H0LFt, H1Ft, Mt, GLt, KLt, kLt, Vn, Vn3,
         Vt) = stages[t]
        U = Vn.dot(Ft)              # both players' Vbar Fbar, stacked rows
        QF = FTFt.dot(U[nv:])       # the follower's rows of its stage Q-function
        QF += H1Ft
        if reg_F is None:
            Mt[...] = QF[:, iF]
        else:
            np.add(QF[:, iF], reg_F, out=Mt)
        # [P^x, P^L, (M^-1 M), -k^F]: the total reaction and the feedforward at once
        sol, info = posv(Mt, QF)[1:]    # upper triangle, no overwrite: the defaults
        if info:
            return None
        reactions[t] = sol
        np.negative(sol[:, :nw], out=ZhF)
        np.negative(sol[:, N], out=z0F)
        if not given:   # the leader's rows [G_L, h_L] of its stage Q-function in (x, u^L, 1)
            QLF = FTLFt.dot(U[:nv])
            QLF += H0LFt            # its rows (u^L, u^F) of its stage Q-function
            GLa = ZLF.dot(QLF).dot(Zh)
            if reg_L is None:
                GLt[...] = GLa[:, n:nw]
            else:
                np.add(GLa[:, n:nw], reg_L, out=GLt)
            sol, info = posv(GLt, GLa)[1:]
            if info:
                return None
            KLt[...] = sol[:, :n]
            np.negative(sol[:, nw], out=kLt)
        np.negative(KLt, out=CL)
        kLrow[...] = kLt
        dot(ZhF, CW, out=CF)        # the followers' rows of Cbar = Zh Wa
        CF[:, n] += z0F
        dot(Ft, C, out=CP)
        dot(H0t, C, out=HC0)
        dot(H1t, C, out=HC1)
        dot(Vn3[0], CP, out=VP0)
        dot(Vn3[1], CP, out=VP1)
        Va = X.T @ BX               # Cbar' Hbar Cbar + Pbar' Vbar Pbar, both players
        np.add(Va, Va.transpose(0, 2, 1), out=Vt)
        Vt *= 0.5
    if not (np.isfinite(Ms).all() and np.isfinite(GLLs).all()):
        return None
    R = np.stack(reactions)
    S, s = V[:, :, :n, :n], V[:, :, :n, n]
    # the follower's policy split: M^-1 [B^F' S^F_{t+1}, H^F_{Fx}, H^F_{FL}] at all stages
    split = np.linalg.solve(0.5 * (Ms + Ms.transpose(0, 2, 1)), np.concatenate(
        [BF.transpose(0, 2, 1) @ S[1:, 1], H1F[:, :, :nw]], axis=2))
    if not np.all(np.isfinite(split)):
        return None
    Sf, sf = S[:, 1].copy(), s[:, 1].copy()
    return AffineFSE(KL, kL, split[:, :, :n].copy(), split[:, :, n:2 * n].copy(),
                     split[:, :, 2 * n:].copy(), -R[:, :, N], S[:, 0].copy(), s[:, 0].copy(),
                     Sf, sf, R[:, :, :n].copy(), R[:, :, n:nw].copy(), (Sf,), (sf,))


__all__ = ["AffineFSE", "LQApproximation", "NashSingularError", "NotConvexError",
           "QuadraticModel", "fse_affine", "one_follower_fse", "probe_direction",
           "relative_change"]
