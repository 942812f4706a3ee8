r"""Second-order cone constraints of a follower: ``follower_cones``.

A cone function returns a pair ``(t, v)`` of expressions meaning

.. math::

    (t, v) \in \mathcal K_{q+1} = \{(t, v) \in \mathbb R \times \mathbb R^q :
    \|v\|_2 \le t\},

with :math:`t` a scalar and :math:`v` a vector, both affine in the
follower's own variables (the set of its feasible decisions is then convex,
for each decision of the leader: a nonlinear dependence on the leader's
decision is fine).  A :class:`~stackopt.Bilevel` problem takes them as
``follower_cones=[fn(x, y), ...]``, a :class:`~stackopt.PlayerModel` of a
follower stage by stage as ``follower_cones=[fn(x_t, u_leader_t,
u_follower_t, t), ...]`` (the signature of its joint constraints).

This module defines and checks them (their tracing on CasADi symbols is
:func:`stackopt.symbolic.cone_pair`); the casadi backend's conic
optimality conditions are ``stackopt.backends.casadi.cones``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from ..exceptions import GameError

#: ``fn(...) -> (t, v)``: the cone :math:`\|v\|_2 \le t` (the arguments of its owner).
ConeFunction = Callable[..., Any]


def check_cones(value: Any, name: str) -> tuple[ConeFunction, ...]:
    """``value`` (one function or a sequence) as a tuple, or a GameError naming ``name``."""
    if value is None:
        return ()
    if callable(value):
        return (value,)
    try:
        cones = tuple(value)
    except TypeError:
        raise GameError(f"{name} must be a sequence of functions returning (t, v) (the "
                        f"cones ||v||_2 <= t), got {type(value).__name__}") from None
    for k, fn in enumerate(cones):
        if not callable(fn):
            raise GameError(f"{name}[{k}] must be a function returning (t, v) (the cone "
                            f"||v||_2 <= t), got {type(fn).__name__}")
    return cones


def cone_violation(t: float, v: Any) -> float:
    r"""How far :math:`(t, v)` is outside the cone: :math:`\max(\|v\|_2 - t, 0)`."""
    return max(float(np.linalg.norm(np.asarray(v, dtype=float).ravel())) - float(t), 0.0)


def has_cones(game: Any) -> bool:
    """Whether a game (or a Bilevel problem) has second-order cones on some player."""
    if hasattr(game, "n_leader"):  # a Bilevel problem
        return bool(game.follower_cones)
    models = (getattr(game, "leader", None), *getattr(game, "followers", ()),
              getattr(game, "follower", None))
    return any(bool(getattr(m, "follower_cones", ())) for m in models)


def cone_refusal(game: Any, backend: str, why: str) -> str | None:
    """A backend's one-line refusal of ``game``'s cones (None: it has none).

    ``why``: what the backend's formulation needs that a cone is not.
    """
    if not has_cones(game):
        return None
    return (f"follower_cones (a second-order cone lower level) are solved by the casadi "
            f"backend only: the {backend} backend {why}")


__all__ = ["ConeFunction", "check_cones", "cone_refusal", "cone_violation", "has_cones"]
