r"""OL lower bound (an exact QP), FB best-known gains (IPOPT) and the Markov check."""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..exceptions import GameError
from ..games.followers import require_single_follower
from ..games.lqgame import LQGame
from ..games.quadratic import QuadraticCost
from ..lq.fse import fse_gains
from ..lq.ops import FEEDBACK, OPEN_LOOP
from ..lq.response import nash_open_loop
from .certificate import simulated_cost
from .objective import Realized
from .results import GainSearch, LowerBound, MarkovCheck

FloatArray = NDArray[np.float64]

# --------------------------------------------------------------------------
# Lower bound (OL): an exact convex QP
# --------------------------------------------------------------------------

def ol_bound_qp(game: LQGame, x0: ArrayLike, tau: int
                ) -> tuple[FloatArray, FloatArray, float, FloatArray, FloatArray]:
    r"""The OL bound's QP :math:`\min_v v^\top H v + 2 g^\top v + c` and the map to :math:`x_\tau`.

    With the TRUE follower's response :math:`u^F = \hat G v + \hat H x_0` to the
    whole plan :math:`v` (paper eq. br_ol_lq) the states are affine,
    :math:`x = a + M v`; after :math:`\tau` the OLSE under :math:`b^\star` from
    :math:`x_\tau` is optimal (Prop. 1) and its realized cost is a quadratic
    form :math:`x_\tau^\top W x_\tau`:

    .. math::

        f(v) = \sum_{t<\tau} (a_t + M_t v)^\top Q^L (a_t + M_t v) + v_t^\top R^L v_t
               + (a_\tau + M_\tau v)^\top W (a_\tau + M_\tau v).

    Parameters
    ----------
    game : LQGame
        The game with the TRUE follower.
    x0 : array_like, shape (n,)
        Initial state.
    tau : int
        Update time in ``1..T``.

    Returns
    -------
    H : ndarray, shape (T m_L, T m_L)
        The (PSD) Hessian.
    g : ndarray, shape (T m_L,)
        The linear term.
    c : float
        The constant.
    a_tau : ndarray, shape (n,)
        ``x_tau`` under the zero plan.
    M_tau : ndarray, shape (n, T m_L)
        ``x_tau = a_tau + M_tau @ v``.

    Notes
    -----
    With k followers (a game with a sequence of followers) the same
    construction holds with the TRUE followers' OL Nash response in place of
    the follower's best response.  It is unique
    (:func:`~stackopt.lq.response.nash_open_loop` refuses it otherwise) and
    linear in :math:`(v, x_0)`, so :math:`x = a + M v` again; from
    :math:`x_\tau` the leader's least cost over all plans, the followers
    responding with their true Nash equilibrium, is the k-follower OLSE under
    the TRUE followers (it minimizes :math:`J^L` subject to exactly the true
    followers' Nash conditions, which are the realized play: Prop. 1's
    argument, follower by follower), a quadratic form
    :math:`x_\tau^\top W x_\tau` again.  Every pair of belief tuples
    :math:`(b^1, b^2)` with the update at :math:`\tau` is one such plan
    followed by one such strategy, so the QP's minimum bounds them all; with
    per-follower update times, the bound at the first of them,
    :math:`\min_j \tau_j`, bounds every strategy that re-plans then.
    """
    x0v = game.check_x0(x0)
    T, n, mL = game.horizon, game.n, game.m_leader
    if isinstance(tau, bool) or not isinstance(tau, (int, np.integer)) or not 1 <= tau <= T:
        raise GameError(f"tau must be an integer in 1..{T} (T = no update), got {tau!r}")
    Xa, M = _true_state_maps(game, T)
    a = Xa @ x0v
    QL, RL = game.leader.Q, game.leader.R
    H = np.zeros((mL * T, mL * T))
    g = np.zeros(mL * T)
    c = 0.0
    for t in range(tau):
        Mt, at = M[t * n:(t + 1) * n], a[t * n:(t + 1) * n]
        H += Mt.T @ QL @ Mt
        g += Mt.T @ QL @ at
        c += float(at @ QL @ at)
        H[t * mL:(t + 1) * mL, t * mL:(t + 1) * mL] += RL
    W = game.leader.Q_terminal if tau == T else _olse_cost_form(game.remaining(tau))
    Mt, at = M[tau * n:(tau + 1) * n], a[tau * n:(tau + 1) * n]
    H += Mt.T @ W @ Mt
    g += Mt.T @ W @ at
    c += float(at @ W @ at)
    return 0.5 * (H + H.T), g, c, at, Mt


def _true_state_maps(game: LQGame, T: int) -> tuple[FloatArray, FloatArray]:
    r"""States of the TRUE follower's OL response as affine maps: :math:`x = X_a x_0 + M v`.

    The play is linear in ``(x0, v)``: the columns are plays of unit inputs by
    :func:`~stackopt.lq.response.nash_open_loop` (all at once), whose states are
    propagated under the followers' closed-loop map (stable), not by
    re-rolling the plan through :math:`A` (prediction matrices carry
    :math:`A^t` and lose everything to rounding on an unstable game).

    Returns
    -------
    X_a : ndarray, shape (n (T+1), n)
    M : ndarray, shape (n (T+1), m_L T)
    """
    n, mL = game.n, game.m_leader
    k = mL * T
    U = np.zeros((T, mL, k + n))
    for t in range(T):
        U[t, :, t * mL:(t + 1) * mL] = np.eye(mL)
    X0 = np.hstack([np.zeros((n, k)), np.eye(n)])
    # the TRUE followers' (Nash) response, closed-loop states
    x = nash_open_loop(game.A, game.B_leader, game.B_followers, game.followers, U, X0).x
    states = x.reshape(n * (T + 1), k + n)
    return states[:, k:], states[:, :k]


def _olse_cost_form(game: LQGame) -> FloatArray:
    r""":math:`W` with realized :math:`J^L_{0:T}(b^\star, x) = x^\top W x` (OLSE vs true BR).

    Linear in :math:`x`: :math:`W = \sum_t X_t^\top Q^L X_t + U_t^\top R^L U_t
    + X_T^\top Q^L_T X_T` from the plays of the unit initial states by
    :func:`stackopt.solve` with the lq backend (closed-loop states).
    """
    from ..solving import solve

    n = game.n
    W = np.zeros((n, n))
    X, U = [], []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for k in range(n):
            r = solve(game, np.eye(n)[k], info=OPEN_LOOP, backend="lq")
            X.append(r.x)
            U.append(r.u_leader)
    Xs, Us = np.stack(X, axis=-1), np.stack(U, axis=-1)  # (T+1, n, n), (T, mL, n)
    for t in range(game.horizon):
        W += Xs[t].T @ game.leader.Q @ Xs[t] + Us[t].T @ game.leader.R @ Us[t]
    W += Xs[-1].T @ game.leader.Q_terminal @ Xs[-1]
    return 0.5 * (W + W.T)


def _psd_root(M: FloatArray) -> FloatArray:
    r""":math:`S` with :math:`S^\top S = M` for a symmetric PSD ``M`` (rounding clipped)."""
    w, V = np.linalg.eigh(0.5 * (M + M.T))
    return np.asarray(np.sqrt(np.clip(w, 0.0, None))[:, None] * V.T)


def _bound_least_squares(game: LQGame, x0: FloatArray, tau: int) -> tuple[FloatArray, float]:
    r"""The bound's QP as the least-squares problem :math:`\min_v \|F v + e\|^2`, and its value.

    The same objective as :func:`ol_bound_qp`, its square roots stacked:
    :math:`F = [S_Q M_0; \dots; S_Q M_{\tau-1}; S_R \otimes I; S_W M_\tau]`.
    With k followers the maps :math:`M_t` of an unstable game reach
    :math:`10^{13}` and more (the followers' Nash response amplifies the
    plan, :mod:`stackopt.lq.response`), so that the normal equations
    :math:`H v = -g` (condition squared) and the value
    :math:`v^\top H v + 2 g^\top v + c` (cancellation of huge terms) lose
    every digit; the factored solve keeps the condition of :math:`F` and the
    value is the norm of the residual.
    """
    T, n, mL = game.horizon, game.n, game.m_leader
    Xa, M = _true_state_maps(game, T)
    a = Xa @ x0
    SQ, SR = _psd_root(game.leader.Q), _psd_root(np.atleast_2d(game.leader.R))
    W = game.leader.Q_terminal if tau == T else _olse_cost_form(game.remaining(tau))
    rows, rhs = [], []
    for t in range(tau):
        rows.append(SQ @ M[t * n:(t + 1) * n])
        rhs.append(SQ @ a[t * n:(t + 1) * n])
        Rt = np.zeros((mL, mL * T))
        Rt[:, t * mL:(t + 1) * mL] = SR
        rows.append(Rt)
        rhs.append(np.zeros(mL))
    SW = _psd_root(W)
    rows.append(SW @ M[tau * n:(tau + 1) * n])
    rhs.append(SW @ a[tau * n:(tau + 1) * n])
    F, e = np.vstack(rows), np.concatenate(rhs)
    v, *_ = np.linalg.lstsq(F, -e, rcond=None)
    r = F @ v + e
    return np.asarray(v, dtype=float), float(r @ r)


def ol_lower_bound(game: LQGame, x0: ArrayLike, tau: int) -> LowerBound:
    r"""The least realized leader cost of ANY OL strategy with an update at :math:`\tau`.

    Any plan :math:`v` announced at 0 (the true follower responds to all of
    it), then the OLSE under :math:`b^\star` from :math:`x_\tau` (optimal there
    by Prop. 1).  Every belief pair is such a strategy, so the value bounds the
    search from below.  With k followers: their TRUE OL Nash response in place
    of the best response, and the k-follower OLSE under the true followers
    after :math:`\tau` (the Notes of :func:`ol_bound_qp`).  The QP of
    :func:`ol_bound_qp` is convex (its Hessian is a sum of PSD terms); it is
    solved exactly by least squares (the tail of the plan may leave free
    directions: the minimum-norm minimizer is returned).

    Parameters
    ----------
    game, x0
        As in :func:`ol_bound_qp`.
    tau : int
        Update time in ``1..T`` (``T``: the bound is the OLSE cost under :math:`b^\star`).

    Returns
    -------
    LowerBound
        The value, the optimal first plan, the state it leads to at :math:`\tau`,
        the value re-played through independent numpy pieces, and the Hessian rank.
    """
    from ..solving import solve

    x0v = game.check_x0(x0)
    H, g, c, a_tau, M_tau = ol_bound_qp(game, x0v, tau)
    if not game.has_follower_sequence:
        v, *_ = np.linalg.lstsq(H, -g, rcond=None)
        value = float(v @ H @ v + 2.0 * g @ v + c)
    else:
        v, value = _bound_least_squares(game, x0v, tau)
    rank = int(np.linalg.matrix_rank(H))
    T, mL = game.horizon, game.m_leader
    plan: FloatArray = np.asarray(v, dtype=float).reshape(T, mL)
    x_tau = a_tau + M_tau @ v
    # Re-play with the independent numpy pieces: the Riccati BR (closed-loop states), solve().
    x = nash_open_loop(game.A, game.B_leader, game.B_followers, game.followers, plan, x0v).x
    first = game.leader.segment(x, plan, 0, tau)
    if tau == game.horizon:
        resim = first
    else:
        second = solve(game.remaining(tau), x[tau], info=OPEN_LOOP)
        resim = first + second.leader_cost
    return LowerBound(value=value, plan=plan, x_tau=x_tau, resimulated=float(resim),
                      hessian_rank=rank)


# --------------------------------------------------------------------------
# FB: best-known gains (IPOPT) and the Markov-perfectness check
# --------------------------------------------------------------------------

def _gain_nlp(realized: Realized, split: bool, starts: list[FloatArray]
              ) -> tuple[float, FloatArray, list[str]]:
    """Minimize the realized FB cost over gains with IPOPT from several starts."""
    ca, g = realized.ca, realized.game
    T, tau, mL, n = g.horizon, realized.tau, g.m_leader, g.n
    k1 = T * mL * n
    k2 = (T - tau) * mL * n if split else 0
    z = ca.SX.sym("K", k1 + k2)

    def gains(vec: Any, count: int) -> list[Any]:
        return [ca.reshape(vec[t * mL * n:(t + 1) * mL * n], mL, n) for t in range(count)]

    K1 = gains(z[:k1], T)
    if split:
        K2 = gains(z[k1:], T - tau)
        first, second = realized.play(K1, lambda _x: K2)
        J = first + second
    else:
        J, _ = realized.segment(K1, ca.DM(realized.x0), T)
    solver = ca.nlpsol("gains", "ipopt", {"x": z, "f": J},
                       {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes",
                        "ipopt.max_iter": 500, "ipopt.tol": 1e-10})
    value = ca.Function("J", [z], [J])
    best_cost, best_z, statuses = math.inf, starts[0], []
    for z0 in starts:
        sol = solver(x0=z0)
        statuses.append(str(solver.stats()["return_status"]))
        zs = np.array(sol["x"], dtype=float).reshape(-1)
        cost = float(value(zs))
        if np.isfinite(cost) and cost < best_cost:
            best_cost, best_z = cost, zs
    return best_cost, best_z, statuses


def gain_vector(K: FloatArray) -> FloatArray:
    """The gains (T, m_L, n) as one vector, each gain column-major (as CasADi reshapes)."""
    return np.concatenate([k.reshape(-1, order="F") for k in K] + [np.zeros(0)])


def _gain_array(vec: FloatArray, count: int, mL: int, n: int) -> FloatArray:
    return np.stack([vec[t * mL * n:(t + 1) * mL * n].reshape(mL, n, order="F")
                     for t in range(count)])


def _perturbed(rng: np.random.Generator, vec: FloatArray) -> FloatArray:
    return vec + rng.normal(0.0, 1.0, vec.shape) * (0.3 * np.abs(vec) + 0.05)


def fb_best_gains(game: LQGame, x0: ArrayLike, tau: int, *, seed: int = 0, n_starts: int = 4,
                  extra_starts: Sequence[tuple[QuadraticCost, QuadraticCost]] = ()
                  ) -> GainSearch:
    r"""Best-known FB leader gains with an update at :math:`\tau` (local NLP, NOT a bound).

    Decision variables: the gains :math:`K^1_{0:T-1}` announced at 0 (the true
    follower responds to all of them, so the never-played tail matters) and
    :math:`K^2_{\tau:T-1}` announced at :math:`\tau`; objective: the realized
    :math:`J^L_{0:\tau-1} + J^L_{\tau:T}`.  IPOPT from the FSE under
    :math:`b^\star`, from the FSE gains of every pair in ``extra_starts`` (so
    the result is never worse than a belief pair found by :func:`search`), and
    from seeded random perturbations.

    Parameters
    ----------
    game, x0, tau
        As in :func:`ol_bound_qp`.
    seed : int
        Seed of the random perturbation starts.
    n_starts : int
        Starts: the FSE under :math:`b^\star` and ``n_starts - 1`` perturbations
        (plus one per ``extra_starts`` pair).
    extra_starts : sequence of (QuadraticCost, QuadraticCost)
        Belief pairs whose FSE gains are also starts.

    Returns
    -------
    GainSearch
        The best realized cost found, its two gain sequences and the IPOPT statuses.
    """
    require_single_follower(game, "fb_best_gains")
    realized = Realized(game, np.asarray(x0, dtype=float).reshape(-1), FEEDBACK, tau)
    T, mL, n = game.horizon, game.m_leader, game.n
    rng = np.random.default_rng(seed)

    def start_of(b1: QuadraticCost | None, b2: QuadraticCost | None) -> FloatArray:
        K1, _ = fse_gains(game, b1)
        K2, _ = fse_gains(game.remaining(tau), b2) if tau < T else (np.zeros((0, mL, n)), None)
        return np.concatenate([gain_vector(K1), gain_vector(K2)])

    base = start_of(None, None)
    starts = [base] + [start_of(p, q) for p, q in extra_starts]
    starts += [_perturbed(rng, base) for _ in range(max(0, n_starts - 1))]
    cost, z, statuses = _gain_nlp(realized, tau < T, starts)
    k1 = T * mL * n
    return GainSearch(cost=cost, K_first=_gain_array(z[:k1], T, mL, n),
                      K_second=_gain_array(z[k1:], T - tau, mL, n) if tau < T else None,
                      starts=len(starts), statuses=statuses)


def markov_perfect_check(game: LQGame, x0: ArrayLike, *, seed: int = 0, n_starts: int = 4,
                         rtol: float = 1e-8) -> MarkovCheck:
    r"""Def. 3 at :math:`t = 0`: the FSE under :math:`b^\star` against all gain sequences.

    .. math::

        \text{miss} = J^L_{0:T}(K^{L\star}, b^\star(K^{L\star}))
          - \min_{K^L_{0:T-1}} J^L_{0:T}(K^L, b^\star(K^L)),

    the minimum by IPOPT (multi-start, local): a positive miss proves the FSE
    is not Markov perfect (a gain sequence that does better is exhibited);
    a zero miss is evidence, not proof, of Markov perfectness.

    Parameters
    ----------
    game, x0
        As in :func:`ol_bound_qp`.
    seed : int
        Seed of the perturbed starts.
    n_starts : int
        IPOPT starts (the FSE gains and ``n_starts - 1`` perturbations).
    rtol : float
        Relative miss below which the FSE counts as Markov perfect.

    Returns
    -------
    MarkovCheck
        The FSE cost, the best cost found, the miss and the verdict.
    """
    require_single_follower(game, "markov_perfect_check")
    T, mL, n = game.horizon, game.m_leader, game.n
    realized = Realized(game, np.asarray(x0, dtype=float).reshape(-1), FEEDBACK, T)
    rng = np.random.default_rng(seed)
    base = gain_vector(fse_gains(game)[0])
    starts = [base] + [_perturbed(rng, base) for _ in range(max(0, n_starts - 1))]
    best, z, statuses = _gain_nlp(realized, False, starts)
    fse_cost = simulated_cost(game, realized.x0, FEEDBACK, None, None, T)
    miss = fse_cost - best
    gains = GainSearch(cost=best, K_first=_gain_array(z, T, mL, n), K_second=None,
                       starts=len(starts), statuses=statuses)
    return MarkovCheck(fse_cost=fse_cost, best_cost=best, miss=miss,
                       markov_perfect=bool(miss <= rtol * max(1.0, abs(fse_cost))),
                       gains=gains)
