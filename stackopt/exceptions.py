"""Exception hierarchy of stackopt (qpsolvers-style: one base, few leaves)."""

from __future__ import annotations

import difflib
from collections.abc import Iterable


class StackoptError(Exception):
    """Base class of every error raised by stackopt."""


class GameError(StackoptError, ValueError):
    """A game, cost or argument is malformed; the message names the culprit."""


class NashNotUnique(GameError):
    """The followers' Nash response is not unique: a stacked stationarity system is singular.

    Raised for a game with several followers (:mod:`stackopt.lq`),
    for the TRUE followers or the believed ones, naming which and where.
    """


class BackendNotFound(StackoptError, LookupError):
    """An unknown backend was requested, or its optional package is missing."""


class BackendError(StackoptError, RuntimeError):
    """A backend raised an exception of its own; wrapped with its context."""


class ReplanFailed(StackoptError, RuntimeError):
    """A receding-horizon re-plan failed and no earlier plan is in force to fall back on."""


class StackoptWarning(UserWarning):
    """Base class of every warning stackopt issues."""


class InaccurateSolutionWarning(StackoptWarning, RuntimeWarning):
    """A result is not ``optimal``: the message names the residual that failed and its value.

    Also a ``RuntimeWarning``, so that filters on numerical runtime warnings
    catch it.
    """


def did_you_mean(word: object, choices: Iterable[str]) -> str:
    """``" (did you mean 'x'?)"`` for the closest of ``choices`` to a misspelt ``word``.

    The hint every check of a name (an option, a keyword, a backend, a
    problem) appends to its message, from ``difflib.get_close_matches``
    (ratio at least 0.6); ``""`` when nothing is close or ``word`` is not a str.
    """
    if not isinstance(word, str):
        return ""
    close = difflib.get_close_matches(word, list(choices), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def one_line(exc: BaseException, limit: int = 300) -> str:
    """``"Type: message"`` of an exception on one line, at most ``limit`` characters.

    CasADi's messages span lines (its "Possible prototypes are: ..." list); a
    GameError is one line, so every wrapped fault of a user's function is
    reduced here (:func:`stackopt.symbolic.call_on_symbols` and the games' checks).
    """
    text = " ".join(line.strip() for line in str(exc).splitlines() if line.strip())
    return f"{type(exc).__name__}: {text[:limit]}"
