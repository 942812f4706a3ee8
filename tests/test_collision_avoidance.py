"""The Sec. V collision-avoidance game: dynamics, block patterns, sign conditions, PSD."""

from __future__ import annotations

import numpy as np
import pytest
from stackopt.problems import collision_avoidance as ca
from stackopt.problems import get

import stackopt as so

# Index blocks of x = [x^L, x^F, r^L, r^F] (NOTES.md), each 2 wide.
XL, XF, RL, RF = (slice(0, 2), slice(2, 4), slice(4, 6), slice(6, 8))
BLOCKS = {"xL": XL, "xF": XF, "rL": RL, "rF": RF}


def eig(M: np.ndarray) -> np.ndarray:
    return np.linalg.eigvalsh(0.5 * (M + M.T))


def assert_psd(M: np.ndarray) -> None:
    assert eig(M)[0] >= -1e-12 * max(1.0, np.abs(M).max())


def assert_pd(M: np.ndarray) -> None:
    assert eig(M)[0] > 0


def assert_nd(M: np.ndarray) -> None:
    assert eig(M)[-1] < 0


def assert_zero_except(M: np.ndarray, nonzero: set[tuple[str, str]]) -> None:
    for a, ia in BLOCKS.items():
        for b, ib in BLOCKS.items():
            if (a, b) not in nonzero and (b, a) not in nonzero:
                assert np.all(M[ia, ib] == 0), f"block ({a}, {b}) should be zero"


@pytest.mark.parametrize("sigma", [1e-6, 0.3, 1.0])
def test_dynamics_blocks(sigma: float) -> None:
    A, BL, BF = ca.dynamics(sigma)
    D = np.array([[1.0, 1.0], [0.0, 1.0]])
    expected = np.zeros((8, 8))
    expected[XL, XL] = D
    expected[XF, XF] = D
    expected[RL, RL] = sigma * np.eye(2)
    expected[RF, RF] = sigma * np.eye(2)
    np.testing.assert_array_equal(A, expected)
    np.testing.assert_array_equal(BL.ravel(), [0.5, 1, 0, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(BF.ravel(), [0, 0, 0.5, 1, 0, 0, 0, 0])


@pytest.mark.parametrize("sigma", [0.0, -0.1, 1.5, float("nan")])
def test_bad_sigma(sigma: float) -> None:
    with pytest.raises(so.GameError, match="sigma must be in"):
        ca.dynamics(sigma)


def test_leader_pattern_and_signs() -> None:
    L = ca.leader_cost()
    Q = L.Q
    assert_zero_except(Q, {("xL", "xL"), ("xL", "xF"), ("xL", "rL"), ("xF", "xF"),
                           ("rL", "rL")})
    assert_pd(Q[XL, XF])                                  # Q^{L2} > 0
    assert_nd(Q[XL, RL])                                  # Q^{L3} < 0
    eps = Q[2, 2]
    assert eps > 0
    np.testing.assert_array_equal(Q[XF, XF], eps * np.eye(2))   # eps I
    assert_psd(Q)
    assert_psd(L.Q_terminal)
    assert_pd(L.R)


def test_follower_patterns_and_signs() -> None:
    models = ca.follower_models()
    assert tuple(models) == ("T", "I", "A")
    QT, QI, QA = (models[k].Q for k in "TIA")
    assert_zero_except(QT, {("xL", "xL"), ("xL", "xF"), ("xF", "xF")})
    assert_nd(QT[XL, XF])                                 # Q^{F3}(T) < 0
    assert_zero_except(QI, {("xF", "xF"), ("xF", "rF"), ("rF", "rF")})
    assert_nd(QI[XF, RF])                                 # Q^{F4}(I) < 0
    assert_zero_except(QA, {("xL", "xL"), ("xL", "xF"), ("xF", "xF"), ("xF", "rF"),
                            ("rF", "rF")})
    assert_nd(QA[XF, RF])                                 # Q^{F4}(A) < 0
    alpha = QA[0, 0]
    assert alpha > 0
    np.testing.assert_array_equal(QA[XL, XL], alpha * np.eye(2))  # alpha I
    for m in models.values():
        assert_psd(m.Q)
        assert_psd(m.Q_terminal)
        assert_pd(m.R)


def test_block_dicts_match_matrices() -> None:
    b = ca.leader_blocks()
    Q = ca.leader_cost().Q
    np.testing.assert_array_equal(Q[XL, XL], b["Q_L1"])
    np.testing.assert_array_equal(Q[XL, XF], b["Q_L2"])
    np.testing.assert_array_equal(Q[XL, RL], b["Q_L3"])
    np.testing.assert_array_equal(Q[RL, RL], b["Q_L4"])
    fa = ca.follower_blocks("A")
    QA = ca.follower_cost("A").Q
    np.testing.assert_array_equal(QA[XL, XF], fa["Q_F3"])
    np.testing.assert_array_equal(QA[XF, RF], fa["Q_F4"])
    with pytest.raises(so.GameError, match="follower model must be one of"):
        ca.follower_blocks("X")


def test_intentions_mean_what_they_say() -> None:
    # Independent reading of the patterns: T penalizes x^F - x^L, I penalizes x^F - r^F
    # (so it ignores x^L), and the leader's own cost rises with its reference error.
    rng = np.random.default_rng(3)
    models = ca.follower_models()
    x = rng.normal(size=8)
    same = x.copy()
    same[XF] = same[XL]
    assert same @ models["T"].Q @ same == pytest.approx(0.0, abs=1e-12)
    moved = x.copy()
    moved[XL] += 5.0
    assert moved @ models["I"].Q @ moved == pytest.approx(x @ models["I"].Q @ x, rel=1e-12)
    on_ref = np.zeros(8)
    on_ref[RF] = on_ref[XF] = [1.0, 0.5]
    assert on_ref @ models["I"].Q @ on_ref == pytest.approx(0.0, abs=1e-12)


def test_registered_problem() -> None:
    prob = get("collision_avoidance")
    assert isinstance(prob.game, so.LQGame)
    assert prob.game.n == 8 and prob.game.horizon == 20
    assert set(prob.extras["models"]) == {"T", "I", "A"}
    assert prob.extras["leader"].Q.shape == (8, 8)
    res = so.solve(prob.game, prob.x0, info=prob.info)
    assert res.status.ok and np.isfinite(res.leader_cost)
    other = ca.problem(sigma=0.9, truth="T")
    np.testing.assert_array_equal(other.game.follower.Q, ca.follower_cost("T").Q)
    assert other.game.A[4, 4] == 0.9
