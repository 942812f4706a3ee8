r"""The exact quadratic data of an open-loop game whose followers solve LPs or convex QPs.

Every piece of the game is read from its CasADi callables on symbols of the
whole play, stacked in one vector

.. math::

    v = (x_1, \dots, x_T,\ u^L_0, \dots, u^L_{T-1},\ u^1_0, \dots, u^1_{T-1},\ \dots,
         u^k_0, \dots, u^k_{T-1}),

with :math:`x_0` the given initial state (a :class:`~stackopt.Bilevel`
problem is its one-stage game: ``v`` holds its dummy state, ``x`` and ``y``).
An expression is accepted as quadratic when its Hessian in :math:`v` is
constant (``casadi.depends_on(hessian, v)`` is False: CasADi's own symbolic
test) and as affine when ``casadi.is_linear`` holds; the coefficients are
then exact evaluations at :math:`v = 0`.

Follower :math:`j` chooses its own controls and the states (the dynamics
are equality rows of its problem), so its problem at the others' fixed
variables is

.. math::

    \min_{v_{D_j}}\ \tfrac12 v^\top H_j v + c_j^\top v
    \quad\text{s.t.}\quad A_j v + b_j \le 0,\ E_j v + e_j = 0,

with :math:`D_j` its decision indices, convex when :math:`H_j[D_j, D_j]
\succeq 0` (checked exactly, by its eigenvalues).  The leader's objective
and constraints may be any quadratics (convex or not).  A leader of its
follower's multipliers (a :class:`~stackopt.Bilevel` problem's ``duals``,
:class:`~stackopt.games.pricing.Pricing`) has its rows read as quadratics in
:math:`(v, \lambda, \nu)`, the follower's multipliers of the rows above
(``GameProgram.named_duals`` maps them to the problem's groups), so a
price-times-quantity term :math:`\nu\, y` is one bilinear entry.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ...exceptions import GameError
from ...games.pricing import Pricing, pricing_of

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int_]

#: A follower's reduced Hessian is convex when its smallest eigenvalue is above
#: ``-PSD_TOL * max(1, max |H|)``.
PSD_TOL = 1e-9


@dataclass(frozen=True)
class Quadratic:
    r"""Rows :math:`q_i(v) = \tfrac12 v^\top H_i v + c_i^\top v + d_i`.

    ``H`` (p, N, N), ``c`` (p, N), ``d`` (p,).
    """

    H: FloatArray
    c: FloatArray
    d: FloatArray

    @property
    def rows(self) -> int:
        """The number of rows p."""
        return int(self.d.size)

    @property
    def linear(self) -> bool:
        """Whether every row is affine (all Hessians zero)."""
        return not np.any(self.H)

    def value(self, v: FloatArray) -> FloatArray:
        """The rows at ``v``, shape (p,)."""
        return 0.5 * np.einsum("i,pij,j->p", v, self.H, v) + self.c @ v + self.d


@dataclass(frozen=True)
class FollowerData:
    """One follower's problem: decisions ``own``, objective, rows ``ineq <= 0`` and ``eq = 0``."""

    name: str
    own: IntArray
    objective: Quadratic
    ineq: Quadratic
    eq: Quadratic


@dataclass(frozen=True)
class GameProgram:
    """The stacked variables' layout and every player's exact quadratic data.

    ``offsets`` maps ``"x"`` (T n), ``"u_leader"`` (T m_L) and ``"u_follower[j]"``
    (T m_j) to slices of ``v``; ``lower`` / ``upper`` are the variables' own
    bounds (the leader's and the followers', and none on the states).
    """

    size: int
    offsets: dict[str, slice]
    lower: FloatArray
    upper: FloatArray
    objective: Quadratic
    ineq: Quadratic
    eq: Quadratic
    followers: tuple[FollowerData, ...]
    #: A leader of the follower's multipliers: its multipliers in the groups of
    #: :class:`~stackopt.games.pricing.Pricing`, from the follower's ``(lambda, nu)``.
    named_duals: Callable[[Any, Any], dict[str, Any]] | None = None

    @property
    def pairs(self) -> int:
        """The number of complementarity pairs (the followers' inequality rows)."""
        return sum(f.ineq.rows for f in self.followers)

    def leader_point(self, v: FloatArray, duals: list[tuple[FloatArray, FloatArray]]
                     ) -> FloatArray:
        r"""The point of the leader's rows: ``v``, and the follower's multipliers.

        :math:`(v, \lambda, \nu)` when the leader's functions take them
        (``named_duals``).
        """
        if self.named_duals is None:
            return v
        lam, nu = duals[0]
        return np.concatenate([v, lam, nu])


def _expression(ca: Any, value: Any, what: str) -> Any:
    try:
        expr = ca.vertcat(*value) if isinstance(value, (list, tuple)) else ca.SX(value)
    except Exception:
        raise GameError(f"{what} must return a CasADi expression, got "
                        f"{type(value).__name__}") from None
    return ca.vec(expr)


def _quadratic(ca: Any, expr: Any, v: Any, what: str, degree: int) -> Quadratic:
    """The rows of ``expr`` as :class:`Quadratic` data, or a GameError naming ``what``.

    ``degree`` 1 asks for affine rows, 2 for quadratic ones.
    """
    N = int(v.numel())
    p = int(expr.numel())
    if p == 0:
        return Quadratic(np.zeros((0, N, N)), np.zeros((0, N)), np.zeros(0))
    if degree == 1:
        if not ca.is_linear(expr, v):
            raise GameError(f"{what} is not affine")
        fn = ca.Function("affine", [v], [ca.jacobian(expr, v), expr])
        J, d = (np.asarray(a, dtype=float) for a in fn(np.zeros(N)))
        return Quadratic(np.zeros((p, N, N)), J.reshape(p, N), d.ravel())
    H = np.zeros((p, N, N))
    rows = []
    for i in range(p):
        hess = ca.hessian(expr[i], v)[0]
        if ca.depends_on(hess, v):
            row = f" (row {i})" if p > 1 else ""
            raise GameError(f"{what}{row} is not quadratic: its Hessian is not constant (the "
                            f"global backend takes linear or quadratic functions only)")
        rows.append(hess)
    fn = ca.Function("quadratic", [v], [*rows, ca.jacobian(expr, v), expr])
    out = [np.asarray(a, dtype=float) for a in fn(np.zeros(N))]
    for i in range(p):
        H[i] = 0.5 * (out[i] + out[i].T)
    if not (np.all(np.isfinite(H)) and np.all(np.isfinite(out[p]))
            and np.all(np.isfinite(out[p + 1]))):
        raise GameError(f"{what} has non-finite coefficients")
    return Quadratic(H, out[p].reshape(p, N), out[p + 1].ravel())


def _stack(parts: list[Quadratic], N: int) -> Quadratic:
    parts = [q for q in parts if q.rows]
    if not parts:
        return Quadratic(np.zeros((0, N, N)), np.zeros((0, N)), np.zeros(0))
    return Quadratic(np.concatenate([q.H for q in parts]), np.vstack([q.c for q in parts]),
                     np.concatenate([q.d for q in parts]))


def _bound_rows(index: IntArray, lo: FloatArray, hi: FloatArray, N: int) -> Quadratic:
    """``lo - v_i <= 0`` and ``v_i - hi <= 0`` for the finite bounds of ``v[index]``."""
    c, d = [], []
    for i, low, high in zip(index, lo, hi):
        if np.isfinite(low):
            row = np.zeros(N)
            row[i] = -1.0
            c.append(row)
            d.append(low)
        if np.isfinite(high):
            row = np.zeros(N)
            row[i] = 1.0
            c.append(row)
            d.append(-high)
    p = len(d)
    return Quadratic(np.zeros((p, N, N)), np.array(c).reshape(p, N), np.array(d, dtype=float))


class _Play:
    """The symbols of the play: states, the leader's and every follower's controls, by stage."""

    def __init__(self, ca: Any, game: Any, x0: FloatArray) -> None:
        T, n, mL, ms = game.horizon, game.n, game.m_leader, game.m_followers
        sizes = [("x", T * n), ("u_leader", T * mL)] + [
            (f"u_follower[{j}]", T * m) for j, m in enumerate(ms)]
        self.offsets: dict[str, slice] = {}
        start = 0
        for key, size in sizes:
            self.offsets[key] = slice(start, start + size)
            start += size
        self.size = start
        self.v = ca.SX.sym("v", start)

        def block(key: str, m: int) -> list[Any]:
            s = self.offsets[key]
            return [self.v[s.start + t * m: s.start + (t + 1) * m] for t in range(T)]

        self.x = [ca.DM(x0)] + block("x", n)
        self.u_leader = block("u_leader", mL)
        self.u_followers = [block(f"u_follower[{j}]", m) for j, m in enumerate(ms)]
        self.u_stacked = [ca.vertcat(*(u[t] for u in self.u_followers)) for t in range(T)]
        rows = []
        Bs = game.B_followers
        for t in range(T):
            nxt = ca.mtimes(ca.DM(game.A_at(t)), self.x[t]) \
                + ca.mtimes(ca.DM(game.B_leader_at(t)), self.u_leader[t])
            for B, u in zip(Bs, self.u_followers):
                nxt += ca.mtimes(ca.DM(B[t] if B.ndim == 3 else B), u[t])
            rows.append(self.x[t + 1] - nxt)
        self.dynamics = ca.vertcat(*rows)


def _player(ca: Any, play: _Play, game: Any, model: Any, own: list[Any], name: str,
            others: list[Any], decisions: IntArray | None = None, over: Any = None
            ) -> tuple[Quadratic, Quadratic, Quadratic]:
    """A player's (objective, inequality rows, equality rows) on the play's symbols.

    ``own`` are its controls by stage (what ``inequalities`` / ``equalities``
    receive), ``others`` what its functions receive as ``u_follower``; the
    bounds on its own controls are NOT among the rows (the caller places them).
    A follower's ``decisions`` (indices of v) must enter its rows affinely:
    quadratic terms in them would make its feasible set non-polyhedral and its
    constraint gradients variable.  ``over``: the symbols the rows are
    quadratic in (default ``v``; a leader of the follower's multipliers:
    ``v`` and the multipliers, :func:`game_program`).
    """
    v = play.v if over is None else over
    N = int(v.numel())

    def rows_of(expr: Any, what: str) -> Quadratic:
        q = _quadratic(ca, expr, v, what, 2)
        if decisions is not None and q.rows:
            bad = np.flatnonzero(np.any(q.H[:, decisions, :] != 0.0, axis=(1, 2)))
            if bad.size:
                raise GameError(f"{what} (row {int(bad[0])}) is not affine in the follower's "
                                f"own decisions (the global backend takes follower "
                                f"constraints affine in them, quadratic in the leader's)")
        return q

    T, off = game.horizon, game.time_offset
    cost = model.terminal_cost(play.x[T])
    for t in range(T):
        cost = cost + model.stage_cost(play.x[t], play.u_leader[t], others[t], t + off)
    objective = _quadratic(ca, _expression(ca, cost, f"{name}.stage_cost"), v,
                           f"{name}.stage_cost", 2)
    ineq: list[Quadratic] = []
    eq: list[Quadratic] = []
    for k, con in enumerate(model.linear_constraints):
        rhs = con.rhs_over(T, off)
        Cx = con.state_matrix(game.n)
        rows = []
        for t in range(T):
            keep = np.flatnonzero(np.isfinite(rhs[t]))
            if keep.size:
                rows.append(ca.mtimes(ca.DM(Cx[keep]), play.x[t])
                            + ca.mtimes(ca.DM(con.C_u[keep]), own[t]) - ca.DM(rhs[t][keep]))
        expr = ca.vertcat(*rows) if rows else ca.SX(0, 1)
        target = eq if con.equality else ineq
        target.append(rows_of(expr, f"{name}.linear_constraints[{k}]"))
    for attr, target in (("inequalities", ineq), ("equalities", eq),
                         ("joint_inequalities", ineq), ("joint_equalities", eq)):
        fn = getattr(model, attr)
        if fn is None:
            continue
        joint = attr.startswith("joint")
        rows = [_expression(ca, fn(play.x[t], play.u_leader[t], others[t], t + off) if joint
                            else fn(play.x[t], own[t], t + off), f"{name}.{attr}")
                for t in range(T)]
        target.append(rows_of(ca.vertcat(*rows), f"{name}.{attr}"))
    return objective, _stack(ineq, N), _stack(eq, N)


def _check_convex(follower: FollowerData, name: str) -> None:
    own = follower.own
    H = follower.objective.H[0][np.ix_(own, own)]
    scale = max(1.0, float(np.max(np.abs(H), initial=0.0)))
    if own.size and float(np.linalg.eigvalsh(H)[0]) < -PSD_TOL * scale:
        raise GameError(f"{name}.stage_cost is not convex in the follower's own decisions "
                        f"(its Hessian has a negative eigenvalue): the follower's KKT "
                        f"conditions would not characterize its response")


def game_program(game: Any, x0: FloatArray, beliefs: tuple[Any, ...],
                 names: list[str]) -> GameProgram:
    """The :class:`GameProgram` of an open-loop ConvexGame against the believed followers.

    Parameters
    ----------
    game : ConvexGame
        Its leader and dynamics; ``beliefs`` replace its followers (one each).
    x0 : ndarray, shape (n,)
    beliefs : tuple of PlayerModel
        The follower models the leader plans against.
    names : list of str
        Each model's name for the messages (``"follower"``, ``"belief[1]"``).

    Raises
    ------
    GameError
        Naming the piece that is not quadratic (an objective), not affine (a
        follower's constraint rows) or not quadratic (a leader's rows), or a
        follower objective that is not convex in its own decisions.
    """
    import casadi as ca

    play = _Play(ca, game, x0)
    N = play.size
    T = game.horizon
    lower, upper = np.full(N, -np.inf), np.full(N, np.inf)
    lo, hi = game.leader.bounds_over(game.m_leader, T, game.time_offset)
    lower[play.offsets["u_leader"]], upper[play.offsets["u_leader"]] = lo.ravel(), hi.ravel()
    pricing = pricing_of(game)
    if pricing is None:  # the leader's rows in v (read first: its refusals come first)
        leader = _player(ca, play, game, game.leader, play.u_leader, "leader", play.u_stacked)
    dynamics = _quadratic(ca, play.dynamics, play.v, "the dynamics", 1)
    followers = []
    f_rows: list[int] = []
    states = np.arange(play.offsets["x"].start, play.offsets["x"].stop)
    for j, (model, name) in enumerate(zip(beliefs, names)):
        key = f"u_follower[{j}]"
        index = np.arange(play.offsets[key].start, play.offsets[key].stop)
        flo, fhi = model.bounds_over(game.m_followers[j], T, game.time_offset)
        lower[index], upper[index] = flo.ravel(), fhi.ravel()
        own = np.concatenate([states, index])
        f_obj, f_ineq, f_eq = _player(ca, play, game, model, play.u_followers[j], name,
                                      play.u_followers[j], own)
        f_rows.append(f_ineq.rows)
        data = FollowerData(name, own, f_obj,
                            _stack([f_ineq, _bound_rows(index, flo.ravel(), fhi.ravel(), N)],
                                   N),
                            _stack([f_eq, dynamics], N))
        _check_convex(data, name)
        followers.append(data)
    named, size = None, N
    if pricing is not None:
        # the leader's rows are quadratic in (v, lambda, nu) of its follower
        f = followers[0]
        lam, nu = ca.SX.sym("lam", f.ineq.rows), ca.SX.sym("nu", f.eq.rows)
        over = ca.vertcat(play.v, lam, nu)
        named = _dual_groups(pricing, beliefs[0], f_rows[0], ca.SX.zeros)
        leader = _player(ca, play, game, pricing.bind(game.leader, named(lam, nu)),
                         play.u_leader, "leader", play.u_stacked, over=over)
        size = int(over.numel())
    objective, ineq, eq = leader
    return GameProgram(N, play.offsets, lower, upper, objective, ineq,
                       _stack([eq, _widen(dynamics, size)], size), tuple(followers), named)


def _widen(q: Quadratic, size: int) -> Quadratic:
    """Rows over ``v`` as rows over ``(v, ...)`` of ``size`` (zero coefficients after ``v``)."""
    N = q.c.shape[1]
    if size == N:
        return q
    H = np.zeros((q.rows, size, size))
    H[:, :N, :N] = q.H
    c = np.zeros((q.rows, size))
    c[:, :N] = q.c
    return Quadratic(H, c, q.d)


def _dual_groups(pricing: Pricing, model: Any, constraints: int, zeros: Any
                 ) -> Callable[[Any, Any], dict[str, Any]]:
    """The follower's ``(lambda, nu)`` of :func:`game_program`'s rows by the pricing's groups.

    Its inequality rows are its constraints' then its bounds' (per variable,
    the finite lower then the finite upper, :func:`_bound_rows`); its
    equality rows its equalities' then the dynamics'.
    """
    n = pricing.n_follower
    lower: dict[int, int] = {}
    upper: dict[int, int] = {}
    k = constraints
    for i, (lo, hi) in enumerate(zip(model.lower(n), model.upper(n))):
        for rows, bound in ((lower, lo), (upper, hi)):
            if np.isfinite(bound):
                rows[i] = k
                k += 1

    def named(lam: Any, nu: Any) -> dict[str, Any]:
        kind = zeros if not isinstance(lam, np.ndarray) else np.zeros
        return pricing.from_rows(lam, nu, slice(0, constraints), lower, upper, kind)

    return named


__all__ = ["FollowerData", "GameProgram", "PSD_TOL", "Quadratic", "game_program"]
