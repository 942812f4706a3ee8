"""Segment solves shared between plays (simulate_periodic's ``first_solves``).

Independent check: every play with sharing is the play without it (each
solve made anew, the second code path), exactly; and the sharing is real
(the plays that differ in tau alone hold the same first solve, an MMAE at its
prior plays the fixed belief it picks) and keyed by identity, never by an
equal-looking object.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import pytest
from stackopt.problems import collision_unicycle as cu

import stackopt as so
from stackopt.estimation import MMAE
from stackopt.segments import shared_entry

pytestmark = pytest.mark.casadi

T = 3
TAUS = (1, T)


def _plays(info: str, first: dict[Any, Any] | None) -> dict[tuple[str, int], Any]:
    game = cu.game("T", T)
    x0 = cu.random_x0(np.random.default_rng(3))
    models = cu.follower_models()
    out = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for tau in TAUS:
            for name in ("T", "I", "Ad"):
                policy: Any = MMAE(models) if name == "Ad" else models[name]
                out[name, tau] = so.simulate_periodic(game, x0, info, tau, policy,
                                                      first_solves=first)
    return out


@pytest.mark.parametrize("info", ["open_loop", "feedback"])
def test_plays_that_share_solves_are_the_plays_without(info: str) -> None:
    alone, shared = _plays(info, None), _plays(info, {})
    for key, res in alone.items():
        other = shared[key]
        assert other.status == res.status
        for a, b in ((res.x, other.x), (res.u_leader, other.u_leader),
                     (res.u_follower, other.u_follower)):
            assert np.array_equal(a, b, equal_nan=True), key
        assert np.array_equal(res.leader_cost, other.leader_cost, equal_nan=True), key
        assert other.belief_names == res.belief_names
    # what is shared: the first update's solve of every tau under a belief, and the
    # MMAE's while it picks the tracking model at its (uniform) prior, as T does
    assert MMAE(cu.follower_models()).belief == "T"
    for name in ("T", "I", "Ad"):
        assert shared[name, 1].segments[0] is shared[name, T].segments[0]
        assert alone[name, 1].segments[0] is not alone[name, T].segments[0]
    assert shared["Ad", T].segments[0] is shared["T", T].segments[0]
    assert shared["I", T].segments[0] is not shared["T", T].segments[0]


@pytest.mark.parametrize("info", ["open_loop", "feedback"])
def test_an_estimator_that_stops_at_the_last_update_plays_the_same(info: str) -> None:
    game = cu.game("I", T)
    x0 = cu.random_x0(np.random.default_rng(5))
    models = cu.follower_models()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        full = so.simulate_periodic(game, x0, info, 1, MMAE(models))
        short = so.simulate_periodic(game, x0, info, 1, MMAE(models), observe_last=False)
    assert full.status.ok and short.status.ok
    for a, b in ((full.x, short.x), (full.u_leader, short.u_leader),
                 (full.u_follower, short.u_follower)):
        assert np.array_equal(a, b)
    assert full.leader_cost == short.leader_cost
    assert short.belief_names == full.belief_names
    # the history ends at the last update t_K = T - 1: the prior and x_1..x_{T-1}
    assert full.probabilities is not None and short.probabilities is not None
    assert short.probabilities.shape == (T, len(models))
    assert np.array_equal(short.probabilities, full.probabilities[:T])
    with pytest.raises(so.GameError, match="observe_last"):
        so.simulate_periodic(game, x0, info, 1, MMAE(models), observe_last="no")


def test_a_cold_ilq_plan_is_the_same_under_every_truth() -> None:
    from stackopt.backends.ilq.backend import ILQBackend

    x0 = cu.random_x0(np.random.default_rng(6))
    belief = so.PlayerModel.from_quadratic(cu.follower_cost("I"), "follower")
    remembering = ILQBackend()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for truth in ("T", "A"):
            game = cu.game(truth, T)   # its own leader and follower objects
            got = so.solve(game, x0, info="feedback", backend=remembering, belief=belief)
            # a backend of its own: every iteration made
            alone = so.solve(game, x0, info="feedback", backend=ILQBackend(), belief=belief)
            assert got.status == alone.status
            for a, b in ((got.x, alone.x), (got.u_leader, alone.u_leader),
                         (got.u_follower, alone.u_follower), (got.K_leader, alone.K_leader)):
                assert np.array_equal(a, b), truth
            assert got.stats.iterations == alone.stats.iterations
    assert len(remembering.cold_plans) == 1   # one plan, realized against both truths
    # a warm start, another state or another belief is iterated anew
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        so.solve(cu.game("T", T), x0 + 1e-3, info="feedback", backend=remembering,
                 belief=belief)
        so.solve(cu.game("T", T), x0, info="feedback", backend=remembering,
                 belief=so.PlayerModel.from_quadratic(cu.follower_cost("A"), "follower"))
        so.solve(cu.game("T", T), x0, info="feedback", backend=remembering, belief=belief,
                 warm_start=got)
        # another leader on the same dynamics: its own plan
        cost = cu.leader_cost()
        other = so.NonlinearGame(cu.dynamics, cu.N, 2, 2, so.PlayerModel.from_quadratic(
            so.QuadraticCost(2.0 * cost.Q, cost.R, Q_terminal=cost.Q_terminal), "leader"),
            so.PlayerModel.from_quadratic(cu.follower_cost("T"), "follower"), T)
        moved = so.solve(other, x0, info="feedback", backend=remembering, belief=belief)
    assert len(remembering.cold_plans) == 4
    assert not np.array_equal(moved.u_leader, got.u_leader)
    remembering.clear_cache()
    assert len(remembering.cold_plans) == 0
    # another penalty schedule (the ilq option) is another iteration
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for penalty in (None, (1e9, 10.0, 1e12)):
            options = {} if penalty is None else {"penalty": penalty}
            so.solve(cu.game("T", T), x0, info="feedback", backend=remembering,
                     belief=belief, **options)
    assert len(remembering.cold_plans) == 2


def test_a_belief_equal_to_another_but_not_it_is_solved_anew() -> None:
    game = cu.game("A", T)
    x0 = cu.random_x0(np.random.default_rng(4))
    first: dict[Any, Any] = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        a = so.simulate_periodic(game, x0, "feedback", T, cu.follower_cost("I"),
                                 first_solves=first)
        b = so.simulate_periodic(game, x0, "feedback", T, cu.follower_cost("I"),
                                 first_solves=first)
        c = so.simulate_periodic(game, x0 + 1e-3, "feedback", T, cu.follower_cost("I"),
                                 first_solves=first)
    assert a.segments[0] is not b.segments[0]
    assert np.array_equal(a.x, b.x)   # the same numbers, solved twice
    assert not np.allclose(a.x[1:], c.x[1:], rtol=0, atol=1e-9)


def test_shared_entry_is_keyed_by_identity_and_values() -> None:
    calls: list[int] = []

    def compute() -> int:
        calls.append(1)
        return len(calls)

    store: dict[Any, Any] = {}
    one, same_content = [1.0], [1.0]
    assert shared_entry(store, (one,), ("v",), compute) == 1
    assert shared_entry(store, (one,), ("v",), compute) == 1          # kept
    assert shared_entry(store, (same_content,), ("v",), compute) == 2  # equal, not it
    assert shared_entry(store, (one,), ("w",), compute) == 3           # other values
    assert shared_entry(None, (one,), ("v",), compute) == 4            # no mapping
    assert len(calls) == 4


def test_a_remembered_ipopt_run_is_the_run_itself() -> None:
    import casadi as ca

    from stackopt.backends.casadi.solver import (
        IPOPT_DEFAULTS,
        RememberedSolver,
        build_nlpsol,
    )

    x, p = ca.SX.sym("x", 2), ca.SX.sym("p")
    nlp = {"x": x, "p": p, "g": x[0] + x[1],
           "f": (x[0] - p) ** 2 + (x[0] * x[1] - 1) ** 2 + x[1] ** 4}
    solver = build_nlpsol(ca, "remembered", nlp, {}, warm=False)
    assert isinstance(solver, RememberedSolver)

    class Counting:  # the IPOPT runs the remembered solver makes
        def __init__(self, inner: Any) -> None:
            self.inner, self.runs = inner, 0

        def __call__(self, **args: Any) -> Any:
            self.runs += 1
            return self.inner(**args)

        def stats(self) -> Any:
            return self.inner.stats()

    counting = solver.solver = Counting(solver.solver)
    fresh = ca.nlpsol("fresh", "ipopt", nlp, {"ipopt": dict(IPOPT_DEFAULTS),
                                              "print_time": False})
    args = {"x0": [0.5, 0.5], "p": 2.0, "lbg": -1.0, "ubg": 1.0}
    first = solver(**args)
    first_stats = dict(solver.stats())
    solver(**{**args, "p": 3.0})                  # another run in between
    again = solver(**args)
    assert counting.runs == 2                     # the repeated run was not made
    reference = fresh(**args)                     # an IPOPT of its own
    for out in (first, again):
        for name in ("x", "f", "lam_g", "lam_x"):
            assert np.array_equal(np.asarray(out[name]), np.asarray(reference[name]))
    assert solver.stats()["iter_count"] == fresh.stats()["iter_count"] \
        == first_stats["iter_count"] > 0
    assert solver.stats()["return_status"] == "Solve_Succeeded"


def test_the_dynamics_null_space_is_the_svds_up_to_a_rotation() -> None:
    import scipy.linalg as sla

    from stackopt.backends.casadi.checks import dynamics_null_space

    rng = np.random.default_rng(7)
    n, steps, m = 3, 5, 2
    Jx = -np.eye(n * steps)   # rows f_t(x_t, u_t) - x_{t+1}, columns x_1..x_T
    Ju = np.zeros((n * steps, m * steps))
    for t in range(steps):
        Ju[t * n:(t + 1) * n, t * m:(t + 1) * m] = rng.normal(size=(n, m))
        if t:
            Jx[t * n:(t + 1) * n, (t - 1) * n:t * n] = 3.0 * rng.normal(size=(n, n))
    J = np.hstack([Ju, Jx])
    Z = dynamics_null_space(J, m * steps)
    assert Z is not None and Z.shape == (J.shape[1], m * steps)
    assert np.max(np.abs(J @ Z)) < 1e-12 * np.max(np.abs(J))
    assert np.max(np.abs(Z.T @ Z - np.eye(m * steps))) < 1e-13
    H = rng.normal(size=(J.shape[1], J.shape[1]))
    H = H + H.T
    svd = sla.null_space(J)   # LAPACK's SVD: another basis of the same space
    ours, theirs = np.linalg.eigvalsh(Z.T @ H @ Z), np.linalg.eigvalsh(svd.T @ H @ svd)
    assert np.max(np.abs(ours - theirs)) < 1e-12 * np.max(np.abs(theirs))
    # not the dynamics alone (an active row more), or not triangular: the SVD's
    assert dynamics_null_space(np.vstack([J, rng.normal(size=(1, J.shape[1]))]),
                               m * steps) is None
    upper = J.copy()
    upper[0, m * steps + n] = 1.0
    assert dynamics_null_space(upper, m * steps) is None
