"""Time the diagonal-family OL belief search on the collision-avoidance game (T = 20).

Exact gradients (CasADi AD through the symbolic OLSE recursion) against two
finite-difference baselines, side by side in this one process, same starts:

* ``fd-casadi``: scipy's 2-point differences of the SAME CasADi objective
  (isolates the gradient method);
* ``fd-numpy``: 2-point differences of the numpy ``simulate_belief_update``
  path (what a user without AD would write).

Records wall time of the whole search (same seed, same starts, same iteration
cap), objective evaluations, evaluations per second and the best cost found.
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

    realized = S._Realized(game, x0, "open_loop", TAU)
    obj = S._Objective(realized, family)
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
    text = "\n".join(lines)
    print(text)
    _common.write_section("search", text)


if __name__ == "__main__":
    main()
