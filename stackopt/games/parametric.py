r"""Named parameters of a general game's functions: ``parameters={name: value}``.

A :class:`~stackopt.PlayerModel` (its costs and constraint functions), a
:class:`~stackopt.NonlinearGame` (its dynamics) and a :class:`~stackopt.Bilevel`
problem (its leader's and follower's functions) take ``parameters``, a dict
from a name to a number or an array (its shape kept).  A user function that
takes ONE MORE positional argument than its role needs receives them there,
as a dict name -> value; a function without it keeps working unchanged::

    def stage_cost(x, u_leader, u_follower, t, p):
        return p["weight"] * x[0] ** 2 + u_follower[0] ** 2

The solvers call the functions with the numeric values (read-only float
arrays, a number as a 0-d array); :func:`stackopt.sensitivity` calls them
with CasADi symbols of the same shape (a number as a 1x1 symbol, a vector as
a column, a matrix as itself) to differentiate the equilibrium with respect
to them.  Which functions take the
dict is read from their signatures (:func:`takes_parameters`): the number of
REQUIRED positional arguments, so that ``lambda x, u, t, k=k: ...`` (a
default bound in a loop) is a function without parameters.
"""

from __future__ import annotations

import dataclasses
import inspect
import types
from collections.abc import Callable, Mapping
from typing import Any, NoReturn

import numpy as np

from ..exceptions import GameError
from .validation import as_array, check_magnitude


class ParameterValues(dict[str, Any]):
    """Checked parameter values: a read-only dict (picklable, unlike a mapping proxy)."""

    def _read_only(self, *args: Any, **kwargs: Any) -> NoReturn:
        raise GameError("parameter values are read-only: use with_parameters(name=value)")

    __setitem__ = __delitem__ = __ior__ = _read_only
    clear = pop = popitem = setdefault = update = _read_only

    def __reduce__(self) -> tuple[Any, ...]:
        return (ParameterValues, (dict(self),))


def check_parameters(values: Any, name: str) -> Mapping[str, Any] | None:
    """``values`` as a read-only mapping of read-only float arrays, or a GameError.

    Names are non-empty strings without ``.``, ``[`` or ``]`` (they appear in
    the sensitivity names ``"follower.<name>"``); values are finite numbers or
    arrays of at most two dimensions (a CasADi symbol has two).  A mapping
    checked before is returned as it is (a game rebuilt from another, e.g.
    ``remaining``, keeps its functions' bindings, which the backends cache by).
    """
    if values is None:
        return None
    if isinstance(values, ParameterValues):
        return values
    if not isinstance(values, Mapping):
        raise GameError(f"{name} must be a dict name -> value, got {type(values).__name__}")
    out: dict[str, Any] = {}
    for key, value in values.items():
        if not isinstance(key, str) or not key or any(c in key for c in ".[]"):
            raise GameError(f"{name} has the key {key!r}: a parameter name is a non-empty "
                            "string without '.', '[' or ']'")
        arr = np.array(as_array(value, f"{name}[{key!r}]"), dtype=float)
        if arr.ndim > 2:
            raise GameError(f"{name}[{key!r}] has {arr.ndim} dimensions, at most 2 allowed "
                            "(a number, a vector or a matrix)")
        check_magnitude(arr, f"{name}[{key!r}]")
        arr.flags.writeable = False
        out[key] = arr
    return ParameterValues(out)


def takes_parameters(fn: Callable[..., Any], base: int, name: str) -> bool:
    """Whether ``fn`` takes the parameter dict after its ``base`` positional arguments.

    Raises
    ------
    GameError
        If ``fn`` requires more than ``base + 1`` positional arguments, or
        cannot take ``base``.
    """
    if isinstance(fn, types.FunctionType) and not hasattr(fn, "__wrapped__"):
        # a plain function: its code object says what inspect.signature would, at a
        # small fraction of the cost (models are built at every solve of an LQGame
        # by a general backend)
        code = fn.__code__
        positional = code.co_argcount
        required = positional - len(fn.__defaults__ or ())
        varargs = bool(code.co_flags & inspect.CO_VARARGS)
    else:
        try:
            signature = inspect.signature(fn)
        except (TypeError, ValueError):  # a builtin or a CasADi Function: the plain arguments
            return False
        kinds = [p for p in signature.parameters.values()
                 if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
        positional = len(kinds)
        required = sum(p.default is p.empty for p in kinds)
        varargs = any(p.kind is p.VAR_POSITIONAL for p in signature.parameters.values())
    if required == base + 1:
        return True
    if required > base + 1 or (positional < base and not varargs):
        raise GameError(f"{name} takes {required if required > base + 1 else positional} "
                        f"positional arguments, expected {base} (or {base + 1}, the last "
                        "the dict of the parameters)")
    return False


class Bound:
    """A user function with the parameter dict passed as its last argument.

    Keeps the user's function (``raw``) and the dict (``values``), so that
    another dict (new values, or CasADi symbols) can be bound to the same
    function (:func:`bind`).
    """

    __slots__ = ("raw", "values")

    def __init__(self, raw: Callable[..., Any], values: Mapping[str, Any]) -> None:
        self.raw = raw
        self.values = values

    def __call__(self, *args: Any) -> Any:
        """The user's function of ``args`` and the bound dict."""
        return self.raw(*args, self.values)

    def __repr__(self) -> str:
        return f"{getattr(self.raw, '__qualname__', repr(self.raw))} with {sorted(self.values)}"


def raw(fn: Any) -> Any:
    """The user's function of ``fn`` (``fn`` itself when no parameters are bound to it)."""
    return fn.raw if isinstance(fn, Bound) else fn


def bind(fn: Any, base: int, values: Mapping[str, Any] | None, name: str) -> Any:
    """``fn`` with ``values`` bound when it takes them, else ``fn`` (None stays None).

    A function bound before is rebound to ``values`` (the user's function
    with another dict).

    Raises
    ------
    GameError
        If ``fn`` takes the dict and ``values`` is None (no ``parameters=``
        given), or has a wrong number of arguments (:func:`takes_parameters`).
    """
    if fn is None:
        return None
    user = raw(fn)
    if not takes_parameters(user, base, name):
        return user
    if values is None:
        raise GameError(f"{name} takes a parameter dict (its last argument) but no "
                        "parameters= were given")
    if isinstance(fn, Bound) and fn.values is values:
        return fn  # the same binding: keep the object (backends cache by it)
    return Bound(user, values)


def with_values(obj: Any, values: Mapping[str, Any], what: str, has: str) -> Any:
    """``obj`` (a frozen dataclass with ``parameters``) with the named ones set to ``values``.

    Raises
    ------
    GameError
        For a name ``obj``'s parameters do not have (``what`` names their
        owner, ``has`` its verb phrase in the message).
    """
    current = dict(obj.parameters or {})
    unknown = sorted(set(values) - set(current))
    if unknown:
        raise GameError(f"with_parameters: {unknown} are not parameters of {what} "
                        f"({has} {sorted(current) or 'none'})")
    return dataclasses.replace(obj, parameters={**current, **values})


def bound_values(*fns: Any) -> Mapping[str, Any] | None:
    """The dict bound to the first of ``fns`` that has one (None when none has)."""
    return next((fn.values for fn in fns if isinstance(fn, Bound)), None)


__all__ = ["Bound", "bind", "bound_values", "check_parameters", "raw",
           "takes_parameters", "with_values"]
