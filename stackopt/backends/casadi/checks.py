r"""The casadi backend's checks of a follower's KKT substitution.

Its KKT conditions characterize the follower's best response when its
problem is convex in its own controls: exactly so for a quadratic follower
with affine constraints (:func:`exact_convexity`), else checked on the
Hessians around the solution (:class:`Convexity`).  With nonlinear dynamics
(or an unchecked follower) they only make the response stationary, and the
second-order conditions are graded instead (:class:`SecondOrder`).  Both are
built by :func:`~stackopt.backends.casadi.nlp.follower_system`, per follower.
"""

from __future__ import annotations

import copy
from typing import TYPE_CHECKING, Any

import numpy as np

from ...exceptions import GameError
from ...games.convex import ConvexGame
from ...games.nonlinear import BufferedFunction
from ...games.player import PlayerModel
from ...symbolic import polynomial_degrees, short
from .solver import FloatArray, inputs_digest

if TYPE_CHECKING:
    from .nlp import FollowerSystem, Symbols

#: Relative tolerance of the convexity check (:class:`Convexity`).
CONVEXITY_RTOL = 1e-8

#: Seeded points around the first solution where the follower's convexity is checked.
CONVEXITY_SAMPLES = 16

#: A follower inequality is strongly active in the second-order check when its
#: multiplier exceeds this, relative to max(1, the largest multiplier).
ACTIVE_MULTIPLIER = 1e-6


class SecondOrder:
    r"""The second-order check of a follower's stationary response (nonlinear dynamics).

    With nonlinear dynamics the follower's problem at a fixed leader plan is no
    longer convex, and its KKT conditions only say that the response is
    stationary.  It is a strict local minimum when the Hessian of the
    follower's Lagrangian in its own variables :math:`w = (u^F, x_{1..T})`,
    :math:`H = \nabla^2_{ww} \mathcal L^F`, is positive definite on the null
    space :math:`Z` of the Jacobian of its equality rows (the dynamics, its
    equalities) and of its strongly active inequalities (multiplier above
    :data:`ACTIVE_MULTIPLIER`, relative): the second-order sufficient
    condition (conservative at a degenerate active row, which it leaves out).
    The residual

    .. math::

        r = \frac{\max(0, -\lambda_{\min}(Z^\top H Z))}
                 {\max(\max_i |\lambda_i(Z^\top H Z)|,\ \mathrm{tiny})}

    is 0 at a strict local minimum (and on a flat direction) and 1 at a
    saddle or a maximum whose most negative curvature is the largest one.
    """

    def __init__(self, ca: Any, sym: Symbols, params: Any, fs: FollowerSystem, own: Any,
                 n_controls: int) -> None:
        self.n_controls = n_controls  # the follower's own controls lead ``own``
        self._symbols = (ca, sym, params, fs, own)
        self._fn: Any = None
        # the last point's spectrum, keyed by its arguments' digest: a played response's
        # uniqueness is asked at the point its residual was just evaluated at
        self._last: tuple[bytes, tuple[FloatArray, FloatArray, FloatArray]] | None = None

    @property
    def fn(self) -> Any:
        """The Hessian and Jacobians as one buffered CasADi Function, built on first use.

        Built lazily: a convex follower's check (``FollowerSystem.curvature``)
        is evaluated only where a response's uniqueness decides what is played.
        """
        if self._fn is None:
            ca, sym, params, fs, own = self._symbols
            eq = ca.vertcat(ca.vec(fs.dyn), ca.vec(fs.h))
            # evaluated through its buffer: its results are dense matrices of
            # (n + m_F)^2 T^2 entries, which ``Function.__call__`` would convert to
            # numpy element by element (most of a check's time at n = 12, T = 10)
            self._fn = BufferedFunction(
                "follower_second_order",
                [sym.x0, ca.vec(sym.X), ca.vec(sym.UL), ca.vec(sym.UF), params,
                 ca.vec(fs.P), ca.vec(fs.LAM), ca.vec(fs.NU)],
                [ca.jacobian(fs.grad, own), ca.jacobian(eq, own),
                 ca.jacobian(ca.vec(fs.g), own)])
        return self._fn

    def spectrum(self, x0: FloatArray, X: FloatArray, UL: FloatArray, UF: FloatArray,
                 params: FloatArray, P: FloatArray, LAM: FloatArray, NU: FloatArray
                 ) -> tuple[FloatArray, FloatArray, FloatArray]:
        r"""The eigenvalues and eigenvectors of :math:`Z^\top H Z`, and :math:`Z` (vec'ed args).

        No eigenvalues when :math:`Z` is empty (the active rows fix the response).
        The last point's answer is given again for the same arguments (bit for bit).
        """
        import scipy.linalg as sla

        key = inputs_digest(zip("x0 X UL UF params P LAM NU".split(),
                                (x0, X, UL, UF, params, P, LAM, NU)))
        if self._last is not None and self._last[0] == key:
            return self._last[1]
        # C order, as ``DM.full()`` gives them: the products below see the same layout
        H, Je, Jg = (np.ascontiguousarray(v) for v in
                     self.fn(x0, X, UL, UF, params, P, LAM, NU))
        lam = np.asarray(LAM, dtype=float).ravel()
        active = lam > ACTIVE_MULTIPLIER * max(1.0, float(np.max(np.abs(lam), initial=0.0)))
        J = np.vstack([Je, Jg[active]]) if lam.size else Je
        Z = dynamics_null_space(J, self.n_controls)
        if Z is None:
            Z = sla.null_space(J) if J.shape[0] else np.eye(H.shape[0])
        if Z.shape[1] == 0:
            eig, vec = np.zeros(0), np.zeros((0, 0))
        else:
            eig, vec = np.linalg.eigh(Z.T @ (0.5 * (H + H.T)) @ Z)
        self._last = (key, (eig, vec, Z))
        return eig, vec, Z

    def evaluate(self, *args: FloatArray) -> tuple[float, float, FloatArray]:
        r"""The residual :math:`r`, :math:`\lambda_{\min}` and its direction in :math:`u^F`.

        The arguments are those of :meth:`spectrum`.  The direction is the
        :math:`u^F` part of :math:`Z v` for the eigenvector :math:`v` of
        :math:`\lambda_{\min}` (the way down from a saddle), in the layout of ``UF``.
        """
        eig, vec, Z = self.spectrum(*args)
        nu = self.n_controls
        if eig.size == 0:  # no freedom left: the response is the only feasible point
            return 0.0, float("inf"), np.zeros(nu)
        if not np.all(np.isfinite(eig)):
            return float("inf"), float("nan"), np.zeros(nu)
        scale = max(float(np.max(np.abs(eig))), float(np.finfo(float).tiny))
        return max(0.0, -float(eig[0])) / scale, float(eig[0]), (Z @ vec[:, 0])[:nu]

    def strict(self, *args: FloatArray) -> bool:
        r"""Whether the response is a strict local minimum: :math:`Z^\top H Z \succ 0`.

        :math:`\lambda_{\min} > ` :data:`CONVEXITY_RTOL` :math:`\max_i
        |\lambda_i|` (or no freedom left).  On a convex problem a strict
        local minimum is its unique minimum.  Conservative: a weakly active
        row is left out of :math:`Z`'s constraints, which only enlarges the
        space the curvature is taken over.
        """
        eig, _, _ = self.spectrum(*args)
        if eig.size == 0:
            return True
        return bool(np.all(np.isfinite(eig))
                    and eig[0] > CONVEXITY_RTOL * float(np.max(np.abs(eig))))


def dynamics_null_space(J: FloatArray, n_controls: int) -> FloatArray | None:
    r"""An orthonormal basis of the null space of the dynamics' Jacobian, or None.

    The follower's variables are :math:`w = (u^F, x_{1..T})` and, without
    equality rows or active inequalities, the rows of ``J`` are those of its
    dynamics :math:`f_t(x_t, u_t) - x_{t+1} = 0`: :math:`J = [J_u, J_x]` with
    :math:`J_x` lower (block bidiagonal) triangular with :math:`-1` on its
    diagonal, so the states follow the controls,

    .. math::

        J_u\, du + J_x\, dx = 0 \iff dx = S\, du, \quad S = -J_x^{-1} J_u,
        \qquad \ker J = \operatorname{range} \begin{bmatrix} I \\ S \end{bmatrix},

    one triangular solve and a thin QR of :math:`[I; S]` (0.13 ms against 2.1 ms for the
    full SVD of ``J`` at n = 12, T = 10).  Any orthonormal basis :math:`Z` gives
    :math:`Z^\top H Z` the same eigenvalues (the bases differ by an orthogonal
    rotation), to rounding.  None when ``J`` has another shape or
    :math:`J_x` is not triangular with a nonzero diagonal: the caller then
    takes the SVD's basis.

    Parameters
    ----------
    J : ndarray, shape (rows, n_controls + states)
    n_controls : int
        The follower's controls, leading the columns.

    Returns
    -------
    ndarray, shape (n_controls + states, n_controls), or None
    """
    from scipy.linalg import solve_triangular

    rows, cols = J.shape
    if rows != cols - n_controls or not rows or not n_controls:
        return None
    Ju, Jx = J[:, :n_controls], J[:, n_controls:]
    if np.any(np.diagonal(Jx) == 0) or np.any(np.triu(Jx, 1)) \
            or not np.all(np.isfinite(J)):
        return None
    basis = np.vstack([np.eye(n_controls), -solve_triangular(Jx, Ju, lower=True)])
    return np.linalg.qr(basis)[0]


class Convexity:
    r"""The follower's convexity in its OWN decision, for a fixed :math:`x_0` and leader plan.

    The follower chooses :math:`u^F = (u^F_0, \dots, u^F_{T-1})`; the states
    follow affinely, :math:`x_t = \bar x_t + S_t u^F`, so each stage function
    :math:`f(x_t, u^F_t)` is a function of :math:`u^F` through the linear map
    :math:`M_t = [S_t; E_t]` and its Hessian in :math:`u^F` is
    :math:`M_t^\top \nabla^2 f\, M_t`.  The check: the cost's Hessian
    :math:`\sum_t M_t^\top \nabla^2 \ell_t M_t + S_T^\top \nabla^2 \phi S_T`
    is PSD, every nonlinear inequality row is convex and every equality row
    affine on the range of its :math:`M_t`; a not strictly convex follower
    (an LP, a cost flat in some direction) passes.  State terms the follower
    cannot move (outside the range of :math:`S_t`) may be anything, and so may
    the dependence on the leader's control.  The Hessians are evaluated at the
    solution and at :data:`CONVEXITY_SAMPLES` seeded points around it (within
    the bounds where both are finite), since convexity is a property of the
    functions, not of one point; where the functions are polynomials of degree
    two at most (:attr:`exact`) the Hessians are constant and the solution's
    check is exact.
    """

    def __init__(self, ca: Any, game: ConvexGame, model: PlayerModel, name: str,
                 sym: Symbols, params: Any, cost: Any, g: Any, h: Any, g_src: list[str],
                 h_src: list[str], own: Any, own_input: Any = None) -> None:
        # ``own``: the follower's control symbols (its block of sym.UF), ``own_input(t)``
        # its B^j_t (default the game's B^F_t)
        T, n = game.horizon, game.n
        xs, UF = sym.xs, own
        mF = int(UF.size1())
        B_at = game.B_follower_at if own_input is None else own_input
        self.name, self.time_offset = name, game.time_offset
        (lo_l, hi_l), (lo_f, hi_f) = (game.leader.bounds_over(game.m_leader, T, self.time_offset),
                                      model.bounds_over(mF, T, self.time_offset))
        self.lower, self.upper = (lo_l, lo_f), (hi_l, hi_f)
        blocks = [ca.vertcat(xs[t], UF[:, t]) for t in range(T)] + [xs[T]]
        # S_t = d x_t / d u^F (x_0 and the leader's plan fixed); M_t maps u^F to block t.
        S = np.zeros((n, T * mF))
        self.maps: list[FloatArray] = []
        for t in range(T):
            E = np.zeros((mF, T * mF))
            E[:, t * mF:(t + 1) * mF] = np.eye(mF)
            self.maps.append(np.vstack([S, E]))
            S = game.A_at(t) @ S + B_at(t) @ E
        self.maps.append(S)
        outputs = [ca.densify(ca.hessian(cost, blk)[0]) for blk in blocks]
        self.rows: list[tuple[str, int, int, bool]] = []  # (function, stage, row, equality)
        for mat, src, equality in ((g, g_src, False), (h, h_src, True)):
            for t in range(T):
                for i in range(int(mat.size1())):
                    if not ca.is_linear(mat[i, t], blocks[t]):
                        outputs.append(ca.densify(ca.hessian(mat[i, t], blocks[t])[0]))
                        self.rows.append((src[i], t, i, equality))
        self.ranges = [_range_basis(M) for M in self.maps]
        decisions = ca.vertcat(ca.vec(sym.X), ca.vec(UF))
        #: whether the cost and rows are polynomials in the follower's variables of
        #: degree 2 at most (affine equalities): their Hessians are constant, so the
        #: check at one point is exact and nothing is sampled
        self.exact = (max(polynomial_degrees(ca.vertcat(cost, ca.vec(g)), decisions)) <= 2
                      and max(polynomial_degrees(ca.vertcat(0, ca.vec(h)), decisions)) <= 1)
        self.fn = ca.Function("follower_convexity", [sym.x0, ca.vec(sym.X), ca.vec(sym.UL),
                                                     ca.vec(UF), params],
                              outputs)
        self.sampled = False

    def named(self, name: str) -> Convexity:
        """The same check, its messages naming the model ``name`` (its functions shared)."""
        other = copy.copy(self)
        other.name = name
        return other

    def check(self, x0: FloatArray, X: FloatArray, UL: FloatArray, UF: FloatArray,
              params: FloatArray, samples: int | None = None) -> None:
        """Raise a GameError naming the function and the point where convexity fails.

        ``X``, ``UL``, ``UF`` are the solution, (T, .) arrays.  The first check of a
        built problem samples around it; later ones check the solution only, and
        so does every check of an :attr:`exact` one.
        """
        count = (0 if self.sampled or self.exact else CONVEXITY_SAMPLES) if samples is None \
            else samples
        self.sampled = True
        rng = np.random.default_rng(0)
        points = [(X, UL, UF)]
        for _ in range(count):
            points.append((X + _spread(X) * rng.standard_normal(X.shape),
                           _sample(rng, UL, self.lower[0], self.upper[0]),
                           _sample(rng, UF, self.lower[1], self.upper[1])))
        for k, (Xk, ULk, UFk) in enumerate(points):
            with np.errstate(all="ignore"):
                values = [np.asarray(v, dtype=float) for v in
                          self.fn(x0, Xk.ravel(), ULk.ravel(), UFk.ravel(), params)]
            if k and not all(np.all(np.isfinite(v)) for v in values):
                continue  # a sampled point outside the functions' domain (log, sqrt, ...)
            T = len(self.maps) - 1
            H = sum(M.T @ Hb @ M for M, Hb in zip(self.maps, values[:T + 1]))
            lam = _min_eig(H)
            if lam < -CONVEXITY_RTOL * max(1.0, float(np.max(np.abs(H), initial=0.0))):
                raise GameError(
                    f"{self.name}.stage_cost is not convex in the follower's own controls "
                    f"{_where(ULk, UFk)}: the Hessian of its cost in u_follower has eigenvalue "
                    f"{lam:.3g} < 0; the KKT substitution would be wrong (pass "
                    f"check_convexity=False to skip this check)")
            for (src, t, i, equality), Hr in zip(self.rows, values[T + 1:]):
                B = self.ranges[t]
                R = B.T @ (0.5 * (Hr + Hr.T)) @ B
                scale = max(1.0, float(np.max(np.abs(Hr), initial=0.0)))
                if equality and float(np.max(np.abs(R), initial=0.0)) > CONVEXITY_RTOL * scale:
                    raise GameError(
                        f"{src.split(', row')[0]} (stage t={t + self.time_offset}"
                        f"{_row(src)}) is not affine in "
                        f"the follower's own controls {_where(ULk, UFk)}: the KKT "
                        f"substitution needs affine follower equalities")
                lam = _min_eig(R)
                if not equality and lam < -CONVEXITY_RTOL * scale:
                    raise GameError(
                        f"{src.split(', row')[0]} (stage t={t + self.time_offset}"
                        f"{_row(src)}) is not convex in "
                        f"the follower's own controls {_where(ULk, UFk)}: its Hessian has "
                        f"eigenvalue {lam:.3g} < 0; the KKT substitution would be wrong (pass "
                        f"check_convexity=False to skip this check)")


def _row(source: str) -> str:
    """", row i" of a row label (the row within the function that returned it)."""
    return source[source.index(", row"):] if ", row" in source else ""


def _range_basis(M: FloatArray) -> FloatArray:
    """An orthonormal basis of the column space of ``M``."""
    if M.size == 0:
        return np.zeros((M.shape[0], 0))
    U, sv, _ = np.linalg.svd(M, full_matrices=False)
    keep = sv > 1e-12 * max(1.0, float(sv[0]) if sv.size else 0.0)
    return np.asarray(U[:, keep])


def _min_eig(H: Any) -> float:
    Hn = np.asarray(H, dtype=float)
    if Hn.size == 0:
        return 0.0
    return float(np.linalg.eigvalsh(0.5 * (Hn + Hn.T))[0])


def _spread(values: FloatArray) -> float:
    """The half-width of the sampling box around a solution: its size, at least 1."""
    return max(1.0, float(np.max(np.abs(values), initial=0.0)))


def _sample(rng: np.random.Generator, center: FloatArray, lower: FloatArray,
            upper: FloatArray) -> FloatArray:
    """Uniform in the bounds where both are finite, around ``center`` (clipped) elsewhere."""
    boxed = np.isfinite(lower) & np.isfinite(upper)
    wide = np.clip(center + _spread(center) * rng.standard_normal(center.shape), lower, upper)
    u = rng.random(center.shape)
    lo, hi = np.where(boxed, lower, 0.0), np.where(boxed, upper, 0.0)
    return np.where(boxed, lo + (hi - lo) * u, wide)


def _where(UL: FloatArray, UF: FloatArray) -> str:
    """A sampled point, short: the stage-0 controls (all of them for a one-stage problem)."""
    if UL.shape[0] == 1:
        return f"at u_leader = {short(UL[0])}, u_follower = {short(UF[0])}"
    return (f"at a sampled play with u_leader_0 = {short(UL[0])}, "
            f"u_follower_0 = {short(UF[0])}")


def exact_convexity(model: PlayerModel) -> bool:
    """Quadratic cost with affine constraints: convexity was checked exactly on the data."""
    return model.quadratic is not None and model.has_only_linear_constraints

