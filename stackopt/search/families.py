r"""Belief families: finite sets of follower models and PSD-by-construction parametrizations."""

from __future__ import annotations

import abc
import math
from collections.abc import Callable, Mapping, Sequence
from functools import cached_property
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..exceptions import GameError
from ..games.quadratic import QuadraticCost

FloatArray = NDArray[np.float64]

#: Matrices of one follower model: (Q, R, Q_terminal), numpy or CasADi.
Matrices = tuple[Any, Any, Any]

def import_casadi() -> Any:
    """Import casadi lazily, with an error that names the extra."""
    try:
        import casadi
    except ImportError as exc:  # pragma: no cover - exercised only without casadi
        from ..exceptions import BackendNotFound

        raise BackendNotFound("the continuous belief search needs casadi: "
                              "pip install 'stackopt[casadi]'") from exc
    return casadi


# --------------------------------------------------------------------------
# Belief families
# --------------------------------------------------------------------------

class FiniteFamily:
    """A finite set of follower models; the search tries all ordered pairs.

    Parameters
    ----------
    models : mapping of name to QuadraticCost, or sequence of QuadraticCost
        The candidate beliefs.
    """

    kind = "finite"

    def __init__(self, models: Mapping[str, QuadraticCost] | Sequence[QuadraticCost]) -> None:
        if isinstance(models, Mapping):
            names, costs = [str(k) for k in models], list(models.values())
        else:
            costs = list(models)
            names = [f"model{i}" for i in range(len(costs))]
        if not costs:
            raise GameError("models is empty: a finite family needs at least one model")
        for name, cost in zip(names, costs):
            if not isinstance(cost, QuadraticCost):
                raise GameError(f"models[{name!r}] must be a QuadraticCost, "
                                f"got {type(cost).__name__}")
        self.names: list[str] = names
        self.models: list[QuadraticCost] = costs
        self.name = "finite"

    def __len__(self) -> int:
        return len(self.models)


class ParametricFamily:
    r"""A continuous family :math:`\theta \mapsto (Q^F(\theta), R^F(\theta), Q^F_T(\theta))`.

    Parameters
    ----------
    dim : int
        Number of parameters.
    matrices : callable
        ``matrices(theta) -> (Q, R)`` or ``(Q, R, Q_terminal)`` where ``theta``
        is a CasADi column (``casadi.SX``) of length ``dim``; it must use
        CasADi-compatible operations (``casadi.exp``, ``casadi.mtimes``, ``@``,
        indexing).  It is responsible for symmetric PSD ``Q`` and PD ``R``;
        :meth:`belief` checks that at every numeric point.
    lower, upper : array_like, optional
        Box bounds of the search (default :math:`\pm 8` in every coordinate).
    start_scale : float
        Standard deviation of the random multi-start points around 0.
    names : sequence of str, optional
        Parameter names (for tables and plots).
    name : str
        Family name.
    """

    kind = "continuous"

    def __init__(self, dim: int, matrices: Callable[[Any], Sequence[Any]], *,
                 lower: ArrayLike | None = None, upper: ArrayLike | None = None,
                 start_scale: float = 1.0, names: Sequence[str] | None = None,
                 name: str = "custom") -> None:
        if isinstance(dim, bool) or not isinstance(dim, (int, np.integer)) or dim < 1:
            raise GameError(f"dim must be an integer >= 1, got {dim!r}")
        self.dim = int(dim)
        self._matrices = matrices
        self.lower = np.full(self.dim, -8.0) if lower is None else \
            np.asarray(lower, dtype=float).reshape(-1)
        self.upper = np.full(self.dim, 8.0) if upper is None else \
            np.asarray(upper, dtype=float).reshape(-1)
        for label, arr in (("lower", self.lower), ("upper", self.upper)):
            if arr.shape != (self.dim,):
                raise GameError(f"{label} has {arr.size} entries, expected dim = {self.dim}")
        if np.any(self.lower >= self.upper):
            raise GameError("lower must be < upper in every coordinate")
        if not start_scale > 0:
            raise GameError(f"start_scale must be > 0, got {start_scale}")
        self.start_scale = float(start_scale)
        self.names = [f"theta[{i}]" for i in range(self.dim)] if names is None else \
            [str(s) for s in names]
        if len(self.names) != self.dim:
            raise GameError(f"names has {len(self.names)} entries, expected dim = {self.dim}")
        self.name = name

    def casadi_matrices(self, theta: Any) -> Matrices:
        """``(Q, R, Q_terminal)`` as CasADi expressions of the symbol ``theta``.

        Parameters
        ----------
        theta : casadi.SX or casadi.MX
            Column of length ``dim``.

        Returns
        -------
        tuple
            ``(Q, R, Q_terminal)`` (``Q_terminal = Q`` when ``matrices`` gives two).
        """
        out = tuple(self._matrices(theta))
        if len(out) == 2:
            return out[0], out[1], out[0]
        if len(out) == 3:
            return out[0], out[1], out[2]
        raise GameError(f"matrices(theta) must return (Q, R) or (Q, R, Q_terminal), "
                        f"got {len(out)} items")

    @cached_property
    def function(self) -> Any:
        """CasADi function ``theta -> (Q, R, Q_terminal)`` (callable on SX or MX symbols)."""
        ca = import_casadi()
        th = ca.SX.sym("theta", self.dim)
        return ca.Function("family", [th], list(self.casadi_matrices(th)))

    def belief(self, theta: ArrayLike) -> QuadraticCost:
        """The follower model at ``theta`` (numeric).

        Parameters
        ----------
        theta : array_like, shape (dim,)
            Parameters.

        Returns
        -------
        QuadraticCost
            The (symmetrized) model; validated, so a non-PSD ``Q`` raises.
        """
        th = np.asarray(theta, dtype=float).reshape(-1)
        if th.shape != (self.dim,):
            raise GameError(f"theta has {th.size} entries, expected dim = {self.dim}")
        Q, R, QT = (np.array(m, dtype=float) for m in self.function(th))
        return QuadraticCost(0.5 * (Q + Q.T), 0.5 * (R + R.T), 0.5 * (QT + QT.T))

    def random_theta(self, rng: np.random.Generator) -> FloatArray:
        """A random start point, clipped to the bounds.

        Parameters
        ----------
        rng : numpy.random.Generator
            Source of the normal draws (standard deviation ``start_scale``).

        Returns
        -------
        ndarray, shape (dim,)
        """
        return np.clip(rng.normal(0.0, self.start_scale, self.dim), self.lower, self.upper)


def _psd_cholesky(mat: FloatArray) -> FloatArray:
    r"""Lower-triangular :math:`L` with :math:`L L^\top = M` for a PSD ``M`` (zero pivots kept).

    The outer-product Cholesky; a pivot at round-off level zeroes its column,
    which is exact for a PSD matrix (a zero diagonal entry forces a zero row).
    """
    a = np.array(mat, dtype=float)
    n = a.shape[0]
    L = np.zeros_like(a)
    tol = 1e-12 * max(1.0, float(np.max(np.abs(a))))
    for j in range(n):
        pivot = a[j, j] - L[j, :j] @ L[j, :j]
        if pivot <= tol:
            continue
        L[j, j] = math.sqrt(pivot)
        L[j + 1:, j] = (a[j + 1:, j] - L[j + 1:, :j] @ L[j, :j]) / L[j, j]
    return L


class _Block:
    """One matrix of a structured family: its base, its parameter slice, PD or PSD."""

    def __init__(self, label: str, base: FloatArray, strict: bool) -> None:
        self.label, self.base, self.strict = label, base, strict


class _StructuredFamily(ParametricFamily, abc.ABC):
    """Families built matrix by matrix around a base model (Q, R, and Q_T if it differs).

    Subclasses say how one matrix is parameterized: :meth:`_layout` (names and
    box of its parameters) and :meth:`_matrix` (the matrix from them).
    """

    def __init__(self, base: QuadraticCost, name: str, start_scale: float) -> None:
        if not isinstance(base, QuadraticCost):
            raise GameError(f"base must be a QuadraticCost, got {type(base).__name__}")
        self.base = base
        self.tied_terminal = bool(np.array_equal(base.Q, base.Q_terminal))
        blocks = [_Block("Q", base.Q, False), _Block("R", base.R, True)]
        if not self.tied_terminal:
            blocks.append(_Block("QT", base.Q_terminal, False))
        self.blocks = blocks
        self.slices: list[slice] = []
        names: list[str] = []
        lower: list[float] = []
        upper: list[float] = []
        for block in blocks:
            b_names, b_lo, b_hi = self._layout(block)
            self.slices.append(slice(len(names), len(names) + len(b_names)))
            names += b_names
            lower += b_lo
            upper += b_hi
        super().__init__(len(names), self._build, lower=lower, upper=upper,
                         start_scale=start_scale, names=names, name=name)

    @abc.abstractmethod
    def _layout(self, block: _Block) -> tuple[list[str], list[float], list[float]]:
        """Parameter names, lower and upper bounds of one matrix."""

    @abc.abstractmethod
    def _matrix(self, block: _Block, theta: Any) -> Any:
        """The matrix of ``block`` from its parameters ``theta`` (numbers or CasADi symbols)."""

    def _build(self, theta: Any) -> tuple[Any, Any, Any]:
        mats = [self._matrix(b, theta[s]) for b, s in zip(self.blocks, self.slices)]
        return (mats[0], mats[1], mats[0] if self.tied_terminal else mats[2])


class DiagonalFamily(_StructuredFamily):
    r"""Log-diagonal scaling around a base model.

    .. math::

        Q(\theta) = S_Q Q_0 S_Q, \quad R(\theta) = S_R R_0 S_R,
        \quad S = \mathrm{diag}(e^{\theta/2}),

    a congruence, so PSD/PD by construction; :math:`\theta = 0` is the base.
    The diagonal of the result is :math:`e^{\theta_i} (M_0)_{ii}`.  Only
    coordinates with a positive base diagonal get a parameter (a zero diagonal
    entry of a PSD matrix means a zero row: scaling it changes nothing).
    ``Q_T`` follows ``Q`` when the base has ``Q_T == Q`` (the paper), else it
    has its own parameters.
    """

    def __init__(self, base: QuadraticCost, *, bound: float = 8.0,
                 start_scale: float = 1.5) -> None:
        self.bound = float(bound)
        super().__init__(base, "diagonal", start_scale)

    def _active(self, block: _Block) -> list[int]:
        diag = np.diag(block.base)
        return [i for i in range(diag.size) if diag[i] > 0]

    def _layout(self, block: _Block) -> tuple[list[str], list[float], list[float]]:
        idx = self._active(block)
        return ([f"log{block.label}[{i}]" for i in idx], [-self.bound] * len(idx),
                [self.bound] * len(idx))

    def _matrix(self, block: _Block, theta: Any) -> Any:
        ca = import_casadi()
        n = block.base.shape[0]
        scale = [ca.SX(1.0)] * n
        for k, i in enumerate(self._active(block)):
            scale[i] = ca.exp(0.5 * theta[k])
        S = ca.diag(ca.vertcat(*scale))
        return ca.mtimes([S, ca.DM(block.base), S])


class CholeskyFamily(_StructuredFamily):
    r"""Cholesky factors around a base model.

    .. math::

        Q(\theta) = (L_{Q,0} + \Delta_Q(\theta))(L_{Q,0} + \Delta_Q(\theta))^\top, \qquad
        R(\theta) = L_R(\theta) L_R(\theta)^\top,

    with :math:`\Delta_Q` a free lower-triangular matrix (PSD by construction)
    and :math:`L_R` lower-triangular with diagonal :math:`(L_{R,0})_{ii} e^{\theta_{ii}}`
    and free off-diagonal :math:`(L_{R,0})_{ij} + \theta_{ij}` (PD by
    construction).  :math:`L_0` is the (semidefinite) Cholesky factor of the
    base; :math:`\theta = 0` is the base.
    """

    def __init__(self, base: QuadraticCost, *, bound: float = 8.0,
                 start_scale: float = 0.5) -> None:
        self.bound = float(bound)
        self.factors = {"Q": _psd_cholesky(base.Q), "R": np.linalg.cholesky(base.R),
                        "QT": _psd_cholesky(base.Q_terminal)}
        super().__init__(base, "cholesky", start_scale)

    def _layout(self, block: _Block) -> tuple[list[str], list[float], list[float]]:
        n = block.base.shape[0]
        L0 = self.factors[block.label]
        width = self.bound * (1.0 + float(np.max(np.abs(L0))))
        names, lo, hi = [], [], []
        for i in range(n):
            for j in range(i + 1):
                log_diag = block.strict and i == j
                names.append(f"{'log' if log_diag else ''}L{block.label}[{i},{j}]")
                lo.append(-self.bound if log_diag else -width)
                hi.append(self.bound if log_diag else width)
        return names, lo, hi

    def _matrix(self, block: _Block, theta: Any) -> Any:
        ca = import_casadi()
        n = block.base.shape[0]
        L0 = self.factors[block.label]
        L = ca.SX.zeros(n, n)
        k = 0
        for i in range(n):
            for j in range(i + 1):
                if block.strict and i == j:
                    L[i, j] = L0[i, j] * ca.exp(theta[k])
                else:
                    L[i, j] = L0[i, j] + theta[k]
                k += 1
        return ca.mtimes(L, L.T)


FAMILIES = ("finite", "diagonal", "cholesky")


def make_family(kind: str, base: QuadraticCost,
                models: Mapping[str, QuadraticCost] | Sequence[QuadraticCost] | None = None
                ) -> FiniteFamily | ParametricFamily:
    r"""A family by name: ``"finite"`` (needs ``models``), ``"diagonal"`` or ``"cholesky"``.

    Parameters
    ----------
    kind : {"finite", "diagonal", "cholesky"}
        The family.
    base : QuadraticCost
        The model a continuous family is built around (:math:`\theta = 0`).
    models : mapping or sequence of QuadraticCost, optional
        The models of a finite family.

    Returns
    -------
    FiniteFamily or ParametricFamily
    """
    if kind == "finite":
        if models is None:
            raise GameError("family 'finite' needs models")
        return FiniteFamily(models)
    if kind == "diagonal":
        return DiagonalFamily(base)
    if kind == "cholesky":
        return CholeskyFamily(base)
    raise GameError(f"family must be one of {FAMILIES}, got {kind!r}")
