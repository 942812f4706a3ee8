"""Time the diagonal-family OL belief search on the collision-avoidance game (T = 20).

Exact gradients (CasADi AD through the symbolic OLSE recursion) against two
finite-difference baselines, side by side in this one process, same starts:

* ``fd-casadi``: scipy's 2-point differences of the SAME CasADi objective
  (isolates the gradient method);
* ``fd-numpy``: 2-point differences of the numpy ``simulate_belief_update``
  path (what a user without AD would write).

Records wall time of the whole search (same seed, same starts, same iteration
cap), objective evaluations, evaluations per second and the best cost found.

A second table: the same game as a :class:`~stackopt.games.convex.ConvexGame` with
leader input bounds (active), searched by :func:`stackopt.search.search_convex`
through the casadi backend with exact gradients (implicit differentiation of
the backend's NLP solutions, :mod:`stackopt.backends.casadi.sensitivity`) against scipy's
2-point differences of the realized cost (``gradient="fd"``), side by side.
Run: ``python benchmarks/bench_search.py``.
"""

from __future__ import annotations

import time

import _common
import numpy as np
import scipy.optimize
from stackopt.problems import get

import stackopt as so
from stackopt import search as S

N_STARTS = 4
MAXITER = 100
TAU = 5
#: The convex-game search (each evaluation is four IPOPT solves): fewer starts/iterations.
CONVEX_STARTS = 2
CONVEX_MAXITER = 30
CONVEX_BOUND = 0.5


def fd_numpy_search(problem, family: S.ParametricFamily,  # type: ignore[no-untyped-def]
                    seed: int) -> tuple[float, int, int]:
    """The baseline a user without AD writes: L-BFGS-B with FD gradients of the numpy path."""
    game, x0 = problem.game, problem.x0
    d = family.dim
    count = 0

    def cost(z: np.ndarray) -> float:
        nonlocal count
        count += 1
        sim = so.simulate_belief_update(game, x0, "open_loop", family.belief(z[:d]),
                                        family.belief(z[d:]), TAU)
        return float(sim.leader_cost)

    rng = np.random.default_rng(seed)
    starts = [np.zeros(2 * d)] + [np.concatenate([family.random_theta(rng) for _ in range(2)])
                                  for _ in range(N_STARTS - 1)]
    bounds = list(zip(np.tile(family.lower, 2), np.tile(family.upper, 2)))
    best, nit = np.inf, 0
    for z0 in starts:
        res = scipy.optimize.minimize(cost, z0, method="L-BFGS-B", bounds=bounds,
                                      options={"maxiter": MAXITER, "ftol": 1e-14, "gtol": 1e-9})
        best = min(best, float(res.fun))
        nit += int(res.nit)
    return best, count, nit


def convex_lines() -> list[str]:
    """Exact vs finite-difference gradients in the convex-game search (casadi backend)."""
    import warnings

    from stackopt.backends.casadi.sensitivity import RealizedCostSensitivity
    from stackopt.games.convex import ConvexGame

    problem = get("collision_avoidance")
    game = ConvexGame.from_lq(problem.game, leader=dict(u_lower=[-CONVEX_BOUND],
                                                        u_upper=[CONVEX_BOUND]))
    x0 = problem.x0
    family = S.DiagonalFamily(problem.game.follower)
    d = family.dim
    rows = []
    for label, gradient in (("exact (implicit differentiation of the NLP solutions)", "exact"),
                            ("fd (scipy 2-point FD of simulate_belief_update)", "fd")):
        start = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            res = S.search_convex(game, x0, TAU, family, seed=0, n_starts=CONVEX_STARTS,
                                  maxiter=CONVEX_MAXITER, gradient=gradient)
        wall = time.perf_counter() - start
        nit = sum(int(s["nit"]) for s in res.starts)
        rows.append((label, wall, nit, len(res.evaluations), res.best_cost,
                     res.gradient_fallbacks, res.certificate.passed))
    # Per call, and the gradient's agreement with central differences at a random point.
    sens = RealizedCostSensitivity(game, x0, TAU)
    obj = S.ConvexObjective(family, lambda b1, b2: float("nan"), sens, float("inf"))
    z = 0.3 * np.random.default_rng(0).standard_normal(2 * d)
    b1, b2 = family.belief(z[:d]), family.belief(z[d:])
    raw = sens.evaluate(b1, b2)
    _, grad = obj(z)
    fd = np.zeros(2 * d)
    for i in range(2 * d):
        e = np.zeros(2 * d)
        e[i] = 1e-5
        fd[i] = (obj._value(z + e) - obj._value(z - e)) / 2e-5
    agreement = float(np.max(np.abs(grad - fd)) / max(1.0, float(np.max(np.abs(fd)))))
    t_grad = _common.median_time(lambda: sens.evaluate(b1, b2))
    t_val = _common.median_time(lambda: sens.evaluate(b1, b2, gradient=False))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        t_sim = _common.median_time(lambda: so.simulate_belief_update(
            game, x0, "open_loop", game.follower.with_quadratic(b1),
            game.follower.with_quadratic(b2), TAU, backend="casadi"))
    exact_wall = rows[0][1]
    lines = [
        "",
        "### Convex game through the casadi backend (`search_convex`)",
        "",
        f"The same game as a ConvexGame with leader bounds |u^L| <= {CONVEX_BOUND} (active), "
        f"tau = {TAU}, diagonal family ({2 * d} parameters), {CONVEX_STARTS} starts (seed 0), "
        f"L-BFGS-B, at most {CONVEX_MAXITER} iterations per start; every evaluation is four "
        "IPOPT solves (leader plan, true follower response, twice).",
        "",
        "| gradient | search wall (s) | L-BFGS-B iterations | objective evaluations | "
        "best cost | FD fallbacks | certificate (qp) | wall / exact |",
        "|---|---:|---:|---:|---:|---:|---|---:|",
    ]
    for label, wall, nit, evals, best, fallbacks, passed in rows:
        shown = "n/a" if label.startswith("fd") else str(fallbacks)
        lines.append(f"| {label} | {wall:.2f} | {nit} | {evals} | {best:.6f} | {shown} | "
                     f"{'passed' if passed else 'FAILED'} | {wall / exact_wall:.1f}x |")
    lines += [
        "",
        f"Per call: value + exact gradient {1e3 * t_grad:.1f} ms, value only "
        f"{1e3 * t_val:.1f} ms, simulate_belief_update(backend='casadi') {1e3 * t_sim:.1f} ms "
        f"(an FD gradient costs {2 * d + 1} values). Exact gradient vs central differences "
        f"(step 1e-5) at a random point with {raw.active_inequalities} active bounds: max "
        f"relative difference {agreement:.1e}. FD fallbacks: points where a bound was "
        "neither clearly active nor inactive (no strict complementarity; near the optimum, "
        "where a bound is about to (de)activate), differentiated by central differences "
        f"({4 * d} values each) and counted.",
    ]
    return lines


def main() -> None:
    problem = get("collision_avoidance")
    game, x0 = problem.game, problem.x0
    family = S.DiagonalFamily(game.follower)
    rows = []
    for label, gradient in (("exact (CasADi AD)", "exact"),
                            ("fd-casadi (2-point FD, same objective)", "finite_difference")):
        start = time.perf_counter()
        res = S.search(game, x0, "open_loop", TAU, family, seed=0, n_starts=N_STARTS,
                       maxiter=MAXITER, gradient=gradient, bounds=False, inverse=False)
        wall = time.perf_counter() - start
        nit = sum(int(s["nit"]) for s in res.starts)
        rows.append((label, wall, len(res.evaluations), nit, res.best_cost,
                     res.certificate.passed))
    start = time.perf_counter()
    best, count, nit = fd_numpy_search(problem, family, 0)
    wall = time.perf_counter() - start
    rows.append(("fd-numpy (2-point FD of simulate_belief_update)", wall, count, nit, best,
                 None))

    realized = S.Realized(game, x0, "open_loop", TAU)
    obj = S.Objective(realized, family)
    z = np.zeros(2 * family.dim)
    t_grad = _common.median_time(lambda: obj.fun(z))
    t_val = _common.median_time(lambda: obj.value(z))
    t_np = _common.median_time(lambda: so.simulate_belief_update(
        game, x0, "open_loop", game.follower, game.follower, TAU))
    true_cost = S.simulated_cost(game, x0, "open_loop", None, None, TAU)

    exact_wall = rows[0][1]
    lines = [
        "## Belief search (`benchmarks/bench_search.py`)",
        "",
        f"Collision-avoidance game (sigma = 0.5, true follower A, n = 8, T = "
        f"{game.horizon}), open loop, tau = {TAU}, diagonal family around the truth "
        f"({family.dim} parameters per belief, {2 * family.dim} in all); {N_STARTS} starts "
        f"(seed 0), L-BFGS-B, at most {MAXITER} iterations per start. "
        f"J(b*, b*) = {true_cost:.6f}. BLAS threads pinned to 1.",
        f"Machine: {_common.machine()}",
        f"Measured: {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}",
        "",
        "| method | search wall (s) | L-BFGS-B iterations | objective evaluations | "
        "evaluations / s | ms / iteration | best cost | wall / exact |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for label, wall, evals, nit, best_cost, _ in rows:
        lines.append(f"| {label} | {wall:.2f} | {nit} | {evals} | {evals / wall:.0f} | "
                     f"{1e3 * wall / max(nit, 1):.1f} | {best_cost:.6f} | "
                     f"{wall / exact_wall:.1f}x |")
    lines += [
        "",
        f"Per call: CasADi value + exact gradient {1e3 * t_grad:.3f} ms, CasADi value only "
        f"{1e3 * t_val:.3f} ms, numpy simulate_belief_update (recursion) {1e3 * t_np:.3f} ms. "
        f"An FD gradient costs {2 * family.dim + 1} values.",
        f"Certificate of the exact search: "
        f"{'passed' if rows[0][5] else 'FAILED'}. An exact evaluation is value AND "
        "gradient; an FD evaluation is one value.",
    ]
    lines += convex_lines()
    text = "\n".join(lines)
    print(text)
    _common.write_section("search", text)


if __name__ == "__main__":
    main()
