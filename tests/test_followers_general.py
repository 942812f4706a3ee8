"""casadi with k followers on general games: constraints, time-varying data, nonlinear dynamics.

Expected values come from second paths that share no numerics with the
backend (no casadi, no stackopt solver):

- each follower's optimality given the plan and the others' realized
  controls: its own convex program in cvxpy (Clarabel), in the original
  (sparse) variables, states and controls, with rows built here by plain
  loops, polished on its active set by numpy (:func:`_best_response_cvxpy`);
- the leader's plan, where the followers' constraints are affine: the
  active-set certificate (:func:`_certify`): on every MPCC piece through
  the returned play (active rows as equalities, biactive rows both ways) the
  followers' KKT conditions (written here, :func:`_follower_kkt_rows`) are
  linear, so the leader's problem on the piece is a convex QP, solved by
  cvxpy: the plan must be its optimum;
- with inactive constraints, :func:`stackopt.lq.reference.followers_olse_kkt`
  (one sparse LU of the whole LQ KKT system).

Random games have k = 2 and 3 followers, spectral radius up to 3.5 (T = 20 at
3.5) and horizons up to 40; nonlinear games are checked by perturbation.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import pytest
from strategies import random_followers_game
from tolerances import FOLLOWERS, FOLLOWERS_GENERAL

import stackopt as so
from stackopt.games.convex import ConvexGame
from stackopt.games.nonlinear import NonlinearGame
from stackopt.games.player import PlayerModel
from stackopt.lq import reference as ref
from stackopt.residuals import DEFAULT_TOL

pytestmark = pytest.mark.casadi

TOL = FOLLOWERS_GENERAL


def rel_err(a: Any, b: Any) -> float:
    b = np.asarray(b, dtype=float)
    return float(np.max(np.abs(np.asarray(a) - b)) / max(float(np.max(np.abs(b))), 1.0))


# ------------------------------------------------------------- independent references
# Everything below is in the original (sparse) variables -- states, controls, costates --
# not condensed: on unstable dynamics the condensed maps A^t square the conditioning.

def _at(M: np.ndarray, t: int) -> np.ndarray:
    return M[t] if M.ndim == 3 else M


def _weights(cost: so.QuadraticCost, T: int) -> list[np.ndarray]:
    return [cost.Q] * T + [cost.Q_terminal]


def _rows(lower: np.ndarray, upper: np.ndarray, C_u: np.ndarray | None, d: np.ndarray | None,
          T: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    """Affine rows C u <= e on a follower's stacked controls: bounds (T, m), then C_u rows."""
    C, e = [], []
    for t in range(T):
        for i in range(m):
            k = t * m + i
            if np.isfinite(upper[t, i]):
                C.append(np.eye(T * m)[k])
                e.append(upper[t, i])
            if np.isfinite(lower[t, i]):
                C.append(-np.eye(T * m)[k])
                e.append(-lower[t, i])
        if C_u is not None:
            for r, rhs in zip(np.atleast_2d(C_u), np.atleast_1d(d)):
                row = np.zeros(T * m)
                row[t * m:(t + 1) * m] = r
                C.append(row)
                e.append(rhs)
    return np.array(C).reshape(-1, T * m), np.array(e)


class _Vars:
    """Named blocks of one stacked variable vector z."""

    def __init__(self, **sizes: int) -> None:
        self.at: dict[str, slice] = {}
        k = 0
        for key, size in sizes.items():
            self.at[key] = slice(k, k + size)
            k += size
        self.size = k

    def __getitem__(self, key: str) -> slice:
        return self.at[key]


def _dynamics_rows(game: Any, x0: np.ndarray, v: _Vars, u_blocks: list[str]
                   ) -> tuple[np.ndarray, np.ndarray]:
    """x_{t+1} - A_t x_t - sum_i B^i_t u^i_t = 0 (x_0 given) as rows of z."""
    T, n = game.horizon, game.n
    inputs = [game.B_leader, *game.B_followers]
    E, b = np.zeros((n * T, v.size)), np.zeros(n * T)
    X = v["X"].start
    for t in range(T):
        r = slice(n * t, n * (t + 1))
        E[r, X + n * t:X + n * (t + 1)] = np.eye(n)
        if t:
            E[r, X + n * (t - 1):X + n * t] = -_at(game.A, t)
        else:
            b[r] = _at(game.A, 0) @ x0
        for B, key in zip(inputs, u_blocks):
            m = B.shape[-1]
            if key in v.at:
                s0 = v[key].start
                E[r, s0 + m * t:s0 + m * (t + 1)] = -_at(B, t)
    return E, b


def _follower_kkt_rows(game: Any, v: _Vars, j: int, cost: so.QuadraticCost,
                       Ca: np.ndarray) -> np.ndarray:
    """Follower j's stationarity in its own controls and x_1..x_T (rows of z, = 0).

    Its Lagrangian sum_t x'Qx + u'Ru + x_T'Q_T x_T + p_{t+1}'(A x + ... - x_{t+1})
    + mu'(C_a u - e): 2 R u_t + B_t' p_{t+1} + (C_a' mu)_t = 0 and
    2 W_t x_t + A_t' p_{t+1} - p_t = 0 (p_{T+1} = 0).
    """
    T, n, m = game.horizon, game.n, game.m_followers[j]
    B = game.B_followers[j]
    rows = np.zeros((T * m + T * n, v.size))
    U, P, X = v[f"U{j}"].start, v[f"P{j}"].start, v["X"].start
    for t in range(T):
        r = slice(m * t, m * (t + 1))
        rows[r, U + m * t:U + m * (t + 1)] = 2 * cost.R
        rows[r, P + n * t:P + n * (t + 1)] = _at(B, t).T     # p_{t+1} sits at index t
    rows[:T * m, v[f"MU{j}"]] = Ca.T
    W = _weights(cost, T)
    for t in range(1, T + 1):
        r = slice(T * m + n * (t - 1), T * m + n * t)
        rows[r, X + n * (t - 1):X + n * t] = 2 * W[t]
        rows[r, P + n * (t - 1):P + n * t] = -np.eye(n)
        if t < T:
            rows[r, P + n * t:P + n * (t + 1)] = _at(game.A, t).T
    return rows


def _qp(P: np.ndarray, q: np.ndarray, E: np.ndarray, b: np.ndarray, C: np.ndarray,
        e: np.ndarray, extra: Any = None) -> np.ndarray:
    """argmin z'Pz + 2q'z s.t. E z = b, C z <= e: cvxpy/Clarabel, then polished by numpy.

    The polish solves the equality-constrained KKT system on Clarabel's
    active set and is kept only when its multipliers (>= 0) and rows (<= e)
    confirm that set; ``extra(z)``: more (convex) cvxpy constraints, no
    polish then (Clarabel's answer must be optimal).
    """
    import cvxpy as cp

    z = cp.Variable(P.shape[0])
    cons = [E @ z == b] + ([C @ z <= e] if C.shape[0] else []) \
        + ([] if extra is None else extra(z))
    prob = cp.Problem(cp.Minimize(cp.quad_form(z, cp.psd_wrap(0.5 * (P + P.T))) + 2 * q @ z),
                      cons)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)   # "may be inaccurate": polished below
        try:
            prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12,
                       tol_feas=1e-12)
        except cp.error.SolverError:
            prob.solve(solver=cp.CLARABEL)
    assert prob.status in ("optimal", "optimal_inaccurate"), prob.status
    sol = np.asarray(z.value)
    if extra is None:
        scale = max(1.0, float(np.max(np.abs(e), initial=0.0)))
        act = C @ sol - e >= -1e-6 * scale
        A = np.vstack([E, C[act]])
        k = A.shape[0]
        K = np.block([[P, A.T], [A, np.zeros((k, k))]])
        w = np.linalg.lstsq(K, np.concatenate([-q, b, e[act]]), rcond=None)[0]
        polished, mu = w[:P.shape[0]], w[P.shape[0] + E.shape[0]:]
        if np.all(mu >= 0) and np.all(C @ polished - e <= 1e-10 * scale) \
                and np.max(np.abs(E @ polished - b)) <= 1e-9 * max(1.0, np.max(np.abs(b))):
            return polished
    if prob.status != "optimal":   # Clarabel's defaults, when the tight run stalled
        prob.solve(solver=cp.CLARABEL)
        sol = np.asarray(z.value)
    assert prob.status == "optimal", prob.status
    return sol


def _best_response_cvxpy(game: Any, j: int, cost: so.QuadraticCost, C: np.ndarray,
                         e: np.ndarray, uL: np.ndarray, us: list[np.ndarray], x0: np.ndarray,
                         ball: float | None = None) -> np.ndarray:
    """Follower j's best response to the plan and the others' controls: its own QP.

    Variables (x_1..x_T, u^j), the others' controls fixed; ``ball``: the
    follower's convex callable constraint |u_t|^2 <= ball at every stage.
    """
    import cvxpy as cp

    T, n, m = game.horizon, game.n, game.m_followers[j]
    v = _Vars(X=n * T, **{f"U{j}": m * T})
    keys = ["UL"] + [f"U{i}" for i in range(game.n_followers)]
    E, b = _dynamics_rows(game, x0, v, keys)
    inputs = [game.B_leader, *game.B_followers]
    for t in range(T):   # the fixed inputs' drive
        b[n * t:n * (t + 1)] += _at(inputs[0], t) @ uL[t] + sum(
            _at(inputs[i + 1], t) @ u[t] for i, u in enumerate(us) if i != j)
    P = np.zeros((v.size, v.size))
    W = _weights(cost, T)
    X, U = v["X"].start, v[f"U{j}"].start
    for t in range(1, T + 1):
        P[X + n * (t - 1):X + n * t, X + n * (t - 1):X + n * t] = W[t]
    P[v[f"U{j}"], v[f"U{j}"]] = np.kron(np.eye(T), cost.R)
    q = np.zeros(v.size)
    Cz = np.zeros((C.shape[0], v.size))
    Cz[:, v[f"U{j}"]] = C
    extra = None
    if ball is not None:
        def extra(z: Any) -> list:
            return [cp.sum_squares(z[U + t * m:U + (t + 1) * m]) <= ball for t in range(T)]
    return _qp(P, q, E, b, Cz, e, extra)[v[f"U{j}"]].reshape(T, m)


def _piece(game: Any, x0: np.ndarray, costs: list[so.QuadraticCost], rows: list[Any],
           active: list[np.ndarray]) -> tuple[_Vars, np.ndarray, np.ndarray, list[Any]]:
    """The MPCC piece of the active sets ``active``: its equality rows (E z = b) in z.

    z = (uL, x_1..x_T, u^j, p^j, mu_j) with follower j's active rows as
    equalities and its multipliers mu_j of them (the others' zero): the
    dynamics, every follower's stationarity and its active rows.
    """
    T, n, mL, ms = game.horizon, game.n, game.m_leader, game.m_followers
    k = len(ms)
    na = [int(np.sum(a)) for a in active]
    v = _Vars(UL=mL * T, X=n * T, **{f"U{j}": ms[j] * T for j in range(k)},
              **{f"P{j}": n * T for j in range(k)}, **{f"MU{j}": na[j] for j in range(k)})
    E, b = _dynamics_rows(game, x0, v, ["UL"] + [f"U{j}" for j in range(k)])
    Es, bs = [E], [b]
    for j, (cost, (C, e), a) in enumerate(zip(costs, rows, active)):
        Es.append(_follower_kkt_rows(game, v, j, cost, C[a]))
        bs.append(np.zeros(Es[-1].shape[0]))
        Ra = np.zeros((na[j], v.size))
        Ra[:, v[f"U{j}"]] = C[a]
        Es.append(Ra)
        bs.append(e[a])
    return v, np.vstack(Es), np.concatenate(bs), [(C, e, a) for (C, e), a in zip(rows, active)]


def _certify(case: dict[str, Any], res: so.Result, costs: list[so.QuadraticCost]) -> int:
    r"""The plan is the leader's optimum on every MPCC piece through it (cvxpy per piece).

    The active rows of the returned play, and among them the biactive ones
    (multiplier 0 at the plan: the piece's equalities solved with the plan
    fixed).  For each way of taking the biactive rows active or inactive,
    the piece is a convex QP (the leader's cost, strictly convex in the plan
    once the followers' play is affine in it; the piece's equalities; mu >= 0
    on its active rows and C u <= e on the others): a local solution of the
    MPCC is the optimum of each.  Returns the number of pieces checked.
    """
    import itertools

    game, x0, rows = case["game"], case["x0"], case["rows"]
    T, n = game.horizon, game.n
    active = []
    for (C, e), u in zip(rows, res.u_follower):
        scale = max(1.0, float(np.max(np.abs(e), initial=0.0)))
        active.append(C @ u.ravel() - e >= -1e-7 * scale)
    v, E, b, _ = _piece(game, x0, costs, rows, active)
    # the multipliers at the returned plan: the piece's equalities with uL fixed
    free = np.ones(v.size, dtype=bool)
    free[v["UL"]] = False
    z = np.linalg.lstsq(E[:, free], b - E[:, v["UL"]] @ res.u_leader.ravel(), rcond=None)[0]
    full = np.zeros(v.size)
    full[free], full[v["UL"]] = z, res.u_leader.ravel()
    mus = np.concatenate([full[v[f"MU{j}"]] for j in range(len(rows))])
    mu_scale = max(1.0, float(np.max(np.abs(mus), initial=0.0)))
    assert np.all(mus >= -1e-7 * mu_scale)
    where = [(j, i) for j, a in enumerate(active) for i in np.flatnonzero(a)]
    biactive = [w for w, mu in zip(where, mus) if mu <= 1e-7 * mu_scale]
    assert len(biactive) <= 6, biactive
    L = game.leader.quadratic
    WL = _weights(L, T)
    for drop in itertools.product([False, True], repeat=len(biactive)):
        act = [a.copy() for a in active]
        for (j, i), d in zip(biactive, drop):
            act[j][i] = not d
        v, E, b, parts = _piece(game, x0, costs, rows, act)
        P = np.zeros((v.size, v.size))
        X = v["X"].start
        for t in range(1, T + 1):
            P[X + n * (t - 1):X + n * t, X + n * (t - 1):X + n * t] = WL[t]
        P[v["UL"], v["UL"]] = np.kron(np.eye(T), L.R)
        C_in, e_in = [np.zeros((0, v.size))], [np.zeros(0)]
        for j, (C, e, a) in enumerate(parts):
            M = np.zeros((int(np.sum(a)), v.size))
            M[:, v[f"MU{j}"]] = -np.eye(int(np.sum(a)))      # mu >= 0
            R = np.zeros((int(np.sum(~a)), v.size))
            R[:, v[f"U{j}"]] = C[~a]                         # C u <= e off the active set
            C_in += [M, R]
            e_in += [np.zeros(M.shape[0]), e[~a]]
        sol = _qp(P, np.zeros(v.size), E, b, np.vstack(C_in), np.concatenate(e_in))
        assert rel_err(res.u_leader.ravel(), sol[v["UL"]]) <= TOL["vs_piece"], drop
    return 2 ** len(biactive)


# ------------------------------------------------------------------ random games

def _constrained(seed: int, n: int, k: int, T: int, radius: float, fraction: float,
                 time_varying: bool = False) -> dict[str, Any]:
    """A random k-follower game with bounds on follower 0 and an affine row on follower 1.

    The limits are ``fraction`` of the unconstrained OLSE's controls (so active for
    fraction < 1); with ``time_varying``, A_t and B^L_t vary and follower 0's
    bounds are per stage.
    """
    game, beliefs, x0 = random_followers_game(seed, n, k, T, radius)
    free = so.solve(game, x0, backend="lq")
    assert free.status is so.Status.OPTIMAL
    ms = game.m_followers
    cap = fraction * float(np.max(np.abs(free.u_follower[0])))
    lower0 = np.full((T, ms[0]), -cap)
    upper0 = np.full((T, ms[0]), cap)
    if time_varying:  # stage-varying bounds: looser at odd stages
        upper0[1::2] *= 1.5
    C1 = np.ones((1, ms[1]))
    d1 = np.array([fraction * float(np.max(free.u_follower[1] @ C1.T))])
    if not d1[0] > 0:
        d1 = np.array([fraction * float(np.max(np.abs(free.u_follower[1])))])
    A, BL = game.A, game.B_leader
    if time_varying:
        A = np.stack([A * (1.0 + 0.05 * np.sin(t)) for t in range(T)])
        BL = np.stack([BL * (1.0 + 0.1 * t / T) for t in range(T)])
    row = so.LinearConstraint(C_u=C1, d=d1)

    def model(cost: so.QuadraticCost, j: int) -> PlayerModel:
        if j == 0:
            return PlayerModel.from_quadratic(cost, "follower", u_lower=lower0, u_upper=upper0)
        if j == 1:
            return PlayerModel.from_quadratic(cost, "follower", linear_constraints=[row])
        return PlayerModel.from_quadratic(cost, "follower")

    truth = [model(c, j) for j, c in enumerate(game.followers)]
    convex = ConvexGame(A, BL, list(game.B_followers),
                        PlayerModel.from_quadratic(game.leader, "leader"), truth, T)
    inf = np.full((T, 1), np.inf)
    rows = [_rows(lower0, upper0, None, None, T, ms[0]),
            _rows(-np.broadcast_to(inf, (T, ms[1])), np.broadcast_to(inf, (T, ms[1])), C1, d1,
                  T, ms[1])]
    rows += [(np.zeros((0, T * m)), np.zeros(0)) for m in ms[2:]]
    return dict(lq=game, game=convex, beliefs=beliefs, x0=x0, free=free, rows=rows,
                believed=[model(c, j) for j, c in enumerate(beliefs)])


def _solve(game: Any, x0: np.ndarray, **kw: Any) -> so.Result:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = so.solve(game, x0, backend="casadi", **kw)
    warned = any(issubclass(w.category, so.InaccurateSolutionWarning) for w in caught)
    assert warned == (res.status is not so.Status.OPTIMAL)
    return res


def _check_nash(case: dict[str, Any], res: so.Result, ball: float | None = None) -> None:
    """Every TRUE follower's realized control is its cvxpy best response to the rest."""
    game, x0 = case["game"], case["x0"]
    for j, (cost, (C, e)) in enumerate(zip(case["lq"].followers, case["rows"])):
        expected = _best_response_cvxpy(game, j, cost, C, e, res.u_leader, res.u_follower, x0,
                                        ball if j == len(case["rows"]) - 1 else None)
        assert rel_err(res.u_follower[j], expected) <= TOL["vs_cvxpy"], j


# (seed, n, k, T, radius): k = 2 and 3, stable and unstable, up to T = 40
CASES = [(40, 3, 2, 8, 1.3), (41, 3, 3, 10, 2.5), (42, 4, 2, 20, 3.5), (43, 2, 3, 12, 3.5),
         (44, 3, 2, 40, 1.05), (45, 2, 2, 6, 0.5)]


@pytest.mark.parametrize("case", CASES)
def test_active_constraints_plan_is_its_piece_optimum_and_a_nash_response(case: tuple) -> None:
    c = _constrained(*case, fraction=0.5)
    res = _solve(c["game"], c["x0"])
    assert res.status is so.Status.OPTIMAL, res.stats.extra["accuracy"]
    for key in ("leader_stationarity", "leader_constraints", "belief_complementarity",
                "follower[0]_optimality_gap", "follower[1]_stationarity"):
        assert res.residuals[key] <= DEFAULT_TOL
    # follower 0's bound is active somewhere (the constrained case is exercised)
    C, e = c["rows"][0]
    assert np.max(C @ res.u_follower[0].ravel() - e) >= -1e-6 * np.max(np.abs(e))
    _check_nash(c, res)
    _certify(c, res, list(c["lq"].followers))
    costs = [cost.total(res.x, u) for cost, u in zip(c["lq"].followers, res.u_follower)]
    assert rel_err(res.follower_cost, costs) <= TOL["vs_cvxpy"]


@pytest.mark.parametrize("case", CASES[:4])
def test_believed_followers_plan_and_the_true_nash_response(case: tuple) -> None:
    c = _constrained(*case, fraction=0.5)
    belief = [c["believed"][0], None] + [None] * (len(c["beliefs"]) - 2)
    res = _solve(c["game"], c["x0"], belief=belief)
    if res.status is not so.Status.OPTIMAL:
        # graded, never silent: the numbers of a non-optimal result are not checked here;
        # test_some_believed_cases_are_optimal keeps this from passing vacuously
        return
    _check_nash(c, res)
    for j in range(len(c["beliefs"])):   # the believed followers' KKT systems hold at the plan
        assert res.residuals[f"belief[{j}]_stationarity"] <= DEFAULT_TOL


def test_some_believed_cases_are_optimal() -> None:
    optimal = 0
    for case in CASES[:4]:
        c = _constrained(*case, fraction=0.5)
        belief = [c["believed"][0], None] + [None] * (len(c["beliefs"]) - 2)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", so.InaccurateSolutionWarning)
            res = so.solve(c["game"], c["x0"], belief=belief, backend="casadi")
        optimal += res.status is so.Status.OPTIMAL
    # at one of these plans (seed 42: rho = 3.5, T = 20) the TRUE followers' Nash response
    # is found only to a relative complementarity of 3e-5 (graded optimal_inaccurate)
    assert optimal >= 3


@pytest.mark.parametrize("case", CASES[:3])
def test_time_varying_dynamics_and_stage_varying_bounds(case: tuple) -> None:
    c = _constrained(*case, fraction=0.5, time_varying=True)
    assert c["game"].time_varying and c["game"].followers[0].bounds_vary
    res = _solve(c["game"], c["x0"])
    assert res.status is so.Status.OPTIMAL, res.stats.extra["accuracy"]
    _check_nash(c, res)
    _certify(c, res, list(c["lq"].followers))


@pytest.mark.parametrize("case", [(46, 3, 2, 10, 1.5), (47, 3, 3, 8, 3.5)])
def test_inactive_constraints_are_the_lq_closed_form(case: tuple) -> None:
    c = _constrained(*case, fraction=50.0, time_varying=False)
    res = _solve(c["game"], c["x0"])
    assert res.status is so.Status.OPTIMAL
    uL, us, _ = ref.followers_olse_kkt(c["lq"], tuple(c["lq"].followers), c["x0"])
    assert rel_err(res.u_leader, uL) <= FOLLOWERS["bounded_vs_lsq"]
    for got, expected in zip(res.u_follower, us):
        assert rel_err(got, expected) <= FOLLOWERS["bounded_vs_lsq"]


def test_convex_callable_constraint_of_a_follower() -> None:
    c = _constrained(48, 3, 2, 8, 2.0, fraction=50.0)
    game, lq = c["game"], c["lq"]
    radius = 0.25 * float(np.max(np.sum(c["free"].u_follower[1] ** 2, axis=1)))
    ball = PlayerModel.from_quadratic(lq.followers[1], "follower",
                                      inequalities=lambda x, u, t: u.T @ u - radius)
    game = ConvexGame(game.A, game.B_leader, list(game.B_followers), game.leader,
                      [game.followers[0], ball], game.horizon)
    res = _solve(game, c["x0"])
    assert res.status is so.Status.OPTIMAL, res.stats.extra["accuracy"]
    # the ball is active somewhere
    assert np.max(np.sum(res.u_follower[1] ** 2, axis=1)) >= radius * (1 - 1e-7)
    T = game.horizon
    c["rows"][1] = (np.zeros((0, T * lq.m_followers[1])), np.zeros(0))
    _check_nash(dict(c, game=game), res, ball=radius)


def test_the_leaders_stationarity_is_graded() -> None:
    c = _constrained(40, 3, 2, 8, 1.3, fraction=0.5)
    res = _solve(c["game"], c["x0"])
    assert res.status is so.Status.OPTIMAL
    assert res.residuals["leader_stationarity"] <= DEFAULT_TOL
    # IPOPT stopped early (its tolerances loose, one relaxation step at eps = 0.1): the
    # point is not a KKT point of the leader's MPCC, and the grade says so
    loose = _solve(c["game"], c["x0"], schedule=[1e-1],
                   solver_options={"tol": 1e-2, "acceptable_tol": 1e-2,
                                   "dual_inf_tol": 1e2, "compl_inf_tol": 1e-1})
    assert loose.status is not so.Status.OPTIMAL
    bad = [k for k, v in loose.residuals.items() if not v <= DEFAULT_TOL]
    assert {"leader_stationarity", "belief_complementarity"} & set(bad), bad


# --------------------------------------------------------------- nonlinear dynamics

def test_nonlinear_game_of_a_linear_one_is_the_convex_result() -> None:
    c = _constrained(40, 3, 2, 8, 1.3, fraction=0.5)
    nl = NonlinearGame.from_convex(c["game"])
    res = _solve(nl, c["x0"])
    assert res.status is so.Status.OPTIMAL, res.stats.extra["accuracy"]
    for j in range(2):
        assert res.residuals[f"follower[{j}]_second_order"] <= DEFAULT_TOL
    _check_nash(c, res)
    _certify(c, res, list(c["lq"].followers))


def _unicycles() -> tuple[NonlinearGame, np.ndarray, Any]:
    """A leader and two followers on nonlinear (bilinear, sine) shared dynamics."""
    import casadi as ca

    def dynamics(x: Any, uL: Any, uF: list, t: int) -> Any:
        return ca.vertcat(x[0] + 0.3 * ca.sin(x[1]) + 0.2 * uL[0],
                          x[1] + 0.2 * uF[0][0],
                          x[2] + 0.2 * x[0] * uF[1][0] + 0.1 * uF[1][1])

    def numeric(x: np.ndarray, uL: np.ndarray, u1: np.ndarray, u2: np.ndarray) -> np.ndarray:
        return np.array([x[0] + 0.3 * np.sin(x[1]) + 0.2 * uL[0], x[1] + 0.2 * u1[0],
                         x[2] + 0.2 * x[0] * u2[0] + 0.1 * u2[1]])

    lead = PlayerModel(lambda x, uL, uF, t: ca.sumsqr(x) + ca.sumsqr(uL),
                       lambda x: 2 * ca.sumsqr(x))
    f1 = PlayerModel(lambda x, uL, uF, t: (x[1] - 1) ** 2 + ca.sumsqr(uF),
                     lambda x: (x[1] - 1) ** 2, u_lower=[-0.8], u_upper=[0.8])
    f2 = PlayerModel(lambda x, uL, uF, t: (x[2] + 1) ** 2 + 0.5 * ca.sumsqr(uF),
                     lambda x: (x[2] + 1) ** 2)
    return NonlinearGame(dynamics, 3, 1, [1, 2], lead, [f1, f2], 8), np.array([1.0, 0.0, 0.5]), \
        numeric


def test_nonlinear_followers_are_each_at_a_local_minimum() -> None:
    game, x0, step = _unicycles()
    res = _solve(game, x0)
    assert res.status is so.Status.OPTIMAL, res.stats.extra["accuracy"]
    for j in range(2):
        assert res.residuals[f"follower[{j}]_second_order"] <= DEFAULT_TOL
        assert res.residuals[f"follower[{j}]_stationarity"] <= DEFAULT_TOL
    T = game.horizon

    def costs(uL: np.ndarray, u1: np.ndarray, u2: np.ndarray) -> tuple[float, float]:
        x = [x0]
        for t in range(T):   # a plain numpy rollout of the dynamics
            x.append(step(x[t], uL[t], u1[t], u2[t]))
        J1 = sum((x[t][1] - 1) ** 2 + u1[t] @ u1[t] for t in range(T)) + (x[T][1] - 1) ** 2
        J2 = sum((x[t][2] + 1) ** 2 + 0.5 * u2[t] @ u2[t] for t in range(T)) \
            + (x[T][2] + 1) ** 2
        return J1, J2

    uL, (u1, u2) = res.u_leader, res.u_follower
    J1, J2 = costs(uL, u1, u2)
    assert abs(J1 - res.follower_cost[0]) <= 1e-9 * max(1.0, J1)
    rng = np.random.default_rng(0)
    for _ in range(30):   # feasible perturbations of each follower alone never help it
        d1 = np.clip(u1 + 1e-3 * rng.standard_normal(u1.shape), -0.8, 0.8)
        d2 = u2 + 1e-3 * rng.standard_normal(u2.shape)
        assert costs(uL, d1, u2)[0] >= J1 - TOL["perturbation_rel"] * max(1.0, J1)
        assert costs(uL, u1, d2)[1] >= J2 - TOL["perturbation_rel"] * max(1.0, J2)


@pytest.mark.parametrize("case", [(50, 3, 2, 8, 1.3), (51, 3, 3, 12, 3.5)])
def test_bounds_only_followers_leader_is_graded_and_certified(case: tuple) -> None:
    """The bounds-only formulation (weights as parameters) is graded and certified too."""
    game, _, x0 = random_followers_game(*case)
    free = so.solve(game, x0, backend="lq")
    T, ms = game.horizon, game.m_followers
    caps = [0.5 * float(np.max(np.abs(u))) for u in free.u_follower]
    convex = game.to_convex(follower=[dict(u_lower=-np.full(m, cap), u_upper=np.full(m, cap))
                                      for m, cap in zip(ms, caps)])
    res = _solve(convex, x0)
    assert res.status is so.Status.OPTIMAL, res.stats.extra["accuracy"]
    assert res.stats.method == "followers_kkt_ipopt"
    assert res.residuals["leader_stationarity"] <= DEFAULT_TOL
    rows = [_rows(np.full((T, m), -cap), np.full((T, m), cap), None, None, T, m)
            for m, cap in zip(ms, caps)]
    c = dict(lq=game, game=convex, x0=x0, rows=rows)
    _check_nash(c, res)
    _certify(c, res, list(game.followers))


def test_a_non_convex_follower_is_not_reported_optimal() -> None:
    """Issue 8's follower, locally convex where the KKT point lands, among two followers."""
    import casadi as ca

    zero = lambda x: 0.0  # noqa: E731
    lead = PlayerModel(lambda x, uL, uF, t: ca.sumsqr(x) + ca.sumsqr(uL), zero)
    f0 = PlayerModel.from_quadratic(so.QuadraticCost(np.eye(1), np.eye(1)), "follower")
    f1 = PlayerModel(lambda x, uL, uF, t: -ca.cos(3 * uF[0]) + 0.5 * uF[0] + 0.02 * uF[0] ** 2,
                     zero)
    game = ConvexGame([[0.5]], [[1.0]], [[[1.0]], [[0.2]]], lead, [f0, f1], 2)
    # the two-player backend's convexity check, in follower 1's own controls
    with pytest.raises(so.GameError, match=r"follower\[1\]\.stage_cost is not convex"):
        so.solve(game, [1.0], backend="casadi")
    res = _solve(game, [1.0], check_convexity=False)
    # unchecked, its true best response (a far minimum, cost about -8.25) is found
    # from the seeded starts: the KKT point is not its best response
    assert res.status is not so.Status.OPTIMAL
    assert res.residuals["follower[1]_optimality_gap"] > DEFAULT_TOL


@pytest.mark.parametrize("case", [(52, 3, 3, 15, 3.5), (53, 4, 2, 40, 1.2)])
def test_time_varying_unconstrained_followers_are_the_sparse_kkt_solution(case: tuple) -> None:
    """No inequality: the general formulation's equality QP (one LU) vs the sparse QP here."""
    game, _, x0 = random_followers_game(*case)
    T = game.horizon
    A = np.stack([game.A * (1.0 + 0.05 * np.cos(t)) for t in range(T)])
    Bs = [np.stack([B * (1.0 - 0.02 * t / T) for t in range(T)]) for B in game.B_followers]
    convex = ConvexGame(A, game.B_leader, Bs, PlayerModel.from_quadratic(game.leader, "leader"),
                        [PlayerModel.from_quadratic(c, "follower") for c in game.followers], T)
    res = _solve(convex, x0)
    assert res.status is so.Status.OPTIMAL, res.stats.extra["accuracy"]
    assert res.stats.method == "followers_kkt_lu"
    rows = [(np.zeros((0, T * m)), np.zeros(0)) for m in game.m_followers]
    c = dict(lq=game, game=convex, x0=x0, rows=rows)
    assert _certify(c, res, list(game.followers)) == 1
    _check_nash(c, res)


def test_nonlinear_followers_with_a_wrong_belief_respond_with_their_truth() -> None:
    """The leader believes follower 0 aims at x_1 = 2; the TRUE one (aiming at 1) responds."""
    import casadi as ca

    game, x0, step = _unicycles()
    wrong = PlayerModel(lambda x, uL, uF, t: (x[1] - 2) ** 2 + ca.sumsqr(uF),
                        lambda x: (x[1] - 2) ** 2, u_lower=[-0.8], u_upper=[0.8])
    res = _solve(game, x0, belief=[wrong, None])
    assert res.status is so.Status.OPTIMAL, res.stats.extra["accuracy"]
    assert res.stats.extra["followers_response"]["raw_status"] != "anticipated"
    for j in range(2):
        assert res.residuals[f"follower[{j}]_second_order"] <= DEFAULT_TOL
        assert res.residuals[f"belief[{j}]_second_order"] <= DEFAULT_TOL
    T = game.horizon
    uL, (u1, u2) = res.u_leader, res.u_follower
    x = [x0]
    for t in range(T):   # the reported states are the dynamics' (a plain numpy rollout)
        x.append(step(x[t], uL[t], u1[t], u2[t]))
    assert np.max(np.abs(np.array(x) - res.x)) <= 1e-9 * max(1.0, np.max(np.abs(res.x)))

    def J1(v: np.ndarray) -> float:
        xs = [x0]
        for t in range(T):
            xs.append(step(xs[t], uL[t], v[t], u2[t]))
        return float(sum((xs[t][1] - 1) ** 2 + v[t] @ v[t] for t in range(T))
                     + (xs[T][1] - 1) ** 2)

    rng = np.random.default_rng(1)
    base = J1(u1)
    for _ in range(30):   # the TRUE follower 0 cannot gain by a feasible deviation
        d = np.clip(u1 + 1e-3 * rng.standard_normal(u1.shape), -0.8, 0.8)
        assert J1(d) >= base - TOL["perturbation_rel"] * max(1.0, base)


def test_options_the_general_formulation_does_not_take_are_refused() -> None:
    c = _constrained(40, 3, 2, 8, 1.3, fraction=0.5)
    with pytest.raises(so.GameError, match="info='feedback'"):
        so.solve(c["game"], c["x0"], "feedback", backend="casadi")


# ------------------------------------------- starts, warm starts and initial guesses, k = 2

def _bounded_lq(seed: int) -> tuple[ConvexGame, np.ndarray]:
    """An LQ game whose follower 0 has active constant bounds (the MX formulation)."""
    game, _, x0 = random_followers_game(seed, 3, 2, 8, 1.3)
    free = so.solve(game, x0, backend="lq")
    cap = 0.5 * float(np.max(np.abs(free.u_follower[0])))
    m0 = game.m_followers[0]
    bounds = dict(u_lower=-np.full(m0, cap), u_upper=np.full(m0, cap))
    return game.to_convex(follower=[bounds, None]), x0


def _start_games() -> dict[str, tuple[Any, np.ndarray]]:
    c = _constrained(40, 3, 2, 8, 1.3, fraction=0.5)
    game, x0, _ = _unicycles()
    return {"bounded_lq": _bounded_lq(20), "convex": (c["game"], c["x0"]),
            "nonlinear": (game, x0)}


@pytest.mark.parametrize("kind", ["bounded_lq", "convex", "nonlinear"])
def test_followers_multistart_keeps_the_plan_of_one_start(kind: str) -> None:
    game, x0 = _start_games()[kind]
    one = _solve(game, x0)
    four = _solve(game, x0, starts=4)
    assert one.status.ok and four.status.ok
    report = four.stats.extra["starts"]
    assert report["tried"] == 4 and report["succeeded"] == 4
    assert four.planned_leader_cost <= one.planned_leader_cost + 1e-9 * max(
        1.0, abs(one.planned_leader_cost))
    if kind != "nonlinear":   # convex followers: the starts agree on one plan
        assert rel_err(four.u_leader, one.u_leader) <= 1e-6
        assert all(c == pytest.approx(one.planned_leader_cost, rel=1e-8)
                   for c in report["planned_leader_costs"])


def _one_stage_followers(sign_true: float, kind: str) -> tuple[Any, list[PlayerModel]]:
    """T = 1, x' = x + u_L + u_1 + u_2, leader (u_L^2 - 1)^2 + (u_1 + u_2) / 4.

    Each TRUE follower j is ``(u_j - sign_true u_L)^2``, each belief the other
    sign: the belief's play is u_j = -s u_L and the leader anticipates
    (u^2 - 1)^2 - s u / 2, the one-follower case of test_follower_checks.
    """
    leader = PlayerModel(stage_cost=lambda x, uL, uF, t: (uL[0] ** 2 - 1) ** 2
                         + 0.25 * (uF[0][0] + uF[1][0]), terminal_cost=lambda x: 0)

    def follower(sign: float) -> PlayerModel:
        return PlayerModel(stage_cost=lambda x, uL, uF, t: (uF[0] - sign * uL[0]) ** 2,
                           terminal_cost=lambda x: 0)

    truths = [follower(sign_true), follower(sign_true)]
    game = (ConvexGame([[1.0]], [[1.0]], [[[1.0]], [[1.0]]], leader, truths, 1)
            if kind == "convex" else
            NonlinearGame(lambda x, uL, uF, t: x + uL + uF[0] + uF[1], 1, 1, [1, 1], leader,
                          truths, 1))
    return game, [follower(-sign_true), follower(-sign_true)]


@pytest.mark.parametrize("kind", ["convex", "nonlinear"])
@pytest.mark.parametrize("sign", [1.0, -1.0])
@pytest.mark.parametrize("starts", [3, 8])
def test_followers_multistart_keeps_the_plan_best_under_the_belief(kind: str, sign: float,
                                                                   starts: int) -> None:
    game, belief = _one_stage_followers(sign, kind)
    roots = np.roots([4.0, 0.0, -4.0, -0.5 * sign])
    minima = [float(r.real) for r in roots if abs(r.imag) < 1e-12 and 12 * r.real ** 2 > 4]

    def anticipated(u: float) -> float:
        return (u ** 2 - 1) ** 2 - 0.5 * sign * u

    best, other = min(minima, key=anticipated), max(minima, key=anticipated)
    assert anticipated(other) > anticipated(best) + 0.5
    res = _solve(game, np.zeros(1), belief=belief, starts=starts)
    assert res.status is so.Status.OPTIMAL
    uL = float(res.u_leader[0, 0])
    assert uL == pytest.approx(best, abs=1e-6)
    assert res.planned_leader_cost == pytest.approx(anticipated(uL), abs=1e-9)
    assert res.stats.extra["starts"]["tried"] == starts
    for u in res.u_follower:   # realized against the TRUE followers, u_j = s u_L
        assert float(u[0, 0]) == pytest.approx(sign * uL, abs=1e-6)
    # the truth prefers the other plan: the leader chose by its belief
    assert (other ** 2 - 1) ** 2 + 0.5 * sign * other < res.leader_cost


@pytest.mark.parametrize("kind", ["bounded_lq", "convex", "nonlinear"])
def test_followers_warm_start_reproduces_the_cold_solve(kind: str) -> None:
    game, x0 = _start_games()[kind]
    cold = _solve(game, x0)
    warm = _solve(game, x0, warm_start=cold)
    assert cold.status.ok and warm.status is cold.status
    assert rel_err(warm.u_leader, cold.u_leader) <= 1e-6
    assert warm.planned_leader_cost == pytest.approx(cold.planned_leader_cost, rel=1e-8)


def test_followers_initial_guess_is_taken_and_checked() -> None:
    game, x0 = _start_games()["convex"]
    cold = _solve(game, x0)
    for guess in (cold.u_leader, (cold.u_leader, cold.u_follower),
                  (cold.u_leader, np.hstack(cold.u_follower))):
        assert _solve(game, x0, initial_guess=guess).status.ok
    T = game.horizon
    with pytest.raises(so.GameError, match=r"initial_guess \(u_leader\)"):
        so.solve(game, x0, backend="casadi", initial_guess=np.zeros((T + 1, 1)))
    with pytest.raises(so.GameError, match=r"initial_guess \(u_follower\) must be 2 arrays"):
        so.solve(game, x0, backend="casadi", initial_guess=(cold.u_leader,
                                                            [cold.u_follower[0]]))
    with pytest.raises(so.GameError, match=r"initial_guess \(u_follower\)"):
        so.solve(game, x0, backend="casadi", starts=3,
                 initial_guess=(cold.u_leader, np.zeros((T, 1))))


@pytest.mark.casadi
@pytest.mark.parametrize("seed, radius", [(50, 0.9), (51, 3.5)])
def test_unconstrained_quadratic_followers_of_a_bounded_leader_respond_in_closed_form(
        seed: int, radius: float) -> None:
    """Leader bounded, followers unconstrained quadratic: their problem is LQ (k = 2).

    The TRUE followers' response is their Nash response in closed form,
    checked against the independent stacked sparse KKT solve of
    :func:`stackopt.lq.reference.followers_open_loop_sparse` at the realized
    plan, with each follower's KKT residuals (stationarity and costate).
    """
    game, beliefs, x0 = random_followers_game(seed, 3, 2, 8, radius)
    free = so.solve(game, x0, backend="lq")
    cap = 0.5 * float(np.max(np.abs(free.u_leader)))
    leader = PlayerModel.from_quadratic(game.leader, "leader", u_lower=-cap, u_upper=cap)
    convex = ConvexGame(game.A, game.B_leader, list(game.B_followers), leader,
                        [PlayerModel.from_quadratic(c, "follower") for c in game.followers],
                        game.horizon)
    res = _solve(convex, x0)
    assert res.status is so.Status.OPTIMAL
    assert np.max(np.abs(res.u_leader)) == pytest.approx(cap, rel=1e-6)  # active bounds
    us, x, _, _ = ref.followers_open_loop_sparse(game.A, game.B_leader, game.B_followers,
                                                 game.followers, res.u_leader, x0)
    for j in range(2):
        assert rel_err(res.u_follower[j], us[j]) < FOLLOWERS["ol_vs_kkt"]
        assert res.residuals[f"follower[{j}]_costate"] <= res.tol
    assert rel_err(res.x, x) < FOLLOWERS["ol_vs_kkt"]
