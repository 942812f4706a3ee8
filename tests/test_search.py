"""Counterexample-belief search (issue 5): targets, bounds, certificate, inverse, CLI."""

from __future__ import annotations

import itertools
import json
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from stackopt.problems import get
from strategies import random_game
from tolerances import SEARCH

import stackopt as so
from stackopt.lq import olse as lqolse
from stackopt.lq import tpbvp as lqtpbvp
from stackopt.lq.fse import follower_response_feedback, fse_gains
from stackopt.lq.rollout import feedback_rollout

#: The paper's b' totals (App. B printed 1390.6, NOTES.md 1390.579; App. C 299.426):
#: the issue's thresholds.
APP_B_TARGET = 1390.58
APP_C_TARGET = 299.43


def _search():  # imported lazily: the module needs casadi only when a search runs
    from stackopt import search

    return search


@pytest.fixture(scope="module")
def app_b_result():
    p = get("appendix_b")
    return p, _search().search(p.game, p.x0, "open_loop", 3, "diagonal", seed=0)


@pytest.fixture(scope="module")
def app_c_result():
    p = get("appendix_c")
    return p, _search().search(p.game, p.x0, "feedback", 3, "diagonal", seed=0)


# --------------------------------------------------------------------------
# The targets on the appendix examples
# --------------------------------------------------------------------------

@pytest.mark.casadi
def test_app_b_search_beats_paper_pair(app_b_result) -> None:
    p, res = app_b_result
    assert res.best_cost <= APP_B_TARGET
    assert res.certificate.passed and res.certificate.rel_diff <= SEARCH["certificate"]
    # The reported pair really has this cost (numpy path, default recursion).
    sim = so.simulate_belief_update(p.game, p.x0, "open_loop", res.b1, res.b2, 3)
    assert sim.leader_cost == pytest.approx(res.best_cost, rel=SEARCH["certificate"])
    assert sum(res.best_segments) == pytest.approx(res.best_cost, rel=1e-12)
    truth = so.simulate_belief_update(p.game, p.x0, "open_loop", None, None, 3)
    assert res.true_cost == pytest.approx(truth.leader_cost, rel=1e-12)
    assert res.improvement_pct == pytest.approx(
        100 * (truth.leader_cost - res.best_cost) / truth.leader_cost)


@pytest.mark.casadi
def test_app_c_search_beats_paper_pair(app_c_result) -> None:
    p, res = app_c_result
    assert res.best_cost <= APP_C_TARGET
    assert res.certificate.passed
    sim = so.simulate_belief_update(p.game, p.x0, "feedback", res.b1, res.b2, 3)
    assert sim.leader_cost == pytest.approx(res.best_cost, rel=SEARCH["certificate"])
    assert res.lower_bound is None


@pytest.mark.casadi
def test_search_is_deterministic_under_seed() -> None:
    p = get("appendix_b")
    s = _search()
    a = s.search(p.game, p.x0, "open_loop", 3, seed=3, n_starts=3, bounds=False)
    b = s.search(p.game, p.x0, "open_loop", 3, seed=3, n_starts=3, bounds=False)
    assert a.best_cost == b.best_cost
    np.testing.assert_array_equal(a.theta1, b.theta1)
    assert len(a.evaluations) == len(b.evaluations)


# --------------------------------------------------------------------------
# Lower bound (OL): bound <= found <= J(b*, b*), and the QP against cvxpy
# --------------------------------------------------------------------------

@pytest.mark.casadi
def test_app_b_bound_and_gap(app_b_result) -> None:
    p, res = app_b_result
    lb = res.lower_bound
    assert lb is not None
    assert lb.value <= res.best_cost <= res.true_cost
    assert lb.resimulated == pytest.approx(lb.value, rel=SEARCH["bound_resimulated"])
    assert res.gap_closed == pytest.approx(
        (res.true_cost - res.best_cost) / (res.true_cost - lb.value))


@pytest.mark.casadi
def test_bound_without_update_is_the_olse_cost() -> None:
    """tau = T: the best plan announced at 0 IS the OLSE under b* (its definition)."""
    game, _, x0 = random_game(21, 3, 1, 2, 6, 1.1)
    lb = _search().ol_lower_bound(game, x0, game.horizon)
    truth = so.solve(game, x0, info="open_loop")
    assert lb.value == pytest.approx(truth.leader_cost, rel=1e-9)


@pytest.mark.casadi
@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 4), T=st.integers(3, 5),
       radius=st.sampled_from([0.8, 1.5, 3.0]),
       info=st.sampled_from(["open_loop", "feedback"]), data=st.data())
def test_bound_le_found_le_truth_random(seed: int, n: int, T: int, radius: float, info: str,
                                        data: st.DataObject) -> None:
    """n <= 4, stable and unstable A (spectral radius up to 3)."""
    game, _, x0 = random_game(seed, n, 1, 1, T, radius)
    tau = data.draw(st.integers(1, T - 1))
    s = _search()
    res = s.search(game, x0, info, tau, "diagonal", seed=0, n_starts=2, maxiter=60,
                   bounds=info == "open_loop", inverse=False)
    slack = 1e-9 * max(1.0, res.true_cost)
    assert res.certificate.passed
    assert res.best_cost <= res.true_cost + slack
    if info == "open_loop":
        assert res.lower_bound is not None
        assert res.lower_bound.value <= res.best_cost + slack
        assert res.lower_bound.resimulated == pytest.approx(
            res.lower_bound.value, rel=SEARCH["bound_resimulated"], abs=1e-9)


def _cvxpy_bound(game: so.LQGame, x0: np.ndarray, tau: int) -> float:
    """The same bound as one QP over both phases, written with dynamics and KKT constraints.

    The true follower's best response is imposed by its first-order conditions
    (costates p): R^F u^F_t + B^F' p_{t+1} = 0, p_t = Q^F x_t + A' p_{t+1},
    p_T = Q^F_T x_T -- for the plan v announced at 0 over [0, T] and for the
    plan w announced at tau over [tau, T].  Jointly minimizing over (v, w) is
    the bound: w only acts after tau, and min over w is the OLSE from x_tau.
    """
    import cvxpy as cp

    A, BL, BF = game.A, game.B_leader, game.B_follower
    L, F = game.leader, game.follower
    T, n = game.horizon, game.n

    def phase(horizon: int, x_start):
        v = cp.Variable((horizon, game.m_leader))
        uf = cp.Variable((horizon, game.m_follower))
        x = cp.Variable((horizon + 1, n))
        p = cp.Variable((horizon + 1, n))
        cons = [x[0] == x_start, p[horizon] == F.Q_terminal @ x[horizon]]
        for t in range(horizon):
            cons += [x[t + 1] == A @ x[t] + BL @ v[t] + BF @ uf[t],
                     F.R @ uf[t] + BF.T @ p[t + 1] == 0,
                     p[t] == F.Q @ x[t] + A.T @ p[t + 1]]
        return v, x, cons

    v, x1, cons1 = phase(T, x0)
    w, x2, cons2 = phase(T - tau, x1[tau])
    cost = sum(cp.quad_form(x1[t], L.Q) + cp.quad_form(v[t], L.R) for t in range(tau))
    cost += sum(cp.quad_form(x2[t], L.Q) + cp.quad_form(w[t], L.R) for t in range(T - tau))
    cost += cp.quad_form(x2[T - tau], L.Q_terminal)
    prob = cp.Problem(cp.Minimize(cost), cons1 + cons2)
    prob.solve(solver=cp.CLARABEL)
    assert prob.status == cp.OPTIMAL
    return float(prob.value)


@pytest.mark.casadi
@pytest.mark.qp
@pytest.mark.parametrize("case", ["appendix_b", "random1", "random2"])
def test_ol_bound_equals_cvxpy(case: str) -> None:
    if case == "appendix_b":
        p = get("appendix_b")
        game, x0, tau = p.game, p.x0, 3
    else:
        game, _, x0 = random_game(11 if case == "random1" else 12, 3, 2, 1, 6, 0.9)
        tau = 2 if case == "random1" else 4
    lb = _search().ol_lower_bound(game, x0, tau)
    assert lb.value == pytest.approx(_cvxpy_bound(game, x0, tau), rel=SEARCH["bound_vs_cvxpy"])


# --------------------------------------------------------------------------
# Finite family: equals an enumeration written here
# --------------------------------------------------------------------------

@pytest.mark.parametrize("name,info,tau", [("appendix_b", "open_loop", 3),
                                           ("appendix_c", "feedback", 3),
                                           ("collision_avoidance", "open_loop", 1)])
def test_finite_family_equals_enumeration(name: str, info: str, tau: int) -> None:
    p = get(name)
    models = dict(p.extras.get("models") or {"truth": p.game.follower,
                                             "alternative": p.alternative})
    if name == "appendix_b":  # a third model so the best pair is not the paper's
        models["third"] = so.QuadraticCost(3.0, 2.0)
    keys = list(models)
    table = {}
    for i, j in itertools.product(range(len(keys)), repeat=2):
        sim = so.simulate_belief_update(p.game, p.x0, info, models[keys[i]], models[keys[j]], tau)
        table[i, j] = sim.leader_cost
    best = min(table, key=table.get)
    res = _search().search(p.game, p.x0, info, tau, "finite", models=models, bounds=False)
    assert (res.theta1, res.theta2) == best
    assert res.best_cost == pytest.approx(table[best], rel=1e-12)
    assert res.b1 is models[keys[best[0]]] and res.b2 is models[keys[best[1]]]
    assert [(e.b1, e.b2) for e in res.evaluations] == list(table)
    np.testing.assert_allclose([e.cost for e in res.evaluations], list(table.values()),
                               rtol=1e-12)
    assert res.certificate.passed


def _without_casadi(monkeypatch: pytest.MonkeyPatch) -> None:
    """Make ``import casadi`` fail (None in sys.modules) for this test, as if not installed.

    The backend registry forgets having found it, so that it reports casadi's
    backends missing (and finds them again after the test).
    """
    import sys

    from stackopt import backends

    monkeypatch.setitem(sys.modules, "casadi", None)
    monkeypatch.setattr(backends, "_FOUND", backends._FOUND - {"casadi"})
    with pytest.raises(ImportError):
        import casadi  # noqa: F401
    assert "casadi" not in so.available_backends()


@pytest.mark.parametrize("name,info", [("appendix_b", "open_loop"), ("appendix_c", "feedback")])
def test_finite_search_needs_no_casadi(name: str, info: str,
                                       monkeypatch: pytest.MonkeyPatch) -> None:
    _without_casadi(monkeypatch)
    p = get(name)
    models = {"truth": p.game.follower, "alt": p.alternative}
    res = _search().search(p.game, p.x0, info, 3, "finite", models=models)
    assert res.certificate.passed and res.status == so.Status.OPTIMAL
    assert "casadi" not in res.certificate.first_path + res.certificate.second_path
    assert res.certificate.first_path != res.certificate.second_path
    # The paper's pair (alt, alt) is in the family: the best pair is at most as costly.
    paper = so.simulate_belief_update(p.game, p.x0, info, p.alternative, p.alternative, 3)
    assert res.best_cost <= paper.leader_cost * (1 + 1e-12)
    if info == "open_loop":
        assert res.lower_bound is not None and res.lower_bound.value <= res.best_cost
    else:
        assert res.best_known is None and any("need casadi" in n for n in res.notes)


def test_finite_second_path_agrees_and_is_independent() -> None:
    """The FB second path (lqreference: rollout values) against simulate_belief_update."""
    p = get("appendix_c")
    s = _search()
    for b1, b2 in itertools.product([None, p.alternative, so.QuadraticCost(3.0, 2.0)],
                                    repeat=2):
        cost, path = s.finite_second_cost(p.game, p.x0, "feedback", b1, b2, 3)
        sim = so.simulate_belief_update(p.game, p.x0, "feedback", b1, b2, 3)
        assert cost == pytest.approx(sim.leader_cost, rel=SEARCH["certificate"])
        assert "lqreference" in path


def test_cli_finite_without_casadi(monkeypatch: pytest.MonkeyPatch,
                                   capsys: pytest.CaptureFixture[str]) -> None:
    _without_casadi(monkeypatch)
    from stackopt.cli import main

    assert main(["search", "appendix_b", "--info", "open_loop", "--tau", "3", "--family",
                 "finite", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["certificate"]["passed"] and data["lower_bound"] is not None
    assert data["best_cost"] <= data["true_cost"]


# --------------------------------------------------------------------------
# The certificate can fail
# --------------------------------------------------------------------------

@pytest.mark.casadi
def test_corrupted_second_path_fails_certificate() -> None:
    """Every pair fails: the truth pair is reported (never a failed candidate), status error."""
    p = get("appendix_b")
    s = _search()

    def corrupted(b1: so.QuadraticCost, b2: so.QuadraticCost) -> float:
        return s.simulated_cost(p.game, p.x0, "open_loop", b1, b2, 3) * (1 + 1e-6)

    with pytest.warns(RuntimeWarning, match="certificate failed"):
        res = s.search(p.game, p.x0, "open_loop", 3, n_starts=2, bounds=False,
                       second_path=corrupted)
    assert not res.certificate.passed
    assert res.certificate.rel_diff > SEARCH["certificate"]
    assert res.status == so.Status.SOLVER_ERROR
    assert res.b1 is p.game.follower and res.b2 is p.game.follower
    assert res.best_cost == res.true_cost and res.improvement == 0.0
    assert any("truth pair is reported" in note for note in res.notes)


@pytest.mark.casadi
def test_failed_candidate_falls_back_to_next_certified_pair() -> None:
    """The best candidate's second path disagrees: the next certified pair is reported."""
    p = get("appendix_b")
    s = _search()
    calls: list[tuple[so.QuadraticCost, so.QuadraticCost]] = []

    def same(a: tuple[so.QuadraticCost, ...], b: tuple[so.QuadraticCost, ...]) -> bool:
        return all(np.array_equal(x.Q, y.Q) and np.array_equal(x.R, y.R) for x, y in zip(a, b))

    def first_call_corrupted(b1: so.QuadraticCost, b2: so.QuadraticCost) -> float:
        # The first pair checked is corrupted whenever it comes back (several starts can
        # converge to the same pair), so the fallback has to reach a different one.
        calls.append((b1, b2))
        cost = s.simulated_cost(p.game, p.x0, "open_loop", b1, b2, 3)
        return cost * (1 + 1e-3) if same(calls[0], (b1, b2)) else cost

    with pytest.warns(RuntimeWarning, match="certificate failed for"):
        res = s.search(p.game, p.x0, "open_loop", 3, n_starts=4, bounds=False,
                       second_path=first_call_corrupted)
    rejected = calls[0]
    assert res.certificate.passed and res.status == so.Status.OPTIMAL
    assert not same((res.b1, res.b2), rejected)
    # The reported pair is certified, costs what it says, and is the cheapest evaluation
    # once the rejected one is left out.
    sim = so.simulate_belief_update(p.game, p.x0, "open_loop", res.b1, res.b2, 3)
    assert sim.leader_cost == pytest.approx(res.best_cost, rel=SEARCH["certificate"])
    assert res.best_cost < res.true_cost
    assert any("best certified pair" in note for note in res.notes)


@pytest.mark.casadi
def test_unstable_game_is_finite_certified_and_improves() -> None:
    """A = 3, T = 45 (|A|^T ~ 3e21): the closed-loop objective stays accurate."""
    game = so.LQGame(3.0, 1.0, 1.0, so.QuadraticCost(1.0, 1.0), so.QuadraticCost(1.0, 1.0), 45)
    x0 = np.array([2.0])
    res = _search().search(game, x0, "open_loop", 3, "diagonal", seed=0, n_starts=4,
                           inverse=False)
    assert np.isfinite(res.best_cost) and np.isfinite(res.true_cost)
    assert res.certificate.passed and res.status == so.Status.OPTIMAL
    assert res.improvement >= 0.0
    # Independent re-checks: the numpy recursion path, and the bound below everything.
    sim = so.simulate_belief_update(game, x0, "open_loop", res.b1, res.b2, 3)
    assert sim.leader_cost == pytest.approx(res.best_cost, rel=SEARCH["certificate"])
    lb = res.lower_bound
    assert lb is not None and np.isfinite(lb.value)
    assert lb.value <= res.best_cost + 1e-9 * res.true_cost
    assert lb.resimulated == pytest.approx(lb.value, rel=SEARCH["bound_resimulated"])
    # The state never leaves the order of x0: nothing like |A|^T survives.
    assert res.true_cost < 10 * float(x0 @ x0) * 45


@pytest.mark.casadi
@pytest.mark.parametrize("info", ["open_loop", "feedback"])
def test_unstable_game_value_and_gradient_match_numpy(info: str) -> None:
    """A = 3, T = 45: the CasADi value and AD gradient against the numpy path and its FD."""
    s = _search()
    game = so.LQGame(3.0, 1.0, 1.0, so.QuadraticCost(1.0, 1.0), so.QuadraticCost(1.0, 1.0), 45)
    x0 = np.array([2.0])
    fam = s.DiagonalFamily(game.follower)
    obj = s.Objective(s.Realized(game, x0, info, 3), fam)

    def numpy_cost(zz: np.ndarray) -> float:
        return s.simulated_cost(game, x0, info, fam.belief(zz[:2]), fam.belief(zz[2:]), 3)

    rng = np.random.default_rng(7)
    for _ in range(3):
        z = rng.normal(0.0, 1.5, 4)
        value, grad = obj(z)
        assert value == pytest.approx(numpy_cost(z), rel=SEARCH["certificate"])
        h = 1e-6
        fd = np.array([(numpy_cost(z + h * e) - numpy_cost(z - h * e)) / (2 * h)
                       for e in np.eye(4)])
        np.testing.assert_allclose(grad, fd, rtol=SEARCH["gradient_vs_fd"],
                                   atol=SEARCH["gradient_vs_fd"] * max(1.0, np.max(np.abs(fd))))


@pytest.mark.casadi
def test_unstable_feedback_game_is_certified() -> None:
    game = so.LQGame(3.0, 1.0, 1.0, so.QuadraticCost(1.0, 1.0), so.QuadraticCost(1.0, 1.0), 45)
    res = _search().search(game, [2.0], "feedback", 3, "diagonal", seed=0, n_starts=3,
                           bounds=False)
    assert np.isfinite(res.best_cost) and res.certificate.passed and res.improvement >= 0.0


@pytest.mark.casadi
def test_corrupted_sparse_solver_fails_certificate(monkeypatch: pytest.MonkeyPatch) -> None:
    """Corrupt the real second path (the sparse TPBVP solve inside simulate): the check fails."""
    p = get("appendix_b")
    s = _search()
    real = lqtpbvp.tpbvp_sparse

    def broken(blocks, T, Z0):
        z, q = real(blocks, T, Z0)
        return z, q * (1 + 1e-5)

    monkeypatch.setattr(lqtpbvp, "tpbvp_sparse", broken)
    with pytest.warns(RuntimeWarning) as record:
        res = s.search(p.game, p.x0, "open_loop", 3, n_starts=1, bounds=False)
    assert not res.certificate.passed
    messages = [str(w.message) for w in record]
    assert any("certificate failed" in m for m in messages)
    # the corrupted solves are flagged by the LQ backend too, never silently "optimal"
    assert any("lq backend: status optimal_inaccurate" in m for m in messages)


def test_certify_rejects_nan() -> None:
    cert = _search().certify(1.0, float("nan"), "a", "b")
    assert not cert.passed


# --------------------------------------------------------------------------
# Exact gradients, families
# --------------------------------------------------------------------------

@pytest.mark.casadi
@pytest.mark.parametrize("info,name", [("open_loop", "appendix_b"), ("feedback", "appendix_c")])
@pytest.mark.parametrize("family", ["diagonal", "cholesky"])
def test_exact_gradient_matches_finite_differences_of_numpy_path(info: str, name: str,
                                                                 family: str) -> None:
    s = _search()
    p = get(name)
    fam = s.make_family(family, p.game.follower)
    obj = s.Objective(s.Realized(p.game, p.x0, info, 3), fam)
    rng = np.random.default_rng(5)
    z = 0.3 * rng.standard_normal(2 * fam.dim)
    _, grad = obj(z)

    def numpy_cost(zz: np.ndarray) -> float:
        t1, t2 = zz[:fam.dim], zz[fam.dim:]
        return s.simulated_cost(p.game, p.x0, info, fam.belief(t1), fam.belief(t2), 3)

    h = 1e-6
    fd = np.array([(numpy_cost(z + h * e) - numpy_cost(z - h * e)) / (2 * h)
                   for e in np.eye(z.size)])
    np.testing.assert_allclose(grad, fd, rtol=SEARCH["gradient_vs_fd"],
                               atol=SEARCH["gradient_vs_fd"] * np.max(np.abs(fd)))


@pytest.mark.casadi
@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), family=st.sampled_from(["diagonal", "cholesky"]))
def test_families_are_psd_by_construction(seed: int, family: str) -> None:
    rng = np.random.default_rng(seed)
    s = _search()
    M = rng.standard_normal((3, 2))
    base = so.QuadraticCost(M @ M.T, np.eye(2) + 0.1, Q_terminal=np.diag([1.0, 0.0, 2.0]))
    fam = s.make_family(family, base)
    b0 = fam.belief(np.zeros(fam.dim))
    for got, want in ((b0.Q, base.Q), (b0.R, base.R), (b0.Q_terminal, base.Q_terminal)):
        np.testing.assert_allclose(got, want, atol=1e-12)
    theta = np.clip(rng.normal(0, 3, fam.dim), fam.lower, fam.upper)
    b = fam.belief(theta)
    b.validate("belief", 3, 2)  # raises unless symmetric, Q PSD, R PD
    assert np.linalg.eigvalsh(b.R)[0] > 0


@pytest.mark.casadi
def test_user_defined_family_in_search() -> None:
    import casadi as ca

    s = _search()
    p = get("appendix_b")
    fam = s.ParametricFamily(2, lambda th: (ca.exp(th[0]), ca.exp(th[1])),
                             lower=[-6, -6], upper=[6, 6], names=["logQ", "logR"])
    res = s.search(p.game, p.x0, "open_loop", 3, fam, n_starts=4, bounds=False)
    assert res.best_cost <= APP_B_TARGET and res.certificate.passed
    assert res.b1.Q[0, 0] == pytest.approx(np.exp(res.theta1[0]))


# --------------------------------------------------------------------------
# FB: best-known gains and Markov perfectness
# --------------------------------------------------------------------------

def _numpy_fb_cost(game: so.LQGame, x0: np.ndarray, K1: np.ndarray, K2, tau: int) -> float:
    """Realized FB cost of announced gains by the numpy BR and rollout (independent of CasADi)."""
    KF1 = follower_response_feedback(game, K1)
    x, uL, _ = feedback_rollout(game, x0, K1, KF1)
    if K2 is None:
        return game.leader.total(x, uL)
    first = game.leader.segment(x, uL, 0, tau)
    rest = game.remaining(tau)
    KF2 = follower_response_feedback(rest, K2)
    x2, uL2, _ = feedback_rollout(rest, x[tau], K2, KF2)
    return first + rest.leader.total(x2, uL2)


@pytest.mark.casadi
def test_app_c_best_known_and_markov(app_c_result) -> None:
    p, res = app_c_result
    bk, mk = res.best_known, res.markov
    assert bk is not None and mk is not None
    # Started from the found pair's gains: never worse than it.
    assert bk.cost <= res.best_cost + SEARCH["nlp_abs"]
    assert _numpy_fb_cost(p.game, p.x0, bk.K_first, bk.K_second, 3) == pytest.approx(
        bk.cost, abs=SEARCH["nlp_abs"])
    # Def. 3 fails: a gain sequence beats the FSE under b* from x0 (re-checked by numpy).
    truth = so.simulate_belief_update(p.game, p.x0, "feedback", None, None, 3)
    assert mk.fse_cost == pytest.approx(truth.leader_cost, rel=1e-12)
    assert not mk.markov_perfect and mk.miss > 1.0
    assert _numpy_fb_cost(p.game, p.x0, mk.gains.K_first, None, 3) == pytest.approx(
        mk.best_cost, abs=SEARCH["nlp_abs"])
    # x0' Q^L x0 is a lower bound of every FB play: the NLP cannot beat it.
    assert mk.best_cost >= float(p.x0 @ p.game.leader.Q @ p.x0) - SEARCH["nlp_abs"]


# --------------------------------------------------------------------------
# Inverse construction
# --------------------------------------------------------------------------

@pytest.mark.casadi
@pytest.mark.parametrize("info,name", [("open_loop", "appendix_b"), ("feedback", "appendix_c")])
def test_inverse_recovers_a_reachable_target(info: str, name: str) -> None:
    s = _search()
    p = get(name)
    fam = s.DiagonalFamily(p.game.follower)
    if info == "open_loop":
        target = np.einsum("tmn,n->tm", lqolse.olse_maps(p.game, p.alternative).L, p.x0)
    else:
        target = fse_gains(p.game, p.alternative)[0]
    inv = s.inverse_belief(p.game, p.x0, info, target, fam, seed=0)
    assert inv.relative_residual <= SEARCH["inverse_rel"]
    np.testing.assert_allclose(inv.reproduced, target, rtol=1e-5, atol=1e-8)


@pytest.mark.casadi
def test_inverse_of_bound_plan_reports_residual(app_b_result) -> None:
    p, res = app_b_result
    inv = res.inverse
    assert inv is not None and res.lower_bound is not None
    got = np.einsum("tmn,n->tm", lqolse.olse_maps(p.game, inv.belief).L, p.x0)
    assert inv.residual == pytest.approx(float(np.linalg.norm(got - res.lower_bound.plan)),
                                         rel=1e-9)
    # No belief does better than the least-squares optimum's start (the truth).
    truth_plan = np.einsum("tmn,n->tm", lqolse.olse_maps(p.game).L, p.x0)
    assert inv.residual <= np.linalg.norm(truth_plan - res.lower_bound.plan) + 1e-12


# --------------------------------------------------------------------------
# Errors and the CLI
# --------------------------------------------------------------------------

@pytest.mark.casadi
def test_bad_arguments_raise_named_errors() -> None:
    s = _search()
    p = get("appendix_b")
    with pytest.raises(so.GameError, match="tau"):
        s.search(p.game, p.x0, "open_loop", 0)
    with pytest.raises(so.GameError, match="family"):
        s.search(p.game, p.x0, "open_loop", 3, "spectral")
    with pytest.raises(so.GameError, match="gradient"):
        s.search(p.game, p.x0, "open_loop", 3, gradient="magic")
    with pytest.raises(so.GameError, match="models"):
        s.search(p.game, p.x0, "open_loop", 3, "finite")
    with pytest.raises(so.GameError, match="target"):
        s.inverse_belief(p.game, p.x0, "open_loop", np.zeros((9, 1)), s.DiagonalFamily(
            p.game.follower))


@pytest.mark.casadi
@pytest.mark.parametrize("argv,target,has_bound", [
    (["appendix_b", "--info", "open_loop", "--tau", "3"], APP_B_TARGET, True),
    (["appendix_c", "--info", "feedback", "--tau", "3"], APP_C_TARGET, False),
])
def test_cli_json(argv: list[str], target: float, has_bound: bool,
                  capsys: pytest.CaptureFixture[str]) -> None:
    from stackopt.cli import main

    assert main(["search", *argv, "--json"]) == 0
    out = capsys.readouterr().out
    data = json.loads(out)  # exactly one JSON object on stdout
    for key in ("true_cost", "best_cost", "lower_bound", "improvement_pct", "b1", "b2"):
        assert key in data
    assert data["best_cost"] <= target
    assert (data["lower_bound"] is not None) == has_bound
    for b in ("b1", "b2"):
        assert set(data[b]) >= {"Q", "R"}
    assert data["certificate"]["passed"]


def _problem_file(folder: Path, *body: str) -> Path:
    """A user problem file: the imports, then ``def problem():`` with ``body`` as its lines."""
    path = folder / "user_problem.py"
    head = ["import stackopt as so", "from stackopt.games.convex import ConvexGame",
            "from stackopt.problems import Problem, get", "def problem():"]
    path.write_text("\n".join(head + [f"    {line}" for line in body]) + "\n")
    return path


def test_cli_table_and_problem_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from stackopt.cli import main

    path = _problem_file(
        tmp_path, "g = so.LQGame(1.1, 1, 0.5, so.QuadraticCost(2, 1), so.QuadraticCost(1, 3), 4)",
        "return Problem('mine', g, [2.0], 'open_loop', 2, so.QuadraticCost(4, 1))")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert main(["search", str(path), "--info", "open_loop", "--tau", "2",
                     "--family", "finite"]) == 0
    out = capsys.readouterr().out
    assert "true pair" in out and "lower bound" in out and "certificate" in out


# --------------------------------------------------------------------------
# Convex games (OL) through the casadi backend
# --------------------------------------------------------------------------

@pytest.mark.casadi
@pytest.mark.qp
def test_convex_search_with_leader_bounds_is_certified_by_qp() -> None:
    from stackopt.games.convex import ConvexGame

    p = get("appendix_b")
    game = ConvexGame.from_lq(p.game, leader=dict(u_lower=[-3.0], u_upper=[3.0]))
    s = _search()
    res = s.search_convex(game, p.x0, 3, "diagonal", n_starts=2, maxiter=15)
    assert res.certificate.passed and "qp" in res.certificate.second_path
    # The truth is evaluated, so the search never does worse; re-check the pair's cost.
    sim = so.simulate_belief_update(game, p.x0, "open_loop", game.follower.with_quadratic(res.b1),
                                    game.follower.with_quadratic(res.b2), 3, backend="qp")
    assert sim.leader_cost == pytest.approx(res.best_cost, rel=1e-7)
    assert res.best_cost <= res.true_cost
    paper = so.simulate_belief_update(game, p.x0, "open_loop",
                                      game.follower.with_quadratic(p.alternative),
                                      game.follower.with_quadratic(p.alternative), 3,
                                      backend="qp").leader_cost
    assert res.best_cost <= paper


@pytest.mark.casadi
@pytest.mark.qp
def test_convex_search_of_an_lq_game_matches_the_lq_search(app_b_result) -> None:
    from stackopt.games.convex import ConvexGame

    p, lq_res = app_b_result
    res = _search().search_convex(ConvexGame.from_lq(p.game), p.x0, 3, "diagonal", n_starts=1,
                                  maxiter=20)
    assert res.true_cost == pytest.approx(lq_res.true_cost, rel=1e-9)
    assert res.best_cost == pytest.approx(lq_res.best_cost, rel=1e-6)


@pytest.mark.casadi
def test_convex_finite_search_with_constrained_follower() -> None:
    """A belief with input bounds is an MPCC: no independent QP path, the status says so."""
    from stackopt.games.convex import ConvexGame

    p = get("appendix_b")
    game = ConvexGame.from_lq(p.game, follower=dict(u_lower=[-5.0], u_upper=[5.0]))
    models = {"truth": p.game.follower, "alt": p.alternative}
    with pytest.warns(RuntimeWarning, match="certificate did not pass"):
        res = _search().search_convex(game, p.x0, 3, "finite", models=models)
    table = {}
    for i, j in itertools.product(range(2), repeat=2):
        b = [game.follower.with_quadratic(models[k]) for k in models]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            table[i, j] = so.simulate_belief_update(game, p.x0, "open_loop", b[i], b[j], 3,
                                                    backend="casadi").leader_cost
    assert (res.theta1, res.theta2) == min(table, key=table.get)
    assert not res.certificate.passed and res.status == so.Status.OPTIMAL_INACCURATE


@pytest.mark.casadi
@pytest.mark.qp
def test_cli_convex_problem_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from stackopt.cli import main

    path = _problem_file(
        tmp_path, "p = get('appendix_b')",
        "g = ConvexGame.from_lq(p.game, leader=dict(u_lower=[-3.0], u_upper=[3.0]))",
        "return Problem('cvx', g, p.x0, 'open_loop', 3, p.alternative)")
    assert main(["search", str(path), "--info", "open_loop", "--tau", "3", "--family", "finite",
                 "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["certificate"]["passed"] and data["lower_bound"] is None
    assert data["best_cost"] <= data["true_cost"]
    # feedback: the ilq backend, certified by the replay of the realized controls
    fb = _problem_file(tmp_path, "p = get('appendix_c')", "g = ConvexGame.from_lq(p.game)",
                       "return Problem('cvx_fb', g, p.x0, 'feedback', 3, p.alternative)")
    assert main(["search", str(fb), "--info", "feedback", "--tau", "3", "--family", "finite",
                 "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["info"] == "feedback" and data["certificate"]["passed"]
    assert data["best_cost"] <= data["true_cost"] and data["lower_bound"] is None


def test_cli_rejects_bad_tau_before_the_progress_bar(capsys: pytest.CaptureFixture[str]) -> None:
    from stackopt.cli import main

    assert main(["search", "appendix_b", "--info", "open_loop", "--tau", "0"]) == 2
    err = capsys.readouterr().err
    assert "tau must be an integer in 1..5" in err
    assert "search appendix_b" not in err  # the bar's label: it never started
    assert len(err.strip().splitlines()) == 1


def test_matrices_print_on_one_line() -> None:
    from stackopt.search.report import _fmt_matrix

    s = _search()
    assert s.format_cost(so.QuadraticCost(2.5, 1.0)) == "Q=2.5, R=1"
    assert _fmt_matrix(np.diag([1.0, 2.0, 0.5])) == "diag(1, 2, 0.5)"
    full = np.array([[2.0, 0.5], [0.5, 1.25]])
    text = _fmt_matrix(full)
    assert "\n" not in text and np.array_equal(np.array(json.loads(text)), full)
    p = get("collision_avoidance")
    res = s.search(p.game, p.x0, "open_loop", 1, "finite", models={"truth": p.game.follower},
                   bounds=False)
    table = s.format_table(res)
    b1 = [line for line in table.splitlines() if line.lstrip().startswith("b1 ")]
    assert len(b1) == 1 and "Q=" in b1[0] and "R=" in b1[0]
    # Every line of the table is a key and a value: nothing wrapped onto its own line.
    keys = ("search:", "true pair", "best pair", "J_0", "b1", "b2", "improvement", "pairs",
            "parameters", "certificate", "note")
    assert all(line.lstrip().startswith(keys) for line in table.splitlines())


@pytest.mark.casadi
def test_best_pair_on_the_box_is_flagged(capsys: pytest.CaptureFixture[str]) -> None:
    import casadi as ca

    s = _search()
    p = get("appendix_b")
    # A narrow box around the truth: the paper's b' (Q^F = 2, vs 1) lies outside it.
    fam = s.ParametricFamily(2, lambda th: (ca.exp(th[0]), ca.exp(th[1])),
                             lower=[-0.05, -0.05], upper=[0.05, 0.05])
    res = s.search(p.game, p.x0, "open_loop", 3, fam, n_starts=2, bounds=False)
    assert res.at_bounds > 0
    assert any("search box" in note for note in res.notes)
    assert any("search box" in note for note in res.to_dict()["notes"])
    assert "a wider box may go lower" in s.format_table(res)


@pytest.mark.casadi
def test_uninformative_inverse_is_said_in_words(app_b_result) -> None:
    import dataclasses

    p, res = app_b_result
    s = _search()
    inv = res.inverse
    assert inv is not None
    flat = dataclasses.replace(inv, relative_residual=1.0)
    assert flat.uninformative
    assert not dataclasses.replace(inv, relative_residual=1e-3).uninformative
    table = s.format_table(dataclasses.replace(res, inverse=flat))
    assert "uninformative" in table and "relative 1.000e+00" not in table
    assert s.format_table(res).count("uninformative") == int(inv.uninformative)
