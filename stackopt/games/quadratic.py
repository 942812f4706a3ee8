"""A quadratic cost, :class:`~stackopt.QuadraticCost` (the paper's App. A weights and more)."""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from ..exceptions import GameError
from .validation import (
    PSD_RTOL,
    FloatArray,
    as_matrix,
    as_vector,
    check_definite,
    check_magnitude,
    check_square,
    check_symmetric,
    smallest_eigenvalue,
    suggest_keywords,
)


@suggest_keywords
@dataclass(frozen=True, eq=False)
class QuadraticCost:
    r"""A player's quadratic cost (paper App. A), with optional linear and cross terms.

    .. math::

        J = x_T^\top Q_T x_T + 2 q_T^\top x_T
            + \sum_{t=0}^{T-1} \left( x_t^\top Q x_t + u_t^\top R u_t
            + 2 x_t^\top S u_t + 2 q^\top x_t + 2 r^\top u_t \right),

    where :math:`u` is the player's OWN control (a player's cost holds its own
    control only).  The factors 2 make :math:`(S, q, r)` the off-diagonal
    blocks of one symmetric stage matrix,

    .. math::

        \ell(x, u) = \begin{bmatrix} x \\ u \\ 1 \end{bmatrix}^\top
        \begin{bmatrix} Q & S & q \\ S^\top & R & r \\ q^\top & r^\top & 0 \end{bmatrix}
        \begin{bmatrix} x \\ u \\ 1 \end{bmatrix},

    and the paper's cost is the case :math:`S = 0, q = 0, r = 0, q_T = 0`.

    Parameters
    ----------
    Q : array_like, shape (n, n)
        Stage state weight, symmetric.
    R : array_like, shape (m, m)
        Control weight, symmetric positive definite (strict convexity,
        the paper's Assumption 1).
    Q_terminal : array_like, shape (n, n), optional
        Terminal weight :math:`Q_T`, symmetric positive semidefinite;
        defaults to ``Q`` as in the paper.
    S : array_like, shape (n, m), optional
        State-control cross weight; default zero.
    q : array_like, shape (n,), optional
        Linear state weight; default zero.
    r : array_like, shape (m,), optional
        Linear control weight; default zero.
    q_terminal : array_like, shape (n,), optional
        Linear terminal weight :math:`q_T`; default zero (not ``q``: a
        terminal target is stated on its own).

    Notes
    -----
    Convexity.  The stage block :math:`[[Q, S], [S^\top, R]]` must be positive
    semidefinite and :math:`R` positive definite (with ``S = 0`` this is
    :math:`Q \succeq 0`, :math:`R \succ 0`), and :math:`Q_T \succeq 0`.  Then each
    stage cost is convex jointly in :math:`(x_t, u_t)`; the states are affine
    in the controls, so the player's cost is convex in its control sequence,
    and strictly so: a direction that changes the controls first changes
    some :math:`u_t` while :math:`x_t` is still unchanged, where the block's
    curvature is :math:`R \succ 0`.  The Schur complement
    :math:`Q - S R^{-1} S^\top \succeq 0` is the state weight of the same
    cost written in :math:`v = u + R^{-1} S^\top x`, which is what the Riccati
    recursions of :mod:`stackopt.lq` need.  The linear terms do not
    affect convexity (they shift the minimizer and make the equilibria
    affine, not linear, in :math:`x_0`).

    Scalars and lists are accepted where a 1x1 or vector is meant.  At
    construction the entries are converted and checked for finiteness
    (messages name ``QuadraticCost.Q``: the role is not known yet); the
    checks against a game (shapes, magnitude at most :data:`~stackopt.games.validation.MAX_ENTRY`,
    symmetry, definiteness) run when the cost is attached to one
    (:class:`LQGame` for ``leader``/``follower``, :func:`stackopt.solve` for
    a ``belief``), so that the messages name the cost's role, e.g.
    ``"follower.R is not positive definite"``.
    """

    Q: FloatArray
    R: FloatArray
    Q_terminal: FloatArray = field(default=None)  # type: ignore[arg-type]
    S: FloatArray = field(default=None)  # type: ignore[arg-type]
    q: FloatArray = field(default=None)  # type: ignore[arg-type]
    r: FloatArray = field(default=None)  # type: ignore[arg-type]
    q_terminal: FloatArray = field(default=None)  # type: ignore[arg-type]

    def __post_init__(self) -> None:
        # The role (leader, follower, belief) is not known yet: the class names the field.
        object.__setattr__(self, "Q", as_matrix(self.Q, "QuadraticCost.Q"))
        object.__setattr__(self, "R", as_matrix(self.R, "QuadraticCost.R"))
        qt = (self.Q if self.Q_terminal is None
              else as_matrix(self.Q_terminal, "QuadraticCost.Q_terminal"))
        object.__setattr__(self, "Q_terminal", qt)
        n, m = self.Q.shape[0], self.R.shape[0]
        given = [a for a in ("S", "q", "r", "q_terminal") if getattr(self, a) is not None]
        S = (np.zeros((n, m)) if self.S is None
             else as_matrix(self.S, "QuadraticCost.S", column=True))
        object.__setattr__(self, "S", S)
        for attr, size in (("q", n), ("r", m), ("q_terminal", n)):
            value = getattr(self, attr)
            object.__setattr__(self, attr, np.zeros(size) if value is None
                               else as_vector(value, f"QuadraticCost.{attr}"))
        for mat in (self.Q, self.R, self.Q_terminal, self.S, self.q, self.r, self.q_terminal):
            mat.flags.writeable = False  # frozen for real: validation results are cached
        # Costs without the extra terms keep the paper's code paths exactly.
        plain = not any(np.any(getattr(self, a) != 0) for a in given)
        object.__setattr__(self, "_plain", plain)
        object.__setattr__(self, "_validated", set())

    def __repr__(self) -> str:
        # The paper's form prints as it always did; the terms only when present.
        names = ("Q", "R", "Q_terminal") + (() if self.is_plain else
                                            ("S", "q", "r", "q_terminal"))
        return f"QuadraticCost({', '.join(f'{k}={getattr(self, k)!r}' for k in names)})"

    @property
    def is_plain(self) -> bool:
        """Whether ``S``, ``q``, ``r`` and ``q_terminal`` are all zero (the paper's cost)."""
        return bool(self._plain)  # type: ignore[attr-defined]

    @property
    def has_affine_terms(self) -> bool:
        """Whether the cost has a nonzero linear or cross term (``not is_plain``)."""
        return not self.is_plain

    def validate(self, name: str, n: int, m: int) -> None:
        r"""Check shapes, magnitude and convexity against state size ``n`` and control size ``m``.

        Parameters
        ----------
        name : str
            The cost's role, the prefix of every message (``"follower"``).
        n, m : int
            State and control dimensions.

        Raises
        ------
        GameError
            Naming ``name.Q``, ``name.R``, ``name.Q_terminal``, ``name.S``,
            ``name.q``, ``name.r`` or ``name.q_terminal`` and the fault (shape,
            an entry above :data:`~stackopt.games.validation.MAX_ENTRY`, asymmetry, definiteness),
            or
            the stage block :math:`[[Q, S], [S^\top, R]]` when it is not
            positive semidefinite (see the class notes).
        """
        validated: set[tuple[int, int]] = self._validated  # type: ignore[attr-defined]
        if (n, m) in validated:  # the arrays are read-only, so a passed check stays passed
            return
        plain = self.is_plain
        for attr, size, strict in (("Q", n, None), ("Q_terminal", n, False), ("R", m, True)):
            mat = getattr(self, attr)
            check_square(mat, f"{name}.{attr}", size)
            check_magnitude(mat, f"{name}.{attr}")  # before the eigenvalues, which would overflow
            check_symmetric(mat, f"{name}.{attr}")
            if strict is not None or plain:  # with S, Q's check is the block's below
                check_definite(mat, f"{name}.{attr}", strict=bool(strict))
        if plain:
            validated.add((n, m))
            return
        if self.S.shape != (n, m):
            raise GameError(f"{name}.S has shape {self.S.shape}, expected ({n}, {m})")
        for attr, size in (("q", n), ("r", m), ("q_terminal", n)):
            vec = getattr(self, attr)
            if vec.shape != (size,):
                raise GameError(f"{name}.{attr} has {vec.size} entries, expected {size}")
        for attr in ("S", "q", "r", "q_terminal"):
            check_magnitude(getattr(self, attr), f"{name}.{attr}")
        block = np.block([[self.Q, self.S], [self.S.T, self.R]])
        lam = smallest_eigenvalue(block)
        if lam < -PSD_RTOL * max(1.0, float(np.max(np.abs(block)))):
            raise GameError(f"{name}: the stage block [[Q, S], [S^T, R]] is not positive "
                            f"semidefinite (smallest eigenvalue {lam:.3g}); the cost must be "
                            "convex in (state, own control)")
        validated.add((n, m))

    @functools.cached_property
    def R_inverse(self) -> FloatArray:
        """:math:`R^{-1}` (cached: the arrays are read-only)."""
        inv = np.asarray(np.linalg.inv(self.R), dtype=np.float64)
        inv.flags.writeable = False
        return inv

    def _affine_stages(self, xs: FloatArray, us: FloatArray) -> float:
        r""":math:`\sum_t 2 x_t^\top S u_t + 2 q^\top x_t + 2 r^\top u_t` over the given stages."""
        return 2.0 * float(np.vdot(xs @ self.S, us) + np.sum(xs @ self.q)
                           + np.sum(us @ self.r))

    def segment(self, x: ArrayLike, u: ArrayLike, start: int = 0,
                stop: int | None = None) -> float:
        r"""Segment cost :math:`J_{a:b}` along a trajectory.

        Sums the stages ``start .. stop-1`` and adds the terminal term
        :math:`x_T^\top Q_T x_T + 2 q_T^\top x_T` iff ``stop == T`` (the paper's
        :math:`J_{\tau:T}`); ``J_{0:\tau-1}`` is ``segment(x, u, 0, tau)``.

        .. math::

            J_{a:b} = \sum_{t=a}^{b-1} \ell(x_t, u_t)
                      + [b = T]\, (x_T^\top Q_T x_T + 2 q_T^\top x_T),

        with the stage cost :math:`\ell` of the class docstring.

        Parameters
        ----------
        x : array_like, shape (T+1, n)
            State trajectory.
        u : array_like, shape (T, m)
            This player's controls (T is read from ``x``: ``u`` is reshaped to
            ``len(x) - 1`` rows).
        start, stop : int, optional
            Segment bounds :math:`a, b`, ``0 <= start <= stop <= T``; ``start``
            defaults to 0 and ``stop`` to T.

        Returns
        -------
        float
            :math:`J_{start:stop}`; ``start == stop < T`` gives 0.

        Raises
        ------
        GameError
            If the bounds violate ``0 <= start <= stop <= T``.
        """
        xa = np.asarray(x, dtype=float)
        ua = np.asarray(u, dtype=float).reshape(xa.shape[0] - 1, -1)
        T = ua.shape[0]
        stop = T if stop is None else stop
        if not 0 <= start <= stop <= T:
            raise GameError(f"segment bounds must satisfy 0 <= start <= stop <= {T}, got "
                            f"start={start}, stop={stop}")
        xs, us = xa[start:stop], ua[start:stop]
        total = float(np.vdot(xs @ self.Q, xs)) + float(np.vdot(us @ self.R, us))
        if not self.is_plain:
            total += self._affine_stages(xs, us)
        if stop == T:
            total += float(xa[T] @ self.Q_terminal @ xa[T])
            if not self.is_plain:
                total += 2.0 * float(self.q_terminal @ xa[T])
        return total

    def total(self, x: ArrayLike, u: ArrayLike) -> float:
        r"""Total cost :math:`J_{0:T}` along a trajectory.

        .. math::

            J_{0:T} = x_T^\top Q_T x_T + 2 q_T^\top x_T + \sum_{t=0}^{T-1}
                      x_t^\top Q x_t + u_t^\top R u_t + 2 x_t^\top S u_t
                      + 2 q^\top x_t + 2 r^\top u_t.

        Parameters
        ----------
        x : array_like, shape (T+1, n)
            State trajectory.
        u : array_like, shape (T, m)
            This player's controls.

        Returns
        -------
        float
            :math:`J_{0:T}`, the :math:`x_0` stage term included; equals
            ``segment(x, u)``.
        """
        xa = np.asarray(x, dtype=float)
        ua = np.asarray(u, dtype=float)
        if ua.ndim != 2:
            ua = ua.reshape(xa.shape[0] - 1, -1)
        xs, xT = xa[:-1], xa[-1]
        value = float(np.vdot(xs @ self.Q, xs) + np.vdot(ua @ self.R, ua)
                      + xT @ self.Q_terminal @ xT)
        if self.is_plain:
            return value
        return value + self._affine_stages(xs, ua) + 2.0 * float(self.q_terminal @ xT)


def require_plain(cost: QuadraticCost, name: str, what: str) -> None:
    """Raise unless ``cost`` is the paper's form (no linear or cross terms).

    For the parts of stackopt written for the paper's costs only (the Monte
    Carlo kernel, the belief search), so that a cost with terms is refused by
    name rather than solved without them.
    """
    if not cost.is_plain:
        raise GameError(f"{name} has linear or cross terms (S, q, r, q_terminal); {what} "
                        "supports costs x'Qx + u'Ru only")
