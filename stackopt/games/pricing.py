r"""The follower's multipliers in a leader's functions: their groups, binding and terms.

A :class:`~stackopt.Bilevel` leader function of three arguments,
``F(x, y, duals)``, receives the follower's multipliers by the groups of
:data:`DUAL_GROUPS` (a :class:`Duals`), with the signs of the follower's
Lagrangian (:class:`Pricing`).  In the problem's one-stage game such a
function is a :class:`PricedFunction`: a backend binds the multipliers of
its own formulation into it (:meth:`Pricing.bind`, symbols), the
realization binds the reported ones (numbers) and checks them against the
follower's KKT conditions from :meth:`Pricing.kkt_terms`
(:func:`stackopt.pipeline.priced.dual_feasibility`).  casadi is imported
lazily.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..exceptions import GameError
from .player import PlayerModel

FloatArray = NDArray[np.float64]

#: The groups of the follower's multipliers, the keys of ``duals``: ``"constraints"``
#: (of ``follower_constraints``, in its rows' order), ``"equalities"`` (of
#: ``follower_equalities``), ``"lower"`` and ``"upper"`` (of the bounds of ``y``, one
#: entry per variable of ``y``, 0 where the bound is infinite).
DUAL_GROUPS = ("constraints", "equalities", "lower", "upper")


def stacked(value: Any) -> Any:
    """A function's value, a list of expressions stacked into one column."""
    if isinstance(value, (list, tuple)):
        import casadi as ca

        return ca.vertcat(*value)
    return value


class Duals(dict[str, Any]):
    """The ``duals`` a leader function receives: the follower's multipliers by group.

    A dict of :data:`~stackopt.games.pricing.DUAL_GROUPS`, whose missing key names the groups.
    """

    def __missing__(self, key: str) -> Any:
        raise KeyError(f"duals has no group {key!r}; its groups: {', '.join(DUAL_GROUPS)}")


@dataclass(frozen=True, eq=False)
class Pricing:
    r"""The follower's multipliers in the leader's problem: their groups and their check.

    The follower's Lagrangian, with the multipliers of each group of
    :data:`~stackopt.games.pricing.DUAL_GROUPS`,

    .. math::

        \mathcal L(y; x) = f(x, y) + \lambda^\top g(x, y) + \nu^\top h(x, y)
        + \underline\mu^\top (\underline y - y) + \overline\mu^\top (y - \overline y),

    so :math:`\lambda, \underline\mu, \overline\mu \ge 0` (the multipliers of
    rows :math:`\le 0`) and :math:`\nu` free.  The multiplier of an equality
    :math:`h_i = 0` is the derivative of the follower's optimal value in the
    row's constant: a balance written ``demand - supply = 0`` has the market
    price as its multiplier (written ``supply - demand``, its negative).
    """

    n_leader: int
    n_follower: int
    #: Rows of ``follower_constraints`` and of ``follower_equalities``.
    n_constraints: int
    n_equalities: int
    #: The follower's bounds (infinite: none).
    lower: FloatArray
    upper: FloatArray
    #: The follower's ``f(x, y)``, ``g(x, y)`` and ``h(x, y)`` (None: no rows).
    objective: Callable[..., Any]
    constraints: Callable[..., Any] | None
    equalities: Callable[..., Any] | None
    _cache: dict[str, Any] = field(default_factory=dict, repr=False)

    @property
    def sizes(self) -> dict[str, int]:
        """The number of multipliers in each group."""
        n = self.n_follower
        return {"constraints": self.n_constraints, "equalities": self.n_equalities,
                "lower": n, "upper": n}

    def named(self, constraints: Any, equalities: Any, lower: Any, upper: Any) -> Duals:
        """The ``duals`` mapping of the groups (symbols, or numbers).

        Its keys are :data:`~stackopt.games.pricing.DUAL_GROUPS`.
        """
        return Duals(constraints=constraints, equalities=equalities, lower=lower, upper=upper)

    def from_rows(self, lam: Any, nu: Any, constraints: slice, lower: dict[int, int],
                  upper: dict[int, int], zeros: Callable[[int], Any]) -> Duals:
        """The groups from a formulation's multipliers of the follower's rows.

        ``lam`` (inequality rows) and ``nu`` (equality rows, the follower's
        equalities first) are symbols or numbers; ``constraints`` the slice of
        ``lam`` of ``follower_constraints``, ``lower`` / ``upper`` the row of
        ``lam`` of each finite bound of ``y`` (variable -> row); ``zeros(n)`` a
        vector of the same kind, the multipliers of the infinite bounds.
        """
        n = self.n_follower
        by_bound = []
        for rows in (lower, upper):
            side = zeros(n)
            for i, k in rows.items():
                side[i] = lam[k]
            by_bound.append(side)
        return self.named(lam[constraints], nu[:self.n_equalities], *by_bound)

    def numeric(self, duals: dict[str, Any]) -> dict[str, FloatArray]:
        """``duals`` as read-only float vectors of the groups' sizes."""
        out = {}
        for key, size in self.sizes.items():
            value = np.asarray(duals[key], dtype=float).reshape(-1)
            if value.size != size:
                raise GameError(f"duals[{key!r}] has {value.size} entries, expected {size}")
            value.flags.writeable = False
            out[key] = value
        return out

    def bind(self, model: PlayerModel, duals: dict[str, Any]) -> PlayerModel:
        """The leader's model with its functions of the multipliers at ``duals``.

        ``duals`` are symbols (a backend's formulation) or numbers (the
        realized play: converted to ``casadi.DM``, as the model's evaluations
        pass the play).
        """
        if isinstance(next(iter(duals.values())), np.ndarray):
            import casadi as ca

            duals = Duals({key: ca.DM(value) for key, value in duals.items()})
        bound: dict[str, Any] = {
            attr: functools.partial(fn, duals=duals)
            for attr in ("stage_cost", "joint_inequalities", "joint_equalities")
            if isinstance(fn := getattr(model, attr), PricedFunction)}
        return replace(model, **bound)

    def bind_game(self, game: Any, duals: dict[str, Any]) -> Any:
        """A problem's game (:attr:`stackopt.Bilevel.game`), its leader bound at ``duals``."""
        return replace(game, leader=self.bind(game.leader, duals))

    def kkt_terms(self, x: FloatArray, y: FloatArray
                  ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        r"""The follower's :math:`\nabla_y f`, :math:`J_y g`, :math:`J_y h`, :math:`g` at (x, y).

        What its KKT conditions with given multipliers are made of
        (:func:`stackopt.pipeline.priced.dual_feasibility`).
        """
        import casadi as ca

        out = self._terms()(ca.DM(x), ca.DM(y))
        grad, jac_g, jac_h, g = (np.asarray(v, dtype=float) for v in out)
        return grad.ravel(), jac_g.reshape(-1, y.size), jac_h.reshape(-1, y.size), g.ravel()

    def _terms(self) -> Any:
        """The follower's gradient, its rows' Jacobians and ``g`` as a function of (x, y)."""
        if "terms" in self._cache:
            return self._cache["terms"]
        import casadi as ca

        x = ca.SX.sym("x", self.n_leader)
        y = ca.SX.sym("y", self.n_follower)

        def rows(fn: Callable[..., Any] | None) -> Any:
            return ca.SX(0, 1) if fn is None else ca.vec(ca.SX(stacked(fn(x, y))))

        f = ca.SX(stacked(self.objective(x, y)))
        g, h = rows(self.constraints), rows(self.equalities)
        terms = ca.Function("follower_kkt_terms", [x, y],
                            [ca.gradient(f, y), ca.jacobian(g, y), ca.jacobian(h, y), g])
        self._cache["terms"] = terms
        return terms


@dataclass(frozen=True, eq=False)
class PricedFunction:
    """A leader function of the follower's multipliers, as a stage function of the game.

    ``fn(x, y, duals)`` is called with the ``duals`` keyword a backend
    passes (:meth:`Pricing.bind`); without it the leader's problem cannot be
    written, and the call names the function.
    """

    fn: Callable[..., Any]
    name: str
    pricing: Pricing

    def __call__(self, x: Any, u_leader: Any, u_follower: Any, t: int,
                 duals: dict[str, Any] | None = None) -> Any:
        """The function's value at the stage's controls, with the follower's ``duals``."""
        if duals is None:
            raise GameError(f"{self.name} takes the follower's multipliers (duals): only "
                            f"backend='casadi' or 'global' writes them into the leader's "
                            f"problem")
        return stacked(self.fn(u_leader, u_follower, duals))


def pricing_of(game: Any) -> Pricing | None:
    """The :class:`Pricing` of a game whose leader's functions take the follower's duals."""
    leader = getattr(game, "leader", None)
    for attr in ("stage_cost", "joint_inequalities", "joint_equalities"):
        fn = getattr(leader, attr, None)
        if isinstance(fn, PricedFunction):
            return fn.pricing
    return None


__all__ = ["DUAL_GROUPS", "Duals", "FloatArray", "PricedFunction", "Pricing", "pricing_of",
           "stacked"]
