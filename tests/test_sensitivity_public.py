"""stackopt.sensitivity and stackopt.fit_follower on LQ games, against finite differences of solve.

The expected derivatives are central differences of :func:`stackopt.solve` on
perturbed games (Richardson-extrapolated, a code path sharing no numerics
with the forward-mode derivatives); the fits recover parameters that drew
the plays.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest
from strategies import _pd, _psd

import stackopt as so
from stackopt.sensitivity.parameters import lq_parameters, with_values

SYM = ("Q", "R", "Q_terminal")


def pd_cost(rng: np.random.Generator, n: int, m: int, affine: bool) -> so.QuadraticCost:
    """A cost strictly inside the convex set (Q, Q_T positive definite): FD steps stay valid."""
    extra = {}
    if affine:
        extra = {"S": 0.1 * rng.standard_normal((n, m)), "q": rng.standard_normal(n),
                 "r": rng.standard_normal(m), "q_terminal": rng.standard_normal(n)}
    return so.QuadraticCost(_psd(rng, n, n) + np.eye(n), _pd(rng, m) + np.eye(m),
                            Q_terminal=_psd(rng, n, n) + np.eye(n), **extra)


def make_game(seed: int, n: int, k: int | None, T: int, radius: float, affine: bool):
    """A random game (k followers, or the two-player game for None), a belief != truth, x0."""
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((n, n))
    A *= radius / np.max(np.abs(np.linalg.eigvals(A)))
    if k is None:
        ms = [int(rng.integers(1, 3))]
    else:
        ms = [int(rng.integers(1, 3)) for _ in range(k)]
    plain = affine and k is None
    BF = [rng.standard_normal((n, m)) for m in ms]
    truths = [pd_cost(rng, n, m, plain) for m in ms]
    models = [pd_cost(rng, n, m, plain) for m in ms]
    leader = pd_cost(rng, n, 1, plain)
    if k is None:
        game = so.LQGame(A, rng.standard_normal((n, 1)), BF[0], leader, truths[0], T)
        return game, models[0], rng.standard_normal(n)
    return so.LQGame(A, rng.standard_normal((n, 1)), BF, leader, truths, T), models, \
        rng.standard_normal(n)


def outputs(r: so.Result) -> dict[str, np.ndarray]:
    keys = ["x", "u_leader", "u_follower", "leader_cost", "follower_cost"]
    if r.info == "feedback":
        keys += ["K_leader", "K_follower"]
    out = {}
    for key in keys:
        value = getattr(r, key)
        out[key] = [np.asarray(v, float) for v in value] if isinstance(value, list) \
            else np.asarray(value, float)
    return out


def fd(game, x0, info, belief, name, value, idx, h):
    """Central difference of solve's outputs in entry idx (a symmetric pair moved together)."""
    def at(step):
        w = np.array(value, float)
        w[idx] += step
        pair = name.rsplit(".", 1)[-1] in SYM and "." in name and idx[0] != idx[1]
        if pair:
            w[idx[::-1]] += step
        g, x, b = with_values(game, x0, belief, {name: w})
        with warnings.catch_warnings():
            warnings.simplefilter("error", so.StackoptWarning)
            r = so.solve(g, x, info, backend="lq", belief=b)
        assert r.status is so.Status.OPTIMAL
        return outputs(r), 2.0 if pair else 1.0

    def diff(step):
        (plus, scale), (minus, _) = at(step), at(-step)
        return {k: ([(a - b) / (2 * step * scale) for a, b in zip(plus[k], minus[k])]
                    if isinstance(plus[k], list) else (plus[k] - minus[k]) / (2 * step * scale))
                for k in plus}

    big, small = diff(2 * h), diff(h)
    return {k: ([(4 * s - b) / 3 for s, b in zip(small[k], big[k])]
                if isinstance(small[k], list) else (4 * small[k] - big[k]) / 3) for k in small}


def compare(result, derivative, game, x0, belief, name, value):
    scale = max(1.0, float(np.max(np.abs(value))))
    worst = 0.0
    for idx in np.ndindex(*np.shape(value)):
        expected = fd(game, x0, result.info, belief, name, value, idx, 1e-4 * scale)
        for key, e in expected.items():
            got = derivative[key]
            pairs = zip(got, e) if isinstance(e, list) else [(got, e)]
            for g, ex in pairs:
                g = np.asarray(g)[(Ellipsis,) + idx]
                err = np.max(np.abs(g - ex), initial=0.0) / max(1.0, np.max(np.abs(ex),
                                                                              initial=0.0))
                worst = max(worst, float(err))
    return worst


CASES = [  # (seed, n, k, T, radius, affine)
    (1, 2, None, 6, 0.9, False),
    (2, 2, None, 6, 3.5, False),
    (3, 3, None, 5, 1.8, True),
    (4, 2, None, 8, 3.5, True),
    (5, 2, 2, 5, 1.5, False),
    (6, 2, 2, 4, 3.5, False),
]


@pytest.mark.parametrize("info", ["open_loop", "feedback"])
@pytest.mark.parametrize("case", CASES)
def test_every_parameter_against_finite_differences(case, info):
    game, belief, x0 = make_game(*case)
    result = so.solve(game, x0, info, backend="lq", belief=belief)
    assert result.status is so.Status.OPTIMAL
    names = so.parameter_names(result)
    derivative = so.sensitivity(result, names)
    values = lq_parameters(game, x0, belief)
    for name in names:
        worst = compare(result, derivative[name], game, x0, belief, name, values[name])
        assert worst < 1e-6, (name, worst)


#: Long unstable open-loop horizons: the stage-wise sparse conditions form no power of A.
LONG_CASES = [  # (seed, n, k, T, radius, affine)
    (7, 2, None, 20, 3.5, False),
    (8, 3, None, 30, 2.0, True),
    (10, 2, None, 60, 1.2, True),
    (11, 3, 2, 40, 1.5, False),
    (12, 2, None, 40, 3.5, True),
]


@pytest.mark.parametrize("case", LONG_CASES)
def test_long_unstable_open_loop_against_finite_differences(case):
    game, belief, x0 = make_game(*case)
    result = so.solve(game, x0, "open_loop", backend="lq", belief=belief)
    assert result.status is so.Status.OPTIMAL
    names = ["A", "x0", "leader.Q"] + [name for name in so.parameter_names(result)
                                       if name.startswith(("B_follower", "belief.Q",
                                                           "belief[1].Q"))]
    derivative = so.sensitivity(result, names)
    values = lq_parameters(game, x0, belief)
    for name in names:
        worst = compare(result, derivative[name], game, x0, belief, name, values[name])
        assert worst < 1e-6, (name, worst)


#: Backends that solve the open-loop LQ games of CASES, besides lq (qp: a sequence of
#: followers too; casadi); feedback: ilq (one follower).
OTHER_BACKENDS = {"open_loop": ("casadi", "qp"), "feedback": ("ilq",)}


@pytest.mark.parametrize("info", ["open_loop", "feedback"])
@pytest.mark.parametrize("case", [CASES[0], CASES[1], CASES[4]])
def test_every_backend_s_result_has_the_same_derivative(case, info):
    """The derivative is the equilibrium's: another backend's result of it gives the same one."""
    game, belief, x0 = make_game(*case)
    reference = so.solve(game, x0, info, backend="lq", belief=belief)
    names = so.parameter_names(reference)
    expected = so.sensitivity(reference, names)
    for backend in OTHER_BACKENDS[info]:
        if backend not in so.available_backends() or not so.backends.get_backend(
                backend).accepts(game, info):
            continue
        other = so.solve(game, x0, info, backend=backend, belief=belief, tol=1e-10)
        assert other.status is so.Status.OPTIMAL, (backend, other.status)
        got = so.sensitivity(other, names)
        for name in names:
            for key, value in expected[name].items():
                for a, b in zip(*(v if isinstance(v, list) else [v]
                                  for v in (got[name][key], value))):
                    scale = max(1.0, float(np.max(np.abs(b), initial=0.0)))
                    assert np.max(np.abs(a - b), initial=0.0) <= 1e-6 * scale, \
                        (backend, name, key)


def test_shapes_and_symmetric_entries():
    game, belief, x0 = make_game(7, 3, None, 4, 1.2, False)
    r = so.solve(game, x0, "feedback", backend="lq", belief=belief)
    d = so.sensitivity(r, "follower.Q")
    assert d["x"].shape == (5, 3, 3, 3) and d["K_leader"].shape == (4, 1, 3, 3, 3)
    assert d["leader_cost"].shape == (3, 3)
    np.testing.assert_array_equal(d["x"], np.swapaxes(d["x"], -1, -2))
    # the truth alone: the leader's plan cannot depend on it
    assert np.max(np.abs(d["K_leader"])) == 0.0
    assert np.max(np.abs(so.sensitivity(r, "belief.Q")["K_leader"])) > 0.0


def test_without_belief_follower_moves_truth_and_model():
    game, _, x0 = make_game(8, 2, None, 5, 1.4, False)
    r = so.solve(game, x0, backend="lq")
    value = game.follower.R
    worst = compare(r, so.sensitivity(r, "follower.R"), game, x0, None, "follower.R", value)
    assert worst < 1e-6
    assert np.max(np.abs(so.sensitivity(r, "follower.R")["u_leader"])) > 0.0


def test_refusals_are_one_line_game_errors():
    game, belief, x0 = make_game(9, 2, None, 4, 1.0, False)
    r = so.solve(game, x0, backend="lq", belief=belief)
    with pytest.raises(so.GameError, match="did you mean 'follower.Q'") as err:
        so.sensitivity(r, "folower.Q")
    assert "\n" not in str(err.value)
    bare = dataclasses.replace(r, problem=None)
    with pytest.raises(so.GameError, match="no problem record"):
        so.sensitivity(bare, "A")
    other = dataclasses.replace(r, problem=dataclasses.replace(r.problem, game="not a game"))
    with pytest.raises(so.GameError, match="sensitivity differentiates results of an LQGame"):
        so.sensitivity(other, "A")
    moved = dataclasses.replace(r, u_leader=r.u_leader + 1e-3)
    with pytest.raises(so.GameError, match="differs from the result in u_leader"):
        so.sensitivity(moved, "A")
    failed = dataclasses.replace(r, status=so.Status.OPTIMAL_INACCURATE)
    with pytest.raises(so.GameError, match="optimal_inaccurate"):
        so.sensitivity(failed, "A")
    with pytest.raises(so.GameError, match="not unique"):
        so.sensitivity(dataclasses.replace(r, follower_unique=False), "A")


def plays(game, count, info="open_loop", seed=0, noise=0.0, rng=None):
    rng = np.random.default_rng(seed) if rng is None else rng
    out = []
    for _ in range(count):
        x0 = rng.standard_normal(game.n)
        x = so.solve(game, x0, info, backend="lq").x
        item = {"x0": x0, "x": x + noise * rng.standard_normal(x.shape)}
        if noise:
            item["noise"] = noise
        out.append(item)
    return out


@pytest.mark.parametrize("info", ["open_loop", "feedback"])
def test_fit_recovers_the_truth_from_noiseless_play(info):
    game, _, _ = make_game(10, 2, None, 8, 1.6, True)
    obs = plays(game, 3, info)
    wrong = dataclasses.replace(game, follower=dataclasses.replace(
        game.follower, R=1.5 * game.follower.R, q=np.zeros(2)))
    fit = so.fit_follower(wrong, obs, ["follower.R", "follower.q"], info)
    assert fit.status is so.Status.OPTIMAL and not fit.unidentifiable
    np.testing.assert_allclose(fit.estimate["follower.R"], game.follower.R, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(fit.estimate["follower.q"], game.follower.q, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(fit.game.follower.R, game.follower.R, rtol=1e-6)


def test_fit_covariance_covers_the_truth():
    """95 % intervals from the reported covariance hold the truth in 95 % of 200 noisy fits."""
    game, _, _ = make_game(11, 2, None, 6, 1.2, False)
    truth = float(game.follower.R[0, 0]) if game.follower.R.shape == (1, 1) else None
    assert truth is not None
    rng = np.random.default_rng(12)
    hits = 0
    for _ in range(200):
        obs = plays(game, 2, noise=0.01, rng=rng)
        fit = so.fit_follower(game, obs, "follower.R")
        sd = np.sqrt(fit.covariance[0, 0])
        hits += abs(float(fit.estimate["follower.R"][0, 0]) - truth) <= 1.96 * sd
    # binomial(200, 0.95): mean 190, sd 3.1
    assert 181 <= hits <= 199, hits


def test_unidentifiable_parameter_is_named():
    game, _, _ = make_game(13, 2, None, 5, 1.1, False)
    # a follower whose input matrix is zero cannot act: its control weight does
    # not affect the play, the leader's does
    inert = dataclasses.replace(game, B_follower=np.zeros((2, game.B_follower.shape[1])))
    obs = plays(inert, 2)
    with pytest.warns(so.StackoptWarning, match="follower.r"):
        fit = so.fit_follower(inert, obs, ["follower.r", "leader.r"])
    assert any(e.startswith("follower.r") for e in fit.unidentifiable)
    assert not any(e.startswith("leader.r") for e in fit.unidentifiable)


def test_fit_bad_inputs():
    game, _, _ = make_game(14, 2, None, 4, 1.0, False)
    obs = plays(game, 1)
    with pytest.raises(so.GameError, match="did you mean 'follower.R'"):
        so.fit_follower(game, obs, "follower.RR")
    with pytest.raises(so.GameError, match=r"observations\[0\]\['x'\] has shape \(4, 2\)"):
        so.fit_follower(game, [(obs[0]["x0"], obs[0]["x"][:-1])], "follower.R")
    with pytest.raises(so.GameError, match="x0"):
        so.fit_follower(game, [(np.zeros(3), obs[0]["x"])], "follower.R")
    with pytest.raises(so.GameError, match="noise"):
        so.fit_follower(game, [{**obs[0], "noise": -1.0}], "follower.R")
