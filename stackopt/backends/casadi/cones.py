r"""The conic optimality conditions of a follower with second-order cones, in symbols.

A follower's cone :math:`(t, v) = (a^\top y + b,\ C y + d) \in \mathcal K =
\{\|v\|_2 \le t\}` (affine in its variables :math:`y`, see
:mod:`stackopt.games.cones`) enters its Lagrangian with a dual
:math:`(\mu_0, \mu)` in the dual cone, which for the second-order cone is
the cone itself:

.. math::

    \mathcal L = f(y) + \lambda^\top g(y) + \nu^\top h(y) - (\mu_0 t + \mu^\top v),
    \qquad \nabla_y \mathcal L = 0,

    (t, v) \in \mathcal K,\quad (\mu_0, \mu) \in \mathcal K,\quad
    \mu_0 t + \mu^\top v = 0.

For convex data these are necessary and sufficient under Slater's condition
(a strictly feasible point; the standard conic KKT theorem), with no
constraint qualification at the apex :math:`t = 0, v = 0` where
:math:`\sqrt{v^\top v} - t \le 0` has no gradient (its derivative is NaN
there, which is why IPOPT fails on that form) and where the smooth scalar
form :math:`t^2 - v^\top v \ge 0` has a zero gradient (no scalar multiplier
need exist).  With both pairs in the cone, :math:`\mu_0 t + \mu^\top v \ge
0` (Cauchy-Schwarz: :math:`\mu^\top v \ge -\|\mu\|\|v\| \ge -\mu_0 t`), and
it is zero exactly when the Jordan products vanish (:math:`\mu_0 v + t \mu
= 0` as well): the scalar condition is the whole SOC complementarity.

In the leader's NLP every piece is a polynomial, smooth everywhere,
the apex included (no square root is ever formed):

.. math::

    -t \le 0,\quad v^\top v - t^2 \le 0,\quad -\mu_0 \le 0,\quad
    \mu^\top \mu - \mu_0^2 \le 0,\quad \mu_0 t + \mu^\top v \le \varepsilon,

the complementarity relaxed as the scalar pairs' (Scholtes' relaxation
:math:`\lambda_i g_i \ge -\varepsilon` of
:mod:`stackopt.backends.casadi.kkt`) and driven to zero by the same
decreasing schedule of :math:`\varepsilon`, each step warm-started from the
last.  This is the Scholtes-type relaxation of a mathematical program with
second-order cone complementarity constraints (MPSOCC): its limit points
are C-stationary under MPSOCC-LICQ (Zhang, Zhang and Wu, "Convergence
properties of a smoothing approach for MPSOCC", 2011; stationarity
concepts in Ye and Zhou, SIAM J. Optim. 26, 2016).  The alternative,
the Jordan-product equations :math:`\mu_0 t + \mu^\top v = 0,\ \mu_0 v + t
\mu = 0` imposed exactly, has no interior for IPOPT at any
:math:`\varepsilon` and was not taken.  The B-stationarity test of the
scalar pairs (:mod:`~stackopt.backends.casadi.stationarity`) does not
cover the cone pairs: a plan where both sides of a cone pair are at the
apex (:func:`biactive_cones`, where the Scholtes limit can be only
C-stationary) is reported not proved B-stationary, and graded so.

The realized follower is never graded by this system: it is re-solved at
the leader's plan as a conic program by Clarabel
(:mod:`stackopt.backends.casadi.conic_response`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ...exceptions import GameError
from ...games.player import PlayerModel
from ...symbolic import check_affine, cone_pair
from .sensitivity import COMPLEMENTARITY_RATIO
from .stationarity import BIACTIVE, DEGENERATE


@dataclass
class ConeBlock:
    r"""A follower's cones over the horizon: the stacked ``(t, v)`` and their duals.

    ``S[:, t]`` stacks :math:`(t_k, v_k)` of every cone k at stage t (sizes
    ``sizes``, :math:`1 + q_k` each), ``MU`` the dual symbols of the same
    shape (:math:`(\mu_{0k}, \mu_k)`).
    """

    S: Any  # (ns, T)
    MU: Any  # (ns, T)
    sizes: tuple[int, ...]

    @property
    def size(self) -> int:
        """Entries of the cones at one stage (the rows of ``S``)."""
        return sum(self.sizes)

    def lagrangian(self, ca: Any) -> Any:
        r"""The cones' term of the follower's Lagrangian, :math:`-\sum (\mu_0 t + \mu^\top v)`."""
        return -ca.dot(self.MU, self.S)

    def pieces(self, ca: Any) -> tuple[Any, Any]:
        r"""The leader NLP's rows: ``(membership <= 0, complementarity <= eps)``, stage-major.

        Membership: :math:`-t,\ v^\top v - t^2,\ -\mu_0,\ \mu^\top\mu - \mu_0^2`
        per cone and stage; complementarity :math:`\mu_0 t + \mu^\top v`.
        """
        member, comp = [], []
        for t in range(int(self.S.size2())):
            at = 0
            for q in self.sizes:
                s, mu = self.S[at:at + q, t], self.MU[at:at + q, t]
                at += q
                member += [-s[0], ca.sumsqr(s[1:]) - s[0] ** 2,
                           -mu[0], ca.sumsqr(mu[1:]) - mu[0] ** 2]
                comp.append(ca.dot(mu, s))
        return ca.vertcat(*member), ca.vertcat(*comp)


def cone_block(ca: Any, model: PlayerModel, name: str, xs: list[Any], UL: Any, UF: Any,
               offset: int) -> ConeBlock | None:
    """``model``'s cones at every stage as a :class:`ConeBlock` (None: it has none).

    Each cone is traced at each stage on the symbols and checked affine in
    the stage's state and the follower's own control (its Jacobian in them
    does not depend on them).

    Raises
    ------
    GameError
        Naming ``{name}.follower_cones[k]`` and the stage: a wrong return, or
        a ``t`` or ``v`` not affine in the follower's variables.
    """
    if not model.follower_cones:
        return None
    T = int(UF.size2())
    stages: list[Any] = []
    sizes: tuple[int, ...] = ()
    for t in range(T):
        own = ca.vertcat(xs[t], UF[:, t])
        parts = []
        for k, fn in enumerate(model.follower_cones):
            what = f"{name}.follower_cones[{k}] (stage t={t + offset})"
            top, v = cone_pair(fn, what, xs[t], UL[:, t], UF[:, t], t + offset)
            check_affine(ca, top, v, own, what, "the follower's own control and the state")
            parts.append(ca.vertcat(top, v))
        stage_sizes = tuple(int(p.numel()) for p in parts)
        if t and stage_sizes != sizes:
            raise GameError(f"{name}.follower_cones return cones of sizes {stage_sizes} at "
                            f"stage t={t + offset}, {sizes} before: a cone keeps its size")
        sizes = stage_sizes
        stages.append(ca.vertcat(*parts))
    S = ca.horzcat(*stages)
    return ConeBlock(S, ca.SX.sym("MU_cone", S.size1(), T), sizes)


@dataclass
class ConicPieces:
    """The followers' cones in the leader's NLP: the dual blocks, the rows, where they sit.

    ``layout``: the dual blocks ``CONE{j}`` (after every other multiplier);
    ``duals``: their symbols, vectorized; ``rows``: membership rows (``<= 0``)
    then the complementarity rows (``<= eps``), appended to the leader's
    inequality rows of the NLP (:meth:`place` marks the latter).
    """

    layout: dict[str, tuple[int, int]] = field(default_factory=dict)
    duals: list[Any] = field(default_factory=list)
    rows: list[Any] = field(default_factory=list)
    values: list[Any] = field(default_factory=list)  # the stacked (t, v), vectorized
    complementarity: int = 0
    sizes: tuple[int, ...] = ()  # each cone's 1 + q, at one stage

    def place(self, prob: Any) -> None:
        """Mark the complementarity rows of ``prob`` (its ``cone_comp``) and make it an MPCC.

        The rows are the last of the leader's inequality rows (``prob.lbg``:
        after the complementarity of the scalar pairs).  Sets
        ``prob.cone_values``: the cones' :math:`(t, v)` and duals at a point.
        """
        if not self.complementarity:
            return
        import casadi as ca

        stop = int(np.flatnonzero(np.isinf(prob.lbg))[-1]) + 1
        prob.cone_comp = slice(stop - self.complementarity, stop)
        prob.cone_sizes = self.sizes
        prob.mpcc = True
        w, p = prob._nlp["x"], prob._nlp["p"]
        prob.cone_values = ca.Function("follower_cones", [w, p],
                                       [ca.vertcat(*self.values), ca.vertcat(*self.duals)])


def conic_pieces(ca: Any, game: Any, systems: Any) -> ConicPieces:
    """The :class:`ConicPieces` of the followers' systems (empty when none has a cone).

    Raises
    ------
    GameError
        For cones on the leader's model, or on one of several followers (their
        joint response at a plan is the stacked KKT system of
        :mod:`~stackopt.backends.casadi.nash`, which has no cones).
    """
    if game.leader.follower_cones:
        raise GameError("leader.follower_cones: second-order cones are a follower's "
                        "constraints (the leader's are not supported)")
    pieces = ConicPieces()
    with_cones = [(j, fs.cones) for j, fs in enumerate(systems) if fs.cones is not None]
    if with_cones and len(systems) > 1:
        raise GameError("follower_cones are supported with one follower only (the "
                        "followers' joint response has no conic conditions)")
    for j, cones in with_cones:
        T = int(cones.S.size2())
        pieces.layout[f"CONE{j}"] = (cones.size, T)
        pieces.duals.append(ca.vec(cones.MU))
        pieces.values.append(ca.vec(cones.S))
        member, comp = cones.pieces(ca)
        pieces.rows += [member, comp]
        pieces.complementarity += int(comp.numel())
        pieces.sizes = cones.sizes
    return pieces


def cone_complementarity(prob: Any, w: Any, pval: Any) -> float:
    r"""The cones' :math:`\max |\mu_0 t + \mu^\top v|`, relative to :math:`\max(1, |\mu| |s|)`.

    As the scalar pairs' ``belief_complementarity``
    (:func:`~stackopt.backends.casadi.solver.leader_kkt_residuals`).
    """
    g = np.asarray(prob.constraints(w, pval), dtype=float).ravel()
    s, mu = (np.asarray(v, dtype=float).ravel() for v in prob.cone_values(w, pval))
    scale = max(1.0, float(np.max(np.abs(s), initial=0.0))
                * float(np.max(np.abs(mu), initial=0.0)))
    return float(np.max(np.abs(g[prob.cone_comp]), initial=0.0)) / scale


def biactive_cones(prob: Any, w: Any, pval: Any) -> Any:
    r"""The cone pairs (index over stages and cones) at which both sides are at the apex.

    There :math:`(t, v) \approx 0` and :math:`(\mu_0, \mu) \approx 0`
    (norms relative to :math:`\max(1, \cdot)` of all of them, as
    :func:`~stackopt.backends.casadi.stationarity.linearize` classifies the
    scalar pairs: both at most ``BIACTIVE``, or both at most ``DEGENERATE``
    and within ``COMPLEMENTARITY_RATIO`` of each other).  The tangent cone
    of the SOC complementarity set there is the union of :math:`\{0\}
    \times \mathcal K`, :math:`\mathcal K \times \{0\}` and the opposite
    rays of the boundary: infinitely many pieces, not tested here.
    """
    s, mu = (np.asarray(v, dtype=float).ravel() for v in prob.cone_values(w, pval))
    norms = []
    at = 0
    while at < s.size:
        for q in prob.cone_sizes:
            norms.append((np.linalg.norm(s[at:at + q]), np.linalg.norm(mu[at:at + q])))
            at += q
    primal, dual = np.array(norms, dtype=float).T
    primal = primal / max(1.0, float(np.max(primal, initial=0.0)))
    dual = dual / max(1.0, float(np.max(dual, initial=0.0)))
    big, small = np.maximum(primal, dual), np.minimum(primal, dual)
    return np.flatnonzero((big <= BIACTIVE) | ((big <= DEGENERATE)
                                               & (big <= COMPLEMENTARITY_RATIO * small)))


__all__ = ["ConeBlock", "ConicPieces", "biactive_cones", "cone_block", "cone_complementarity",
           "conic_pieces"]
