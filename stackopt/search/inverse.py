r"""The inverse construction of Prop. 2: the belief that reproduces a target strategy."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..exceptions import GameError
from ..games.followers import require_single_follower
from ..games.lqgame import LQGame
from ..games.quadratic import QuadraticCost
from ..lq.fse import fse_gains
from ..lq.olse import olse_maps
from ..lq.ops import INFOS, OPEN_LOOP
from .bounds import gain_vector
from .families import FiniteFamily, ParametricFamily
from .objective import Realized
from .results import InverseResult

FloatArray = NDArray[np.float64]

# --------------------------------------------------------------------------
# Inverse construction (proof of Prop. 2)
# --------------------------------------------------------------------------

def inverse_belief(game: LQGame, x0: ArrayLike, info: str, target: ArrayLike,
                   family: ParametricFamily | FiniteFamily, *, seed: int = 0,
                   n_starts: int = 4) -> InverseResult:
    r"""The belief whose equilibrium reproduces a target leader strategy best.

    .. math::

        \min_{b \in \mathcal F} \| s(b) - s_{target} \|_2^2,

    with :math:`s(b)` the OLSE plan from ``x0`` (OL, target shape (T', m_L))
    or the FSE leader gains (FB, target shape (T', m_L, n)) on the horizon
    :math:`T'` of the target (the game's last :math:`T'` steps).  Continuous
    families: scipy ``least_squares`` with the CasADi Jacobian, multi-start;
    finite: every model.  As in the proof of Prop. 2, a zero residual means
    the target strategy is an equilibrium for some belief.

    Parameters
    ----------
    game : LQGame
        The game (its last :math:`T'` steps are used).
    x0 : array_like, shape (n,)
        Initial state of the target's horizon.
    info : {"open_loop", "feedback"}
        OL: the target is a plan; FB: a gain sequence.
    target : array_like, shape (T', m_L) or (T', m_L, n)
        The leader strategy to reproduce.
    family : ParametricFamily or FiniteFamily
        Where to look.
    seed : int
        Seed of the random starts (continuous families).
    n_starts : int
        Least-squares starts (the first is :math:`\theta = 0`).

    Returns
    -------
    InverseResult
        The best belief, its parameters, the absolute and relative residuals,
        and the strategy it reproduces; ``uninformative`` when the relative
        residual is ~1 (the family cannot reproduce the target at all).
    """
    require_single_follower(game, "inverse_belief")
    import scipy.optimize

    if info not in INFOS:
        raise GameError(f"info must be one of {INFOS}, got {info!r}")
    tgt = np.asarray(target, dtype=float)
    mL, n = game.m_leader, game.n
    expect = (mL,) if info == OPEN_LOOP else (mL, n)
    if tgt.ndim != 1 + len(expect) or tgt.shape[1:] != expect or \
            not 1 <= tgt.shape[0] <= game.horizon:
        dims = ", ".join(map(str, expect))
        raise GameError(f"target has shape {tgt.shape}, expected (T', {dims}) "
                        f"with 1 <= T' <= {game.horizon}")
    horizon = tgt.shape[0]
    sub = game.with_horizon(horizon)
    x0v = game.check_x0(x0)
    norm = max(float(np.linalg.norm(tgt)), 1e-300)

    def strategy_np(b: QuadraticCost) -> FloatArray:
        if info == OPEN_LOOP:
            return np.einsum("tmn,n->tm", olse_maps(sub, b).L, x0v)
        return fse_gains(sub, b)[0]

    if isinstance(family, FiniteFamily):
        res = [float(np.linalg.norm(strategy_np(b) - tgt)) for b in family.models]
        k = int(np.argmin(res))
        return InverseResult(family.models[k], None, res[k], res[k] / norm,
                             strategy_np(family.models[k]))
    realized = Realized(sub, x0v, info, horizon)
    ca = realized.ca
    th = realized.sym.sym("theta", family.dim)
    mats = tuple(family.function(th))
    if info == OPEN_LOOP:
        s = realized.olse_plan(mats, horizon, ca.DM(x0v))
        flat_target = tgt.reshape(-1)
    else:
        s = ca.vertcat(*[ca.vec(K) for K in realized.fse_gains(mats, horizon)])
        flat_target = gain_vector(tgt)
    r = s - ca.DM(flat_target)
    fr = ca.Function("r", [th], [r])
    fj = ca.Function("J", [th], [ca.jacobian(r, th)])

    def resid(z: FloatArray) -> FloatArray:
        out = np.array(fr(z), dtype=float).reshape(-1)
        return np.where(np.isfinite(out), out, 1e6 * norm)

    def jac(z: FloatArray) -> FloatArray:
        out = np.array(fj(z), dtype=float)
        return np.where(np.isfinite(out), out, 0.0)

    rng = np.random.default_rng(seed)
    starts = [np.zeros(family.dim)] + [family.random_theta(rng) for _ in range(n_starts - 1)]
    best_z, best = starts[0], math.inf
    for z0 in starts:
        sol = scipy.optimize.least_squares(resid, z0, jac=jac, bounds=(family.lower,
                                                                        family.upper),
                                           xtol=1e-14, ftol=1e-14, gtol=1e-14, max_nfev=500)
        val = float(np.linalg.norm(resid(sol.x)))
        if val < best:
            best_z, best = np.array(sol.x, dtype=float), val
    belief = family.belief(best_z)
    reproduced = strategy_np(belief)
    residual = float(np.linalg.norm(reproduced - tgt))
    return InverseResult(belief, best_z, residual, residual / norm, reproduced)
