"""The two-driver collision problem: dynamics, PSD costs, unique Nash responses."""

from __future__ import annotations

import numpy as np
import pytest
from stackopt.problems import collision_two_drivers as c2
from stackopt.problems import get
from tolerances import TWO_DRIVERS

import stackopt as so
from stackopt.lq.reference import followers_fse_reference

D = np.array([[1.0, 1.0], [0.0, 1.0]])


def test_dynamics_are_three_double_integrators_and_decaying_references() -> None:
    A, BL, Bs = c2.dynamics(0.3)
    expected = np.zeros((12, 12))
    for i in range(3):
        expected[2 * i:2 * i + 2, 2 * i:2 * i + 2] = D
    expected[6:, 6:] = 0.3 * np.eye(6)
    np.testing.assert_array_equal(A, expected)
    for B, block in zip([BL, *Bs], range(3)):
        col = np.zeros(12)
        col[2 * block:2 * block + 2] = [0.5, 1.0]
        np.testing.assert_array_equal(B.ravel(), col)
    with pytest.raises(so.GameError, match="sigma must be in"):
        c2.dynamics(0.0)


def _minimum_eigenvalue(M: np.ndarray) -> float:
    return float(np.linalg.eigvalsh(0.5 * (M + M.T))[0])


def test_every_cost_matrix_is_psd_and_symmetric() -> None:
    costs = [c2.leader_cost()] + [m for j in (1, 2) for m in c2.driver_models(j).values()]
    for cost in costs:
        for M in (cost.Q, cost.Q_terminal):
            np.testing.assert_array_equal(M, M.T)
            assert _minimum_eigenvalue(M) >= -TWO_DRIVERS["psd_abs"]
        assert _minimum_eigenvalue(np.atleast_2d(cost.R)) > 0


def test_driver_costs_expand_to_the_documented_quadratic_forms() -> None:
    # x' Q x against the terms written out by hand, at a random state
    rng = np.random.default_rng(3)
    x = rng.normal(size=12)
    xL, x1, x2, r1 = x[0:2], x[2:4], x[4:6], x[8:10]
    W = np.diag([1.0, 0.1])
    CD, beta, dD = c2.C_DRIVERS, c2.BETA, c2.DELTA_DRIVERS
    apart = 2 * x1 @ CD @ x2 + beta * x2 @ x2 + x1 @ (CD @ CD / beta + dD) @ x1
    track = (x1 - xL) @ W @ (x1 - xL)
    own = (x1 - r1) @ W @ (x1 - r1)
    tol = TWO_DRIVERS["cost_by_hand_rel"]
    assert x @ c2.driver_cost(1, "T").Q @ x == pytest.approx(track + apart, rel=tol)
    assert x @ c2.driver_cost(1, "I").Q @ x == pytest.approx(own + apart, rel=tol)
    CF, alpha, dF = np.diag([0.6, 0.1]), 0.6, np.diag([0.02, 0.005])
    avoid = own + alpha * xL @ xL + 2 * xL @ CF @ x1 + x1 @ (CF @ CF / alpha + dF) @ x1
    assert x @ c2.driver_cost(1, "A").Q @ x == pytest.approx(avoid + apart, rel=tol)
    # driver 2: the same with the drivers' roles swapped
    r2 = x[10:12]
    apart2 = 2 * x2 @ CD @ x1 + beta * x1 @ x1 + x2 @ (CD @ CD / beta + dD) @ x2
    assert x @ c2.driver_cost(2, "I").Q @ x == pytest.approx(
        (x2 - r2) @ W @ (x2 - r2) + apart2, rel=tol)
    # the leader: track r^L, same-side penalty towards both drivers
    rL, CL, eps, dL = x[6:8], np.diag([0.8, 0.2]), 0.8, np.diag([0.1, 0.025])
    leader = ((xL - rL) @ W @ (xL - rL) + sum(2 * xL @ CL @ xj + eps * xj @ xj for xj in (x1, x2))
              + xL @ (2 * CL @ CL / eps + dL) @ xL)
    assert x @ c2.leader_cost().Q @ x == pytest.approx(leader, rel=tol)


def _condensed_nash_matrix(game: so.LQGame) -> np.ndarray:
    r"""The followers' OL Nash conditions in their stacked controls, from prediction matrices.

    :math:`x = \Phi x_0 + \Gamma_L u^L + \sum_i \Gamma_i u^i`; follower j's
    stationarity :math:`(\Gamma_j^\top \bar Q_j \Gamma_i + \delta_{ji} \bar R_j)_{i}`
    stacked over j: unique Nash response iff this matrix is nonsingular.
    """
    T, n = game.horizon, game.n
    powers = [np.linalg.matrix_power(game.A, t) for t in range(T + 1)]

    def gamma(B: np.ndarray) -> np.ndarray:
        m = B.shape[1]
        G = np.zeros(((T + 1) * n, T * m))
        for t in range(1, T + 1):
            for s in range(t):
                G[t * n:(t + 1) * n, s * m:(s + 1) * m] = powers[t - 1 - s] @ B
        return G

    Gs = [gamma(B) for B in game.B_followers]
    rows = []
    for j, cost in enumerate(game.followers):
        Qbar = np.kron(np.eye(T + 1), cost.Q)
        Qbar[T * n:, T * n:] = cost.Q_terminal
        Rbar = np.kron(np.eye(T), np.atleast_2d(cost.R))
        rows.append(np.hstack([Gs[j].T @ Qbar @ Gi + (Rbar if i == j else 0.0)
                               for i, Gi in enumerate(Gs)]))
    return np.vstack(rows)


@pytest.mark.parametrize("truth", c2.belief_pairs())
def test_the_drivers_nash_response_is_unique(truth: tuple[str, str]) -> None:
    game = c2.game(0.7, truth)
    assert np.linalg.cond(_condensed_nash_matrix(game)) < TWO_DRIVERS["nash_cond_max"]
    # FB: every stage's Nash among the drivers is unique (the reference's dense vec-form
    # stage solve raises on a singular system and would give non-finite gains)
    _, KF = followers_fse_reference(game)
    assert np.all(np.isfinite(KF))
    for info in ("open_loop", "feedback"):
        assert so.solve(game, np.ones(12), info=info).status.ok


def test_the_drivers_interact_so_their_responses_are_coupled() -> None:
    # driver 1's cost depends on driver 2's state: the condensed Nash matrix has a
    # nonzero off-diagonal block (without it each driver would just best-respond alone)
    M = _condensed_nash_matrix(c2.game(0.5, ("A", "A")))
    half = M.shape[0] // 2
    assert np.abs(M[:half, half:]).max() > 1e-3


def test_registered_problem_and_bad_arguments() -> None:
    prob = get("collision_two_drivers")
    assert prob.game.n_followers == 2 and prob.x0.shape == (12,)
    assert len(c2.belief_pairs()) == 9
    assert [b.Q.tolist() for b in c2.beliefs(("T", "A"))] == [
        c2.driver_cost(1, "T").Q.tolist(), c2.driver_cost(2, "A").Q.tolist()]
    for bad in ("AA", ("A",), ("A", "X")):
        with pytest.raises(so.GameError, match="truth must be a pair of intentions"):
            c2.game(0.5, bad)  # type: ignore[arg-type]
    with pytest.raises(so.GameError, match="driver j must be 1 or 2"):
        c2.driver_cost(True, "A")  # type: ignore[arg-type]
    with pytest.raises(so.GameError, match="driver model must be one of"):
        c2.driver_cost(1, "X")
