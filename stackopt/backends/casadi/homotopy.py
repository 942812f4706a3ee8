r"""Scholtes' homotopy on a leader's MPCC, and the escape from a point that is not B-stationary.

The leader's problem against followers' KKT systems with inequalities is a
mathematical program with complementarity constraints (MPCC); IPOPT solves
it along a schedule of relaxations :math:`\lambda_i g_i \ge -\varepsilon`
(:func:`homotopy`).  The limit point is checked for B-stationarity at its
bi-active pairs and left along a descending branch (:func:`escape`).  The
problem is a :class:`~stackopt.backends.casadi.followers.FollowersProblem`
(its solvers, bounds, rows and ``linearization``).
"""

from __future__ import annotations

from collections.abc import Generator, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from ...residuals import DEFAULT_TOL
from ...result import Status
from ...strategy import warn
from ..base import IterationLog
from .cones import biactive_cones
from .solver import FloatArray, map_status, max_abs, run_solver
from .stationarity import Verdict, branch_bounds, verdict

#: What a generator of steps returns (:func:`run_to_end`).
Done = TypeVar("Done")

#: At most this many escapes along a descent branch of the MPCC (:func:`escape`).
ESCAPES = 3
#: The escape's start: this far along the descent direction (box-normalized), relative
#: to max(1, \|w\|).
STEP = 1e-3


#: The columns of a homotopy step's log line (:func:`homotopy`).
HOMOTOPY_COLUMNS = ("step", "eps", "IPOPT status", "iterations")


@dataclass
class Homotopy:
    """What :func:`homotopy` ends with: the point, multipliers, status, log."""

    w: FloatArray
    lam_g: FloatArray
    lam_x: FloatArray
    status: Status = Status.SOLVER_ERROR
    raw: str = "not_run"
    solved: bool = False   # whether a step was solved (else ``w`` is not a solution)
    log: list[dict[str, Any]] = field(default_factory=list)
    iterations: int = 0
    #: an MPCC's stationarity at ``w`` (:mod:`~stackopt.backends.casadi.stationarity`)
    stationarity: Verdict | None = None
    escapes: int = 0

    def record(self, residuals: dict[str, float], extra: dict[str, Any]) -> None:
        """The verdict into a plan's residuals and stats (where a pair is bi-active).

        ``extra["stationarity"]`` (an MPCC's), and where a pair is bi-active
        ``leader_mpcc_stationarity`` (graded) and a warning naming the pairs
        when the plan is not proved B-stationary.
        """
        v = self.stationarity
        if v is None:
            return
        extra["stationarity"] = {**v.report(), "escapes": self.escapes}
        if v.kind == "strict":
            return
        residuals["leader_mpcc_stationarity"] = v.descent
        if not v.stationary:
            warn(v.message("casadi"))


@dataclass
class Iterate:
    """A solved homotopy step, as a multistart reads it (:func:`homotopy_steps`).

    ``cost`` is the leader NLP's objective there (the leader's anticipated
    cost of the relaxed problem's solution), ``play`` its states and
    controls (``problem.primal``), ``step`` its index in the schedule.
    """

    step: int
    cost: float
    play: FloatArray


def homotopy(problem: Any, pval: FloatArray, schedule: Sequence[float],
             w0: FloatArray | None = None, log: IterationLog | None = None,
             tol: float = DEFAULT_TOL, refine: Sequence[float] = ()) -> Homotopy:
    """:func:`homotopy_steps` run to its end: the homotopy's result."""
    return run_to_end(homotopy_steps(problem, pval, schedule, w0, log, tol, refine))


def run_to_end(steps: Generator[Any, None, Done]) -> Done:
    """What a generator of steps returns, its steps run (and their yields dropped)."""
    while True:
        try:
            next(steps)
        except StopIteration as done:
            return done.value


def homotopy_steps(problem: Any, pval: FloatArray, schedule: Sequence[float],
                   w0: FloatArray | None = None, log: IterationLog | None = None,
                   tol: float = DEFAULT_TOL, refine: Sequence[float] = ()
                   ) -> Generator[Iterate, None, Homotopy]:
    r"""IPOPT on the leader's NLP from ``w0`` (default 0); Scholtes' homotopy if an MPCC.

    For each :math:`\varepsilon` of ``schedule`` (one solve at 0 without
    follower inequalities) the rows :math:`\lambda_i g_i \ge -\varepsilon`,
    each step warm-started from the previous solution and its multipliers
    (the problem's ``warm_solver_at(eps)``), then each of ``refine`` while the solution
    is not yet converged in :math:`\varepsilon`: while the last step moved its
    play (``problem.primal``: states and controls, not the multipliers, which
    need not be unique) by more than ``tol`` (relative to
    :math:`\max(1, |w|)`) and so does the rest of the way its last two steps
    predict (:func:`remaining`).  A
    step that fails ends the homotopy at the
    previous one (kept: the checks grade it); a failed first step leaves
    nothing solved.  ``log`` gets a line per step (``HOMOTOPY_COLUMNS``).
    An MPCC's solution is then checked for B-stationarity at its
    bi-active pairs and left along a descent branch (:func:`escape`,
    ``tol`` on the descent).

    A generator: it yields an :class:`Iterate` after each solved step (a
    multistart stops a start there that cannot win,
    :func:`stackopt.pipeline.starts.solve_from_starts`) and returns the
    :class:`Homotopy`; run to its end it is the same sequence of solves
    whether or not it was paused.
    """
    w = np.zeros(problem.nw) if w0 is None else w0
    lam_g, lam_x = np.zeros(problem.ncon), np.zeros(problem.nw)
    lbg, ubg = problem.lbg.copy(), problem.ubg.copy()
    out = Homotopy(w, lam_g, lam_x)
    steps, more = list(schedule if problem.mpcc else (0.0,)), list(refine if problem.mpcc else ())
    moved = before = float("inf")  # the last two steps' changes of the solution, relative
    k = -1
    while k + 1 < len(steps) or (more and out.solved and remaining(moved, before) > tol):
        k += 1
        if k == len(steps):
            steps.append(more.pop(0))
        eps = steps[k]
        lbg[problem.comp] = -eps
        ubg[problem.cone_comp] = eps  # the cones' mu0 t + mu'v <= eps (casadi.cones)
        solver = problem.solver if k == 0 else problem.warm_solver_at(eps)
        step = run_solver(solver, f"the leader problem (eps={eps:g})", x0=w, p=pval,
                          lbx=problem.lbx, ubx=problem.ubx, lbg=lbg, ubg=ubg,
                          lam_x0=lam_x, lam_g0=lam_g)
        stats = solver.stats()
        step_raw = str(stats.get("return_status", "unknown"))
        out.iterations += int(stats.get("iter_count", 0))
        out.log.append({"eps": eps, "raw_status": step_raw,
                        "iterations": stats.get("iter_count")})
        if log is not None:
            log(k + 1, float(eps), step_raw, int(stats.get("iter_count", 0)))
        if k >= len(schedule) and step_raw != "Solve_Succeeded":
            # a refinement is kept only when IPOPT solved it (an acceptable-level
            # point at eps = 1e-12 can be worse than the solved one before it)
            out.log[-1]["kept"] = False
            break
        if not map_status(step_raw).ok:
            if k == 0:
                out.status, out.raw = map_status(step_raw), step_raw
                out.w = np.asarray(step["x"], dtype=float).ravel()
            else:
                # The previous relaxation was solved: keep it; the checks grade it.
                out.raw = f"{out.raw}; eps={eps:g}: {step_raw}"
            break
        w = np.asarray(step["x"], dtype=float).ravel()
        lam_x = np.asarray(step["lam_x"], dtype=float).ravel()
        lam_g = np.asarray(step["lam_g"], dtype=float).ravel()
        if out.solved:
            play = w[problem.primal]
            moved, before = max_abs(play - out.w[problem.primal]) / max(1.0, max_abs(play)), moved
        out.w, out.lam_g, out.lam_x = w, lam_g, lam_x
        out.status, out.raw, out.solved = map_status(step_raw), step_raw, True
        yield Iterate(k, float(step["f"]), w[problem.primal])
    if problem.mpcc and out.solved and map_status(out.raw.split(";")[0]).ok:
        escape(problem, pval, out, lbg, tol)
        cones = (biactive_cones(problem, out.w, pval) if problem.cone_comp.stop
                 else np.zeros(0, dtype=int))
        if cones.size and (out.stationarity is None or out.stationarity.stationary):
            out.stationarity = Verdict("cone", cones, 1.0, test="bi-active cone pairs")
    return out

def remaining(moved: float, before: float) -> float:
    r"""How far the solution still is from its :math:`\varepsilon \to 0` limit, predicted.

    The last step moved it by ``moved``, the one before by ``before`` (both
    relative, over equal ratios of :math:`\varepsilon`): the rest of the way
    is the geometric tail :math:`m\, r / (1 - r)`, :math:`r = m / m_{-1}`,
    bounded by ``moved`` itself (the steps left are no longer than the last
    while they shrink at all).  Scholtes' relaxation converges like
    :math:`\varepsilon` at a strictly complementary row and like
    :math:`\sqrt{\varepsilon}` at a degenerate one, so the steps of a
    schedule with a fixed ratio shrink geometrically and the two measured
    steps give the rate.  ``moved`` itself while only one step was measured
    or when the steps do not shrink.
    """
    if not moved < before < float("inf"):
        return moved
    rate = moved / before
    return min(moved, moved * rate / (1.0 - rate))


def escape(problem: Any, pval: FloatArray, out: Homotopy, lbg: FloatArray, tol: float) -> None:
    r"""Check ``out`` for B-stationarity; leave it along a descent branch (in place).

    :func:`~stackopt.backends.casadi.stationarity.verdict` at ``out.w``.
    While a branch descends (at most ``ESCAPES`` times): the NLP with
    that branch's complementarity fixed (:math:`g_i = 0` or
    :math:`\lambda_i = 0` at the bi-active pairs), from a step along the
    descent direction, then the relaxed NLP of the last homotopy step
    (``lbg``) from its solution; kept when ok and the leader's cost
    decreased, and checked again.  A branch whose own solution does not
    lower the cost by ``tol`` (relative) leaves the point B-stationary to
    ``tol`` (:meth:`~stackopt.backends.casadi.stationarity.Verdict.within_tol`:
    a point off a kink by about IPOPT's accuracy has a linearized descent
    towards it that gains nothing).  ``out.stationarity`` is the last verdict.
    """
    v = verdict(problem, out.w, pval, tol)
    cost = problem.linearization(out.w, pval)[2] if not v.stationary else 0.0
    for _ in range(ESCAPES):
        if v.stationary or v.direction is None:
            break
        lbg_b, ubx_b = branch_bounds(problem, v, lbg, problem.ubx)
        start = out.w + STEP * max(1.0, max_abs(out.w)) * v.direction
        branch = run_solver(problem.solver, "the leader problem on an MPCC branch",
                            x0=start, p=pval, lbx=problem.lbx, ubx=ubx_b, lbg=lbg_b,
                            ubg=problem.ubg, lam_x0=np.zeros(problem.nw),
                            lam_g0=np.zeros(problem.ncon))
        raw = str(problem.solver.stats().get("return_status", "unknown"))
        out.log.append({"eps": "branch", "raw_status": raw,
                        "iterations": problem.solver.stats().get("iter_count")})
        if not map_status(raw).ok:
            break
        if not float(branch["f"]) < cost - tol * max(1.0, abs(cost)):
            # the branch's own local solution is no better: the descent is the
            # linearization's at a point within tol of a B-stationary one
            v = v.within_tol()
            break
        solver = problem.warm_solver_at(float(-lbg[problem.comp][0]))
        step = run_solver(solver, "the leader problem after an MPCC branch",
                          x0=branch["x"], p=pval, lbx=problem.lbx, ubx=problem.ubx, lbg=lbg,
                          ubg=problem.ubg, lam_x0=branch["lam_x"], lam_g0=branch["lam_g"])
        raw = str(solver.stats().get("return_status", "unknown"))
        out.iterations += int(solver.stats().get("iter_count", 0))
        out.log.append({"eps": float(-lbg[problem.comp][0]) if problem.nineq else 0.0,
                        "raw_status": raw, "iterations": solver.stats().get("iter_count")})
        new_cost = float(step["f"])
        if not map_status(raw).ok or not new_cost < cost - tol * max(1.0, abs(cost)):
            break
        out.w = np.asarray(step["x"], dtype=float).ravel()
        out.lam_x = np.asarray(step["lam_x"], dtype=float).ravel()
        out.lam_g = np.asarray(step["lam_g"], dtype=float).ravel()
        out.status, out.raw, cost = map_status(raw), raw, new_cost
        out.escapes += 1
        v = verdict(problem, out.w, pval, tol)
    out.stationarity = v


__all__ = ["ESCAPES", "HOMOTOPY_COLUMNS", "STEP", "Homotopy", "Iterate", "escape", "homotopy",
           "homotopy_steps", "remaining", "run_to_end"]
