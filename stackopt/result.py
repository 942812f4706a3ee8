"""Result containers: status codes, solver statistics and trajectories."""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


class Status(str, enum.Enum):
    """Outcome of a solve, on cvxpy's vocabulary.

    A backend maps its own raw codes onto these through one ``STATUS_MAP``
    with ``solver_error`` as the fallback; the raw code is kept in
    ``SolverStats.raw_status``.
    """

    OPTIMAL = "optimal"
    OPTIMAL_INACCURATE = "optimal_inaccurate"
    INFEASIBLE = "infeasible"
    UNBOUNDED = "unbounded"
    USER_LIMIT = "user_limit"
    SOLVER_ERROR = "solver_error"

    @property
    def ok(self) -> bool:
        """Whether the numbers of the result can be used."""
        return self in (Status.OPTIMAL, Status.OPTIMAL_INACCURATE)


@dataclass
class SolverStats:
    """What the numerical solver reported.

    Attributes
    ----------
    backend : str
        Name of the backend that produced the result.
    method : str
        The formulation or algorithm inside the backend (e.g. ``"recursion"``).
    raw_status : str
        The solver's own status code or message, unchanged.
    iterations : int or None
        Iterations of the underlying solver, where it has any.
    solve_time : float
        Wall-clock seconds of the solve.
    extra : dict
        Anything else the backend reports.
    """

    backend: str
    method: str = ""
    raw_status: str = ""
    iterations: int | None = None
    solve_time: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Problem:
    """What a result was solved from (set by :func:`stackopt.solve`).

    Attributes
    ----------
    game : Any
        The game as given (its ``follower`` the TRUE follower).
    x0 : ndarray or None
        The initial state (None for a Bilevel problem).
    info : str
        ``"open_loop"`` or ``"feedback"``.
    belief : Any
        The follower model the leader planned against (None: the truth).
    backend : str
        The backend's registry name.
    options : dict
        The options of the solve (``tol``, ``max_iter``, backend options, ...).
    """

    game: Any
    x0: Any
    info: str
    belief: Any
    backend: str
    options: dict[str, Any]


class Outcome:
    """``success`` and ``message`` of a result, on scipy's ``OptimizeResult`` conventions.

    A base of :class:`Result`, :class:`SimulationResult` and
    :class:`~stackopt.games.bilevel.BilevelResult`: each has a ``status``
    and a solver report ``stats`` (a simulation: its segments' solves).
    """

    status: Status
    tol: float

    @property
    def success(self) -> bool:
        """Whether the promise of the result held: ``status`` is ``optimal``.

        As scipy's ``OptimizeResult.success`` (the solver reports that it
        converged): ``optimal`` means that the reported play is what happens,
        every constraint holds, the followers' responses are optimal for their
        TRUE problems and the leader's conditions hold against its belief,
        every residual within ``tol``.  ``optimal_inaccurate`` is not a
        success (a residual failed the tolerance, :attr:`message` names it),
        though its numbers are usable: ``status.ok`` says that.
        """
        return self.status is Status.OPTIMAL

    @property
    def message(self) -> str:
        """One line: the status and why (the failed residual, or the solver's report).

        E.g. ``"optimal: every residual within tol 1e-07"`` or
        ``"optimal_inaccurate: follower_stationarity = 3.1e-05 > tol 1e-07"``.
        """
        why = self._reason()
        if why in ("", "ok"):
            why = f"every residual within tol {self.tol:g}" if self.status.ok \
                else "no reason reported"
        return f"{self.status.value}: " + " ".join(str(why).split())

    def _reason(self) -> str:
        stats: SolverStats = getattr(self, "stats")
        return str(stats.extra.get("accuracy") or stats.raw_status or "")


@dataclass
class Rollout:
    """A play of a result's strategy from a new initial state (:meth:`~stackopt.Result.rollout`).

    Attributes
    ----------
    x : ndarray, shape (T+1, n)
        The states.
    u_leader : ndarray, shape (T, m_L)
        The leader's controls.
    u_follower : ndarray, shape (T, m_F), or list of them
        The followers' controls (a list, one per follower, for a sequence).
    leader_cost, follower_cost : float
        The TRUE costs of the play, as ``Result.leader_cost`` (a list of
        follower costs for a sequence).
    """

    x: FloatArray
    u_leader: FloatArray
    u_follower: Any
    leader_cost: float
    follower_cost: Any


@dataclass
class Result(Outcome):
    """A realized play of the game.

    The leader announces a strategy computed under its belief; the follower
    plays its TRUE best response to it.  ``x``, ``u_leader`` and
    ``u_follower`` are what really happens.

    Attributes
    ----------
    x : ndarray, shape (T+1, n)
        State trajectory.
    u_leader, u_follower : ndarray, shape (T, m_L) and (T, m_F)
        Realized controls.  A game with a sequence of followers has
        ``u_follower`` a list, one (T, m_j) array per follower.
    leader_cost, follower_cost : float
        Total costs :math:`J^i_{0:T}` (including the constant :math:`x_0`
        stage term), each with the player's TRUE cost; ``follower_cost`` a
        list (one per follower) with a sequence of followers.
    status : Status
        Outcome of the solve; the numbers are NaN unless ``status.ok``.
    info : str
        ``"open_loop"`` or ``"feedback"``.
    K_leader, K_follower : ndarray or None, shape (T, m_L, n) and (T, m_F, n)
        Feedback gains (feedback information only):
        :math:`u^L_t = -K^L_t x_t`, :math:`u^F_t = -K^F_t (A x_t + B^L u^L_t)`;
        with a sequence of followers ``K_follower`` is a list of (T, m_j, n)
        arrays, :math:`u^j_t = -K^j_t (A x_t + B^L u^L_t)`.
    residuals : dict of str to float
        The checks of the shared pipeline (:mod:`stackopt.pipeline.realize`), each a
        relative residual: the leader's conditions against its belief
        (``leader_*``, ``tpbvp``), the TRUE follower's optimality at the
        realized play (``follower_*``), constraint violations
        (``leader_feasibility``, ``follower_feasibility``) and ``dynamics``.
    stats : SolverStats
        Solver report; ``stats.extra["accuracy"]`` says which residual failed.
    follower_unique : bool or None
        Whether the follower's best response to the announced strategy is
        unique; when it is not, the reported one is the response the leader
        planned for (the optimistic convention).  None: not determined.
    tol : float
        The tolerance the residuals were graded against.
    planned_leader_cost : float
        The leader's ANTICIPATED cost of the returned strategy: its cost on the
        play it planned for (its belief's response).  With the truth as
        belief it equals ``leader_cost`` (up to the optimistic convention
        when the follower's response is not unique); NaN unless ``status.ok``.
    follower_optimality : {"global", "local"} or None
        How far the TRUE follower's response is certified: ``"global"`` when
        its problem is convex (or the response was verified against an
        independent global solve), ``"local"`` when only first- and
        second-order conditions hold; None for a failed solve.
    leader_optimality : {"global", "stationary"} or None
        How far the leader's strategy is certified against its belief:
        ``"global"`` when no strategy is better against that belief (the
        leader's problem is convex for the backend: ``lq`` and ``qp``; or
        the ``global`` backend proved it to its gap, or ``certify=True``
        certified it), ``"stationary"`` when only the leader's first-order
        conditions are checked (``casadi``: KKT, at an MPCC B-stationarity;
        ``ilq``: the stagewise fixed point), which for a non-convex leader
        problem need not be a minimum; None for a failed solve.
    problem : Problem or None
        What the result was solved from (game, x0, info, belief, backend,
        options), set by :func:`stackopt.solve`; None for a result built
        otherwise (e.g. :meth:`tail`).
    lower_bound : float
        A proved lower bound on the leader's anticipated cost (against its
        belief; its true cost when the belief is the truth): the global
        backend's (SCIP's dual bound), or the certificate's of
        ``solve(..., certify=True)``.  NaN when no bound was proved (every
        other backend).  Set whatever the status (a ``user_limit`` solve
        reports the bound it reached).
    certified : bool or None
        ``solve(..., certify=True)`` only: True when the global backend
        proved that no plan is better than the returned one (its
        ``planned_leader_cost`` is within the certificate's gap of
        ``lower_bound``), False when it found a better plan (in
        ``stats.extra["certificate"]``), None when undecided (the global
        solve stopped early) or not asked for.
    """

    x: FloatArray
    u_leader: FloatArray
    u_follower: FloatArray
    leader_cost: float
    follower_cost: float
    status: Status
    info: str
    K_leader: FloatArray | None = None
    K_follower: FloatArray | None = None
    residuals: dict[str, float] = field(default_factory=dict)
    stats: SolverStats = field(default_factory=lambda: SolverStats(backend=""))
    follower_unique: bool | None = True
    tol: float = float("nan")
    k_leader: FloatArray | None = None
    k_follower: FloatArray | None = None
    policy_dynamics: tuple[FloatArray, FloatArray] | None = None
    follower_cross: tuple[FloatArray, FloatArray] | None = None
    planned_leader_cost: float = float("nan")
    follower_optimality: str | None = None
    leader_optimality: str | None = None
    lower_bound: float = float("nan")
    certified: bool | None = None
    problem: Problem | None = None

    def rollout(self, x0: Any) -> Rollout:
        r"""Play the returned strategy from a new initial state ``x0``.

        A feedback result plays its policies stage by stage from ``x0``:
        :math:`u^L_t = k^L_t - K^L_t x_t` and the followers'
        :meth:`follower_policy` of :math:`(x_t, u^L_t)`, through the game's
        own dynamics.  On a :class:`~stackopt.NonlinearGame` (or a constrained
        general game) those policies are the LOCAL affine approximations
        around the solved play (an iterated-LQ fixed point): the rollout
        applies them, unchanged, to the nonlinear dynamics, so far from the
        solved trajectory it is not the equilibrium of the new initial state
        (solve again from ``x0`` for that).  An open-loop result announced
        controls, not a policy: the rollout plays the same controls
        ``u_leader`` and ``u_follower`` from ``x0`` (what the announcement
        implies when the play does not re-optimize; the followers' best
        response to it from another state generally differs).

        Parameters
        ----------
        x0 : array_like, shape (n,)
            The new initial state.

        Returns
        -------
        Rollout
            States, controls and the TRUE costs of the play.

        Raises
        ------
        GameError
            For a result that is not ``ok`` (its numbers are NaN), one not
            returned by :func:`stackopt.solve` (no game), or a bad ``x0``.
        """
        from .exceptions import GameError

        game = None if self.problem is None else self.problem.game
        if game is None:
            raise GameError("rollout needs the game of the result: call it on a result of "
                            "stackopt.solve")
        if not self.status.ok:
            raise GameError(f"rollout needs an ok result, this one is {self.status.value}")
        x0v = game.check_x0(x0)
        many = isinstance(self.u_follower, list)
        T = self.u_leader.shape[0]
        x = np.empty((T + 1, x0v.size))
        x[0] = x0v
        uL = np.array(self.u_leader, dtype=float)
        parts = [np.array(u, dtype=float) for u in self.u_follower] if many \
            else [np.array(self.u_follower, dtype=float)]
        policy = self.policy_dynamics is not None
        # far from the solved play a nonlinear system may overflow: the costs say so (inf)
        with np.errstate(all="ignore"):
            for t in range(T):
                if policy:
                    uL[t] = self.leader_policy(t, x[t])
                    for j, part in enumerate(parts):
                        part[t] = self.follower_policy(t, x[t], uL[t], j if many else None)
                x[t + 1] = game.step(x[t], uL[t], np.concatenate([p[t] for p in parts]), t)
            uF: Any = parts if many else parts[0]
            follower = game.follower_cost(x, uL, uF)
            return Rollout(x=x, u_leader=uL, u_follower=uF,
                           leader_cost=float(game.leader_cost(x, uL, uF)),
                           follower_cost=[float(c) for c in follower] if many
                           else float(follower))

    def leader_policy(self, t: int, x: Any) -> FloatArray:
        r"""The leader's feedback policy at stage ``t``: :math:`u^L_t = k^L_t - K^L_t x`.

        Parameters
        ----------
        t : int
            Stage, ``0 <= t < T``.
        x : array_like, shape (n,)
            Any state (not only the nominal one).

        Returns
        -------
        ndarray, shape (m_L,)
            :math:`-K^L_t x` on an LQ game (:math:`k^L_t = 0`).

        Raises
        ------
        GameError
            For a result without feedback gains, or a bad ``t`` or ``x``.
        """
        K = self._gain(self.K_leader, t, "leader_policy")
        u = -(K @ self._vector(x, K.shape[1], "x"))
        return u if self.k_leader is None else u + self.k_leader[t]

    def follower_policy(self, t: int, x: Any, u_leader: Any,
                        follower: int | None = None) -> FloatArray:
        r"""The follower's policy at ``t``: :math:`u^F_t = k^F_t - K^F_t (A_t x + B^L_t u^L)`.

        The follower sees the leader's action of the stage (the paper's
        feedback information pattern).

        Parameters
        ----------
        t : int
            Stage, ``0 <= t < T``.
        x : array_like, shape (n,)
            Any state.
        u_leader : array_like, shape (m_L,)
            Any leader action.
        follower : int, optional
            With a sequence of followers: which one (required then).

        Returns
        -------
        ndarray, shape (m_F,)
            :math:`-K^F_t (A x + B^L u^L)` on an LQ game.

        Raises
        ------
        GameError
            For a result without feedback gains, or a bad ``t``, ``x``,
            ``u_leader`` or ``follower``.
        """
        gains = self.K_follower
        if isinstance(gains, list):
            from .exceptions import GameError

            if isinstance(follower, bool) or not isinstance(follower, (int, np.integer)) \
                    or not 0 <= follower < len(gains):
                raise GameError(f"follower must be an index in 0..{len(gains) - 1} (this "
                                f"result has {len(gains)} followers), got {follower!r}")
            # the offsets and direct reactions of a general game stack the followers' rows
            first = sum(int(g.shape[1]) for g in gains[:int(follower)])
            rows = slice(first, first + int(gains[int(follower)].shape[1]))
            gains = gains[int(follower)]
        else:
            rows = slice(None)
        K = self._gain(gains, t, "follower_policy")
        assert self.policy_dynamics is not None
        A, BL = (M[t] if M.ndim == 3 else M for M in self.policy_dynamics)
        pre = A @ self._vector(x, A.shape[1], "x") \
            + BL @ self._vector(u_leader, BL.shape[1], "u_leader")
        u = -(K @ pre)
        if self.follower_cross is not None:
            # a general game's follower also reacts directly to (x, u^L) through its
            # stage cost's cross terms: u^F = k^F - K^F (A x + B^L u^L) - D^x x - D^L u^L
            Dx, DL = self.follower_cross
            u -= Dx[t, rows] @ self._vector(x, Dx.shape[2], "x") \
                + DL[t, rows] @ self._vector(u_leader, DL.shape[2], "u_leader")
        return u if self.k_follower is None else u + self.k_follower[t, rows]

    def _gain(self, K: FloatArray | None, t: Any, what: str) -> FloatArray:
        from .exceptions import GameError

        if K is None or self.policy_dynamics is None:
            raise GameError(f"{what} needs a feedback result (info='feedback'), this one is "
                            f"{self.info!r}")
        T = K.shape[0]
        if isinstance(t, bool) or not isinstance(t, (int, np.integer)) or not 0 <= t < T:
            raise GameError(f"t must be an integer stage in 0..{T - 1}, got {t!r}")
        return K[int(t)]

    @staticmethod
    def _vector(value: Any, size: int, name: str) -> FloatArray:
        from .games.validation import as_vector

        return as_vector(value, name, size)

    def tail(self, start: int) -> Result:
        """The same play from stage ``start`` on: a warm start for re-planning there.

        Parameters
        ----------
        start : int
            A stage ``0 <= start < T``.

        Returns
        -------
        Result
            States ``x[start:]``, controls and gains from ``start``; the same
            status, info, tolerance and solver report.
        """
        def cut(a: Any) -> Any:
            if isinstance(a, list):
                return [item[start:] for item in a]
            return None if a is None else a[start:]

        dynamics = self.policy_dynamics
        if dynamics is not None:
            dynamics = (dynamics[0][start:] if dynamics[0].ndim == 3 else dynamics[0],
                        dynamics[1][start:] if dynamics[1].ndim == 3 else dynamics[1])
        return Result(x=self.x[start:], u_leader=self.u_leader[start:],
                      u_follower=cut(self.u_follower), leader_cost=float("nan"),
                      follower_cost=_nan_costs(self.follower_cost),
                      status=self.status, info=self.info,
                      K_leader=cut(self.K_leader), K_follower=cut(self.K_follower),
                      stats=self.stats, follower_unique=self.follower_unique, tol=self.tol,
                      follower_optimality=self.follower_optimality,
                      leader_optimality=self.leader_optimality,
                      k_leader=cut(self.k_leader), k_follower=cut(self.k_follower),
                      policy_dynamics=dynamics,
                      follower_cross=None if self.follower_cross is None else (
                          self.follower_cross[0][start:], self.follower_cross[1][start:]))

    def to_dict(self) -> dict[str, Any]:
        """The result as JSON-serializable data (arrays as nested lists, NaN as None).

        Returns
        -------
        dict
            Every field; ``stats`` as a dict with only its JSON-serializable
            ``extra`` entries.
        """
        data: dict[str, Any] = {
            "status": self.status.value, "info": self.info,
            "leader_cost": self.leader_cost, "follower_cost": self.follower_cost,
            "planned_leader_cost": self.planned_leader_cost,
            "follower_optimality": self.follower_optimality,
            "leader_optimality": self.leader_optimality,
            "lower_bound": self.lower_bound, "certified": self.certified,
            "x": self.x, "u_leader": self.u_leader, "u_follower": self.u_follower,
            "K_leader": self.K_leader, "K_follower": self.K_follower,
            "residuals": self.residuals, "follower_unique": self.follower_unique,
            "tol": self.tol,
            "success": self.success, "message": self.message,
            "stats": stats_dict(self.stats),
        }
        return jsonable(data)

    def summary(self) -> str:
        """A short human-readable report: status, costs, sizes and the residuals.

        Returns
        -------
        str
            Several lines, e.g. for ``print(result.summary())``.
        """
        T, n = self.u_leader.shape[0], self.x.shape[1]
        unique = {True: "unique", False: "not unique", None: "uniqueness unknown"}
        lines = [f"stackopt result ({self.stats.backend}, {self.info}, "
                 f"method {self.stats.method or '-'})",
                 f"  status          {self.status.value}"
                 + (f" ({self.stats.extra.get('accuracy')})"
                    if self.status.value != "optimal" else ""),
                 f"  horizon, states T = {T}, n = {n}",
                 f"  leader cost     {self.leader_cost:.10g}",
                 f"  planned cost    {self.planned_leader_cost:.10g} (against the belief"
                 + ("" if self.leader_optimality is None
                    else f"; {self.leader_optimality} plan") + ")",
                 *_bound_lines(self),
                 f"  follower cost   {_format_costs(self.follower_cost, '.10g')}",
                 f"  follower BR     {unique[self.follower_unique]}"
                 + ("" if self.follower_optimality is None
                    else f", {self.follower_optimality} optimum"),
                 f"  solve time      {self.stats.solve_time * 1e3:.3g} ms"]
        if self.residuals:
            lines.append(f"  residuals (relative, tol {self.tol:g}):")
            lines += [f"    {k:<24} {v:.2e}" for k, v in self.residuals.items()]
        return "\n".join(lines)

    def __repr__(self) -> str:
        T = self.u_leader.shape[0]
        return (
            f"Result(info={self.info!r}, status={self.status.value!r}, T={T}, "
            f"leader_cost={self.leader_cost:.6g}, "
            f"follower_cost={_format_costs(self.follower_cost, '.6g')}, "
            f"backend={self.stats.backend!r})"
        )


def _bound_lines(result: Result) -> list[str]:
    """The summary's lines of a proved bound and a certificate (none without them)."""
    lines = []
    if np.isfinite(result.lower_bound):
        lines.append(f"  lower bound     {result.lower_bound:.10g} (proved, leader's cost)")
    if result.certified is not None:
        lines.append(f"  certified       {'global optimum' if result.certified else 'NOT global'}")
    return lines


def _format_costs(cost: Any, spec: str) -> str:
    """A cost, or a list of them (one per follower), formatted with ``spec``."""
    if isinstance(cost, list):
        return "[" + ", ".join(format(c, spec) for c in cost) + "]"
    return format(cost, spec)


def _nan_costs(cost: Any) -> Any:
    """NaN in the shape of a cost or a list of them (a tail's costs are not computed)."""
    return [float("nan")] * len(cost) if isinstance(cost, list) else float("nan")


def stats_dict(stats: SolverStats) -> dict[str, Any]:
    """A solver report as a dict (its ``extra`` made JSON-serializable by :func:`jsonable`)."""
    return {"backend": stats.backend, "method": stats.method, "raw_status": stats.raw_status,
            "iterations": stats.iterations, "solve_time": stats.solve_time,
            "extra": stats.extra}


def jsonable(value: Any) -> Any:
    """``value`` with arrays as lists, numpy scalars as Python ones, non-finite floats as None."""
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, dict):
        items = ((str(k), jsonable(v)) for k, v in value.items())
        return {k: v for k, v in items if v is not _SKIP}
    if isinstance(value, (list, tuple)):
        return [v for v in map(jsonable, value) if v is not _SKIP]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if np.isfinite(value) else None
    if value is None or isinstance(value, str):
        return value
    return _SKIP


_SKIP = object()


@dataclass
class SimulationResult(Outcome):
    """A play with belief updates (paper Sec. III-B).

    Attributes
    ----------
    x, u_leader, u_follower : ndarray
        The composite realized trajectory and controls.
    leader_cost, follower_cost : float
        Total costs over :math:`[0, T]` with the TRUE costs.
    segment_costs : ndarray, shape (K,)
        Leader cost of each segment between updates; the last holds the
        terminal term.  They add up to ``leader_cost``.
    beliefs : list
        The follower model assumed on each segment.
    update_times : ndarray of int, shape (K,)
        Start of each segment (``update_times[0] == 0``).
    status : Status
        Worst status over the segment solves.
    info : str
        ``"open_loop"`` or ``"feedback"``.
    K_leader, K_follower : ndarray or None
        Realized gains (feedback only), shapes (T, m_L, n) and (T, m_F, n).
    segments : list of Result
        The per-update solves (each over its remaining horizon); shorter than
        ``update_times`` when a segment's solve failed (the play stops there).

    Notes
    -----
    ``success`` and ``message`` are those of the worst segment: the
    simulation succeeds when every segment's solve is ``optimal``.
    """

    x: FloatArray
    u_leader: FloatArray
    u_follower: FloatArray
    leader_cost: float
    follower_cost: float
    segment_costs: FloatArray
    beliefs: list[Any]
    update_times: NDArray[np.int_]
    status: Status
    info: str
    K_leader: FloatArray | None = None
    K_follower: FloatArray | None = None
    segments: list[Result] = field(default_factory=list)

    @property
    def tol(self) -> float:  # type: ignore[override]
        """The tolerance of the segments' residuals (NaN without a segment)."""
        return self.segments[0].tol if self.segments else float("nan")

    @property
    def message(self) -> str:
        """One line: the status and, unless every segment is optimal, the worst segment's why.

        E.g. ``"optimal_inaccurate: segment 1 (t = 5): follower_stationarity = ..."``.
        """
        worst = next((k for k, seg in enumerate(self.segments) if seg.status is self.status
                      and seg.status is not Status.OPTIMAL), None)
        if worst is None:
            return (f"{self.status.value}: every segment's residuals within tol {self.tol:g}"
                    if self.segments else f"{self.status.value}: no segment solved")
        why = self.segments[worst].message.split(": ", 1)[-1]
        return f"{self.status.value}: segment {worst} (t = {int(self.update_times[worst])}): {why}"

    def _segment_rows(self) -> list[dict[str, Any]]:
        """One row per update: its stages, belief, leader cost and solve's status."""
        T = self.u_leader.shape[0]
        bounds = [*map(int, self.update_times), T]
        rows = []
        for k, (start, stop) in enumerate(zip(bounds[:-1], bounds[1:])):
            seg = self.segments[k] if k < len(self.segments) else None
            rows.append({"start": start, "stop": stop, "belief": describe_belief(self.beliefs[k]),
                         "leader_cost": float(self.segment_costs[k]),
                         "status": "not solved" if seg is None else seg.status.value,
                         "message": "an earlier segment failed" if seg is None else seg.message,
                         "planned_leader_cost": float("nan") if seg is None
                         else seg.planned_leader_cost,
                         "backend": "" if seg is None else seg.stats.backend})
        return rows

    def to_dict(self) -> dict[str, Any]:
        """The simulation as JSON-serializable data (arrays as nested lists, NaN as None).

        Returns
        -------
        dict
            ``status``, ``success``, ``message``, ``info``, both total costs,
            the play (``x``, ``u_leader``, ``u_follower``, the gains),
            ``update_times``, ``segment_costs`` and ``segments``: per update its
            ``start`` and ``stop`` stages, the ``belief`` (``describe_belief``),
            the segment's ``leader_cost``, the solve's ``status``, ``message``,
            ``planned_leader_cost`` (over its remaining horizon) and ``backend``.
        """
        return jsonable({
            "status": self.status.value, "success": self.success, "message": self.message,
            "info": self.info, "leader_cost": self.leader_cost,
            "follower_cost": self.follower_cost, "x": self.x, "u_leader": self.u_leader,
            "u_follower": self.u_follower, "K_leader": self.K_leader,
            "K_follower": self.K_follower, "update_times": self.update_times,
            "segment_costs": self.segment_costs, "segments": self._segment_rows()})

    def summary(self) -> str:
        """A short report: status, the total costs, and a line per segment.

        Returns
        -------
        str
            Several lines, e.g. for ``print(sim.summary())``.
        """
        lines = [f"stackopt simulation ({self.info}, {len(self.update_times)} segments, "
                 f"T = {self.u_leader.shape[0]})",
                 f"  status          {self.message}",
                 f"  leader cost     {self.leader_cost:.10g}",
                 f"  follower cost   {_format_costs(self.follower_cost, '.10g')}",
                 "  segment  stages     leader cost       status              belief"]
        for k, row in enumerate(self._segment_rows()):
            label = _belief_label(row["belief"])
            lines.append(f"  {k:<8} {row['start']:>3}..{row['stop']:<5} "
                         f"{row['leader_cost']:<17.10g} {row['status']:<19} {label[:60]}")
        return "\n".join(lines)

    def __repr__(self) -> str:
        return (
            f"SimulationResult(info={self.info!r}, status={self.status.value!r}, "
            f"update_times={self.update_times.tolist()}, leader_cost={self.leader_cost:.6g})"
        )


def _belief_label(described: Any) -> str:
    """A ``describe_belief`` on one line: ``truth``, ``QuadraticCost(Q=..., R=...)``."""
    if isinstance(described, list):
        return "[" + ", ".join(map(_belief_label, described)) + "]"
    if isinstance(described, dict):
        entries = {k: np.ravel(np.asarray(described[k], dtype=float)) for k in ("Q", "R")}
        return f"{described['kind']}(" + ", ".join(
            f"{k}={np.array2string(v, precision=3, separator=' ')}"
            for k, v in entries.items()) + ")"
    return str(described)


def describe_belief(belief: Any) -> Any:
    """A belief as data: ``"truth"`` for None, a quadratic cost's matrices, else its class.

    A sequence (one belief per follower) is described entry by entry.
    """
    if belief is None:
        return "truth"
    if isinstance(belief, (list, tuple)):
        return [describe_belief(b) for b in belief]
    cost = getattr(belief, "quadratic", None) or belief
    if all(hasattr(cost, k) for k in ("Q", "R", "Q_terminal")):
        return {"kind": type(cost).__name__,
                "Q": jsonable(cost.Q), "R": jsonable(cost.R),
                "Q_terminal": jsonable(cost.Q_terminal)}
    return type(belief).__name__
