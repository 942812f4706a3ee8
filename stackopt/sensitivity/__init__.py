r"""Derivatives of a solved equilibrium with respect to the game's named parameters.

:func:`sensitivity` differentiates the REALIZED play of a result (what
:func:`stackopt.solve` reports) exactly, by the implicit function theorem on
the conditions the result was graded on, through both of its stages: the
leader's strategy from its data and its belief, then the true followers'
response.  The parameter names are those of
:mod:`stackopt.sensitivity.parameters`.

One differentiator per kind of conditions (:data:`DIFFERENTIATORS`, chosen
by :func:`differentiator_of` from the game and the information structure,
not from the backend that solved it: every backend's optimal result is
graded on the same conditions, and each differentiator re-solves them from
the result's play and refuses when its point differs from the result's):
``"lq"`` (:mod:`stackopt.sensitivity.lq`, an :class:`~stackopt.LQGame`: open
loop and feedback, beliefs, one or k followers, costs with linear and cross
terms), ``"casadi"`` (:mod:`stackopt.sensitivity.casadi`: the open-loop KKT
system with its active set, of a :class:`~stackopt.ConvexGame`, a
:class:`~stackopt.NonlinearGame` or a static :class:`~stackopt.Bilevel`
problem, beliefs, one or k followers) and ``"ilq"``
(:mod:`stackopt.sensitivity.ilq`: the feedback equilibria of a ConvexGame or
a NonlinearGame, the iterated-LQ fixed points of the leader's plan against
its belief and of the TRUE followers' response, beliefs, one or k
followers; with constraints, the limit of the iteration's penalty, each
strictly active row an exact equality).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from ..exceptions import GameError
from ..games.bilevel import Bilevel
from ..games.convex import ConvexGame
from ..games.lqgame import LQGame
from ..games.nonlinear import NonlinearGame
from ..result import Outcome, Status
from . import casadi, ilq, lq
from .parameters import check_names, general_parameters, lq_parameters

#: The differentiators, by name: ``(result, wrt) -> (play, directions)`` where
#: ``play`` maps each output to a :class:`~stackopt.sensitivity.tangent.Tangent`
#: (a list of them per follower) and ``directions`` each name to its slice of
#: the tangent directions.
DIFFERENTIATORS: dict[str, Callable[[Any, list[str]], tuple[dict[str, Any],
                                                             dict[str, slice]]]] = {
    "lq": lq.differentiate, "casadi": casadi.differentiate, "ilq": ilq.differentiate}

#: The games each differentiator takes.
GAMES: dict[str, tuple[type, ...]] = {"lq": (LQGame,),
                                      "casadi": (ConvexGame, NonlinearGame, Bilevel),
                                      "ilq": (ConvexGame, NonlinearGame)}

OUTPUTS = ("x", "u_leader", "u_follower", "leader_cost", "follower_cost", "K_leader",
           "K_follower")

#: The outputs of a static :class:`~stackopt.Bilevel` problem (its decisions x and y).
BILEVEL_OUTPUTS = ("x", "y", "leader_cost", "follower_cost")


def parameter_names(result: Outcome) -> list[str]:
    """The parameter names :func:`sensitivity` accepts for ``result`` (in a fixed order).

    Raises
    ------
    GameError
        As :func:`sensitivity` for a result it cannot differentiate.
    """
    return list(_parameters(_problem(result)))


def _parameters(problem: Any) -> dict[str, Any]:
    """The parameter names of a result's problem, with their values."""
    if isinstance(problem.game, LQGame):
        return lq_parameters(problem.game, problem.x0, problem.belief)
    return general_parameters(problem.game, problem.x0, problem.belief)


def sensitivity(result: Outcome, wrt: str | Sequence[str]) -> dict[str, Any]:
    r"""The exact derivatives of a solved play with respect to named parameters.

    Parameters
    ----------
    result : Result or BilevelResult
        An ``optimal`` result of :func:`stackopt.solve` (it records its problem
        in ``result.problem``).
    wrt : str or list of str
        Parameter names (:func:`parameter_names`): ``"x0"``, ``"A"``,
        ``"B_leader"``, ``"B_follower"``, ``"leader.Q"``, ``"follower.R"``,
        ``"follower.q"``, ``"belief.Q"``, ...; with several followers
        ``"B_follower[j]"``, ``"follower[j].Q"``, ``"belief[j].Q"``.  Without a
        belief (the leader knows the follower) ``"follower.F"`` moves the
        truth and the leader's model together, ``"belief.F"`` the model alone.
        A ConvexGame or NonlinearGame (open loop or feedback) has
        ``"x0"``, a ConvexGame's matrices ``"A"``, ``"B_leader"``,
        ``"B_follower"`` (``"B_follower[j]"``; a time-varying matrix of
        shape (T, n, n) keeps its shape), ``"dynamics.<name>"``, ``"leader.<name>"``,
        ``"follower.<name>"`` (``"follower[j].<name>"``) and
        ``"belief.<name>"`` for the ``parameters=`` of its models and
        dynamics; a Bilevel problem ``"leader.<name>"`` and
        ``"follower.<name>"``.  The result may come from any backend
        (``stackopt.sensitivity.differentiator_of``).

    Returns
    -------
    dict
        For one name: output -> derivative, the outputs ``x``, ``u_leader``,
        ``u_follower``, ``leader_cost``, ``follower_cost`` and, for feedback,
        ``K_leader``, ``K_follower``; each array has the output's shape
        followed by the parameter's, ``d[..., i, j]`` = :math:`\partial
        \,\mathrm{out}[\dots] / \partial \theta_{ij}`.  With several followers
        ``u_follower``, ``follower_cost`` and ``K_follower`` are lists, as in
        the result.  A Bilevel problem's outputs are ``x``, ``y``,
        ``leader_cost``, ``follower_cost``.  For a list of names: name -> that
        mapping.

    Notes
    -----
    Each entry of a matrix parameter is its own direction.  The symmetric
    weights (``Q``, ``R``, ``Q_terminal``) enter the costs as
    :math:`x^\top Q x`, which sees :math:`(Q + Q^\top)/2` only, so
    ``d[..., i, j] == d[..., j, i]`` and a symmetric change :math:`\delta Q`
    moves an output by :math:`\sum_{ij} d_{ij}\,\delta Q_{ij}` (an off-diagonal
    pair moved together counts twice).  ``"follower.Q"`` does not move
    ``Q_terminal`` (a separate parameter, even when it defaulted to ``Q``).

    The derivative exists where the equilibrium is unique and smooth: a
    result that is not ``optimal``, a follower response that is not unique,
    a singular stage, reduced or KKT problem, or (casadi) a weakly active
    constraint (on its bound with a zero multiplier: a kink) is refused with
    a GameError naming the cause.  Backend ``ilq`` differentiates the fixed
    point the result was graded on (the LQ approximation's affine FSE about
    the play it produces: the dynamics linearized to first order, the costs'
    full Hessians) and refuses a singular fixed-point Jacobian; with
    constraints it differentiates the limit of the iteration's penalty (each
    strictly active row an equality of its player's stage problem, its
    multiplier an unknown), refuses a weakly active row or an ambiguous
    active set, and a result whose penalized gains are farther than
    1e-6 from that limit (relative): solve such a result with the ilq option
    ``penalty=(1e9, 10, 1e12)``
    (:data:`~stackopt.backends.ilq.derivatives.SENSITIVITY_PENALTY`; the default's
    final penalty leaves gaps up to 1e-4, :mod:`stackopt.backends.ilq.backend`).

    Raises
    ------
    GameError
        For a result without its problem, of a game no differentiator takes,
        a non-optimal or non-unique result, a point the differentiator's
        re-solve does not reproduce, or an unknown name (with a "did you
        mean").

    Examples
    --------
    >>> import stackopt as so
    >>> game = so.LQGame(A=1.2, B_leader=1.0, B_follower=0.5,
    ...                  leader=so.QuadraticCost(1, 1), follower=so.QuadraticCost(2, 1),
    ...                  horizon=3)
    >>> d = so.sensitivity(so.solve(game, x0=1.0), "follower.R")
    >>> d["u_leader"].shape
    (3, 1, 1, 1)
    """
    problem = _problem(result)
    known = _parameters(problem)
    names = check_names(wrt, list(known))
    play, where = DIFFERENTIATORS[differentiator_of(problem)](result, names)
    shapes = {name: np.shape(value) for name, value in known.items()}
    out = {name: {key: _derivative(value, where[name], shapes[name], result, key)
                  for key, value in play.items()} for name in names}
    return out[names[0]] if isinstance(wrt, str) else out


def _derivative(value: Any, directions: slice, shape: tuple[int, ...], result: Outcome,
                key: str) -> Any:
    """One output's derivative along one parameter: output shape + parameter shape."""
    if isinstance(value, list) and not isinstance(getattr(result, key), list):
        value = value[0]  # the two-player result holds one follower's output, not a list
    if isinstance(value, list):
        return [_derivative(v, directions, shape, result, "") for v in value]
    size = directions.stop - directions.start
    dot = np.zeros((size,) + value.shape) if value.dot is None else value.dot[directions]
    return np.moveaxis(dot.reshape(shape + value.shape), tuple(range(len(shape))),
                       tuple(range(-len(shape), 0))) if shape else dot.reshape(value.shape)


def differentiator_of(problem: Any) -> str:
    """The differentiator of a result's conditions: by its game and information structure.

    ``"lq"`` for an LQGame, ``"ilq"`` for the feedback equilibrium of a
    ConvexGame or NonlinearGame, ``"casadi"`` for their open-loop equilibria
    and a Bilevel problem.

    Raises
    ------
    GameError
        For a game none of them takes.
    """
    game = problem.game
    if isinstance(game, LQGame):
        return "lq"
    if isinstance(game, (ConvexGame, NonlinearGame)):
        return "ilq" if problem.info == "feedback" else "casadi"
    if isinstance(game, Bilevel):
        return "casadi"
    raise GameError(f"sensitivity differentiates results of an LQGame, ConvexGame, "
                    f"NonlinearGame or Bilevel problem, got {type(game).__name__}")


def _problem(result: Any) -> Any:
    """The result's problem if it can be differentiated, or a one-line GameError."""
    if not isinstance(result, Outcome) or not hasattr(result, "problem"):
        raise GameError(f"result must be a stackopt Result, got {type(result).__name__}")
    problem = result.problem
    if problem is None:
        raise GameError("result has no problem record (result.problem is None): differentiate "
                        "a result returned by stackopt.solve")
    differentiator_of(problem)  # a game no differentiator takes: refused here, by name
    if result.status is not Status.OPTIMAL:
        raise GameError(f"the derivative does not exist for a result with status "
                        f"{result.status.value!r} (only an optimal result is differentiated)")
    if getattr(result, "follower_unique", None) is False:
        raise GameError("the derivative does not exist: the follower's best response to the "
                        "announced strategy is not unique (result.follower_unique is False)")
    return problem


__all__ = ["BILEVEL_OUTPUTS", "DIFFERENTIATORS", "GAMES", "OUTPUTS", "differentiator_of",
           "parameter_names",
           "sensitivity"]
