"""The cost of ``stackopt.sensitivity`` relative to the solve it differentiates, and of a fit.

On random LQ games (n = 4, scalar controls, spectral radius 0.95) at T = 20
and T = 200, open loop and feedback, side by side in this one process: the
median time of ``solve(..., backend="lq")``, of ``sensitivity(result, wrt)``
for a growing number of parameter entries p (``"follower.R"``: 1,
``"follower.Q"``: 16, ``["A", "follower.Q"]``: 32, ``["A", "B_leader",
"follower.Q", "leader.Q"]``: 52) and their ratio, and of one
``fit_follower`` iteration (one residual and one Jacobian evaluation of one
observed play: ``max_nfev=1``) for the same names.  Then the general rows:
the same random dynamics as a ConvexGame with smooth non-quadratic costs
(weights ``"leader.Q"``, ``"follower.Q"``, ``"follower.R"`` as parameters),
open loop by ``casadi`` (the KKT system with its active set) and feedback by
``ilq`` (the implicit function theorem on the two iterated-LQ fixed points,
O(T^2): its Jacobian in the trajectories is dense), each ``solve`` against
``sensitivity`` of its result and one ``fit_follower`` iteration (T = 200:
one call each).  ``--only constrained``: the feedback rows of the same game
with constraints (the follower's input within half its unconstrained peak and
an affine state-input row, the leader's input within 0.8 of its peak), solved
by ``ilq`` with ``penalty=SENSITIVITY_PENALTY`` (the final penalty the
derivatives of the penalty's limit need to agree with the result), in CPU
time (``time.process_time``).  It prints the
rows; it does not write RESULTS.md.
Run: ``python benchmarks/bench_sensitivity.py [--repeat K] [--general
[--only casadi|ilq|constrained]]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
import warnings

import _common
import numpy as np

import stackopt as so
from stackopt.backends.ilq.derivatives import SENSITIVITY_PENALTY

N = 4
#: The random dynamics' spectral radius (stable, so that T = 200 rows compare like with like).
RADIUS = 0.95
HORIZONS = (20, 200)
NAMES: tuple[tuple[str, ...], ...] = (("follower.R",), ("follower.Q",), ("A", "follower.Q"),
                                      ("A", "B_leader", "follower.Q", "leader.Q"))


def game(T: int) -> tuple[so.LQGame, np.ndarray]:
    rng = np.random.default_rng(T)
    A = rng.standard_normal((N, N))
    A *= RADIUS / np.max(np.abs(np.linalg.eigvals(A)))
    cost = [so.QuadraticCost(M @ M.T + np.eye(N), 1.0)
            for M in (rng.standard_normal((N, N)) for _ in range(2))]
    return so.LQGame(A, rng.standard_normal((N, 1)), rng.standard_normal((N, 1)), cost[0],
                     cost[1], T), rng.standard_normal(N)


#: The ilq rows' parameter names (entries: 1, 16, 33).
ILQ_NAMES: tuple[tuple[str, ...], ...] = (("follower.R",), ("follower.Q",),
                                          ("follower.R", "follower.Q", "leader.Q"))


def convex_game(T: int) -> tuple[so.ConvexGame, np.ndarray]:
    """The dynamics of :func:`game` with non-quadratic costs of parametric weights."""
    import casadi as ca

    lq, x0 = game(T)

    def leader(x: object, uL: object, uF: object, t: int, p: dict) -> object:
        return ca.bilin(p["Q"], x, x) + ca.sumsqr(uL) + 0.1 * ca.sum1(ca.log(ca.cosh(x)))

    def follower(x: object, uL: object, uF: object, t: int, p: dict) -> object:
        return ca.bilin(p["Q"], x, x) + p["R"] * ca.sumsqr(uF) \
            + 0.1 * ca.sum1(ca.exp(0.3 * uF))

    def terminal(x: object, p: dict) -> object:
        return ca.bilin(p["Q"], x, x)

    lead = so.PlayerModel(leader, terminal, parameters={"Q": lq.leader.Q})
    foll = so.PlayerModel(follower, terminal, parameters={"Q": lq.follower.Q, "R": 1.0})
    return so.ConvexGame(lq.A, lq.B_leader, lq.B_follower, lead, foll, horizon=T), x0


def general_rows(repeat: int, info: str, backend: str) -> None:
    """The rows of :func:`convex_game` solved by ``backend`` under ``info``."""
    label = f"{'ol' if info == 'open_loop' else 'fb'} ({backend})"
    for T in HORIZONS:
        g, x0 = convex_game(T)
        res = so.solve(g, x0, info, backend=backend)
        assert res.status is so.Status.OPTIMAL
        reps = repeat if T < 100 else 1
        t_solve = _common.median_time(lambda: so.solve(g, x0, info, backend=backend),
                                      repeat=reps)
        obs = [{"x0": x0, "x": res.x}]
        wrong = dataclasses.replace(g, follower=g.follower.with_parameters(R=2.0))
        for names in ILQ_NAMES:
            t_sens = _common.median_time(lambda: so.sensitivity(res, list(names)),
                                         repeat=reps)

            def one_iteration() -> None:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    so.fit_follower(wrong, obs, list(names), info, max_nfev=1)

            t_fit = _common.median_time(one_iteration, repeat=reps)
            print(f"{label:<10} {T:>4} {', '.join(names):<38} {entries(res, names):>3} "
                  f"{1e3 * t_solve:>9.2f} {1e3 * t_sens:>9.2f} {t_sens / t_solve:>10.1f} "
                  f"{1e3 * t_fit:>11.2f}", flush=True)


def constrained_game(T: int) -> tuple[so.ConvexGame, np.ndarray]:
    """:func:`convex_game` with bounds at fractions of its play's peaks and an affine row."""
    g, x0 = convex_game(T)
    free = so.solve(g, x0, "feedback", backend="ilq", tol=1e-12)
    top_F = 0.5 * float(np.max(np.abs(free.u_follower)))
    top_L = 0.8 * float(np.max(np.abs(free.u_leader)))
    row = so.LinearConstraint(C_u=[[1.0]], d=[0.5 * top_F], C_x=0.1 * np.ones((1, N)))
    follower = dataclasses.replace(g.follower, u_lower=[-top_F], u_upper=[top_F],
                                   linear_constraints=(row,))
    leader = dataclasses.replace(g.leader, u_lower=[-top_L], u_upper=[top_L])
    return dataclasses.replace(g, leader=leader, follower=follower), x0


def constrained_rows(repeat: int) -> None:
    """The rows of :func:`constrained_game` (feedback, ilq, ``SENSITIVITY_PENALTY``), CPU times."""
    cpu = time.process_time
    for T in HORIZONS:
        g, x0 = constrained_game(T)
        res = so.solve(g, x0, "feedback", backend="ilq", penalty=SENSITIVITY_PENALTY)
        assert res.status is so.Status.OPTIMAL
        reps = repeat if T < 100 else 1
        t_solve = _common.median_time(
            lambda: so.solve(g, x0, "feedback", backend="ilq", penalty=SENSITIVITY_PENALTY),
            repeat=reps, clock=cpu)
        for names in ILQ_NAMES:
            try:
                t_sens = _common.median_time(lambda: so.sensitivity(res, list(names)),
                                             repeat=reps, clock=cpu)
            except so.GameError as exc:
                print(f"fb (ilq, constrained) {T:>4} {', '.join(names)}: refused: {exc}")
                continue
            print(f"{'fb (ilq, c)':<10} {T:>4} {', '.join(names):<38} {entries(res, names):>3} "
                  f"{1e3 * t_solve:>9.2f} {1e3 * t_sens:>9.2f} {t_sens / t_solve:>10.1f}",
                  flush=True)


def entries(res: so.Result, names: tuple[str, ...]) -> int:
    d = so.sensitivity(res, list(names))
    return sum(int(np.prod(np.shape(d[n]["leader_cost"]))) for n in names)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--general", action="store_true",
                        help="only the rows of the general game (casadi and ilq)")
    parser.add_argument("--only", choices=("casadi", "ilq", "constrained"),
                        help="of the general rows, only this differentiator's")
    args = parser.parse_args()
    print(_common.machine())
    print(f"{'info':<10} {'T':>4} {'wrt':<38} {'p':>3} {'solve ms':>9} {'sens ms':>9} "
          f"{'sens/solve':>10} {'fit iter ms':>11}")
    for info in () if args.general else ("open_loop", "feedback"):
        for T in HORIZONS:
            g, x0 = game(T)
            res = so.solve(g, x0, info, backend="lq")
            assert res.status is so.Status.OPTIMAL
            t_solve = _common.median_time(lambda: so.solve(g, x0, info, backend="lq"),
                                          repeat=args.repeat)
            obs = [{"x0": x0, "x": res.x}]
            wrong = dataclasses.replace(g, follower=dataclasses.replace(
                g.follower, R=2.0 * g.follower.R))
            for names in NAMES:
                t_sens = _common.median_time(lambda: so.sensitivity(res, list(names)),
                                             repeat=args.repeat)

                def one_iteration() -> None:
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore")
                        so.fit_follower(wrong, obs, list(names), info, max_nfev=1)

                t_fit = _common.median_time(one_iteration, repeat=args.repeat)
                print(f"{info:<10} {T:>4} {', '.join(names):<38} {entries(res, names):>3} "
                      f"{1e3 * t_solve:>9.2f} {1e3 * t_sens:>9.2f} {t_sens / t_solve:>10.1f} "
                      f"{1e3 * t_fit:>11.2f}", flush=True)
    if args.only == "constrained":
        constrained_rows(args.repeat)
        return
    if args.only != "ilq":
        general_rows(args.repeat, "open_loop", "casadi")
    if args.only != "casadi":
        general_rows(args.repeat, "feedback", "ilq")


if __name__ == "__main__":
    main()
