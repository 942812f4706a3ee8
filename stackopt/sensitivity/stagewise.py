r"""The open-loop equilibrium's conditions stage by stage: one sparse system on tangents.

The ``lq`` differentiator's open-loop path (:func:`open_loop`).  The leader's
plan against its believed followers is the solution of its KKT system: it
minimizes its cost :math:`J^L(x, u^L)` over the whole play :math:`v = (x_{1..T},
u^L, u^1, \dots, u^k, p^1, \dots, p^k)` subject to the dynamics and every
believed follower's first-order conditions (the followers' response is the
unique solution of these, :math:`R^j \succ 0`),

.. math::

    x_{t+1} = A x_t + B^L u^L_t + \textstyle\sum_i B^i u^i_t, \quad
    R^j u^j_t + S^{j\top} x_t + B^{j\top} p^j_{t+1} = -r^j, \\
    p^j_t = Q^j x_t + S^j u^j_t + q^j + A^\top p^j_{t+1}\ (1 \le t < T), \quad
    p^j_T = Q^j_T x_T + q^j_T,

written :math:`C v = d`: with :math:`H`, :math:`h` the Hessian and gradient of
:math:`J^L`, :math:`[H, C^\top; C, 0] [v; y] = [-h; d]` (:math:`y` the
leader's multipliers).  The realized play is the TRUE followers' solution of
the same rows with the plan given.  Cost convention :math:`J = \sum_t x_t^\top
Q x_t + u_t^\top R u_t + 2 x_t^\top S u_t + 2 q^\top x_t + 2 r^\top u_t +
x_T^\top Q_T x_T + 2 q_T^\top x_T` (own control only).

Every block of both matrices is a datum of the game or an identity, so the
matrices are linear in the parameters and the derivative of a solution is, by
the implicit function theorem, :math:`dw = M^{-1}(db - dM\,w)`: one sparse LU
factorization (the values') and p right-hand sides (:class:`SparseSystem`).
Nothing is condensed, no power of :math:`A` is formed: on long unstable
horizons the derivatives keep the accuracy of the sparse solve of the same
conditions (:func:`stackopt.lq.tpbvp.tpbvp_sparse`, the TPBVP's stable
fallback), at O(T) cost.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse
import scipy.sparse.linalg

from ..exceptions import GameError
from .tangent import Tangent, concat, lift

#: One variable block of a system: (name, stage).
Key = tuple[str, int]


class SparseSystem:
    r""":math:`M w = b` assembled from blocks that are tangents of the data (or constants).

    Variables are named blocks (:meth:`variable`), equations are row blocks
    (:meth:`equation`); :meth:`add` places :math:`M_{rc}` and :meth:`constant`
    adds to :math:`b`.  :meth:`solve` returns :math:`w` with its directions
    :math:`M^{-1}(db - dM\,w)`.
    """

    def __init__(self) -> None:
        self.columns: dict[Key, tuple[int, int]] = {}
        self.n_columns = 0
        self.n_rows = 0
        self.blocks: list[tuple[int, int, Tangent]] = []
        self.rhs: list[tuple[int, Tangent]] = []

    def variable(self, name: str, t: int, size: int) -> None:
        """A block of ``size`` unknowns."""
        self.columns[(name, t)] = (self.n_columns, size)
        self.n_columns += size

    def equation(self, size: int) -> int:
        """A block of ``size`` rows; returns its first row."""
        row = self.n_rows
        self.n_rows += size
        return row

    def add(self, row: int, column: int, block: Any) -> None:
        """``block`` at rows ``row``.., columns ``column``.. of :math:`M`."""
        self.blocks.append((row, column, lift(block)))

    def term(self, row: int, key: Key, block: Any, known: Any = None) -> None:
        """``block`` times variable ``key`` at rows ``row``.. (or the ``known`` value, in b)."""
        if known is not None:
            self.constant(row, -(lift(block) @ lift(known).reshape(-1, 1)).reshape(-1))
        else:
            self.add(row, self.columns[key][0], block)

    def constant(self, row: int, vector: Any) -> None:
        """``vector`` added to :math:`b` at ``row``.."""
        self.rhs.append((row, lift(vector).reshape(-1)))

    def solve(self, what: str) -> Tangent:
        """The solution and its directions, or a GameError naming ``what`` (singular)."""
        N = self.n_columns
        if self.n_rows != N:
            raise AssertionError(f"{what}: {self.n_rows} equations for {N} unknowns")
        rows, cols, vals = [], [], []
        pattern: dict[tuple[int, ...], tuple[Any, Any]] = {}  # a block's entries, row-major
        for r, c, block in self.blocks:
            shape = block.shape
            if shape not in pattern:
                pattern[shape] = (np.repeat(np.arange(shape[0]), shape[1]),
                                  np.tile(np.arange(shape[1]), shape[0]))
            rr, cc = pattern[shape]
            rows.append(rr + r)
            cols.append(cc + c)
            vals.append(block.val.ravel())
        M = scipy.sparse.csc_matrix((np.concatenate(vals), (np.concatenate(rows),
                                                              np.concatenate(cols))),
                                    shape=(N, N))
        b = np.zeros(N)
        for r, vec in self.rhs:
            b[r:r + vec.shape[0]] += vec.val
        try:
            lu = scipy.sparse.linalg.splu(M)
        except RuntimeError:  # SuperLU: exactly singular
            raise _singular(what) from None
        w = lu.solve(b)
        if not np.all(np.isfinite(w)):
            raise _singular(what)
        p = next((t.dot.shape[0] for _, _, t in self.blocks if t.dot is not None),
                 next((v.dot.shape[0] for _, v in self.rhs if v.dot is not None), 0))
        if p == 0:
            return Tangent(w)
        change = np.zeros((p, N))   # db - dM w, one row per direction
        for r, vec in self.rhs:
            if vec.dot is not None:
                change[:, r:r + vec.shape[0]] += vec.dot
        for r, c, block in self.blocks:
            if block.dot is not None:
                a, s = block.shape
                change[:, r:r + a] -= block.dot @ w[c:c + s]
        return Tangent(w, np.ascontiguousarray(lu.solve(np.ascontiguousarray(change.T)).T))

    def get(self, w: Tangent, name: str, t: int) -> Tangent:
        """Variable ``(name, t)``'s part of the solution ``w``."""
        first, size = self.columns[(name, t)]
        return w[first:first + size]


def _singular(what: str) -> GameError:
    return GameError(f"sensitivity: {what} is singular (its conditions have no unique "
                     "solution); no derivative is returned (backend lq)")


def follower_rows(system: SparseSystem, data: Any, costs: list[Any],
                  u_leader: list[Tangent] | None) -> None:
    """The dynamics and every follower's conditions (module docstring), as rows of ``system``.

    ``costs``: the followers' (believed or TRUE) costs; ``u_leader``: the
    plan, stage by stage, when it is given (else the leader's controls are
    variables ``("uL", t)``).  :math:`x_0` is the data's.
    """
    T, A, x0 = data.T, data.A, data.x0
    n = A.shape[0]
    eye = np.eye(n)

    def known(name: str, t: int) -> Any:
        if name == "x" and t == 0:
            return x0
        return u_leader[t] if name == "uL" and u_leader is not None else None

    def term(row: int, name: str, t: int, block: Any) -> None:
        system.term(row, (name, t), block, known(name, t))

    # each block formed once: the stages share them (and so do their transposes, plan)
    minus_A, minus_AT = -A, -A.T
    minus_B = [-data.B_leader] + [-B for B in data.B_followers]
    for t in range(T):
        row = system.equation(n)
        term(row, "x", t + 1, eye)
        term(row, "x", t, minus_A)
        for name, B in zip(["uL"] + [f"u{i}" for i in range(len(data.B_followers))], minus_B):
            term(row, name, t, B)
    for j, (cost, B) in enumerate(zip(costs, data.B_followers)):
        ST, BT, minus_r = cost.S.T, B.T, -cost.r
        minus_Q, minus_S = -cost.Q, -cost.S
        for t in range(T):
            row = system.equation(B.shape[1])
            term(row, f"u{j}", t, cost.R)
            term(row, "x", t, ST)
            term(row, f"p{j}", t + 1, BT)
            system.constant(row, minus_r)
        for t in range(1, T):
            row = system.equation(n)
            term(row, f"p{j}", t, eye)
            term(row, "x", t, minus_Q)
            term(row, f"u{j}", t, minus_S)
            term(row, f"p{j}", t + 1, minus_AT)
            system.constant(row, cost.q)
        row = system.equation(n)
        term(row, f"p{j}", T, eye)
        term(row, "x", T, -cost.Q_terminal)
        system.constant(row, cost.q_terminal)


def _play_variables(system: SparseSystem, data: Any, leader: bool) -> None:
    """The play's unknowns: states, (the leader's controls,) the followers' controls, costates."""
    n, T = data.A.shape[0], data.T
    for t in range(1, T + 1):
        system.variable("x", t, n)
    if leader:
        for t in range(T):
            system.variable("uL", t, data.B_leader.shape[1])
    for j, B in enumerate(data.B_followers):
        for t in range(T):
            system.variable(f"u{j}", t, B.shape[1])
        for t in range(1, T + 1):
            system.variable(f"p{j}", t, n)


def plan(data: Any) -> list[Tangent]:
    r"""The leader's plan :math:`u^L_t` against the believed followers: its KKT system.

    The constraint rows :math:`C v = d` of :func:`follower_rows` (the
    beliefs), their transposes against the multipliers, and the Hessian and
    gradient of the leader's cost (module docstring).
    """
    rows = SparseSystem()
    _play_variables(rows, data, leader=True)
    follower_rows(rows, data, data.beliefs, None)
    kkt = SparseSystem()
    kkt.columns = dict(rows.columns)
    kkt.n_columns = rows.n_columns + rows.n_rows      # the multipliers follow the play
    kkt.n_rows = kkt.n_columns
    m = rows.n_columns
    transposed: dict[int, Tangent] = {}
    for r, c, block in rows.blocks:                   # C and C^T
        kkt.add(m + r, c, block)
        if id(block) not in transposed:
            transposed[id(block)] = block.T
        kkt.add(c, m + r, transposed[id(block)])
    for r, vec in rows.rhs:
        kkt.constant(m + r, vec)
    L, T, x0 = data.leader, data.T, data.x0
    at = kkt.columns

    def hessian(a: Key, b: Key, block: Tangent) -> None:
        kkt.add(at[a][0], at[b][0], block)

    R2, Q2, S2, ST2, r2, q2 = (2.0 * L.R, 2.0 * L.Q, 2.0 * L.S, 2.0 * L.S.T, -2.0 * L.r,
                               -2.0 * L.q)
    for t in range(T):
        hessian(("uL", t), ("uL", t), R2)
        kkt.constant(at[("uL", t)][0], r2)
        if t == 0:   # x_0 is known: its cross term is a constant of u^L_0's gradient
            kkt.constant(at[("uL", 0)][0], -(ST2 @ x0.reshape(-1, 1)).reshape(-1))
        else:
            hessian(("x", t), ("x", t), Q2)
            hessian(("x", t), ("uL", t), S2)
            hessian(("uL", t), ("x", t), ST2)
            kkt.constant(at[("x", t)][0], q2)
    hessian(("x", T), ("x", T), 2.0 * L.Q_terminal)
    kkt.constant(at[("x", T)][0], -2.0 * L.q_terminal)
    w = kkt.solve("the leader's open-loop problem (its KKT system against the believed "
                  "followers)")
    return [kkt.get(w, "uL", t) for t in range(T)]


def cost(c: Any, x: Tangent, u: Tangent) -> Tangent:
    """A player's cost (module docstring) of states ``x`` (T+1, n) and its controls ``u``."""
    X, xT = x[:-1], x[-1:]
    q, r = c.q.reshape(-1, 1), c.r.reshape(-1, 1)
    return ((X @ c.Q * X).sum() + (u @ c.R * u).sum() + 2.0 * (X @ c.S * u).sum()
            + 2.0 * (X @ q).sum() + 2.0 * (u @ r).sum() + (xT @ c.Q_terminal * xT).sum()
            + 2.0 * (xT @ c.q_terminal.reshape(-1, 1)).sum())


def open_loop(data: Any) -> dict[str, Any]:
    """The realized open-loop play as tangents: states, controls (followers' a list), costs."""
    T = data.T
    u_leader = plan(data)
    response = SparseSystem()
    _play_variables(response, data, leader=False)
    follower_rows(response, data, data.truths, u_leader)
    w = response.solve("the TRUE followers' open-loop response")
    x = concat([data.x0.reshape(1, -1)] + [response.get(w, "x", t).reshape(1, -1)
                                          for t in range(1, T + 1)], 0)
    uL = concat([u.reshape(1, -1) for u in u_leader], 0)
    us = [concat([response.get(w, f"u{j}", t).reshape(1, -1) for t in range(T)], 0)
          for j in range(len(data.B_followers))]
    return {"x": x, "u_leader": uL, "u_follower": us,
            "leader_cost": cost(data.leader, x, uL),
            "follower_cost": [cost(f, x, u) for f, u in zip(data.truths, us)]}


__all__ = ["Key", "SparseSystem", "cost", "follower_rows", "open_loop", "plan"]
