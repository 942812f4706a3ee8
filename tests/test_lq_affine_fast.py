"""The iterated-LQ step's one-follower recursion against the library's reference FSE loop.

:func:`stackopt.lq.affine.one_follower_fse` is :func:`stackopt.lq.affine.fse_affine`'s
recursion in fewer array operations (the follower's reaction solved in one piece, its
split after the loop, the values as one block form); the second code path here is
:func:`~stackopt.lq.affine.fse_affine` itself, whose numbers these tests do not touch.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from stackopt.lq import affine as lqaffine
from stackopt.lq.affine import one_follower_fse

FIELDS = ("K_leader", "k_leader", "K_follower", "D_state", "D_leader", "k_follower",
          "S_leader", "s_leader", "S_follower", "s_follower", "P_state", "P_leader")
#: Rounding of two orders of the same products, on well-scaled data (n <= 12, T <= 40).
AGREE = 1e-11


def _psd(rng: np.random.Generator, k: int) -> Any:
    M = rng.standard_normal((k, k))
    return M @ M.T / k


def approximation(seed: int, n: int, mL: int, mF: int, T: int,
                  radius: float) -> lqaffine.LQApproximation:
    """Time-varying affine dynamics, full PSD stage Hessians with cross terms, offsets."""
    rng = np.random.default_rng(seed)
    N = n + mL + mF
    A = rng.standard_normal((T, n, n))
    for t in range(T):
        A[t] *= radius / max(np.max(np.abs(np.linalg.eigvals(A[t]))), 1e-9)

    def model(own: slice) -> lqaffine.QuadraticModel:
        H = np.stack([0.3 * _psd(rng, N) for _ in range(T)])
        H[:, own, own] += np.eye(own.stop - own.start)
        return lqaffine.QuadraticModel(H, rng.standard_normal((T, N)), _psd(rng, n),
                                       rng.standard_normal(n))

    follower = model(slice(n + mL, N))
    return lqaffine.LQApproximation(A, rng.standard_normal((T, n, mL)),
                                    rng.standard_normal((T, n, mF)),
                                    rng.standard_normal((T, n)), model(slice(n, n + mL)),
                                    follower)


def rel(a: Any, b: Any) -> float:
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


CASES = [(0, 2, 1, 1, 6, 0.9), (1, 4, 2, 2, 12, 1.3), (2, 12, 2, 2, 20, 1.0),
         (3, 3, 1, 2, 40, 1.1), (4, 5, 3, 1, 8, 2.0)]


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("regularization", [0.0, 0.5])
def test_one_follower_recursion_is_the_reference_fse(case: tuple[Any, ...],
                                                     regularization: float) -> None:
    """Every policy and value of the one-follower recursion is fse_affine's to rounding,
    the leader optimizing and the follower's response to a given leader policy."""
    approx = approximation(*case)
    ref = lqaffine.fse_affine(approx, regularization=regularization)
    fast = one_follower_fse(approx, None, None, regularization)
    assert fast is not None
    for name in FIELDS:
        assert rel(getattr(fast, name), getattr(ref, name)) <= AGREE, name
    rng = np.random.default_rng(case[0])
    K = ref.K_leader + 0.1 * rng.standard_normal(ref.K_leader.shape)
    k = rng.standard_normal(ref.k_leader.shape)
    ref = lqaffine.fse_affine(approx, K_leader=K, k_leader=k, regularization=regularization)
    fast = one_follower_fse(approx, K, k, regularization)
    assert fast is not None
    for name in FIELDS:
        assert rel(getattr(fast, name), getattr(ref, name)) <= AGREE, name
    assert fast.S_followers[0] is fast.S_follower and fast.rcond is None


def test_one_follower_recursion_refuses_what_the_reference_refuses() -> None:
    """A stage that is not strictly convex, or data that are not finite: None, where
    fse_affine raises (the iteration then calls it for the error)."""
    approx = approximation(1, 4, 2, 2, 12, 1.3)
    H = approx.follower.H.copy()
    H[5, 6:, 6:] -= 50 * np.eye(2)    # the follower's own block at t = 5: indefinite
    bad = lqaffine.LQApproximation(approx.A, approx.B_leader, approx.B_follower, approx.c,
                                   approx.leader,
                                   lqaffine.QuadraticModel(H, approx.follower.g,
                                                           approx.follower.H_terminal,
                                                           approx.follower.g_terminal))
    assert one_follower_fse(bad, None, None, 0.0) is None
    with pytest.raises(lqaffine.NotConvexError) as err:
        lqaffine.fse_affine(bad)
    assert (err.value.who, err.value.t) == ("follower", 5)
    c = approx.c.copy()
    c[3, 0] = np.inf
    inf = lqaffine.LQApproximation(approx.A, approx.B_leader, approx.B_follower, c,
                                   approx.leader, approx.follower)
    with np.errstate(all="ignore"):
        assert one_follower_fse(inf, None, None, 0.0) is None
        with pytest.raises(lqaffine.NotConvexError):
            lqaffine.fse_affine(inf)
