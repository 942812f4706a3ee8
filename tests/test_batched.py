"""The Monte Carlo kernel's input helpers (stackopt.batched): lq.ops.control_input's numbers."""

from __future__ import annotations

import numpy as np
import pytest

from stackopt import batched
from stackopt.lq.ops import control_input

RNG = np.random.default_rng(21)


def bits(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a).view(np.int64)


# B^L of the paper's study (two nonzeros in one column), a B with two nonzeros in a row
# (terms added in column order), and one with more nonzeros than the sums take.
SPARSE = [np.array([[0.5], [1.0], [0.0], [0.0]]),
          np.array([[0.0, 0.0], [0.3, -1.7], [0.0, 2.0]])]
DENSE = RNG.standard_normal((5, 4))


@pytest.mark.parametrize("B", SPARSE)
def test_apply_input_is_control_input_bit_for_bit(B: np.ndarray) -> None:
    U = RNG.standard_normal((6, 3, B.shape[1], 7))
    S = batched.sparse_input(B)
    assert S.rows is not None
    np.testing.assert_array_equal(bits(batched.apply_input(S, U)), bits(control_input(B, U)))
    # and it is B U (an independent product, to rounding)
    np.testing.assert_allclose(batched.apply_input(S, U), np.einsum("ij,...jk->...ik", B, U),
                               rtol=1e-14, atol=1e-14)


@pytest.mark.parametrize("B", SPARSE)
def test_add_input_adds_only_the_nonzero_rows(B: np.ndarray) -> None:
    U = RNG.standard_normal((4, B.shape[1], 5))
    target = RNG.standard_normal((4, B.shape[0], 5))
    expected = target + control_input(B, U)
    zero_rows = ~np.any(B != 0, axis=1)
    before = target[:, zero_rows].copy()
    out = batched.add_input(target, batched.sparse_input(B), U)
    assert out is target                      # in place
    np.testing.assert_array_equal(bits(out), bits(expected))
    np.testing.assert_array_equal(bits(out[:, zero_rows]), bits(before))


def test_dense_input_is_a_product() -> None:
    assert np.count_nonzero(DENSE) > batched.SPARSE_TERMS
    S = batched.sparse_input(DENSE)
    assert S.rows is None
    U = RNG.standard_normal((3, 4, 2))
    np.testing.assert_array_equal(bits(batched.apply_input(S, U)), bits(control_input(DENSE, U)))
    target = np.ones((3, 5, 2))
    np.testing.assert_allclose(batched.add_input(target, S, U),
                               1.0 + np.einsum("ij,...jk->...ik", DENSE, U), rtol=1e-13)
