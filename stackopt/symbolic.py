"""Calling user functions on CasADi symbols, with errors that name the function.

Every code path that traces a user's cost, constraint or dynamics into a CasADi
expression (the casadi backend, its sensitivities, the follower checks) goes
through these, so a function that fails, or returns a string or a matrix where
a scalar belongs, is reported the same way wherever it is first traced.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from .exceptions import GameError, one_line


def as_sx(value: Any, what: str, kind: str) -> Any:
    """``value`` (an expression or a number) as an SX, or a GameError naming ``what``."""
    import casadi as ca

    try:
        return ca.SX(value)
    except (TypeError, NotImplementedError, RuntimeError):
        raise GameError(f"{what} must return a {kind} CasADi expression, got "
                        f"{type(value).__name__}") from None


def scalar(value: Any, what: str) -> Any:
    """``value`` as a 1x1 SX, or a GameError naming the function that returned it."""
    expr = as_sx(value, what, "scalar")
    if expr.shape != (1, 1):
        raise GameError(f"{what} must return a scalar, got shape {expr.shape}")
    return expr


def column(value: Any, what: str) -> Any:
    """``value`` as an SX column (a row is transposed), or a GameError naming ``what``."""
    expr = as_sx(value, what, "vector")
    if expr.size2() != 1 and expr.size1() == 1:
        expr = expr.T
    if expr.size2() != 1:
        raise GameError(f"{what} must return a vector, got shape {expr.shape}")
    return expr


def call_on_symbols(fn: Callable[..., Any], what: str, *args: Any) -> Any:
    """Call a user function on CasADi symbols; wrap its failure in a GameError."""
    try:
        return fn(*args)
    except GameError:
        raise
    except Exception as exc:  # a user function failing on symbols is a game fault
        raise GameError(f"{what} failed on CasADi symbols: {one_line(exc)}") from exc


def next_state(game: Any, x: Any, u_leader: Any, u_follower: Any, t: int) -> Any:
    r""":math:`x_{t+1}` in symbols: the game's own dynamics, or its matrices.

    ``u_follower`` stacks every follower's controls; ``t`` is relative to the
    game's first stage (a NonlinearGame's dynamics see the absolute stage).
    """
    import casadi as ca

    from .games.nonlinear import NonlinearGame

    if isinstance(game, NonlinearGame):
        # with k followers the dynamics receive the list of the followers' controls
        return column(call_on_symbols(game.dynamics, "dynamics", x, u_leader,
                                      game._controls(u_follower), t + game.time_offset),
                      "dynamics")
    return (ca.mtimes(game.A_at(t), x) + ca.mtimes(game.B_leader_at(t), u_leader)
            + ca.mtimes(game.B_follower_at(t), u_follower))


def short(v: Any) -> str:
    """A vector in a message: its entries to four significant digits."""
    import numpy as np

    return "[" + ", ".join(f"{float(e):.4g}" for e in np.ravel(v)) + "]"


__all__ = ["as_sx", "call_on_symbols", "column", "next_state", "scalar", "short"]
