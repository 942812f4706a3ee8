r"""The follower's multipliers in the leader's problem: the played duals and their check.

A :class:`~stackopt.Bilevel` problem whose leader's functions take the
follower's multipliers (:class:`~stackopt.games.pricing.Pricing`) is planned
by a backend that writes them into the leader's problem and reports the ones
it planned with (``strategy.stats.extra["follower_duals"]``, by the groups of
:data:`~stackopt.games.pricing.DUAL_GROUPS`).  The realization evaluates the
leader's functions at those multipliers (:func:`played_game`) and grades
whether they are multipliers of the TRUE follower's problem at the realized
play (:func:`dual_feasibility`): where the follower's multipliers are not
unique any of its KKT multipliers is a valid answer, and the leader's own
choice among them (the optimistic convention) is the one reported.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..exceptions import GameError
from ..games.pricing import Pricing
from ..residuals import relative
from ..strategy import FloatArray, Strategy


def played_game(pricing: Pricing, game: Any, strategy: Strategy
                ) -> tuple[Any, dict[str, FloatArray]]:
    """The game with its leader's functions at the strategy's multipliers, and those.

    Raises
    ------
    GameError
        When the backend reported no multipliers (it cannot plan a leader of
        the follower's duals).
    """
    duals = strategy.stats.extra.get("follower_duals")
    if duals is None:
        raise GameError(f"the {strategy.stats.backend} backend planned without the "
                        f"follower's multipliers that the leader's functions take")
    numeric = pricing.numeric(duals)
    return pricing.bind_game(game, numeric), numeric


def dual_feasibility(pricing: Pricing, x: FloatArray, y: FloatArray,
                     duals: dict[str, FloatArray]) -> float:
    r"""``follower_dual_feasibility``: the follower's KKT conditions with the reported duals.

    With the follower's Lagrangian of :class:`~stackopt.games.pricing.Pricing`
    at the realized :math:`(x, y)`, the largest of: the stationarity
    :math:`\nabla_y f + J_g^\top \lambda + J_h^\top \nu - \underline\mu
    + \overline\mu` over its largest term (:func:`~stackopt.residuals.relative`);
    the complementarity :math:`\max_i |\lambda_i g_i|` (and of the bounds'
    rows) over :math:`\max(1, \max|\lambda| \max|g|)`; the signs
    :math:`\max(-\lambda, -\underline\mu, -\overline\mu)` and the
    multipliers of infinite bounds (which must vanish) over
    :math:`\max(1, \max|\lambda|)`.  Zero exactly when ``duals`` are KKT
    multipliers of the follower's problem at :math:`y` (which, the problem
    being convex, proves :math:`y` optimal too).
    """
    grad, jac_g, jac_h, g = pricing.kkt_terms(x, y)
    lo, hi = pricing.lower, pricing.upper
    lam, nu = duals["constraints"], duals["equalities"]
    mu_lo, mu_hi = duals["lower"], duals["upper"]
    pieces = [grad, jac_g.T @ lam, jac_h.T @ nu, -mu_lo, mu_hi]
    stationarity = relative(sum(pieces[1:], pieces[0]), *pieces)
    finite_lo, finite_hi = np.isfinite(lo), np.isfinite(hi)
    rows = np.concatenate([g, np.where(finite_lo, lo - y, 0.0), np.where(finite_hi, y - hi, 0.0)])
    mult = np.concatenate([lam, mu_lo, mu_hi])
    largest = float(np.max(np.abs(mult), initial=0.0))
    complementarity = float(np.max(np.abs(mult * rows), initial=0.0)) / max(
        1.0, largest * float(np.max(np.abs(rows), initial=0.0)))
    wrong = np.concatenate([-mult, np.abs(mu_lo[~finite_lo]), np.abs(mu_hi[~finite_hi])])
    sign = float(np.max(wrong, initial=0.0)) / max(1.0, largest)
    return max(stationarity, complementarity, sign)


__all__ = ["dual_feasibility", "played_game"]
