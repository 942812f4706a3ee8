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
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .exceptions import GameError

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
    if not np.all(np.isfinite(arr)):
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
    if not np.all(np.isfinite(arr)):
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
    recursions of :mod:`stackopt.lqcore` need.  The linear terms do not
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


@dataclass(frozen=True, eq=False)
class LQGame:
    r"""A two-player LQ Stackelberg game with time-invariant linear dynamics.

    .. math::

        x_{t+1} = A x_t + B^L u^L_t + B^F u^F_t, \qquad t = 0, \dots, T-1.

    Parameters
    ----------
    A : array_like, shape (n, n)
        State matrix (may be unstable).
    B_leader, B_follower : array_like, shape (n, m_L) and (n, m_F)
        Input matrices; a 1-D sequence is read as a column.  Entries of ``A``
        and ``B`` are finite reals of magnitude at most :data:`MAX_ENTRY`.
    leader : QuadraticCost
        The leader's cost.
    follower : QuadraticCost
        The follower's TRUE cost: the follower always plays its best
        response with it, whatever the leader believes.
    horizon : int
        :math:`T \ge 1`.

    Raises
    ------
    GameError
        On any malformed argument, naming it and the fault.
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
        for attr in ("B_leader", "B_follower"):
            B = check_magnitude(as_matrix(getattr(self, attr), attr, column=True), attr)
            if B.shape[0] != n:
                raise GameError(f"{attr} has {B.shape[0]} rows, expected n = {n} (rows of A)")
            B.flags.writeable = False
            object.__setattr__(self, attr, B)
        for role, m in (("leader", self.m_leader), ("follower", self.m_follower)):
            cost = getattr(self, role)
            if not isinstance(cost, QuadraticCost):
                raise GameError(f"{role} must be a QuadraticCost, got {type(cost).__name__}")
            cost.validate(role, n, m)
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
        """Follower control dimension."""
        return int(self.B_follower.shape[1])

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

    def to_convex(self, **constraints: Any) -> ConvexGame:
        """The exact :class:`~stackopt.ConvexGame` (``leader=``/``follower=`` constraint dicts).

        Parameters
        ----------
        **constraints
            ``leader`` and/or ``follower``: a dict of constraint keyword
            arguments for that player (``u_lower``, ``u_upper``,
            ``linear_constraints``, ``inequalities``, ``equalities``); none
            given: the unconstrained, exactly equivalent game.  Passed to
            :meth:`~stackopt.ConvexGame.from_lq` unchanged.

        Returns
        -------
        ConvexGame
            The same dynamics, costs and horizon as a convex game.
        """
        from .convex import ConvexGame

        return ConvexGame.from_lq(self, **constraints)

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
        float
            :math:`J^F_{start:stop}` with the game's (TRUE) follower cost.

        Raises
        ------
        GameError
            If the bounds are out of range.
        """
        if start == 0 and stop is None:
            return self.follower.total(x, u_follower)
        return self.follower.segment(x, u_follower, start, stop)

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
        if belief is None:
            return self.follower
        if not isinstance(belief, QuadraticCost):
            raise GameError(f"{name} must be a QuadraticCost, got {type(belief).__name__}")
        belief.validate(name, self.n, self.m_follower)
        return belief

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
