"""One leader and k followers in Nash among themselves: the lq backend against second paths.

Expected values come from code that shares no numerics with the tested path:
:func:`stackopt.lq.reference.followers_olse_kkt` (the leader's QP with every
follower's KKT system as constraints, one sparse LU),
:func:`~stackopt.lq.reference.followers_open_loop_sparse` (the followers'
stacked KKT system), :func:`~stackopt.lq.reference.followers_fse_reference`
(backward induction on rollout values, the stage Nash in vec form, the
leader by least squares), each follower's own Riccati best response to the
others (:mod:`stackopt.lq.response`, :mod:`stackopt.lq.olse`,
:mod:`stackopt.lq.fse`), and the two-player code for k = 1.  Random
games have spectral radius up to 3.5 and horizons up to 100.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from strategies import random_followers_game
from tolerances import FOLLOWERS

import stackopt as so
from stackopt import NashNotUnique
from stackopt.lq import reference as ref
from stackopt.lq.fse import feedback_sweep, fse
from stackopt.lq.olse import olse, olse_blocks, olse_controls
from stackopt.lq.ops import ConditioningWarning
from stackopt.lq.response import (
    input_weights,
    nash_open_loop,
    nash_riccati,
)
from stackopt.lq.tpbvp import low_rank_coupling


def rel_err(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(np.asarray(a) - b)) / max(np.max(np.abs(b)), 1e-300))


# (seed, n, k, T, radius): k = 2 and 3, stable and unstable, short and long horizons
CASES = [(0, 3, 2, 1, 0.8), (1, 4, 2, 12, 1.0), (2, 5, 3, 20, 2.0), (3, 4, 3, 30, 3.5),
         (4, 6, 2, 100, 1.05), (5, 8, 2, 100, 3.5), (6, 3, 3, 100, 3.5), (7, 2, 2, 7, 0.3)]
FB_CASES = [c for c in CASES if c[3] <= 30] + [(8, 4, 2, 60, 3.5)]


def _beliefs(case: tuple[int, ...], which: str) -> list[so.QuadraticCost | None] | None:
    game, beliefs, _ = random_followers_game(*case)
    if which == "truth":
        return None
    if which == "first":
        return [beliefs[0]] + [None] * (game.n_followers - 1)
    return list(beliefs)


def _reference_ill_conditioned(game: so.LQGame, planned: tuple[so.QuadraticCost, ...],
                               uL: np.ndarray, uF_planned: tuple[np.ndarray, ...],
                               x0: np.ndarray) -> bool:
    """Whether the sparse KKT path's own numbers are barely determined: its response to
    its own plan is not its anticipated play, or a plan change of relative size 1e-6
    moves a play (states and controls) by more than 1e-9 / eps times that (a hundredth
    of the grading threshold: the probe's direction is not the pipeline's)."""
    def play(costs: tuple[so.QuadraticCost, ...], u: np.ndarray) -> np.ndarray:
        us, x, *_ = ref.followers_open_loop_sparse(game.A, game.B_leader, game.B_followers,
                                                   costs, u, x0)
        return np.concatenate([x.ravel(), np.hstack(us).ravel()])

    if rel_err(play(planned, uL)[(game.horizon + 1) * game.n:],
               np.hstack(uF_planned).ravel()) > 1e-7:
        return True
    delta = 1e-6 * np.max(np.abs(uL)) * np.sin(np.arange(uL.size) + 1.0).reshape(uL.shape)
    for costs in (planned, game.followers):
        base = play(costs, uL)
        if rel_err(play(costs, uL + delta), base) / 1e-6 * np.finfo(float).eps > 1e-9:
            return True
    return False


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("which", ["truth", "first", "all"])
def test_open_loop_is_the_leaders_kkt_solution_and_the_true_followers_nash(
        case: tuple[int, ...], which: str) -> None:
    game, _, x0 = random_followers_game(*case)
    belief = _beliefs(case, which)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = so.solve(game, x0, "open_loop", belief=belief)
    warned = any(issubclass(w.category, so.InaccurateSolutionWarning) for w in caught)
    assert warned == (res.status is not so.Status.OPTIMAL)
    planned = game.check_beliefs(belief)
    uL, uF_planned, _ = ref.followers_olse_kkt(game, planned, x0)
    if res.status is not so.Status.OPTIMAL:
        # Refused only where the independent path sees the same: a followers' response
        # map so badly conditioned that no play is determined to tol.
        accuracy = res.stats.extra["accuracy"]
        assert "followers_anticipation" in accuracy or "followers_sensitivity" in accuracy
        assert _reference_ill_conditioned(game, planned, uL, uF_planned, x0)
        return
    assert rel_err(res.u_leader, uL) <= FOLLOWERS["ol_vs_kkt"]
    # the realized play: the TRUE followers' Nash response to the announced plan
    us, x, _, _ = ref.followers_open_loop_sparse(game.A, game.B_leader, game.B_followers,
                                                 game.followers, res.u_leader, x0)
    assert isinstance(res.u_follower, list) and len(res.u_follower) == game.n_followers
    for got, expected in zip(res.u_follower, us):
        assert rel_err(got, expected) <= FOLLOWERS["ol_vs_kkt"]
    assert rel_err(res.x, x) <= FOLLOWERS["ol_vs_kkt"]
    if which == "truth":
        for got, expected in zip(res.u_follower, uF_planned):
            assert rel_err(got, expected) <= FOLLOWERS["ol_vs_kkt"]
    costs = [c.total(x, u) for c, u in zip(game.followers, us)]
    assert rel_err(res.follower_cost, costs) <= FOLLOWERS["ol_vs_kkt"]
    assert set(res.residuals) >= {f"follower[{j}]_{r}" for j in range(game.n_followers)
                                  for r in ("stationarity", "costate")}


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 6), st.integers(2, 3),
       st.one_of(st.tuples(st.floats(0.3, 3.5), st.integers(1, 30)),
                 st.tuples(st.floats(0.3, 1.05), st.integers(30, 100))),
       st.sampled_from(["open_loop", "feedback"]), st.booleans())
@example(629, 2, 2, (0.5, 21), "open_loop", False)   # stable, yet a barely determined play
@example(629, 2, 2, (0.5, 6), "feedback", False)     # gains of size 2e2
def test_random_games_optimal_only_with_the_reference_numbers(
        seed: int, n: int, k: int, shape: tuple[float, int], info: str, believe: bool) -> None:
    radius, T = shape
    game, beliefs, x0 = random_followers_game(seed, n, k, T, radius)
    belief = list(beliefs) if believe else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", so.InaccurateSolutionWarning)
        warnings.simplefilter("ignore", ConditioningWarning)
        try:
            res = so.solve(game, x0, info, belief=belief)
        except NashNotUnique:
            return          # a random game can have a singular stage system; refused
    planned = game.check_beliefs(belief)
    if res.status is not so.Status.OPTIMAL:
        # only where the independent path sees a barely determined OL play
        assert info == "open_loop", res.stats.extra["accuracy"]
        uL, uF, _ = ref.followers_olse_kkt(game, planned, x0)
        assert _reference_ill_conditioned(game, planned, uL, uF, x0)
        return
    if info == "open_loop":
        uL, _, _ = ref.followers_olse_kkt(game, planned, x0)
        assert rel_err(res.u_leader, uL) <= FOLLOWERS["ol_vs_kkt"]
        us, *_ = ref.followers_open_loop_sparse(game.A, game.B_leader, game.B_followers,
                                                game.followers, res.u_leader, x0)
        assert rel_err(np.hstack(res.u_follower), np.hstack(us)) <= FOLLOWERS["ol_vs_kkt"]
    elif T <= 40:       # the rollout reference costs O(T^2) rollouts
        KL, _ = ref.followers_fse_reference(game, planned)
        assert rel_err(res.K_leader, KL) <= FOLLOWERS["fb_vs_reference"]
        _, KF = ref.followers_fse_reference(game, game.followers, K_leader=res.K_leader)
        assert rel_err(np.concatenate(res.K_follower, axis=1), KF) \
            <= FOLLOWERS["fb_vs_reference"]


@pytest.mark.parametrize("case", [c for c in CASES if c[4] < 2.0])
def test_each_followers_play_is_its_own_best_response_to_the_others(
        case: tuple[int, ...]) -> None:
    game, beliefs, x0 = random_followers_game(*case)
    res = so.solve(game, x0, "open_loop", belief=list(beliefs))
    assert res.status.ok
    for j, (B, cost) in enumerate(zip(game.B_followers, game.followers)):
        # follower j facing the leader and the other followers as a known drive
        others = [i for i in range(game.n_followers) if i != j]
        drive_B = np.hstack([game.B_leader] + [game.B_followers[i] for i in others])
        drive_u = np.hstack([res.u_leader] + [res.u_follower[i] for i in others])
        best = nash_open_loop(game.A, drive_B, (B,), (cost,), drive_u, x0)
        assert rel_err(res.u_follower[j], best.u_stacked) \
            <= FOLLOWERS["nash_vs_best_response"]


@pytest.mark.parametrize("case", FB_CASES)
@pytest.mark.parametrize("which", ["truth", "first", "all"])
def test_feedback_is_the_backward_induction_from_the_definition(case: tuple[int, ...],
                                                                which: str) -> None:
    game, _, x0 = random_followers_game(*case)
    belief = _beliefs(case, which)
    res = so.solve(game, x0, "feedback", belief=belief)
    assert res.status is so.Status.OPTIMAL, res.stats.extra["accuracy"]
    KL, _ = ref.followers_fse_reference(game, game.check_beliefs(belief))
    assert rel_err(res.K_leader, KL) <= FOLLOWERS["fb_vs_reference"]
    _, KF = ref.followers_fse_reference(game, game.followers, K_leader=res.K_leader)
    assert isinstance(res.K_follower, list)
    assert [K.shape for K in res.K_follower] == [(game.horizon, m, game.n)
                                                 for m in game.m_followers]
    assert rel_err(np.concatenate(res.K_follower, axis=1), KF) <= FOLLOWERS["fb_vs_reference"]
    # the play from the definition, u^j_t = -K^j_t (A x_t + B^L u^L_t)
    x, uL, uF = ref._followers_rollout(game, x0, KL, KF)
    assert rel_err(res.x, x) <= FOLLOWERS["fb_vs_reference"]
    offsets = np.cumsum([0] + list(game.m_followers))
    for j, u in enumerate(res.u_follower):
        assert rel_err(u, uF[:, offsets[j]:offsets[j + 1]]) <= FOLLOWERS["fb_vs_reference"]
        t = game.horizon // 2
        pre = game.A @ res.x[t] + game.B_leader @ res.u_leader[t]
        assert np.allclose(res.follower_policy(t, res.x[t], res.u_leader[t], follower=j),
                           -res.K_follower[j][t] @ pre, rtol=1e-12, atol=0)


# ------------------------------------------------------------------ one follower

@pytest.mark.parametrize("info", ["open_loop", "feedback"])
@pytest.mark.parametrize("believe", [False, True])
def test_one_element_sequence_gives_the_two_player_numbers(info: str, believe: bool) -> None:
    game, beliefs, x0 = random_followers_game(11, 4, 1, 15, 2.5)
    single = game.single_follower()
    one = so.solve(game, x0, info, belief=[beliefs[0]] if believe else None)
    two = so.solve(single, x0, info, belief=beliefs[0] if believe else None)
    assert one.status is two.status is so.Status.OPTIMAL
    assert np.array_equal(one.x, two.x) and np.array_equal(one.u_leader, two.u_leader)
    assert isinstance(one.u_follower, list) and np.array_equal(one.u_follower[0], two.u_follower)
    assert one.follower_cost == [two.follower_cost] and one.leader_cost == two.leader_cost
    if info == "feedback":
        assert isinstance(one.K_follower, list)
        assert np.array_equal(one.K_follower[0], two.K_follower)
    assert one.residuals == {k.replace("follower", "follower[0]", 1)
                             if k.startswith("follower") else k: v
                             for k, v in two.residuals.items()}


def test_the_k_follower_code_at_k1_is_the_two_player_code() -> None:
    game, _, x0 = random_followers_game(12, 5, 1, 25, 3.0)
    single = game.single_follower()
    sol = olse(game, x0, game.followers)
    uL, _ = olse_controls(single, x0)
    assert rel_err(sol.u_leader, uL) <= FOLLOWERS["k1_vs_lqcore"]
    fb = feedback_sweep(game.A, game.B_leader, game.B_followers, game.leader,
                        game.followers, game.horizon)
    two = fse(single)
    assert rel_err(fb.K_leader, two.K_leader) <= FOLLOWERS["k1_vs_lqcore"]
    assert rel_err(fb.K_followers, two.K_follower) <= FOLLOWERS["k1_vs_lqcore"]
    play = nash_open_loop(game.A, game.B_leader, game.B_followers, game.followers,
                          uL, x0)
    # the two-player OL response is the k = 1 case itself: against its sparse KKT solve
    br, _, _ = ref.follower_open_loop_sparse(single.A, single.B_follower, single.follower,
                                             (uL @ single.B_leader.T)[..., None], x0[:, None])
    assert rel_err(play.u[0], br[..., 0]) <= FOLLOWERS["k1_vs_lqcore"]


# ------------------------------------------------------------------ cached sweeps

def _same(a: object, b: object) -> bool:
    """Equal to the last bit (NaN equal to NaN), arrays, lists of them, dicts and floats."""
    if isinstance(a, dict) and isinstance(b, dict):
        return list(a) == list(b) and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return bool(np.array_equal(np.asarray(a, dtype=float), np.asarray(b, dtype=float),
                               equal_nan=True))


@pytest.mark.parametrize("radius", [0.9, 3.5])
def test_a_game_solved_before_gives_the_numbers_of_a_game_never_solved(radius: float) -> None:
    """What a solve caches on the game (the x0-independent sweeps, per beliefs by identity)
    is that of the beliefs asked for: solves switching between the truth, a belief and
    another belief with other values, from several x0, give to the last bit the numbers of
    the same solve of an equal game solved for the first time."""
    game, beliefs, x0 = random_followers_game(31, 4, 3, 30, radius)
    other = [so.QuadraticCost(2.0 * b.Q, b.R) for b in beliefs]

    def fresh() -> so.LQGame:
        return so.LQGame(game.A, game.B_leader, list(game.B_followers), game.leader,
                         list(game.followers), game.horizon)

    for i, belief in enumerate([None, beliefs, None, other, beliefs, None]):
        start = x0 * (1.0 + 0.1 * i)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            got, want = (so.solve(g, start, belief=belief) for g in (game, fresh()))
        assert got.status is want.status
        for field in ("x", "u_leader", "u_follower", "leader_cost", "follower_cost",
                      "residuals"):
            assert _same(getattr(got, field), getattr(want, field)), (i, field)


def test_the_olse_low_rank_factors_give_its_input_coupling() -> None:
    game, beliefs, _ = random_followers_game(5, 3, 3, 4, 1.5)
    _, Sc, _, _ = olse_blocks(game, tuple(beliefs))
    G, Hinv = low_rank_coupling(game.B_leader, game.B_followers, game.leader.R,
                                [b.R for b in beliefs])
    assert rel_err(G @ np.linalg.solve(Hinv, G.T), Sc) <= FOLLOWERS["low_rank_factors"]


@pytest.mark.parametrize("radius", [0.5, 3.5])
def test_the_pivots_rcond_is_their_exact_1_norm_condition(radius: float) -> None:
    game, _, _ = random_followers_game(8, 4, 2, 12, radius)
    ric = nash_riccati(game.A, game.B_followers, game.followers, game.horizon)
    S = np.hstack(input_weights(game.B_followers, game.followers))
    Pi = ric.Pi.reshape(game.horizon + 1, -1, game.n)
    rconds = [1.0 / np.linalg.cond(np.eye(game.n) + S @ Pi[t + 1], 1)
              for t in range(game.horizon)]
    assert ric.worst == int(np.argmin(rconds))
    assert abs(ric.rcond - min(rconds)) <= FOLLOWERS["pivot_rcond_rel"] * min(rconds)


# ------------------------------------------------------------------ non-unique Nash

def _singular_game(T: int, eps: float = 0.0, *, leader_belief: bool = False
                   ) -> tuple[so.LQGame, list[so.QuadraticCost], np.ndarray]:
    """Two followers whose last-stage Nash system is singular: B^j = e_j, R^j = 1,
    Q^1_T = [[1, 2 - eps], [2 - eps, 4]], Q^2_T = [[4, 2], [2, 1]] (PSD): the stacked
    stationarity matrix [[1 + 1, 2 - eps], [2, 1 + 1]] (by hand) has determinant 2 eps."""
    Q1 = np.array([[1.0, 2.0 - eps], [2.0 - eps, 4.0]])
    Q2 = np.array([[4.0, 2.0], [2.0, 1.0]])
    fine = [so.QuadraticCost(np.eye(2), 1.0), so.QuadraticCost(np.eye(2), 1.0)]
    bad = [so.QuadraticCost(np.zeros((2, 2)), 1.0, Q_terminal=Q1),
           so.QuadraticCost(np.zeros((2, 2)), 1.0, Q_terminal=Q2)]
    followers, beliefs = (fine, bad) if leader_belief else (bad, fine)
    game = so.LQGame(0.9 * np.eye(2), [1.0, 1.0], [[1.0, 0.0], [0.0, 1.0]],
                     so.QuadraticCost(np.eye(2), 1.0), followers, T)
    return game, beliefs, np.array([1.0, -2.0])


@pytest.mark.parametrize("info", ["open_loop", "feedback"])
@pytest.mark.parametrize("T", [1, 6])
def test_non_unique_nash_of_the_true_followers_is_refused(info: str, T: int) -> None:
    game, beliefs, x0 = _singular_game(T)
    with pytest.raises(NashNotUnique, match=r"TRUE followers' Nash response is not unique"):
        so.solve(game, x0, info, belief=beliefs)
    with pytest.raises(NashNotUnique, match="not unique"):
        so.solve(game, x0, info)          # the leader itself plans against them


@pytest.mark.parametrize("info", ["open_loop", "feedback"])
def test_non_unique_nash_of_the_believed_followers_is_refused(info: str) -> None:
    game, beliefs, x0 = _singular_game(4, leader_belief=True)
    with pytest.raises(NashNotUnique, match="believed followers"):
        so.solve(game, x0, info, belief=beliefs)
    assert so.solve(game, x0, info).status is so.Status.OPTIMAL   # the truth is regular


@pytest.mark.parametrize("info", ["open_loop", "feedback"])
def test_nearly_singular_nash_is_refused_and_a_regular_one_is_not(info: str) -> None:
    game, beliefs, x0 = _singular_game(3, 1e-14)
    with pytest.raises(NashNotUnique):
        so.solve(game, x0, info, belief=beliefs)
    game, beliefs, x0 = _singular_game(3, 1e-3)
    assert so.solve(game, x0, info, belief=beliefs).status is so.Status.OPTIMAL


# ------------------------------------------------------------------ validation

def _kwargs(**change: object) -> dict[str, object]:
    c = so.QuadraticCost(np.eye(2), 1.0)
    kw: dict[str, object] = dict(A=np.eye(2), B_leader=[1.0, 0.0],
                                 B_follower=[[1.0, 0.0], [0.0, 1.0]], leader=c,
                                 follower=[c, c], horizon=3)
    kw.update(change)
    return kw


@pytest.mark.parametrize("change, message", [
    (dict(follower=[so.QuadraticCost(np.eye(2), 1.0), so.QuadraticCost(np.eye(2), -1.0)]),
     r"follower\[1\]\.R is not positive definite"),
    (dict(follower=[so.QuadraticCost(np.eye(2), 1.0), so.QuadraticCost(np.eye(3), 1.0)]),
     r"follower\[1\]\.Q has shape \(3, 3\), expected \(2, 2\)"),
    (dict(follower=[so.QuadraticCost(np.eye(2), 1.0), "nope"]),
     r"follower\[1\] must be a QuadraticCost, got str"),
    (dict(B_follower=[[1.0, 0.0]]), r"B_follower has 1 entries but follower has 2"),
    (dict(B_follower=[[1.0, 0.0], [0.0, 1.0, 2.0]]),
     r"B_follower\[1\] has 3 rows, expected n = 2"),
    (dict(B_follower=np.eye(2)), r"B_follower must be a sequence of 2 input matrices"),
    (dict(follower=[], B_follower=[]), r"follower is an empty sequence"),
    (dict(B_follower=[[1.0, 0.0], [np.inf, 1.0]]), r"B_follower\[1\] has non-finite entries"),
])
def test_malformed_followers_are_refused_by_name(change: dict[str, object],
                                                  message: str) -> None:
    with pytest.raises(so.GameError, match=message):
        so.LQGame(**_kwargs(**change))  # type: ignore[arg-type]


def test_per_follower_properties_and_malformed_beliefs() -> None:
    game = so.LQGame(**_kwargs())  # type: ignore[arg-type]
    assert game.n_followers == 2 and game.m_followers == (1, 1) and game.has_follower_sequence
    assert len(game.followers) == 2 and len(game.B_followers) == 2
    with pytest.raises(so.GameError, match="m_follower is ambiguous"):
        _ = game.m_follower
    x0 = np.ones(2)
    c = so.QuadraticCost(np.eye(2), 1.0)
    for belief, message in [([c], r"belief has 1 entries, expected one per follower \(2\)"),
                            (c, r"belief must be a sequence with one entry per follower"),
                            ([None, "x"], r"belief\[1\] must be a QuadraticCost or None"),
                            ([so.QuadraticCost(np.eye(3), 1.0), None],
                             r"belief\[0\]\.Q has shape \(3, 3\)")]:
        with pytest.raises(so.GameError, match=message):
            so.solve(game, x0, belief=belief)
    with pytest.raises(so.GameError, match="method 'batch'.*is for one follower"):
        so.solve(game, x0, method="batch")
    assert game.with_horizon(5).n_followers == 2
    assert game.remaining(1).horizon == 2
    assert not so.LQGame(np.eye(2), [1, 0], [0, 1], c, c, 3).has_follower_sequence


@pytest.mark.casadi
@pytest.mark.qp
def test_the_other_solvers_refuse_several_followers_clearly() -> None:
    game = so.LQGame(**_kwargs())  # type: ignore[arg-type]
    x0 = np.ones(2)
    from stackopt.backends import get_backend

    # casadi and qp take open-loop LQ games with k followers (tests/test_followers_backends.py)
    for backend in map(get_backend, ("casadi", "qp")):
        assert backend.accepts(game, "open_loop") and not backend.accepts(game, "feedback")
    # ilq takes feedback with k followers (tests/test_ilq_followers.py), not open loop
    backend = get_backend("ilq")
    assert backend.accepts(game, "feedback") and not backend.accepts(game, "open_loop")
    with pytest.raises(so.GameError, match="ilq backend solves feedback information"):
        backend.plan(game, x0, info="open_loop")
    with pytest.raises(so.GameError, match=r"cannot solve this LQGame with 2 followers.*'lq'"):
        so.solve(game, x0, "feedback", backend="casadi")
    # to_convex keeps the followers as a sequence (tests/test_followers_backends.py)
    assert game.to_convex().n_followers == 2


def test_results_with_several_followers_print_cut_and_serialize() -> None:
    game, _, x0 = random_followers_game(21, 3, 3, 6, 1.5)
    res = so.solve(game, x0, "feedback")
    assert "follower cost   [" in res.summary() and "follower_cost=[" in repr(res)
    tail = res.tail(2)
    assert [u.shape[0] for u in tail.u_follower] == [4, 4, 4]
    assert len(res.to_dict()["follower_cost"]) == 3
    with pytest.raises(so.GameError, match="follower must be an index in 0..2"):
        res.follower_policy(0, x0, res.u_leader[0])
    # a closed form has no starting point, but a warm start of this game is accepted
    assert so.solve(game, x0, "feedback", warm_start=res).status is so.Status.OPTIMAL


class _WithTerms(so.QuadraticCost):
    """Stands for a cost with linear or cross terms (``is_plain`` False)."""

    is_plain = False


def test_costs_with_linear_or_cross_terms_are_refused_with_several_followers() -> None:
    c = so.QuadraticCost(np.eye(2), 1.0)
    with pytest.raises(so.GameError, match=r"follower\[0\] has linear or cross terms"):
        so.LQGame(**_kwargs(follower=[_WithTerms(np.eye(2), 1.0), c]))  # type: ignore[arg-type]
    with pytest.raises(so.GameError, match=r"leader has linear or cross terms"):
        so.LQGame(**_kwargs(leader=_WithTerms(np.eye(2), 1.0)))  # type: ignore[arg-type]
    game = so.LQGame(**_kwargs())  # type: ignore[arg-type]
    with pytest.raises(so.GameError, match=r"belief\[1\] has linear or cross terms"):
        so.solve(game, np.ones(2), belief=[None, _WithTerms(np.eye(2), 1.0)])


@pytest.mark.qp
def test_one_element_sequence_through_another_backend_is_its_two_player_solve() -> None:
    from stackopt.backends.qp import backend as qp

    game, beliefs, x0 = random_followers_game(13, 3, 1, 8, 1.2)
    qp.clear_cache()    # the second solve would start from the first one's active set
    one = so.solve(game, x0, backend="qp", belief=[beliefs[0]])
    qp.clear_cache()
    two = so.solve(game.single_follower(), x0, backend="qp", belief=beliefs[0])
    assert one.status is two.status is so.Status.OPTIMAL
    assert np.array_equal(one.u_leader, two.u_leader)
    assert isinstance(one.u_follower, list) and np.array_equal(one.u_follower[0], two.u_follower)
    # the backend's own k-follower KKT plan on the one-element sequence (solve() reduces it
    # to the two-player game) is the same plan by another factorization
    from stackopt.backends import get_backend

    qp.clear_cache()
    direct = get_backend("qp").plan(game, x0, info="open_loop", belief=[beliefs[0]])
    assert rel_err(direct.u_leader, two.u_leader) <= 1e-9
