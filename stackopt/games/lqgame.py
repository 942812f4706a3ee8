"""Game definitions: linear dynamics, quadratic costs, LQ games (no solving).

Validation follows one rule: every fault raises :class:`~stackopt.GameError`
(a ``ValueError``) with a one-line message that names the argument, its role
once the role is known, and the fault, e.g.
``"follower.R is not positive definite (smallest eigenvalue -0.3)"``.  Game
data is real, rectangular, finite and of magnitude at most :data:`MAX_ENTRY`.
"""

from __future__ import annotations

import functools
import numbers
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..exceptions import GameError

if TYPE_CHECKING:
    from .convex import ConvexGame

FloatArray = NDArray[np.float64]

# Relative tolerance of the symmetry and semidefiniteness checks: a matrix
# that is PSD up to round-off (e.g. built as L L^T) must be accepted.
_SYM_RTOL = 1e-10
_PSD_RTOL = 1e-10


#: Largest magnitude of a finite entry of game data (A, B, Q, R, constraints, bounds).
#: The solvers multiply entries pairwise (A^T Q A, B R^{-1} B^T, ...): at most
#: 1e150 keeps such a product at most 1e300, below the largest double (1.8e308),
#: whereas two entries of 1e155 already overflow to inf and end in a failed
#: factorization.  Larger but representable data (e.g. 1e50) is accepted: how
#: well it is solved is the backend's status to report, as it is for an ``x0`` so
#: large that the costs overflow (a solve argument, not game data).
MAX_ENTRY = 1e150


def as_array(value: ArrayLike, name: str) -> FloatArray:
    """Convert real numeric data of any shape to a new float64 array, or raise naming ``name``.

    Parameters
    ----------
    value : array_like
        A real number or a (nested) sequence or array of them.
    name : str
        The argument's name, used in error messages.

    Returns
    -------
    ndarray
        A new float64 array of the shape of ``value`` (not checked for finiteness).

    Raises
    ------
    GameError
        If ``value`` is None, ragged, complex, holds bools, strings or other
        non-numbers (numpy would read ``True`` and ``"1.5"`` as numbers) or an
        integer too large for a float.
    """
    try:
        raw = np.asarray(value)
    except ValueError:  # numpy refuses nested sequences of unequal lengths
        raise GameError(f"{name} must be rectangular numeric data "
                        "(rows of different lengths)") from None
    kind = raw.dtype.kind
    if kind == "c":
        raise GameError(f"{name} must be real, got complex entries")
    if kind == "O":
        for entry in raw.flat:
            if isinstance(entry, (bool, np.bool_)) or not isinstance(entry, numbers.Real):
                what = "None" if entry is None else f"an entry of type {type(entry).__name__}"
                raise GameError(f"{name} must be numeric, got {what}")
    elif kind not in "iuf":
        what = {"b": "bool", "U": "str", "S": "bytes"}.get(kind, f"dtype {raw.dtype}")
        raise GameError(f"{name} must be numeric, got {what} entries")
    try:
        return np.array(raw, dtype=float)
    except OverflowError:  # a Python int beyond the largest double
        raise GameError(f"{name} has an entry too large for a float") from None


def check_magnitude(arr: FloatArray, name: str) -> FloatArray:
    """Return ``arr`` unless a finite entry exceeds :data:`MAX_ENTRY` in magnitude.

    Parameters
    ----------
    arr : ndarray
        Game data; infinite entries (``inf`` for "no bound") are not checked.
    name : str
        Its name in the error message (e.g. ``"follower.Q"``).

    Returns
    -------
    ndarray
        ``arr`` itself.

    Raises
    ------
    GameError
        Giving the largest such entry and the limit.
    """
    big = np.abs(arr[np.isfinite(arr)])
    if big.size and float(big.max()) > MAX_ENTRY:
        raise GameError(f"{name} has an entry of magnitude {float(big.max()):.3g}, above the "
                        f"limit {MAX_ENTRY:.0e} (products of two entries overflow)")
    return arr


def as_matrix(value: ArrayLike, name: str, *, column: bool = False) -> FloatArray:
    """Convert a scalar, list or array to a finite 2-D float array.

    Parameters
    ----------
    value : array_like
        A scalar (read as 1x1), a 1-D sequence (read as a column when
        ``column`` is true, else as a row), or a 2-D array.
    name : str
        The argument's name, used in error messages.
    column : bool, optional
        Read a 1-D input as a column vector (input matrices ``B``); default
        False (a row).

    Returns
    -------
    ndarray
        A new float64 2-D array.

    Raises
    ------
    GameError
        If ``value`` is not real numeric data (see :func:`as_array`), has more
        than 2 dimensions, is empty or has non-finite entries; the message
        names ``name``.
    """
    arr = as_array(value, name)
    if arr.ndim == 0:
        arr = arr.reshape(1, 1)
    elif arr.ndim == 1:
        arr = arr.reshape(-1, 1) if column else arr.reshape(1, -1)
    elif arr.ndim != 2:
        raise GameError(f"{name} must be a matrix, got an array with {arr.ndim} dimensions")
    if arr.size == 0:
        raise GameError(f"{name} is empty")
    if not np.isfinite(arr).all():
        raise GameError(f"{name} has non-finite entries (NaN or inf)")
    return arr


def as_vector(value: ArrayLike, name: str, size: int | None = None) -> FloatArray:
    """Convert a scalar or sequence to a finite 1-D float array of ``size``.

    Parameters
    ----------
    value : array_like
        A scalar or an array of any shape; it is flattened.
    name : str
        The argument's name, used in error messages.
    size : int, optional
        The required number of entries; default None (any size).

    Returns
    -------
    ndarray, shape (size,)
        A new float64 1-D array.

    Raises
    ------
    GameError
        If ``value`` is not real numeric data (see :func:`as_array`), has
        another number of entries than ``size`` or has non-finite entries;
        the message names ``name``.
    """
    arr = as_array(value, name).reshape(-1)
    if size is not None and arr.shape != (size,):
        raise GameError(f"{name} has {arr.size} entries, expected {size}")
    if not np.isfinite(arr).all():
        raise GameError(f"{name} has non-finite entries (NaN or inf)")
    return arr


def check_int(value: Any, name: str, minimum: int) -> int:
    """Return ``value`` as an int, or raise unless it is an integer >= ``minimum``.

    Parameters
    ----------
    value : int
        A Python or numpy integer; bools and integral floats (``3.0``) are refused.
    name : str
        Its name in the error message.
    minimum : int
        The smallest value accepted.

    Returns
    -------
    int

    Raises
    ------
    GameError
        If ``value`` is not an integer >= ``minimum``.
    """
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        raise GameError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def check_square(mat: FloatArray, name: str, size: int) -> None:
    """Raise unless ``mat`` is ``size`` x ``size``.

    Parameters
    ----------
    mat : ndarray
        The matrix to check.
    name : str
        Its name in the error message (e.g. ``"follower.Q"``).
    size : int
        The required number of rows and columns.

    Raises
    ------
    GameError
        If ``mat.shape != (size, size)``.
    """
    if mat.shape != (size, size):
        raise GameError(f"{name} has shape {mat.shape}, expected ({size}, {size})")


def check_symmetric(mat: FloatArray, name: str) -> None:
    r"""Raise unless ``mat`` is symmetric up to round-off.

    .. math::

        \max_{ij} |M_{ij} - M_{ji}| \le 10^{-10} \max(1, \max_{ij} |M_{ij}|).

    Parameters
    ----------
    mat : ndarray, shape (k, k)
        The matrix to check.
    name : str
        Its name in the error message.

    Raises
    ------
    GameError
        If the asymmetry exceeds the relative tolerance above.
    """
    scale = max(1.0, float(np.max(np.abs(mat))))
    asym = float(np.max(np.abs(mat - mat.T)))
    if asym > _SYM_RTOL * scale:
        raise GameError(f"{name} is not symmetric (max |M - M^T| = {asym:.3g})")


def smallest_eigenvalue(mat: FloatArray) -> float:
    r"""Smallest eigenvalue of the symmetric part of ``mat``.

    .. math::

        \lambda_{\min}\left(\tfrac12 (M + M^\top)\right).

    Parameters
    ----------
    mat : ndarray, shape (k, k)
        A square matrix.

    Returns
    -------
    float
        The smallest eigenvalue of :math:`(M + M^\top)/2`.
    """
    return float(np.linalg.eigvalsh(0.5 * (mat + mat.T))[0])


def check_definite(mat: FloatArray, name: str, *, strict: bool) -> None:
    r"""Raise unless ``mat`` is positive (semi)definite.

    With :math:`\lambda = \lambda_{\min}((M + M^\top)/2)` (see
    :func:`smallest_eigenvalue`), definite means :math:`\lambda > 0` and
    semidefinite :math:`\lambda \ge -10^{-10} \max(1, \max_{ij} |M_{ij}|)`, so
    that a matrix PSD up to round-off passes.

    Parameters
    ----------
    mat : ndarray, shape (k, k)
        The matrix to check (assumed symmetric, see :func:`check_symmetric`).
    name : str
        Its name in the error message.
    strict : bool
        True: require positive definite; False: positive semidefinite.

    Raises
    ------
    GameError
        If the test fails; the message gives the smallest eigenvalue.
    """
    lam = smallest_eigenvalue(mat)
    scale = max(1.0, float(np.max(np.abs(mat))))
    if strict and lam <= 0.0:
        raise GameError(f"{name} is not positive definite (smallest eigenvalue {lam:.3g})")
    if not strict and lam < -_PSD_RTOL * scale:
        raise GameError(f"{name} is not positive semidefinite (smallest eigenvalue {lam:.3g})")


def check_start(start: Any, horizon: int) -> int:
    """Return the re-planning time ``start`` as an int, or raise unless it is in ``0..T-1``."""
    if isinstance(start, bool) or not isinstance(start, numbers.Integral) \
            or not 0 <= int(start) < horizon:
        raise GameError(f"start must be in 0..{horizon - 1}, got {start!r}")
    return int(start)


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
    checks against a game (shapes, magnitude at most :data:`MAX_ENTRY`,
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
            an entry above :data:`MAX_ENTRY`, asymmetry, definiteness), or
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
        if lam < -_PSD_RTOL * max(1.0, float(np.max(np.abs(block)))):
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


def per_follower(game: Any, belief: Any, entry: Callable[[Any, str, int], Any]
                 ) -> tuple[Any, ...]:
    """The per-follower beliefs of ``game`` (any kind), each checked by ``entry``.

    The checks every game shares: None is every TRUE follower; a two-player
    game also takes a single model; otherwise ``belief`` is a list or tuple
    with one entry per follower, None standing for that TRUE follower.
    ``entry(model, name, m_j)`` checks one given model (``name`` is
    ``"belief[j]"``) and returns it.
    """
    if belief is None:
        return tuple(game.followers)
    if not game.has_follower_sequence and not isinstance(belief, (list, tuple)):
        return (game.check_belief(belief),)
    if not isinstance(belief, (list, tuple)):
        raise GameError(f"belief must be a sequence with one entry per follower "
                        f"({game.n_followers}; None for a true follower), got "
                        f"{type(belief).__name__}")
    if len(belief) != game.n_followers:
        raise GameError(f"belief has {len(belief)} entries, expected one per follower "
                        f"({game.n_followers})")
    return tuple(truth if b is None else entry(b, f"belief[{j}]", m)
                 for j, (b, truth, m) in enumerate(zip(belief, game.followers,
                                                       game.m_followers)))


class Followers:
    """The follower accessors every game shares (the two-player game is k = 1).

    A game sets ``_sequence`` (whether ``follower`` was given as a sequence)
    at construction; ``follower`` is then the tuple of the followers' models.
    """

    follower: Any

    def _record_followers(self) -> int:
        """At construction: note whether ``follower`` is a sequence and store it as a tuple.

        Returns
        -------
        int
            k for a sequence of followers, 0 for the two-player game.

        Raises
        ------
        GameError
            For an empty sequence.
        """
        sequence = isinstance(self.follower, (list, tuple))
        object.__setattr__(self, "_sequence", sequence)
        if not sequence:
            return 0
        if not self.follower:
            raise GameError("follower is an empty sequence: a game needs at least one follower")
        object.__setattr__(self, "follower", tuple(self.follower))
        return len(self.follower)

    def _follower_name(self, j: int) -> str:
        """``"follower"`` for the single follower, ``"follower[j]"`` in a sequence."""
        return f"follower[{j}]" if self.has_follower_sequence else "follower"

    @property
    def has_follower_sequence(self) -> bool:
        """Whether the followers were given as sequences (results then carry lists)."""
        return bool(self._sequence)  # type: ignore[attr-defined]

    @property
    def n_followers(self) -> int:
        """The number k of followers (1 for the two-player game)."""
        return len(self.follower) if self.has_follower_sequence else 1

    @property
    def followers(self) -> tuple[Any, ...]:
        """The TRUE followers' models, one per follower (a 1-tuple for the two-player game)."""
        if self.has_follower_sequence:
            return tuple(self.follower)
        return (self.follower,)


@dataclass(frozen=True, eq=False)
class LQGame(Followers):
    r"""An LQ Stackelberg game (one leader, one or k followers), time-invariant dynamics.

    .. math::

        x_{t+1} = A x_t + B^L u^L_t + \sum_{j=1}^{k} B^j u^j_t, \qquad t = 0, \dots, T-1.

    With several followers (``B_follower`` and ``follower`` sequences, one
    entry per follower) the followers play a Nash equilibrium among
    themselves in response to the leader's announced strategy: over whole
    control sequences under open loop, stage by stage under feedback (every
    follower sees :math:`x_t` and :math:`u^L_t`, not the other followers'
    controls of the stage).  Each follower's cost holds its own control only
    and depends on the others' through the shared state.

    Parameters
    ----------
    A : array_like, shape (n, n)
        State matrix (may be unstable).
    B_leader : array_like, shape (n, m_L)
        Leader input matrix; a 1-D sequence is read as a column.  Entries of
        ``A`` and ``B`` are finite reals of magnitude at most :data:`MAX_ENTRY`.
    B_follower : array_like, shape (n, m_F), or a sequence of k of them
        The follower's input matrix; with a sequence of followers, one input
        matrix :math:`B^j` (n, m_j) per follower, in the order of ``follower``.
    leader : QuadraticCost
        The leader's cost.
    follower : QuadraticCost, or a sequence of k of them
        The follower's TRUE cost: the follower always plays its best
        response with it, whatever the leader believes.  A list or tuple
        makes a game with ``len(follower)`` followers (``B_follower`` must be
        a sequence of the same length); it is stored as a tuple.  A single
        cost (not a sequence) is the two-player game.
    horizon : int
        :math:`T \ge 1`.

    Raises
    ------
    GameError
        On any malformed argument, naming it (``follower[1].R``,
        ``B_follower[0]``) and the fault.
    """

    A: FloatArray
    B_leader: FloatArray
    B_follower: FloatArray
    leader: QuadraticCost
    follower: QuadraticCost
    horizon: int

    def __post_init__(self) -> None:
        A = check_magnitude(as_matrix(self.A, "A"), "A")
        if A.shape[0] != A.shape[1]:
            raise GameError(f"A must be square, got shape {A.shape}")
        n = A.shape[0]
        A.flags.writeable = False
        object.__setattr__(self, "A", A)
        object.__setattr__(self, "B_leader", _input_matrix(self.B_leader, "B_leader", n))
        k = self._record_followers()
        if k:
            # Several followers: one cost and one input matrix each.  The annotations
            # keep the two-player types, which every single-follower caller relies on;
            # code for k followers reads the tuples through `followers`/`B_followers`.
            object.__setattr__(self, "B_follower", _follower_inputs(self.B_follower, k, n))
        else:
            object.__setattr__(self, "B_follower",
                               _input_matrix(self.B_follower, "B_follower", n))
        roles = [("leader", self.leader, self.m_leader)]
        roles += [(self._follower_name(j), cost, B.shape[1])
                  for j, (cost, B) in enumerate(zip(self.followers, self.B_followers))]
        for role, cost, m in roles:
            if not isinstance(cost, QuadraticCost):
                raise GameError(f"{role} must be a QuadraticCost, got {type(cost).__name__}")
            cost.validate(role, n, m)
            if self.n_followers > 1:
                require_plain(cost, role, "a game with several followers")
        object.__setattr__(self, "horizon", check_int(self.horizon, "horizon", 1))

    @property
    def n(self) -> int:
        """State dimension."""
        return int(self.A.shape[0])

    @property
    def m_leader(self) -> int:
        """Leader control dimension."""
        return int(self.B_leader.shape[1])

    @property
    def m_follower(self) -> int:
        """Follower control dimension (of the only follower).

        Raises
        ------
        GameError
            For a game with several followers (use :attr:`m_followers`).
        """
        if self.has_follower_sequence:
            if self.n_followers > 1:
                raise GameError(f"m_follower is ambiguous in a game with {self.n_followers} "
                                "followers: use m_followers (one entry per follower)")
            return int(self.B_followers[0].shape[1])
        return int(self.B_follower.shape[1])

    @property
    def B_followers(self) -> tuple[FloatArray, ...]:
        """The followers' input matrices :math:`B^j`, one per follower."""
        if self.has_follower_sequence:
            return tuple(self.B_follower)
        return (self.B_follower,)

    @property
    def m_followers(self) -> tuple[int, ...]:
        """The followers' control dimensions :math:`m_j`."""
        return tuple(int(B.shape[1]) for B in self.B_followers)

    def single_follower(self) -> LQGame:
        """The two-player game of a one-element follower sequence (same numbers).

        Returns
        -------
        LQGame
            ``self`` with ``B_follower[0]`` and ``follower[0]`` given directly.

        Raises
        ------
        GameError
            If the game has more than one follower.
        """
        if self.n_followers != 1:
            raise GameError(f"this game has {self.n_followers} followers, not one")
        if not self.has_follower_sequence:
            return self
        return LQGame(self.A, self.B_leader, self.B_followers[0], self.leader,
                      self.followers[0], self.horizon)

    def with_horizon(self, horizon: int) -> LQGame:
        """The same game over another horizon (e.g. the remainder after an update).

        Parameters
        ----------
        horizon : int
            The new horizon, an integer >= 1.

        Returns
        -------
        LQGame
            A new game with the same dynamics and costs.

        Raises
        ------
        GameError
            If ``horizon`` is not an integer >= 1.
        """
        return LQGame(self.A, self.B_leader, self.B_follower, self.leader, self.follower, horizon)

    def remaining(self, start: int) -> LQGame:
        """The game on the remaining horizon ``[start, T]`` (re-planning at ``start``).

        Parameters
        ----------
        start : int
            The re-planning time, ``0 <= start < T``.

        Returns
        -------
        LQGame
            The same game over the horizon ``T - start``; its time 0 is the
            original time ``start`` (the game is time-invariant).

        Raises
        ------
        GameError
            If ``start`` is not in ``0..T-1``.
        """
        return self.with_horizon(self.horizon - check_start(start, self.horizon))

    #: The class :meth:`to_convex` builds, set by :mod:`stackopt.games.convex` (which builds
    #: on this module, so this one does not import it back).
    convex_type: ClassVar[type[ConvexGame] | None] = None

    def to_convex(self, **constraints: Any) -> ConvexGame:
        """The exact :class:`~stackopt.ConvexGame` (``leader=``/``follower=`` constraint dicts).

        Parameters
        ----------
        **constraints
            ``leader`` and/or ``follower``: a dict of constraint keyword
            arguments for that player (``u_lower``, ``u_upper``,
            ``linear_constraints``, ``inequalities``, ``equalities``); none
            given: the unconstrained, exactly equivalent game.  With a sequence
            of followers ``follower`` is a sequence of such dicts (or None), one
            per follower, and the result has the followers as a sequence too.
            Passed to :meth:`~stackopt.ConvexGame.from_lq` unchanged.

        Returns
        -------
        ConvexGame
            The same dynamics, costs and horizon as a convex game.
        """
        convex = type(self).convex_type
        if convex is None:  # stackopt.games.convex not imported (importing stackopt imports it)
            raise GameError("to_convex needs stackopt.games.convex: import stackopt first")
        return convex.from_lq(self, **constraints)

    def with_follower(self, follower: QuadraticCost) -> LQGame:
        """The same game with another follower cost (e.g. a belief taken as truth).

        Parameters
        ----------
        follower : QuadraticCost
            The new TRUE follower cost.

        Returns
        -------
        LQGame
            A new game; dynamics, leader cost and horizon unchanged.

        Raises
        ------
        GameError
            If ``follower`` is not a QuadraticCost or does not fit the game.
        """
        return LQGame(self.A, self.B_leader, self.B_follower, self.leader, follower, self.horizon)

    def leader_cost(self, x: ArrayLike, u_leader: ArrayLike, u_follower: ArrayLike,
                    start: int = 0, stop: int | None = None) -> float:
        r"""Leader segment cost :math:`J^L_{start:stop}` (``u_follower`` unused).

        .. math::

            J^L_{a:b} = \sum_{t=a}^{b-1} \left(x_t^\top Q^L x_t + u^{L\top}_t R^L u^L_t\right)
                        + [b = T]\, x_T^\top Q^L_T x_T

        (plus the cost's linear and cross terms, if any: :meth:`QuadraticCost.segment`).

        Parameters
        ----------
        x : array_like, shape (T+1, n)
            State trajectory.
        u_leader : array_like, shape (T, m_L)
            Leader controls.
        u_follower : array_like, shape (T, m_F)
            Follower controls; unused (a player's cost holds its own control
            only), kept so that both cost methods share one signature.
        start, stop : int, optional
            Segment bounds, ``0 <= start <= stop <= T``; default 0 and T.

        Returns
        -------
        float
            :math:`J^L_{start:stop}`, see :meth:`QuadraticCost.segment`.

        Raises
        ------
        GameError
            If the bounds are out of range.
        """
        if start == 0 and stop is None:
            return self.leader.total(x, u_leader)
        return self.leader.segment(x, u_leader, start, stop)

    def follower_cost(self, x: ArrayLike, u_leader: ArrayLike, u_follower: ArrayLike,
                      start: int = 0, stop: int | None = None) -> float:
        r"""TRUE follower segment cost :math:`J^F_{start:stop}` (``u_leader`` unused).

        .. math::

            J^F_{a:b} = \sum_{t=a}^{b-1} \left(x_t^\top Q^F x_t + u^{F\top}_t R^F u^F_t\right)
                        + [b = T]\, x_T^\top Q^F_T x_T

        (plus the cost's linear and cross terms, if any: :meth:`QuadraticCost.segment`).

        Parameters
        ----------
        x : array_like, shape (T+1, n)
            State trajectory.
        u_leader : array_like, shape (T, m_L)
            Leader controls; unused (a player's cost holds its own control only).
        u_follower : array_like, shape (T, m_F)
            Follower controls.
        start, stop : int, optional
            Segment bounds, ``0 <= start <= stop <= T``; default 0 and T.

        Returns
        -------
        float, or list of float
            :math:`J^F_{start:stop}` with the game's (TRUE) follower cost; with
            a sequence of followers (``u_follower`` a sequence too) one cost per
            follower, :math:`J^j_{start:stop}`.

        Raises
        ------
        GameError
            If the bounds are out of range.
        """
        if self.has_follower_sequence:
            return [self._segment(cost, x, u, start, stop)  # type: ignore[return-value]
                    for cost, u in zip(self.followers, u_follower)]  # type: ignore[arg-type]
        return self._segment(self.follower, x, u_follower, start, stop)

    @staticmethod
    def _segment(cost: QuadraticCost, x: ArrayLike, u: ArrayLike, start: int,
                 stop: int | None) -> float:
        if start == 0 and stop is None:
            return cost.total(x, u)
        return cost.segment(x, u, start, stop)

    def check_belief(self, belief: QuadraticCost | None, name: str = "belief") -> QuadraticCost:
        """Return ``belief`` (default: the true follower) after checking it fits the game.

        Parameters
        ----------
        belief : QuadraticCost or None
            A follower model; None stands for the true follower ``self.follower``.
        name : str, optional
            The argument's name in error messages; default ``"belief"``.

        Returns
        -------
        QuadraticCost
            ``belief``, or ``self.follower`` when it is None.

        Raises
        ------
        GameError
            If ``belief`` is not a QuadraticCost, or its shapes or
            definiteness do not fit the game (n, m_F); the message names ``name``.
        """
        require_single_follower(self, "check_belief (use check_beliefs)")
        if belief is None:
            return self.follower
        if not isinstance(belief, QuadraticCost):
            raise GameError(f"{name} must be a QuadraticCost, got {type(belief).__name__}")
        belief.validate(name, self.n, self.m_follower)
        return belief

    def check_beliefs(self, belief: Any) -> tuple[QuadraticCost, ...]:
        """The followers' models the leader plans against, one per follower, checked.

        Parameters
        ----------
        belief : sequence of (QuadraticCost or None), or None
            One entry per follower, None standing for that TRUE follower;
            None altogether: every follower's truth.  For the two-player game
            a single QuadraticCost (or None) is accepted too.

        Returns
        -------
        tuple of QuadraticCost
            One per follower.

        Raises
        ------
        GameError
            If ``belief`` is not a sequence of k entries, or an entry does not
            fit its follower; the message names ``belief[j]``.
        """
        def entry(b: Any, name: str, m: int) -> QuadraticCost:
            if not isinstance(b, QuadraticCost):
                raise GameError(f"{name} must be a QuadraticCost or None, got "
                                f"{type(b).__name__}")
            b.validate(name, self.n, m)
            if self.n_followers > 1:
                require_plain(b, name, "a game with several followers")
            return b

        return per_follower(self, belief, entry)

    def check_x0(self, x0: ArrayLike) -> FloatArray:
        """Return ``x0`` as a finite vector of length n, or raise naming ``x0``.

        Parameters
        ----------
        x0 : array_like, shape (n,)
            Initial state; a scalar is accepted when n = 1.

        Returns
        -------
        ndarray, shape (n,)
            A new float64 vector.

        Raises
        ------
        GameError
            If ``x0`` is not numeric, has another number of entries than n, or
            has non-finite entries.
        """
        return as_vector(x0, "x0", self.n)


def _input_matrix(value: Any, name: str, n: int) -> FloatArray:
    """An input matrix of n rows (a 1-D sequence read as a column), read-only."""
    B = check_magnitude(as_matrix(value, name, column=True), name)
    if B.shape[0] != n:
        raise GameError(f"{name} has {B.shape[0]} rows, expected n = {n} (rows of A)")
    B.flags.writeable = False
    return B


def _follower_inputs(value: Any, k: int, n: int) -> tuple[FloatArray, ...]:
    """The followers' input matrices, one per follower, each of n rows."""
    if not isinstance(value, (list, tuple)):
        raise GameError(f"B_follower must be a sequence of {k} input matrices (one per "
                        f"follower, as follower is a sequence), got {type(value).__name__}")
    if len(value) != k:
        raise GameError(f"B_follower has {len(value)} entries but follower has {k}: one input "
                        "matrix per follower")
    return tuple(_input_matrix(B, f"B_follower[{j}]", n) for j, B in enumerate(value))


def require_single_follower(game: Any, what: str) -> None:
    """Raise a GameError if ``game`` has its followers as a sequence of more than one.

    Parameters
    ----------
    game : object
        Any game; only :class:`LQGame` can have several followers.
    what : str
        The refusing function or backend, for the message.

    Raises
    ------
    GameError
        For a game given with a sequence of followers that ``what`` cannot take.
    """
    k = getattr(game, "n_followers", 1)
    if getattr(game, "has_follower_sequence", False) and k > 1:
        raise GameError(f"{what} does not take games with several followers yet (this game "
                        f"has {k}): solve it with backend='lq'")
    if getattr(game, "has_follower_sequence", False):
        raise GameError(f"{what} takes a single follower directly, not a one-element "
                        "sequence: pass game.single_follower()")
