"""The checks of game data: every fault a one-line :class:`~stackopt.GameError`.

Validation follows one rule: every fault raises :class:`~stackopt.GameError`
(a ``ValueError``) with a one-line message that names the argument, its role
once the role is known, and the fault, e.g.
``"follower.R is not positive definite (smallest eigenvalue -0.3)"``.  Game
data is real, rectangular, finite and of magnitude at most :data:`MAX_ENTRY`.
"""

from __future__ import annotations

import dataclasses
import functools
import numbers
from typing import Any, TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..exceptions import GameError, did_you_mean

FloatArray = NDArray[np.float64]


# Relative tolerance of the symmetry and semidefiniteness checks: a matrix
# that is PSD up to round-off (e.g. built as L L^T) must be accepted.
SYM_RTOL = 1e-10


PSD_RTOL = 1e-10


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


def check_flag(value: Any, name: str, role: str) -> bool:
    """Return ``value`` as a bool, or raise naming ``name`` and its ``role`` unless it is one.

    ``role`` says what the flag decides (e.g. ``"whether the solver's log is
    printed"``); a numpy bool is accepted, ``0``, ``1`` or ``"yes"`` are not.
    """
    if not isinstance(value, (bool, np.bool_)):
        raise GameError(f"{name} ({role}) must be True or False, got {value!r}")
    return bool(value)


def check_rows(mat: FloatArray, name: str, n: int) -> None:
    """Raise unless the matrix (or each of a (T, r, c) stack) has ``n`` rows, the rows of A.

    An input matrix written as a row, ``B_leader=[[0, dt]]`` for a game of two
    states, has its transpose's shape: the message suggests the column.
    """
    rows, cols = mat.shape[-2:]
    if rows != n:
        hint = (f"; did you mean its transpose, of shape ({cols}, {rows})? (an input "
                f"matrix has one row per state)") if cols == n else ""
        raise GameError(f"{name} has {rows} rows, expected n = {n} (rows of A){hint}")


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
    if asym > SYM_RTOL * scale:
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
    if not strict and lam < -PSD_RTOL * scale:
        raise GameError(f"{name} is not positive semidefinite (smallest eigenvalue {lam:.3g})")


def check_start(start: Any, horizon: int) -> int:
    """Return the re-planning time ``start`` as an int, or raise unless it is in ``0..T-1``."""
    if isinstance(start, bool) or not isinstance(start, numbers.Integral) \
            or not 0 <= int(start) < horizon:
        raise GameError(f"start must be in 0..{horizon - 1}, got {start!r}")
    return int(start)


_Class = TypeVar("_Class", bound=type)


def suggest_keywords(cls: _Class) -> _Class:
    """A dataclass whose constructor names a misspelt keyword and the closest real one.

    Python's own ``TypeError`` ("unexpected keyword argument 'u_lowr'") says
    neither what the class takes nor what was meant; the wrapped constructor
    raises a one-line :class:`~stackopt.GameError` with
    :func:`~stackopt.exceptions.did_you_mean` and the list of arguments.
    """
    names = tuple(f.name for f in dataclasses.fields(cls) if f.init)
    init = cls.__init__  # type: ignore[misc]

    @functools.wraps(init)
    def __init__(self: Any, *args: Any, **kwargs: Any) -> None:
        unknown = [k for k in kwargs if k not in names]
        if unknown:
            raise GameError(f"{cls.__name__} got an unknown argument {unknown[0]!r}"
                            f"{did_you_mean(unknown[0], names)}; its arguments: "
                            f"{', '.join(names)}")
        init(self, *args, **kwargs)

    cls.__init__ = __init__  # type: ignore[misc]
    return cls


# The solving layer's checks of a whole game (its followers' convexity, a Nash
# response's uniqueness) live above this layer; ``game.check()`` reaches them
# through this hook, which :mod:`stackopt.solving` fills when it is imported (as
# ``import stackopt`` always does), so no module here imports upwards.
_GAME_CHECK: list[Any] = []


def register_game_check(check: Any) -> None:
    """Install ``check(game, x0, belief)``, the checks :func:`stackopt.solve` runs."""
    _GAME_CHECK[:] = [check]


def run_game_check(game: Any, x0: Any = None, belief: Any = None) -> Any:
    """Run the installed game check (see :func:`stackopt.solving.check_game`)."""
    return _GAME_CHECK[0](game, x0, belief)
