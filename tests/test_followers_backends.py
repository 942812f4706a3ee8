"""One leader and k followers on the casadi and qp backends, against second paths.

Expected values: :func:`stackopt.lq.reference.followers_olse_kkt` (the leader's
QP with every follower's KKT system as constraints, one scipy sparse LU in
the original variables) for the plan, :func:`~stackopt.lq.reference.followers_open_loop_sparse`
(the TRUE followers' stacked KKT system at the plan) for the realized play,
the lq backend's O(T) closed form (:mod:`stackopt.lq.olse`, :mod:`stackopt.lq.fse`), and the
two-player solve of each backend for k = 1.  Random games have k = 2 and 3,
spectral radius up to 3.5 and horizons up to 100; where the followers' OL
response map is so badly conditioned that no play is determined to tol
(``followers_sensitivity``, ``followers_anticipation``), a backend must not
say ``optimal``, and may refuse only where the independent path sees the same.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from strategies import random_followers_game
from test_followers import _reference_ill_conditioned, _singular_game
from tolerances import FOLLOWERS

import stackopt as so
from stackopt import GameError, NashNotUnique
from stackopt.backends import get_backend
from stackopt.lq import reference as ref

pytestmark = [pytest.mark.casadi, pytest.mark.qp]

BACKENDS = ["casadi", "qp"]

# (seed, n, k, T, radius): k = 2 and 3, stable and unstable, short and long horizons
CASES = [(0, 3, 2, 1, 0.8), (1, 4, 2, 12, 1.0), (2, 5, 3, 20, 2.0), (3, 4, 3, 30, 3.5),
         (4, 6, 2, 100, 1.05), (5, 8, 2, 100, 3.5), (6, 3, 3, 100, 3.5), (7, 2, 2, 7, 0.3),
         (9, 3, 2, 8, 3.5), (10, 4, 3, 10, 2.5)]


def rel_err(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(np.asarray(a) - b)) / max(np.max(np.abs(b)), 1e-300))


def _belief(game: so.LQGame, beliefs: list[so.QuadraticCost], which: str) -> list | None:
    if which == "truth":
        return None
    if which == "first":
        return [beliefs[0]] + [None] * (game.n_followers - 1)
    return list(beliefs)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("which", ["truth", "first", "all"])
def test_open_loop_agrees_with_the_kkt_reference_and_the_closed_form(
        backend: str, case: tuple[int, ...], which: str) -> None:
    game, beliefs, x0 = random_followers_game(*case)
    belief = _belief(game, beliefs, which)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = so.solve(game, x0, "open_loop", belief=belief, backend=backend)
    warned = any(issubclass(w.category, so.InaccurateSolutionWarning) for w in caught)
    assert warned == (res.status is not so.Status.OPTIMAL)
    assert res.stats.backend == backend
    planned = game.check_beliefs(belief)
    uL, uF_planned, _ = ref.followers_olse_kkt(game, planned, x0)
    if res.status is not so.Status.OPTIMAL:
        accuracy = res.stats.extra["accuracy"]
        assert "followers_anticipation" in accuracy or "followers_sensitivity" in accuracy
        assert _reference_ill_conditioned(game, planned, uL, uF_planned, x0)
        return
    assert rel_err(res.u_leader, uL) <= FOLLOWERS["ol_vs_kkt"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", so.InaccurateSolutionWarning)
        closed = so.solve(game, x0, "open_loop", belief=belief, backend="lq")
    if closed.status is so.Status.OPTIMAL:
        assert rel_err(res.u_leader, closed.u_leader) <= FOLLOWERS["ol_vs_kkt"]
    # the realized play: the TRUE followers' Nash response to the announced plan
    us, x, _, _ = ref.followers_open_loop_sparse(game.A, game.B_leader, game.B_followers,
                                                 game.followers, res.u_leader, x0)
    assert isinstance(res.u_follower, list) and len(res.u_follower) == game.n_followers
    for got, expected in zip(res.u_follower, us):
        assert rel_err(got, expected) <= FOLLOWERS["ol_vs_kkt"]
    assert rel_err(res.x, x) <= FOLLOWERS["ol_vs_kkt"]
    costs = [c.total(x, u) for c, u in zip(game.followers, us)]
    assert rel_err(res.follower_cost, costs) <= FOLLOWERS["ol_vs_kkt"]
    assert abs(res.leader_cost - game.leader.total(x, res.u_leader)) <= \
        FOLLOWERS["ol_vs_kkt"] * max(1.0, abs(res.leader_cost))
    assert set(res.residuals) >= {f"follower[{j}]_{r}" for j in range(game.n_followers)
                                  for r in ("stationarity", "costate")}


def test_some_cases_are_optimal_on_both_backends() -> None:
    """The agreement test above must not pass by grading everything non-optimal."""
    for backend in BACKENDS:
        optimal = 0
        for case in CASES:
            game, beliefs, x0 = random_followers_game(*case)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", so.InaccurateSolutionWarning)
                res = so.solve(game, x0, "open_loop", belief=list(beliefs), backend=backend)
            optimal += res.status is so.Status.OPTIMAL
        assert optimal >= 5, backend


@pytest.mark.parametrize("backend", BACKENDS)
def test_one_follower_sequence_is_the_two_player_solve(backend: str) -> None:
    game, beliefs, x0 = random_followers_game(11, 4, 1, 15, 1.8)
    single = game.single_follower()
    for belief in (None, [beliefs[0]]):
        # qp: a first (compiling) solve and its cached re-solves differ by rounding, so
        # both solves compared here are re-solves
        so.solve(single, x0, "open_loop", belief=None if belief is None else belief[0],
                 backend=backend)
        got = so.solve(game, x0, "open_loop", belief=belief, backend=backend)
        two = so.solve(single, x0, "open_loop", belief=None if belief is None else belief[0],
                       backend=backend)
        assert isinstance(got.u_follower, list) and len(got.u_follower) == 1
        np.testing.assert_array_equal(got.u_leader, two.u_leader)
        np.testing.assert_array_equal(got.u_follower[0], two.u_follower)
        assert got.follower_cost == [two.follower_cost]
        assert got.status is two.status
        assert "follower[0]_stationarity" in got.residuals


@pytest.mark.parametrize("backend", BACKENDS)
def test_re_solves_reuse_the_built_system(backend: str) -> None:
    game, beliefs, x0 = random_followers_game(12, 8, 2, 10, 1.0)
    first = so.solve(game, x0, "open_loop", belief=list(beliefs), backend=backend)
    again = so.solve(game, 2.0 * x0, "open_loop", belief=list(beliefs), backend=backend)
    assert again.stats.extra["cached"] is True
    # the game is linear: twice the initial state, twice the plan
    assert rel_err(again.u_leader, 2.0 * first.u_leader) <= FOLLOWERS["ol_vs_kkt"]


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("T", [1, 6])
def test_non_unique_nash_is_refused(backend: str, T: int) -> None:
    game, beliefs, x0 = _singular_game(T)
    with pytest.raises(NashNotUnique, match=r"TRUE followers' Nash response is not unique"):
        so.solve(game, x0, "open_loop", belief=beliefs, backend=backend)
    with pytest.raises(NashNotUnique, match="believed followers"):
        so.solve(game, x0, "open_loop", backend=backend)   # the leader plans against them
    game, beliefs, x0 = _singular_game(4, leader_belief=True)
    with pytest.raises(NashNotUnique, match="believed followers"):
        so.solve(game, x0, "open_loop", belief=beliefs, backend=backend)
    assert so.solve(game, x0, "open_loop", backend=backend).status is so.Status.OPTIMAL


@pytest.mark.parametrize("backend", BACKENDS)
def test_validation(backend: str) -> None:
    game, beliefs, x0 = random_followers_game(13, 3, 2, 5, 1.0)
    with pytest.raises(GameError, match="belief"):
        so.solve(game, x0, "open_loop", belief=beliefs[0], backend=backend)
    with pytest.raises(GameError, match="belief"):
        so.solve(game, x0, "open_loop", belief=[beliefs[0]], backend=backend)
    with pytest.raises(GameError, match="x0"):
        so.solve(game, np.ones(4), "open_loop", backend=backend)
    with pytest.raises(GameError):
        so.solve(game, x0, "feedback", backend=backend)
    assert get_backend(backend).accepts(game, "open_loop")
    assert not get_backend(backend).accepts(game, "feedback")


@pytest.mark.casadi
def test_casadi_ipopt_fallback_gives_the_same_plan() -> None:
    """Where the KKT system's LU is unavailable the NLP goes to IPOPT: the same plan."""
    from stackopt.backends.casadi.followers import FollowersProblem

    game, beliefs, x0 = random_followers_game(14, 4, 2, 8, 1.2)
    prob = FollowersProblem(game, None, {})
    prob.equality_qp = None
    strategy = prob.plan(x0, tuple(beliefs), cached=False)
    uL, uFs, x = ref.followers_olse_kkt(game, tuple(beliefs), x0)
    assert strategy.stats.method == "followers_kkt_ipopt"
    # IPOPT's tol (1e-12 in IPOPT_DEFAULTS) on a well-scaled QP
    assert rel_err(strategy.u_leader, uL) <= FOLLOWERS["ipopt_vs_kkt"]
    assert rel_err(strategy.u_follower, np.hstack(uFs)) <= FOLLOWERS["ipopt_vs_kkt"]


# ------------------------------------------------------------------ general games, k followers

def test_lq_game_with_followers_converts_exactly() -> None:
    game, _, x0 = random_followers_game(15, 3, 3, 6, 2.0)
    convex = game.to_convex(follower=[None, dict(u_lower=-np.ones(game.m_followers[1])),
                                      None])
    assert convex.has_follower_sequence and convex.n_followers == 3
    assert convex.m_followers == game.m_followers
    assert convex.followers[1].has_bounds and not convex.followers[0].has_constraints
    for B, expected in zip(convex.B_followers, game.B_followers):
        np.testing.assert_array_equal(B, expected)
    plain = game.to_convex()
    back = plain.to_lq()
    assert back.n_followers == 3 and all(
        b.Q is f.Q or np.array_equal(b.Q, f.Q) for b, f in zip(back.followers, game.followers))
    nonlinear = so.NonlinearGame.from_convex(plain)
    assert nonlinear.m_followers == game.m_followers and nonlinear.n_followers == 3
    assert nonlinear.to_lq().m_followers == game.m_followers
    # the dynamics: every representation steps as x' = A x + B^L u^L + sum_j B^j u^j
    rng = np.random.default_rng(0)
    uL = rng.standard_normal((6, game.m_leader))
    us = [rng.standard_normal((6, m)) for m in game.m_followers]
    x = x0.copy()
    for t in range(6):
        x = game.A @ x + game.B_leader @ uL[t] + sum(B @ u[t] for B, u in
                                                     zip(game.B_followers, us))
    stacked = np.hstack(us)
    np.testing.assert_allclose(plain.rollout(x0, uL, stacked)[-1], x, rtol=1e-12)
    np.testing.assert_allclose(nonlinear.rollout(x0, uL, stacked)[-1], x, rtol=1e-12)


def test_nonlinear_game_passes_the_followers_controls_as_a_list() -> None:
    import casadi as ca

    seen = []

    def dynamics(x: object, u_leader: object, u_follower: list, t: int) -> object:
        seen.append(len(u_follower))
        return 0.5 * x + ca.vertcat(u_leader, 0) + ca.vertcat(u_follower[0], u_follower[1][1])

    lead = so.PlayerModel.from_quadratic(so.QuadraticCost(np.eye(2), 1.0), "leader")
    f1 = so.PlayerModel.from_quadratic(so.QuadraticCost(np.eye(2), 1.0), "follower")
    f2 = so.PlayerModel.from_quadratic(so.QuadraticCost(np.eye(2), np.eye(2)), "follower")
    game = so.NonlinearGame(dynamics, 2, 1, [1, 2], lead, [f1, f2], 3)
    assert seen and set(seen) == {2}
    x = game.rollout([1.0, 2.0], np.ones((3, 1)), np.tile([1.0, 5.0, 2.0], (3, 1)))
    # by hand: x' = 0.5 x + (u^L + u^1, u^2_2) = 0.5 x + (2, 2)
    np.testing.assert_allclose(x[1], [2.5, 3.0])
    with pytest.raises(GameError, match="m_follower must be a sequence of 2"):
        so.NonlinearGame(dynamics, 2, 1, 1, lead, [f1, f2], 3)
    with pytest.raises(GameError, match=r"follower\[1\]"):
        so.NonlinearGame(dynamics, 2, 1, [1, 3], lead, [f1, f2], 3)
    one = so.NonlinearGame(lambda x, uL, uF, t: 0.5 * x + ca.vertcat(uL, uF[0]), 2, 1, [1],
                           lead, [f1], 3)
    single = one.single_follower()
    assert not single.has_follower_sequence and single.m_follower == 1
    np.testing.assert_array_equal(single.rollout([1.0, 2.0], np.ones((3, 1)), np.ones((3, 1))),
                                  one.rollout([1.0, 2.0], np.ones((3, 1)), np.ones((3, 1))))


def test_convex_game_with_followers_validation() -> None:
    game, _, _ = random_followers_game(16, 3, 2, 4, 1.0)
    convex = game.to_convex()
    lead, fs = convex.leader, list(convex.followers)
    with pytest.raises(GameError, match="B_follower must be a sequence of 2"):
        so.ConvexGame(game.A, game.B_leader, game.B_followers[0], lead, fs, 4)
    with pytest.raises(GameError, match=r"B_follower\[1\]"):
        so.ConvexGame(game.A, game.B_leader, [game.B_followers[0], np.ones((4, 1))], lead, fs,
                      4)
    with pytest.raises(GameError, match=r"follower\[0\] must be a PlayerModel"):
        so.ConvexGame(game.A, game.B_leader, list(game.B_followers), lead,
                      [game.followers[0], fs[1]], 4)
    with pytest.raises(GameError, match="empty"):
        so.ConvexGame(game.A, game.B_leader, [], lead, [], 4)
    with pytest.raises(GameError, match="m_follower is ambiguous"):
        convex.m_follower  # noqa: B018
    with pytest.raises(GameError, match="check_beliefs"):
        convex.check_belief(None)
    assert convex.check_beliefs([None, fs[0].with_quadratic(game.followers[1])])[0] is fs[0]
    with pytest.raises(GameError, match=r"belief\[1\] must be a PlayerModel"):
        convex.check_beliefs([None, game.followers[1]])
    with pytest.raises(GameError, match="follower must be a sequence of 2 constraint dicts"):
        game.to_convex(follower=dict(u_lower=-1.0))
    bounded = game.to_convex(follower=[dict(u_upper=np.ones(game.m_followers[0])), None])
    rows = so.LinearConstraint(C_u=np.ones((1, game.m_followers[0])), d=[1.0])
    with_rows = game.to_convex(follower=[dict(linear_constraints=[rows]), None])
    # a general game with k > 1 followers: exactly LQ (both), any convex game (casadi,
    # tests/test_followers_general.py), bounds refused by qp
    for backend in BACKENDS:
        assert get_backend(backend).accepts(convex, "open_loop")
    assert not get_backend("qp").accepts(bounded, "open_loop")
    with pytest.raises(GameError, match="only when it is exactly LQ"):
        get_backend("qp").plan(bounded, np.ones(3), info="open_loop")
    for refused in (bounded, with_rows):
        assert get_backend("casadi").accepts(refused, "open_loop")
        assert not get_backend("casadi").accepts(refused, "feedback")


@pytest.mark.parametrize("backend", BACKENDS)
def test_exactly_lq_general_games_with_followers_are_their_lq_game(backend: str) -> None:
    game, beliefs, x0 = random_followers_game(19, 3, 2, 8, 1.3)
    convex = game.to_convex()
    nonlinear = so.NonlinearGame.from_convex(convex)
    models = [None, so.PlayerModel.from_quadratic(beliefs[1], "follower")]
    expected = so.solve(game, x0, belief=[None, beliefs[1]], backend=backend)
    assert expected.status is so.Status.OPTIMAL
    for general in (convex, nonlinear):
        got = so.solve(general, x0, belief=models, backend=backend)
        np.testing.assert_array_equal(got.u_leader, expected.u_leader)
        for a, b in zip(got.u_follower, expected.u_follower):
            np.testing.assert_array_equal(a, b)
    with pytest.raises(GameError, match=r"belief\[1\] must be an unconstrained quadratic"):
        so.solve(convex, x0, belief=[None, so.PlayerModel.from_quadratic(
            beliefs[1], "follower", u_upper=np.ones(game.m_followers[1]))], backend=backend)


@pytest.mark.parametrize("backend", BACKENDS)
def test_one_follower_convex_sequence_is_the_two_player_solve(backend: str) -> None:
    game, _, x0 = random_followers_game(17, 3, 1, 6, 1.5)
    # a binding bound: on the follower for casadi, on the leader for qp (which
    # substitutes only followers without inequalities)
    if backend == "casadi":
        convex = game.to_convex(follower=[dict(u_upper=np.full(game.m_followers[0], 0.05))])
    else:
        convex = game.to_convex(leader=dict(u_upper=np.full(game.m_leader, 0.05)))
    single = convex.single_follower()
    assert not single.has_follower_sequence
    two = so.solve(single, x0, "open_loop", backend=backend)
    got = so.solve(convex, x0, "open_loop", backend=backend)
    np.testing.assert_array_equal(got.u_leader, two.u_leader)
    np.testing.assert_array_equal(got.u_follower[0], two.u_follower)
    assert got.status is two.status


def test_convex_game_costs_with_followers_are_the_lq_costs() -> None:
    game, _, x0 = random_followers_game(18, 3, 2, 5, 1.5)
    convex = game.to_convex()
    rng = np.random.default_rng(1)
    uL = rng.standard_normal((5, game.m_leader))
    us = [rng.standard_normal((5, m)) for m in game.m_followers]
    x = convex.rollout(x0, uL, np.hstack(us))
    # the LQ costs summed by QuadraticCost.total (a second path: no PlayerModel callables)
    expected = [c.total(x, u) for c, u in zip(game.followers, us)]
    np.testing.assert_allclose(convex.follower_cost(x, uL, us), expected, rtol=1e-13)
    np.testing.assert_allclose(convex.follower_cost(x, uL, np.hstack(us)), expected,
                               rtol=1e-13)
    assert abs(convex.leader_cost(x, uL, us) - game.leader.total(x, uL)) <= \
        1e-13 * abs(game.leader.total(x, uL))


# ------------------------------------------------ a ConvexGame with two followers, bounds

def _best_response_lsq(game: so.LQGame, j: int, lower: np.ndarray, upper: np.ndarray,
                       uL: np.ndarray, us: list, x0: np.ndarray) -> np.ndarray:
    """Follower j's bounded best response to the plan and the others, by scipy's bounded
    least squares on the condensed problem (stacked states built here by a plain loop:
    no stackopt numerics): min |W (c + G u)|^2 + |S u|^2, l <= u <= h."""
    import scipy.linalg
    import scipy.optimize

    T, n, m = game.horizon, game.n, game.m_followers[j]
    B = game.B_followers[j]
    cost = game.followers[j]
    # x_t = c_t + sum_{s < t} A^{t-1-s} B u_s
    c = np.zeros((T + 1, n))
    c[0] = x0
    G = np.zeros((T + 1, n, T, m))
    for t in range(T):
        drive = game.B_leader @ uL[t] + sum(Bi @ ui[t] for i, (Bi, ui) in
                                            enumerate(zip(game.B_followers, us)) if i != j)
        c[t + 1] = game.A @ c[t] + drive
        G[t + 1] = np.einsum("ij,jsk->isk", game.A, G[t])
        G[t + 1, :, t] = B
    W = [scipy.linalg.sqrtm(cost.Q).real] * T + [scipy.linalg.sqrtm(cost.Q_terminal).real]
    S = scipy.linalg.sqrtm(cost.R).real
    rows = [W[t] @ G[t].reshape(n, T * m) for t in range(T + 1)]
    rhs = [-W[t] @ c[t] for t in range(T + 1)]
    rows.append(np.kron(np.eye(T), S))
    rhs.append(np.zeros(T * m))
    sol = scipy.optimize.lsq_linear(np.vstack(rows), np.concatenate(rhs),
                                    bounds=(np.tile(lower, T), np.tile(upper, T)),
                                    method="bvls", tol=1e-14)
    return sol.x.reshape(T, m)


def _bounded_game(seed: int, fraction: float) -> tuple:
    game, beliefs, x0 = random_followers_game(seed, 3, 2, 8, 1.3)
    free = so.solve(game, x0, backend="lq")
    m0 = game.m_followers[0]
    cap = fraction * float(np.max(np.abs(free.u_follower[0])))
    lower, upper = -np.full(m0, cap), np.full(m0, cap)
    convex = game.to_convex(follower=[dict(u_lower=lower, u_upper=upper), None])
    return game, convex, beliefs, x0, free, (lower, upper)


@pytest.mark.casadi
@pytest.mark.parametrize("seed", [20, 21, 22])
@pytest.mark.parametrize("believe", [False, True])
def test_two_followers_one_bounded_each_plays_its_best_response(seed: int,
                                                                believe: bool) -> None:
    game, convex, beliefs, x0, _, (lower, upper) = _bounded_game(seed, 0.5)
    belief = None
    if believe:   # follower 1 believed to have another cost (follower 0: its truth)
        belief = [None, so.PlayerModel.from_quadratic(beliefs[1], "follower")]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = so.solve(convex, x0, "open_loop", belief=belief, backend="casadi")
    warned = any(issubclass(w.category, so.InaccurateSolutionWarning) for w in caught)
    assert warned == (res.status is not so.Status.OPTIMAL)
    if believe and res.status is not so.Status.OPTIMAL:
        # the TRUE followers' response to a plan made against another follower can come
        # out inaccurate (see casadi.nash.NashResponse.respond): graded so, and
        # its numbers are then not checked; test_some_believed_bounded_cases_are_optimal
        # keeps this from passing vacuously
        assert any(k.startswith("follower") for k in res.stats.extra["accuracy"].split())
        return
    assert res.status is so.Status.OPTIMAL, res.stats.extra["accuracy"]
    assert isinstance(res.u_follower, list) and len(res.u_follower) == 2
    # the bound is active somewhere (the constrained case is exercised)
    assert np.max(np.abs(res.u_follower[0])) >= upper[0] * (1 - 1e-9)
    bounds = [(lower, upper), (np.full(game.m_followers[1], -np.inf),
                               np.full(game.m_followers[1], np.inf))]
    for j, (lo, hi) in enumerate(bounds):
        expected = _best_response_lsq(game, j, lo, hi, res.u_leader, res.u_follower, x0)
        assert rel_err(res.u_follower[j], expected) <= FOLLOWERS["bounded_vs_lsq"]
    costs = [c.total(res.x, u) for c, u in zip(game.followers, res.u_follower)]
    assert rel_err(res.follower_cost, costs) <= FOLLOWERS["ol_vs_kkt"]
    if believe:
        assert res.stats.extra["followers_response"]["raw_status"] == "Solve_Succeeded"


@pytest.mark.casadi
def test_some_believed_bounded_cases_are_optimal() -> None:
    optimal = 0
    for seed in (20, 21, 22):
        game, convex, beliefs, x0, _, _ = _bounded_game(seed, 0.5)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", so.InaccurateSolutionWarning)
            res = so.solve(convex, x0, belief=[None, so.PlayerModel.from_quadratic(
                beliefs[1], "follower")], backend="casadi")
        optimal += res.status is so.Status.OPTIMAL
    assert optimal >= 2


@pytest.mark.casadi
def test_two_followers_with_inactive_bounds_are_the_lq_closed_form() -> None:
    game, convex, _, x0, free, _ = _bounded_game(23, 50.0)
    res = so.solve(convex, x0, "open_loop", backend="casadi")
    assert res.status is so.Status.OPTIMAL
    assert rel_err(res.u_leader, free.u_leader) <= FOLLOWERS["bounded_vs_lsq"]
    for got, expected in zip(res.u_follower, free.u_follower):
        assert rel_err(got, expected) <= FOLLOWERS["bounded_vs_lsq"]


@pytest.mark.casadi
def test_bounded_followers_game_refusals() -> None:
    game, convex, beliefs, x0, _, _ = _bounded_game(24, 0.5)
    with pytest.raises(GameError):
        so.solve(convex, x0, "feedback", backend="casadi")
