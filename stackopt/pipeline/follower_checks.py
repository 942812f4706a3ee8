r"""The solving layer's check of the followers' problems, the same for every backend.

A Stackelberg solution is only as good as the follower's best response it
assumes and the one it realizes: a backend finds a STATIONARY response (KKT
conditions, an iterated-LQ fixed point), which is the follower's best
response only where the follower's problem is convex.  Before any backend
runs, :meth:`FollowerChecks.check` tests every follower model the solve uses,
the TRUE followers and the leader's beliefs about them, one per follower of a
sequence, in its OWN control :math:`u^j` at a fixed state and fixed other
controls:

* the stage cost :math:`\ell_t(x, u^L, u^j)`, and
* the terminal cost through the last transition,
  :math:`\phi(f_{T-1}(x, u^L, u^1, \dots, u^k))` (for linear dynamics
  :math:`{B^j}^\top \nabla^2 \phi\, B^j`),

at seeded points spread over several scales around :math:`x_0` (within the
bounds of the controls where both are finite), at the first, the last and
two seeded middle stages.  Two tests, each necessary for convexity:

* **curvature**: the Hessian in :math:`u^j` has no eigenvalue below
  :math:`-\varepsilon \max(1, \|H\|_{\max})`, :math:`\varepsilon` =
  :data:`CONVEXITY_RTOL` (this finds smooth non-convexity, e.g. a cosine);
* **midpoints** (Jensen): :math:`f(\tfrac{a+b}{2}) \le \tfrac{f(a)+f(b)}{2}`
  up to :data:`JENSEN_RTOL` relative, on seeded pairs :math:`a, b` (this finds
  what has no curvature where it is evaluated: a step written with
  ``if_else``, a cost built on ``floor``).

A model that fails raises :class:`~stackopt.GameError` naming the model, the
function, the stage and the point; ``check_convexity=False`` opts out.  A
quadratic model (``PlayerModel.quadratic``, an :class:`~stackopt.LQGame`'s
costs) is exact data, checked where it is used (the LQ sweeps' positive
definiteness), and is not sampled.

:meth:`FollowerChecks.optimality` is what the result reports as
``follower_optimality``: ``"global"`` when every follower's problem is convex
(linear dynamics and the check passed, or exact quadratic data), ``"local"``
when only first- and second-order conditions back the response (nonlinear
dynamics: a convex cost through nonlinear dynamics need not be a convex
problem; or the check was skipped).

Sampling can miss non-convexity in a region it never visits; the casadi
backend additionally checks the open-loop problem's whole Hessian around its
solution (:class:`stackopt.backends.casadi.kkt`), and every backend's
realization checks the response's stationarity.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..cache import LRUCache
from ..exceptions import GameError
from ..games.convex import ConvexGame
from ..games.lqgame import LQGame
from ..games.nonlinear import NonlinearGame
from ..symbolic import call_on_symbols, next_state, scalar, short

FloatArray = NDArray[np.float64]

#: Relative tolerance of the curvature test (as the casadi backend's own check).
CONVEXITY_RTOL = 1e-8

#: Relative tolerance of the midpoint test: roundoff of three cost evaluations.
JENSEN_RTOL = 1e-7

#: The sampling scales, relative to max(1, |x0|) for the state and to 1 for controls.
SCALES = (0.1, 0.5, 1.0, 3.0, 10.0)

#: Seeded points per scale (and per sampled stage).
POINTS_PER_SCALE = 24

#: Stages sampled besides the first and the last.
MIDDLE_STAGES = 2

#: Compiled (model, stage) checks kept per backend instance.
CACHE_SIZE = 256


@dataclass
class _Model:
    """One follower model to check: its name in messages and where it sits in the game."""

    name: str          # "follower", "belief", "follower[1]", "belief[1]"
    model: Any         # PlayerModel
    index: int         # which follower of the game


class FollowerChecks:
    """The followers' convexity checks, compiled once per model and kept here.

    One instance belongs to one backend instance (``clear_cache`` empties it
    with the backend's).  Compiled CasADi functions are keyed by the model
    and the game's structure (``_structure``): a game's tail, or the same
    model in a new game, reuses them.  The functions keyed by ``id`` are held
    with the entry, so an ``id`` is not reused while it is cached; at most
    :data:`CACHE_SIZE` entries are kept (least recently used dropped).
    """

    def __init__(self) -> None:
        self._cache: LRUCache[tuple[Any, list[Any]]] = LRUCache(CACHE_SIZE)
        self._passed: LRUCache[tuple[Any, Any]] = LRUCache(CACHE_SIZE)

    def clear_cache(self) -> None:
        """Forget the compiled checks and the passed ones."""
        self._cache.clear()
        self._passed.clear()

    # -- what the result reports -------------------------------------------------------

    @staticmethod
    def optimality(game: Any, checked: bool) -> str:
        """``"global"`` or ``"local"``: how far the follower's response can be certified.

        Parameters
        ----------
        game : LQGame, ConvexGame or NonlinearGame
        checked : bool
            Whether :meth:`check` ran (``check_convexity``).
        """
        if _kind(game) == "lq":
            return "global"
        if _kind(game) == "nonlinear" and game.linear is None:
            return "local"
        return "global" if checked or all(_exact(m) for m in game.followers) else "local"

    # -- the check ---------------------------------------------------------------------

    def check(self, game: Any, x0: Any, belief: Any, *, show_state: bool = True) -> None:
        """Raise a GameError if a follower model the solve uses is not convex in its control.

        Parameters
        ----------
        game : LQGame, ConvexGame or NonlinearGame
            Its followers are the TRUE ones.
        x0 : array_like
            The initial state (the centre of the sampled states).
        belief : PlayerModel, sequence of them, or None
            The leader's belief (None: the truth); a QuadraticCost belief is
            exact data and is not sampled.
        show_state : bool
            Whether messages name the sampled state (not for a static problem,
            whose one-stage game has a placeholder state).
        """
        if _kind(game) == "lq":
            return
        x0v = game.check_x0(x0)
        for entry in _models(game, belief):
            if _exact(entry.model):
                continue
            # a re-solve of the same game from the same state (a cached static problem, a
            # benchmark) passed before: the test is deterministic
            key = (id(entry.model), id(game), entry.index, show_state, x0v.tobytes())
            if key in self._passed:
                continue
            self._check_model(game, x0v, entry, show_state)
            passed: tuple[Any, Any] = (entry.model, game)  # held: their ids stay theirs
            self._passed.get_or_build(key, lambda: passed)

    def _check_model(self, game: Any, x0: FloatArray, entry: _Model, show_state: bool) -> None:
        T, offset = game.horizon, game.time_offset
        rng = np.random.default_rng(0)
        stages = sorted({0, T - 1, *rng.integers(0, T, MIDDLE_STAGES).tolist()})
        m_own = game.m_followers[entry.index]
        lower, upper = entry.model.bounds_over(m_own, T, offset)
        lead_lo, lead_hi = game.leader.bounds_over(game.m_leader, T, offset)
        for t in stages:
            functions = self._functions(game, entry, t)
            for label, fn in functions:
                self._test(fn, label, entry, game, t, x0, rng, (lower[t], upper[t]),
                           (lead_lo[t], lead_hi[t]), show_state)

    def _functions(self, game: Any, entry: _Model, t: int) -> list[tuple[str, Any]]:
        """``(label, F)``: F(x, u_leader, u_others, u_own) -> (value, Hessian in u_own)."""
        key, held = _structure(game, entry, t)

        def build() -> tuple[Any, list[Any]]:
            return held, self._compile(game, entry, t)

        entry_functions, _ = self._cache.get_or_build(key, build)
        return entry_functions[1]

    @staticmethod
    def _compile(game: Any, entry: _Model, t: int) -> list[tuple[str, Any]]:
        """The CasADi functions of :meth:`_functions` (built on a miss)."""
        import casadi as ca

        n, mL, ms = game.n, game.m_leader, game.m_followers
        j, T, t_abs = entry.index, game.horizon, t + game.time_offset
        x, uL = ca.SX.sym("x", n), ca.SX.sym("uL", mL)
        us = [ca.SX.sym(f"u{i}", m) for i, m in enumerate(ms)]
        own, others = us[j], ca.vertcat(*[u for i, u in enumerate(us) if i != j])
        out = []
        name = entry.name
        stage = scalar(call_on_symbols(entry.model.stage_cost, f"{name}.stage_cost",
                                       x, uL, own, t_abs), f"{name}.stage_cost (stage t={t_abs})")
        out.append(("stage_cost", stage))
        if t == T - 1:
            nxt = next_state(game, x, uL, ca.vertcat(*us), t)
            out.append(("terminal_cost",
                        scalar(call_on_symbols(entry.model.terminal_cost,
                                               f"{name}.terminal_cost", nxt),
                               f"{name}.terminal_cost")))
        # mapped once over the three point sets of _test (a, b and their midpoints)
        functions = [(label, ca.Function(f"check_{label}", [x, uL, others, own],
                                         [f, ca.densify(ca.hessian(f, own)[0])]
                                         ).map(3 * _points()))
                     for label, f in out]
        return functions

    def _test(self, fn: Any, label: str, entry: _Model, game: Any, t: int, x0: FloatArray,
              rng: np.random.Generator, own_bounds: tuple[FloatArray, FloatArray],
              leader_bounds: tuple[FloatArray, FloatArray], show_state: bool) -> None:
        """Curvature and midpoint tests of one function on the seeded points, in one call."""
        m_own = game.m_followers[entry.index]
        m_others = sum(game.m_followers) - m_own
        spread = np.concatenate([[0.0], np.repeat(SCALES, POINTS_PER_SCALE)])
        N = spread.size
        x_scale = max(1.0, float(np.max(np.abs(x0), initial=0.0)))
        X = x0[:, None] + x_scale * spread * rng.standard_normal((game.n, N))
        UL = _inside(spread * rng.standard_normal((game.m_leader, N)), *leader_bounds)
        UO = spread * rng.standard_normal((m_others, N))
        A = _inside(spread * rng.standard_normal((m_own, N)), *own_bounds)
        B = _inside(spread * rng.standard_normal((m_own, N)), *own_bounds)
        with np.errstate(all="ignore"):
            f, H = (np.asarray(v, dtype=float) for v in fn(
                np.tile(X, 3), np.tile(UL, 3), np.tile(UO, 3), np.hstack([A, B, 0.5 * (A + B)])))
        f = f.ravel()
        fa, fb, fm = f[:N], f[N:2 * N], f[2 * N:]
        # the Hessians at the points a: (N, m, m)
        Ha = H[:, :N * m_own].reshape(m_own, N, m_own).transpose(1, 0, 2)
        finite = np.all(np.isfinite(Ha), axis=(1, 2))
        lam = np.full(N, np.inf)
        if np.any(finite):
            Hs = Ha[finite]
            lam[finite] = np.linalg.eigvalsh(0.5 * (Hs + Hs.transpose(0, 2, 1)))[:, 0]
        scale = np.maximum(1.0, np.max(np.abs(np.where(np.isfinite(Ha), Ha, 0.0)), axis=(1, 2)))
        curved = lam < -CONVEXITY_RTOL * scale
        values = np.stack([fa, fb, fm])
        with np.errstate(all="ignore"):  # a cost undefined at a point (inf - inf) is not tested
            gap = fm - 0.5 * (fa + fb)
            size = np.maximum(1.0, np.max(np.abs(values), axis=0))
        jensen = np.all(np.isfinite(values), axis=0) & (gap > JENSEN_RTOL * size)
        bad = np.flatnonzero(curved | jensen)
        if bad.size == 0:
            return
        k = int(bad[0])
        where = (X[:, k] if show_state else None, UL[:, k], A[:, k])
        if curved[k]:
            _refuse(entry, label, t + game.time_offset, where,
                    f"its Hessian in u_follower has eigenvalue {lam[k]:.3g} < 0")
        _refuse(entry, label, t + game.time_offset, where,
                f"at the midpoint of u_follower = {short(A[:, k])} and "
                f"{short(B[:, k])} it exceeds the mean of its values by {gap[k]:.3g}")


def _points() -> int:
    """Seeded points per sampled stage: the centre and POINTS_PER_SCALE per scale."""
    return 1 + len(SCALES) * POINTS_PER_SCALE


def _refuse(entry: _Model, label: str, t: int,
            where: tuple[FloatArray | None, FloatArray, FloatArray], reason: str) -> None:
    """Raise the GameError of a failed test, naming the model, function, stage and point."""
    x, uL, u = where
    state = "" if x is None else f"x = {short(x)}, "
    # a static problem (show_state False) has one stage and a placeholder state
    stage = f"stage t={t}, " if label == "stage_cost" and x is not None else ""
    raise GameError(
        f"{entry.name}.{label} is not convex in the follower's own controls at "
        f"{stage}{state}u_leader = {short(uL)}, u_follower = {short(u)}: {reason}, so a "
        f"stationary response need not be the follower's best response (pass "
        f"check_convexity=False to skip this check)")


def _kind(game: Any) -> str:
    if isinstance(game, LQGame):
        return "lq"
    if isinstance(game, NonlinearGame):
        return "nonlinear"
    if isinstance(game, ConvexGame):
        return "convex"
    return "lq"


def _exact(model: Any) -> bool:
    """A quadratic model: exact data, checked where it is used."""
    return getattr(model, "quadratic", None) is not None


def _models(game: Any, belief: Any) -> list[_Model]:
    """The true followers and the belief models, named as in messages."""
    k = game.n_followers
    names = ["follower"] if k == 1 else [f"follower[{i}]" for i in range(k)]
    out = [_Model(name, model, i) for i, (name, model) in enumerate(zip(names, game.followers))]
    if belief is None:
        return out
    beliefs = list(belief) if isinstance(belief, (list, tuple)) else [belief]
    for i, model in enumerate(beliefs[:k]):
        if model is not None and hasattr(model, "stage_cost") \
                and model is not game.followers[i]:
            out.append(_Model("belief" if k == 1 else f"belief[{i}]", model, i))
    return out


def _structure(game: Any, entry: _Model, t: int) -> tuple[tuple[Any, ...], tuple[Any, ...]]:
    """The key of one model's compiled functions at stage ``t``, and the objects it names.

    What the functions depend on: the model's cost functions, the dimensions,
    the absolute stage, and at the last stage the transition (the dynamics
    function, or the stage's matrices).
    """
    model = entry.model
    held: tuple[Any, ...] = (model.stage_cost, model.terminal_cost)
    key: tuple[Any, ...] = (id(model.stage_cost), id(model.terminal_cost), entry.index,
                            game.n, game.m_leader, tuple(game.m_followers),
                            t + game.time_offset, _kind(game))
    if t == game.horizon - 1:
        if _kind(game) == "nonlinear":
            held += (game.dynamics,)
            key += (id(game.dynamics),)
        else:
            mats = [game.A_at(t), game.B_leader_at(t)]
            for B in game.B_followers:
                Bt = np.asarray(B, dtype=float)
                mats.append(Bt[t] if Bt.ndim == 3 else Bt)
            key += tuple(np.ascontiguousarray(M, dtype=float).tobytes() for M in mats)
    return key, held


def _inside(values: FloatArray, lower: FloatArray, upper: FloatArray) -> FloatArray:
    """Uniform in the bounds where both are finite, ``values`` clipped to them elsewhere."""
    lo, hi = np.asarray(lower, dtype=float)[:, None], np.asarray(upper, dtype=float)[:, None]
    boxed = np.isfinite(lo) & np.isfinite(hi)
    span = np.where(boxed, hi - lo, 0.0)
    uniform = np.where(boxed, lo, 0.0) + span * (0.5 + np.tanh(values) / 2)
    return np.where(boxed, uniform, np.clip(values, lo, hi))


__all__ = ["CACHE_SIZE", "CONVEXITY_RTOL", "JENSEN_RTOL", "FollowerChecks"]
