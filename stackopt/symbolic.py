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


def cone_pair(fn: Callable[..., Any], what: str, *args: Any) -> tuple[Any, Any]:
    """``fn(*args)`` on CasADi symbols as ``(t, v)``: a 1x1 and a column SX.

    Raises
    ------
    GameError
        Naming ``what`` when ``fn`` fails, does not return a pair, or returns
        a ``t`` that is not a scalar or a ``v`` that is not a vector.
    """
    import casadi as ca

    value = call_on_symbols(fn, what, *args)
    if not isinstance(value, (tuple, list)) or len(value) != 2:
        got = (f"a {type(value).__name__} of length {len(value)}"
               if isinstance(value, (tuple, list)) else f"a {type(value).__name__}")
        raise GameError(f"{what} must return a pair (t, v) meaning ||v||_2 <= t, got {got}")
    t, v = value
    if isinstance(v, (list, tuple)):
        try:
            v = ca.vertcat(*v)
        except Exception:
            raise GameError(f"{what}: v must be a CasADi vector (or a list of scalars), "
                            f"got a {type(v).__name__}") from None
    t_expr = scalar(t, f"{what} (its t)")
    v_expr = column(v, f"{what} (its v)")
    if v_expr.numel() == 0:
        raise GameError(f"{what}: v is empty (a cone needs a vector v of length >= 1)")
    return t_expr, v_expr


def check_affine(ca: Any, t: Any, v: Any, variables: Any, what: str, whose: str) -> None:
    """A GameError naming ``what`` when ``t`` or ``v`` is not affine in ``variables``.

    Affine: the Jacobian in ``variables`` does not depend on them (exact, on
    the symbols: ``casadi.jacobian`` and ``casadi.depends_on``).
    """
    for part, expr in (("t", t), ("v", v)):
        jac = ca.jacobian(expr, variables)
        if ca.depends_on(jac, variables):
            raise GameError(f"{what}: {part} is not affine in {whose}; a second-order cone "
                            f"||v||_2 <= t needs t and v affine in them (a convex lower "
                            f"level)")


def polynomial_degrees(expressions: Any, decisions: Any) -> list[float]:
    r"""Each entry's degree as a polynomial in ``decisions`` (inf where it is not one).

    Read off the expression graph, not the derivatives: a step written with
    ``if_else``, ``floor`` or ``fabs`` has zero (or constant) symbolic second
    derivatives, and CasADi's ``is_quadratic`` calls it quadratic, but it is
    not a polynomial and gets degree inf here.  Only sums, differences,
    products, squares, negations and divisions by what does not depend on
    ``decisions`` keep a degree; any other operation of a decision-dependent
    value makes it inf, while operations on the other symbols alone (weights,
    parameters, fixed states) are constants of degree 0.  An expression of
    degree at most 2 has constant Hessians in ``decisions``: convexity checked
    at one point holds everywhere.

    Parameters
    ----------
    expressions : casadi.SX
        The entries to grade (any shape; column-major order in the result).
    decisions : casadi.SX
        The symbols the degree is counted in (any others are constants).

    Returns
    -------
    list of float
        One degree per entry of ``expressions``.
    """
    import casadi as ca

    expr = ca.densify(ca.vec(ca.SX(expressions)))
    mine = {ca.vec(decisions)[i].element_hash() for i in range(int(decisions.numel()))}
    others = [v for v in ca.symvar(expr) if v.element_hash() not in mine]
    f = ca.Function("polynomial_degrees", [ca.vec(decisions), ca.vertcat(*others)], [expr])
    same = {ca.OP_ADD, ca.OP_SUB, ca.OP_NEG, ca.OP_TWICE}  # the highest argument's degree
    work: dict[int, float] = {}
    out = [0.0] * int(expr.numel())
    for k in range(f.n_instructions()):
        op, ins, outs = f.instruction_id(k), f.instruction_input(k), f.instruction_output(k)
        if op == ca.OP_INPUT:
            work[outs[0]] = 1.0 if ins[0] == 0 else 0.0
        elif op == ca.OP_OUTPUT:
            out[outs[1]] = work[ins[0]]
        elif op == ca.OP_CONST:
            work[outs[0]] = 0.0
        else:
            args = [work[i] for i in ins]
            if op in same:
                degree = max(args)
            elif op == ca.OP_MUL:
                degree = args[0] + args[1]
            elif op == ca.OP_SQ:
                degree = 2.0 * args[0]
            elif op == ca.OP_DIV and args[1] == 0.0:
                degree = args[0]
            else:
                degree = 0.0 if max(args, default=0.0) == 0.0 else float("inf")
            work[outs[0]] = degree
    return out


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


__all__ = ["as_sx", "call_on_symbols", "check_affine", "column", "cone_pair", "next_state",
           "polynomial_degrees", "scalar", "short"]
