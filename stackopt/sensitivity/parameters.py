r"""The named parameters of an LQ game and of the leader's belief.

An :class:`~stackopt.LQGame` solved from ``x0`` under ``belief`` has the
parameters

* ``"x0"``, ``"A"``, ``"B_leader"``, ``"B_follower"`` (``"B_follower[j]"``
  with several followers);
* ``"leader.F"``, ``"follower.F"`` (``"follower[j].F"``) and ``"belief.F"``
  (``"belief[j].F"``) for every field F of :class:`~stackopt.QuadraticCost`:
  ``Q``, ``R``, ``Q_terminal``, ``S``, ``q``, ``r``, ``q_terminal``.

``follower`` is the TRUE follower, ``belief`` the model the leader plans
against.  Without a belief (``belief=None``: the leader knows the
follower) ``"follower.F"`` moves both, as solving the changed game does, and
``"belief.F"`` moves the leader's model alone (away from the truth).  Each
field is its own parameter: ``"follower.Q"`` does not move ``Q_terminal``
(even where the game's ``Q_terminal`` was defaulted to ``Q``).

A :class:`~stackopt.ConvexGame` or :class:`~stackopt.NonlinearGame` has the
parameters its models and dynamics declare (``parameters={name: value}``,
:mod:`stackopt.games.parametric`): ``"x0"``, a ConvexGame's dynamics
matrices ``"A"``, ``"B_leader"``, ``"B_follower"`` (``"B_follower[j]"``, each
of the shape it was given: (n, n) or, time-varying, (T, n, n)),
``"dynamics.<name>"`` (a NonlinearGame's), ``"leader.<name>"``, ``"follower.<name>"``
(``"follower[j].<name>"``) and ``"belief.<name>"`` (``"belief[j].<name>"``:
the parameters of the model the leader plans against, its follower's when it
has no belief of its own, with the same meaning as above).  A
:class:`~stackopt.Bilevel` problem has ``"leader.<name>"`` and
``"follower.<name>"`` (its ``leader_parameters`` and ``follower_parameters``).
"""

from __future__ import annotations

import dataclasses
import difflib
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..exceptions import GameError
from ..games.bilevel import Bilevel
from ..games.convex import ConvexGame
from ..games.lqgame import LQGame
from ..games.quadratic import QuadraticCost

COST_FIELDS = ("Q", "R", "Q_terminal", "S", "q", "r", "q_terminal")
#: The dynamics matrices of an LQGame or a ConvexGame that are parameters (with k
#: followers ``"B_follower[j]"``).
MATRICES = ("A", "B_leader", "B_follower")
SYMMETRIC = ("Q", "R", "Q_terminal")


def role(kind: str, j: int, k: int | None) -> str:
    """``"follower"`` / ``"belief"`` with one follower, ``"follower[j]"`` with a sequence."""
    return kind if k is None else f"{kind}[{j}]"


def matrix_parameters(game: Any) -> dict[str, np.ndarray]:
    """The dynamics matrices of an LQGame or ConvexGame by parameter name (:data:`MATRICES`)."""
    k = game.n_followers if game.has_follower_sequence else None
    values: dict[str, np.ndarray] = {"A": game.A, "B_leader": game.B_leader}
    for j, B in enumerate(game.B_followers):
        values["B_follower" if k is None else f"B_follower[{j}]"] = B
    return values


def with_matrices(game: Any, values: dict[str, Any]) -> Any:
    """``game`` (LQGame or ConvexGame) with the dynamics matrices named in ``values``.

    Other names in ``values`` are ignored; the game is validated anew (a
    matrix of another shape is a GameError naming it).
    """
    k = game.n_followers if game.has_follower_sequence else None
    new: dict[str, Any] = {f: values[f] for f in ("A", "B_leader") if f in values}
    BF = list(game.B_followers)
    for j in range(len(BF)):
        BF[j] = values.get("B_follower" if k is None else f"B_follower[{j}]", BF[j])
    if any(n.startswith("B_follower") for n in values):
        new["B_follower"] = BF[0] if k is None else BF
    current = matrix_parameters(game)
    for name, value in values.items():
        if name in current and np.shape(value) != np.shape(current[name]):
            raise GameError(f"{name} must keep its shape {np.shape(current[name])}, got "
                            f"{np.shape(value)}")
    return dataclasses.replace(game, **new) if new else game


def lq_parameters(game: LQGame, x0: Any, belief: Any) -> dict[str, np.ndarray]:
    """Every parameter name of ``game`` solved from ``x0`` under ``belief``, with its value.

    Parameters
    ----------
    game : LQGame
    x0 : array_like, shape (n,)
    belief : QuadraticCost, sequence of them (None entries: the truth), or None

    Returns
    -------
    dict of str to ndarray
        In a fixed order: dynamics, leader, followers, beliefs (a missing
        belief's values are its follower's).
    """
    k = game.n_followers if game.has_follower_sequence else None
    values: dict[str, np.ndarray] = {"x0": game.check_x0(x0), **matrix_parameters(game)}
    costs = [("leader", game.leader)]
    costs += [(role("follower", j, k), c) for j, c in enumerate(game.followers)]
    costs += [(role("belief", j, k), c) for j, c in enumerate(beliefs(game, belief))]
    fields = COST_FIELDS if k is None else SYMMETRIC  # k followers: costs x'Qx + u'Ru only
    for name, cost in costs:
        for f in fields:
            values[f"{name}.{f}"] = np.asarray(getattr(cost, f))
    return values


def general_parameters(game: Any, x0: Any, belief: Any) -> dict[str, np.ndarray]:
    """Every parameter name of a ConvexGame, NonlinearGame or Bilevel problem, with its value.

    Parameters
    ----------
    game : ConvexGame, NonlinearGame or Bilevel
    x0 : array_like, shape (n,), or None (a Bilevel problem)
    belief : PlayerModel, sequence of them (None entries: the truth), or None

    Returns
    -------
    dict of str to ndarray
        In a fixed order: ``x0``, dynamics (a ConvexGame's matrices, a
        NonlinearGame's ``parameters=``), leader, followers, beliefs.
    """
    if isinstance(game, Bilevel):
        return {f"{side}.{name}": value for side in ("leader", "follower")
                for name, value in (getattr(game, f"{side}_parameters") or {}).items()}
    k = game.n_followers if game.has_follower_sequence else None
    values: dict[str, np.ndarray] = {"x0": game.check_x0(x0)}
    if isinstance(game, ConvexGame):
        values.update(matrix_parameters(game))
    values.update({f"dynamics.{name}": value for name, value in
                   (getattr(game, "parameters", None) or {}).items()})
    models = [("leader", game.leader)]
    models += [(role("follower", j, k), f) for j, f in enumerate(game.followers)]
    models += [(role("belief", j, k), b) for j, b in enumerate(game.check_beliefs(belief))]
    for who, model in models:
        values.update({f"{who}.{name}": value
                       for name, value in (model.parameters or {}).items()})
    return values


def beliefs(game: LQGame, belief: Any) -> list[QuadraticCost]:
    """The leader's model of each follower (its truth where the belief is None)."""
    if not game.has_follower_sequence:
        return [game.follower if belief is None else belief]
    given = [None] * game.n_followers if belief is None else list(belief)
    return [f if b is None else b for f, b in zip(game.followers, given)]


def belief_given(game: Any, belief: Any, j: int) -> bool:
    """Whether the leader's model of follower j is a belief of its own (not the truth)."""
    if not game.has_follower_sequence:
        return belief is not None
    return belief is not None and belief[j] is not None


def check_names(wrt: str | Sequence[str], known: Sequence[str],
                what: str = "wrt") -> list[str]:
    """``wrt`` as a list of known parameter names, or a one-line GameError with a guess."""
    names = [wrt] if isinstance(wrt, str) else list(wrt) if isinstance(wrt, (list, tuple)) \
        else None
    if not names or not all(isinstance(n, str) for n in names):
        raise GameError(f"{what} must be a parameter name or a non-empty list of them, got "
                        f"{wrt!r}")
    for name in names:
        if name not in known:
            close = difflib.get_close_matches(name, known, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else \
                f"; the parameters are {', '.join(known)}"
            raise GameError(f"{what}: {name!r} is not a parameter of this game{hint}")
    if len(set(names)) != len(names):
        raise GameError(f"{what} names a parameter twice: {names}")
    return names


def with_values(game: LQGame, x0: Any, belief: Any, values: dict[str, Any]
                ) -> tuple[LQGame, Any, Any]:
    """``(game, x0, belief)`` with the named parameters set to ``values`` (validated anew).

    A ``"belief.F"`` of a follower without a belief of its own makes one:
    the follower's cost with F replaced.
    """
    k = game.n_followers if game.has_follower_sequence else None
    known = lq_parameters(game, x0, belief)
    check_names(list(values), list(known), "parameters")
    x0 = values.get("x0", x0)

    def changed(cost: QuadraticCost, name: str) -> QuadraticCost:
        new = {f: values[f"{name}.{f}"] for f in COST_FIELDS if f"{name}.{f}" in values}
        return dataclasses.replace(cost, **new) if new else cost

    truths = [changed(c, role("follower", j, k)) for j, c in enumerate(game.followers)]
    models: list[Any] = []
    for j, model in enumerate(beliefs(game, belief)):
        name = role("belief", j, k)
        moved = any(f"{name}.{f}" in values for f in COST_FIELDS)
        models.append(changed(model, name) if belief_given(game, belief, j) or moved else None)
    follower: Any = truths[0] if k is None else truths
    new_game = dataclasses.replace(with_matrices(game, values),
                                   leader=changed(game.leader, "leader"), follower=follower)
    if k is None:
        return new_game, x0, models[0]
    return new_game, x0, None if all(m is None for m in models) else models
