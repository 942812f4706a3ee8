r"""The ilq differentiator's stage data: the traced models' values and derivatives as tangents.

Per stage, at the stage points of a play, :class:`ModelFunctions` gives a
player's cost model (its Lagrangian's gradient and Hessian when it holds
constraint rows) and :class:`RowFunctions` the dynamics or a player's
constraint rows (:class:`Rows`) linearized, each with its derivatives in the
stage point, the rows' multipliers and the parameters, by one CasADi call;
:class:`Layout` places them among the directions of the fixed points'
unknowns (:mod:`stackopt.sensitivity.ilq`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..backends.ilq.derivatives import constraint_rows
from ..games.nonlinear import NonlinearGame
from ..symbolic import call_on_symbols, column, scalar
from .casadi import Parameters
from .fse import StageData
from .tangent import Tangent

FloatArray = NDArray[np.float64]


def _sizes(game: NonlinearGame) -> tuple[int, int, int, int]:
    return game.n, game.m_leader, sum(game.m_followers), game.horizon


class Layout:
    r"""Where each variable lives among the directions :math:`(\theta, w^a, w^r)`.

    A block's unknowns are :math:`x_1, \dots, x_T` (rows of n), then
    :math:`u^L_0, \dots`, then :math:`u^F_0, \dots`, then the multipliers of
    the strictly active constraint rows (stage by stage, the players in the
    order of ``active``); :math:`x_0` is the parameter ``"x0"`` (when
    differentiated) or a constant.  ``active[which][key]``: the (rows, T)
    mask of player ``key``'s active rows in block ``which`` (0 anticipated,
    1 realized).
    """

    def __init__(self, game: NonlinearGame, params: Parameters,
                 active: tuple[dict[Any, NDArray[np.bool_]], ...] = ({}, {})) -> None:
        self.n, self.mL, self.mF, self.T = _sizes(game)
        self.play = self.T * (self.n + self.mL + self.mF)
        self.ntheta = int(params.theta_value.size)
        self.multipliers: list[dict[Any, NDArray[np.int_]]] = []
        blocks = []
        for masks in active:
            count = self.play
            where = {key: np.full(mask.shape, -1) for key, mask in masks.items()}
            for t in range(self.T):
                for key, mask in masks.items():
                    rows = np.flatnonzero(mask[:, t])
                    where[key][rows, t] = count + np.arange(rows.size)
                    count += rows.size
            self.multipliers.append(where)
            blocks.append(count)
        self.blocks = blocks
        self.p = self.ntheta + sum(blocks)
        where_theta = params.where()
        self.x0 = np.arange(where_theta["x0"].start, where_theta["x0"].stop) \
            if "x0" in where_theta else np.full(self.n, -1)

    def directions(self, which: int) -> int:
        r"""The directions a block's quantities carry: θ and the blocks up to ``which``.

        The anticipated play does not depend on the realized one, so its
        tangents carry only :math:`(\theta, w^a)` (:func:`pad` lifts them).
        """
        return self.ntheta + sum(self.blocks[:which + 1])

    def offset(self, which: int) -> int:
        """The first direction of block 0 (anticipated) or 1 (realized)."""
        return self.ntheta + sum(self.blocks[:which])

    def multiplier(self, which: int, key: Any) -> NDArray[np.int_]:
        """The directions of player ``key``'s multipliers (rows, T) (-1: an inactive row)."""
        rel = self.multipliers[which][key]
        return np.where(rel >= 0, self.offset(which) + rel, -1)

    def stage(self, which: int, t: int) -> NDArray[np.int_]:
        """The directions of :math:`z_t = (x_t, u^L_t, u^F_t)` (-1: a constant)."""
        n, mL, mF, T = self.n, self.mL, self.mF, self.T
        o = self.offset(which)
        x = self.x0 if t == 0 else o + (t - 1) * n + np.arange(n)
        uL = o + T * n + t * mL + np.arange(mL)
        uF = o + T * (n + mL) + t * mF + np.arange(mF)
        return np.concatenate([x, uL, uF]).astype(int)

    def terminal(self, which: int) -> NDArray[np.int_]:
        """The directions of :math:`x_T`."""
        return self.stage(which, self.T)[:self.n] if self.T > 0 else self.x0


def _tangent(value: FloatArray, local: FloatArray, idx: NDArray[np.int_],
             dtheta: FloatArray, layout: Layout, which: int, vec: bool = False) -> Tangent:
    """A stage quantity with its local Jacobian (columns ``idx``) and its θ-Jacobian.

    The Jacobians' rows are the entries of ``value`` in C order, or with
    ``vec`` in column-major order (CasADi's ``vec`` of a matrix).
    """
    p = layout.directions(which)
    dot = np.zeros((p, value.size))
    keep = idx >= 0
    np.add.at(dot, idx[keep], local[:, keep].T)
    dot[:layout.ntheta] += dtheta.T
    if vec and value.ndim == 2:
        return Tangent(value, np.swapaxes(dot.reshape((p,) + value.shape[::-1]), -1, -2))
    return Tangent(value, dot.reshape((p,) + value.shape))


class ModelFunctions:
    r"""A cost's value, gradient, Hessian and their derivatives at every stage (one call).

    Per stage, in :math:`z_t`, the multipliers :math:`\mu_t` of the player's
    constraint rows :math:`r_t` (``rows``) and :math:`\theta`: :math:`\ell`,
    :math:`\nabla\ell`, the Lagrangian's :math:`g = \nabla_z L` and
    :math:`H = \nabla^2_z L`, :math:`L = \ell + \mu_t^\top r_t` (the cost
    itself without rows), :math:`\partial\,\mathrm{vec} H/\partial(z, \mu)`,
    :math:`\partial\,\mathrm{vec} H/\partial\theta`,
    :math:`\partial g/\partial(z, \mu)`, :math:`\partial g/\partial\theta`,
    :math:`\partial\ell/\partial\theta`; the same of the terminal cost in
    :math:`x_T` (no rows).
    """

    def __init__(self, ca: Any, game: NonlinearGame, model: Any, who: str, own: slice | None,
                 theta: Any, rows: Rows | None = None) -> None:
        n, mL, mF, T = _sizes(game)
        N = n + mL + mF
        self.sizes = (n, N, T)
        r = 0 if rows is None else rows.count
        self.rows = r
        Z = ca.SX.sym("z", N, T)
        MU = ca.SX.sym("mu", r, T)
        xT = ca.SX.sym("xT", n)
        outs: list[list[Any]] = [[] for _ in range(9)]
        for t in range(T):
            z = Z[:, t]
            x, uL, uF = z[:n], z[n:n + mL], z[n + mL:]
            u_own = uF if own is None else uF[own]
            cost = scalar(call_on_symbols(model.stage_cost, f"{who}.stage_cost", x, uL, u_own,
                                          t + game.time_offset), f"{who}.stage_cost")
            lagrangian = cost
            if rows is not None and r:
                lagrangian = cost + ca.dot(MU[:, t], rows.of(x, uL, uF, t + game.time_offset))
            zm = ca.vertcat(z, MU[:, t])
            H, g = ca.hessian(lagrangian, z)
            for out, e in zip(outs, (cost, ca.gradient(cost, z), g, ca.vec(H),
                                     ca.jacobian(ca.vec(H), zm), ca.jacobian(ca.vec(H), theta),
                                     ca.jacobian(g, zm), ca.jacobian(g, theta),
                                     ca.jacobian(cost, theta))):
                out.append(ca.vec(e))
        phi = scalar(call_on_symbols(model.terminal_cost, f"{who}.terminal_cost", xT),
                     f"{who}.terminal_cost")
        HT, gT = ca.hessian(phi, xT)
        terminal = [phi, gT, ca.vec(HT), ca.jacobian(ca.vec(HT), xT),
                    ca.jacobian(ca.vec(HT), theta), ca.jacobian(gT, theta),
                    ca.jacobian(phi, theta)]
        name = "".join(ch if ch.isalnum() else "_" for ch in who).strip("_")
        self.fn = ca.Function(f"ilq_sensitivity_{name}", [Z, xT, theta, MU],
                              [ca.horzcat(*o) if o else ca.SX(0, T) for o in outs]
                              + [ca.vec(e) for e in terminal])

    def at(self, z: FloatArray, xT: FloatArray, theta: FloatArray, layout: Layout,
           which: int, mu: FloatArray | None = None,
           mu_idx: NDArray[np.int_] | None = None) -> tuple[list[StageData], StageData]:
        """The stage models (and the terminal one) at the stage points ``z`` (T, N).

        ``mu`` (rows, T): the multipliers of the player's rows, ``mu_idx`` their
        directions (-1: a constant; default none moves and all are zero).
        """
        n, N, T = self.sizes
        nt = layout.ntheta
        r = self.rows
        mu = np.zeros((r, T)) if mu is None else mu
        mu_idx = np.full((r, T), -1) if mu_idx is None else mu_idx
        out = [np.asarray(v, dtype=float) for v in self.fn(z.T, xT, theta, mu)]
        stages = []
        for t in range(T):
            idx = layout.stage(which, t)
            both = np.concatenate([idx, mu_idx[:, t]]).astype(int)
            cost, grad, g, H, dH, dHt, dg, dgt, dct = (o[:, t] for o in out[:9])
            g_t = _tangent(g, dg.reshape(N, N + r, order="F"), both,
                           dgt.reshape(N, nt, order="F"), layout, which)
            H_t = _tangent(H.reshape(N, N, order="F"), dH.reshape(N * N, N + r, order="F"),
                           both, dHt.reshape(N * N, nt, order="F"), layout, which, vec=True)
            c_t = _tangent(cost.reshape(()), grad.reshape(1, N), idx, dct.reshape(1, nt),
                           layout, which)
            stages.append(StageData(g_t, H_t, c_t))
        phi, gT, HT, dHT, dHTt, dgTt, dphit = (o.ravel() for o in out[9:])
        idx = layout.terminal(which)
        HTm = HT.reshape(n, n, order="F")
        term = StageData(_tangent(gT, HTm, idx, dgTt.reshape(n, nt, order="F"), layout, which),
                         _tangent(HTm, dHT.reshape(n * n, n, order="F"), idx,
                                  dHTt.reshape(n * n, nt, order="F"), layout, which, vec=True),
                         _tangent(phi.reshape(()), gT.reshape(1, n), idx, dphit.reshape(1, nt),
                                  layout, which))
        return stages, term


class Rows:
    """A player's stage constraint rows, inequalities (``g <= 0``) then equalities, and names.

    ``of(x, u_leader, u_follower, t)`` the rows as one CasADi column
    (:func:`~stackopt.backends.ilq.derivatives.constraint_rows` on the
    player's own controls: the leader's, or the rows ``own`` of the stacked
    followers'; the iteration's own rows in its order); ``count`` rows, the
    first ``inequalities`` of them inequalities; ``labels`` name them for the
    refusals.
    """

    def __init__(self, ca: Any, model: Any, who: str, n: int, m: int, leader: bool,
                 own: slice | None) -> None:
        self.model, self.who, self.m = model, who, m
        self.leader, self.own = leader, own
        ineq, eq = constraint_rows(model, who, ca.SX.sym("x", n), ca.SX.sym("u", m), 0, m)
        self.inequalities, self.count = len(ineq), len(ineq) + len(eq)
        labels = [f"u_{side}[{i}]" for i in range(m)
                  for side, b in (("lower", model.lower(m)), ("upper", model.upper(m)))
                  if np.isfinite(b[i])]
        eq_labels: list[str] = []
        for k, con in enumerate(model.linear_constraints):
            names = [f"linear_constraints[{k}] row {r}" for r in range(con.C_u.shape[0])]
            (eq_labels if con.equality else labels).extend(names)
        labels += [f"inequalities row {r}" for r in range(len(ineq) - len(labels))]
        eq_labels += [f"equalities row {r}" for r in range(len(eq) - len(eq_labels))]
        self.labels = labels + eq_labels

    def of(self, x: Any, uL: Any, uF: Any, t: int) -> Any:
        """The rows at a stage, as one column."""
        import casadi as ca

        u = uL if self.leader else (uF if self.own is None else uF[self.own])
        ineq, eq = constraint_rows(self.model, self.who, x, u, t, self.m)
        return ca.vertcat(*ineq, *eq)


class RowFunctions:
    r"""A vector function of the stage point (the dynamics, or a player's constraint rows).

    Per stage: its value, its Jacobian in :math:`z_t` and their derivatives
    in :math:`z_t` and :math:`\theta` (one call).  ``of(x, u_leader, u_follower, t)``
    gives the rows on symbols (the followers' controls stacked).
    """

    def __init__(self, ca: Any, game: NonlinearGame, of: Any, theta: Any, name: str) -> None:
        n, mL, mF, T = _sizes(game)
        N = n + mL + mF
        Z = ca.SX.sym("z", N, T)
        outs: list[list[Any]] = [[] for _ in range(4)]
        size = 0
        for t in range(T):
            z = Z[:, t]
            f = of(z[:n], z[n:n + mL], z[n + mL:], t + game.time_offset)
            size = f.shape[0]
            J = ca.jacobian(f, z)
            by_theta = ca.vertcat(ca.jacobian(f, theta), ca.jacobian(ca.vec(J), theta))
            for out, e in zip(outs, (f, J, ca.jacobian(ca.vec(J), z), by_theta)):
                out.append(ca.vec(e))
        self.sizes = (size, N, T)
        self.fn = ca.Function(f"ilq_sens_{name}", [Z, theta], [ca.horzcat(*o) for o in outs])

    def values(self, z: FloatArray, theta: FloatArray) -> FloatArray:
        """The rows' values at the stage points ``z`` (T, N), as (rows, T)."""
        return np.asarray(self.fn(z.T, theta)[0], dtype=float).reshape(self.sizes[0], -1)

    def at(self, z: FloatArray, theta: FloatArray, layout: Layout,
           which: int) -> list[StageData]:
        """The rows linearized at the stage points ``z`` (T, N): Jacobian and value."""
        n, N, T = self.sizes
        nt = layout.ntheta
        f, J, dJ, dth = (np.asarray(v, dtype=float) for v in self.fn(z.T, theta))
        out = []
        for t in range(T):
            idx = layout.stage(which, t)
            Jt = J[:, t].reshape(n, N, order="F")
            theta_part = dth[:, t].reshape(-1, nt, order="F") if nt else np.zeros((n + n * N, 0))
            f_t = _tangent(f[:, t], Jt, idx, theta_part[:n], layout, which)
            J_t = _tangent(Jt, dJ[:, t].reshape(n * N, N, order="F"), idx, theta_part[n:],
                           layout, which, vec=True)
            out.append(StageData(J_t, f_t, f_t))
        return out


def dynamics_functions(ca: Any, game: NonlinearGame, dynamics: Any, theta: Any
                       ) -> RowFunctions:
    """The dynamics as :class:`RowFunctions` (the followers' controls split for a sequence)."""
    cuts = np.cumsum((0, *game.m_followers))
    sequence = game.has_follower_sequence

    def of(x: Any, uL: Any, uF: Any, t: int) -> Any:
        controls = [uF[int(a):int(b)] for a, b in zip(cuts[:-1], cuts[1:])] \
            if sequence else uF
        return column(call_on_symbols(dynamics, "dynamics", x, uL, controls, t), "dynamics")

    return RowFunctions(ca, game, of, theta, "dynamics")


def constraint_functions(ca: Any, game: NonlinearGame, rows: Rows, theta: Any
                         ) -> RowFunctions:
    """A player's constraint rows as :class:`RowFunctions`."""
    return RowFunctions(ca, game, rows.of, theta, "".join(
        ch if ch.isalnum() else "_" for ch in rows.who).strip("_"))


__all__ = ["Layout", "ModelFunctions", "RowFunctions", "Rows",
           "constraint_functions", "dynamics_functions"]
