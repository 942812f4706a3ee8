r"""Learning the follower: its parameters fitted to observed plays (inverse games).

:func:`~stackopt.fit_follower` fits named parameters of a game to observed
plays by (weighted) least squares, with the exact derivatives of
:func:`stackopt.sensitivity` as the Jacobian of
``scipy.optimize.least_squares``.  One code path for every game that
:func:`stackopt.sensitivity` differentiates; what differs between the game
types is only how a candidate game is built from parameter values and which
backend solves it (:func:`~stackopt.inverse.fit_backend`):

* an :class:`~stackopt.LQGame` (names of
  ``stackopt.sensitivity.parameters.lq_parameters``: ``"follower.Q"``,
  ``"A"``, ...), solved by the ``lq`` backend, open loop and feedback;
* a :class:`~stackopt.ConvexGame` or :class:`~stackopt.NonlinearGame` (the
  ``parameters=`` its models and dynamics declare: ``"follower.<name>"``,
  ``"follower[j].<name>"``, ``"dynamics.<name>"``, ``"leader.<name>"``,
  ``"belief.<name>"``) and, of a ConvexGame, its dynamics matrices
  (``"A"``, ``"B_leader"``, ``"B_follower"``, ``"B_follower[j]"``: e.g. a
  follower's unknown input matrix), rebuilt with
  :meth:`~stackopt.PlayerModel.with_parameters` (and
  ``dataclasses.replace`` of the matrices) and solved by ``casadi``
  under open-loop information; under feedback by the backend whose results
  ``stackopt.sensitivity.DIFFERENTIATORS`` differentiates (``ilq``), and
  refused while there is none.

The model of an observation: the realized play of :func:`stackopt.solve`
from its ``x0`` on the game with the candidate parameters.  By default
(``belief=None``) the leader knows the follower: the candidate follower is
both the truth and the leader's model, so a play is an equilibrium play of
the candidate game.  With ``belief=`` a fixed model the leader planned
against, the candidate is the TRUE follower only (the leader's plan moves
with the fitted parameters only through the data it shares, e.g. ``A``).

Under independent Gaussian noise of standard deviation :math:`\sigma_k` on
the observed entries of observation k, the fit is the maximum-likelihood
estimate, and its Gauss-Newton covariance is :math:`\hat\sigma^2 (J^\top
J)^{-1}` with J the Jacobian of the weighted residuals :math:`(y_{model} -
y)/\sigma_k` at the estimate: :math:`\hat\sigma^2 = 1` when every
observation states its ``noise``, otherwise the residual variance
:math:`\|r\|^2 / (N - p)` (N residuals, p fitted entries).
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .exceptions import GameError, StackoptWarning
from .games.convex import ConvexGame
from .games.lqgame import LQGame
from .games.nonlinear import NonlinearGame
from .result import Status
from .sensitivity import sensitivity
from .sensitivity.parameters import (
    SYMMETRIC,
    belief_given,
    check_names,
    general_parameters,
    lq_parameters,
    role,
    with_matrices,
    with_values,
)
from .solving import INFOS, solve

FloatArray = NDArray[np.float64]

#: A singular value of the weighted Jacobian below this fraction of the largest
#: marks an unidentifiable direction.
RANK_RTOL = 1e-8
#: The residual of a candidate the game refuses (e.g. R not positive definite):
#: large, so that the trust region step is rejected and shrunk.
REFUSED = 1e8
#: The backend that solves (and whose results :func:`stackopt.sensitivity`
#: differentiates) a general game under feedback information.
FEEDBACK_BACKEND = "ilq"


@dataclass
class FollowerFit:
    """The outcome of :func:`~stackopt.fit_follower`.

    Attributes
    ----------
    game : LQGame, ConvexGame or NonlinearGame
        The game with the fitted parameters.
    estimate : dict of str to ndarray
        Parameter name -> fitted value (an LQ game's symmetric matrices
        symmetric; a general game's parameters in their declared shapes).
    covariance : ndarray, shape (p, p)
        Gauss-Newton covariance of the fitted entries, in the order of
        ``entries``; the rows and columns of entries in an unidentifiable
        direction are NaN.
    entries : list of str
        The fitted entries, e.g. ``"follower.Q[0,1]"`` (an LQ game's symmetric
        matrix by its upper triangle, ``i <= j``), ``"follower.goal[1]"``,
        or ``"follower.w"`` for a scalar parameter.
    status : Status
        ``optimal`` when the least-squares solve converged with every model
        solve optimal; ``user_limit`` at the evaluation limit; ``solver_error``
        otherwise.
    residual : ndarray
        The weighted residuals at the estimate.
    unidentifiable : list of str
        Entries with a share in a direction the plays do not determine
        (a singular information matrix by SVD), each named once.  Along
        such a direction the estimate is arbitrary (the trust-region steps
        may move it anywhere the play does not see).
    message : str
        The least-squares solver's message.
    """

    game: Any
    estimate: dict[str, FloatArray]
    covariance: FloatArray
    entries: list[str]
    status: Status
    residual: FloatArray
    unidentifiable: list[str] = field(default_factory=list)
    message: str = ""


@dataclass
class _Observation:
    x0: FloatArray
    x: FloatArray
    u_leader: FloatArray | None
    u_follower: list[FloatArray] | None
    noise: float | None
    start: int
    steps: int
    belief: Any


def fit_follower(game: Any, observations: Sequence[Any], wrt: str | Sequence[str],
                 info: str = "open_loop", initial: dict[str, Any] | None = None, *,
                 belief: Any = None, max_nfev: int = 100, **options: Any) -> FollowerFit:
    r"""Estimate parameters of the follower (or of any part of the game) from observed plays.

    With the observations :math:`y_k` (the observed states
    :math:`x_1, \dots, x_S` of play k and, when given, its controls) and the
    model :math:`y_k(\vartheta)`, the realized play of :func:`stackopt.solve`
    from the observation's ``x0`` on the game with the parameters
    :math:`\vartheta`, the estimate is

    .. math::

        \hat\vartheta = \arg\min_\vartheta \sum_k
        \big\| y_k(\vartheta) - y_k \big\|^2 / \sigma_k^2,

    found by trust-region Gauss-Newton steps (``scipy.optimize.least_squares``)
    whose Jacobian :math:`J = \partial r / \partial \vartheta` of the weighted
    residuals :math:`r_k = (y_k(\vartheta) - y_k)/\sigma_k` is exact
    (:func:`stackopt.sensitivity`: the implicit function theorem on the
    conditions each model play was graded on).  Under independent Gaussian
    noise :math:`\mathcal N(0, \sigma_k^2)` on the observed entries it is the
    maximum-likelihood estimate, with the Gauss-Newton covariance

    .. math::

        \operatorname{Cov}\hat\vartheta \approx \hat\sigma^2 (J^\top J)^{-1},
        \qquad \hat\sigma^2 = 1 \ \text{(every } \sigma_k \text{ given)}, \quad
        \text{else } \hat\sigma^2 = \|r\|^2 / (N - p)

    (N residuals, p fitted entries, :math:`\sigma_k = 1` where not given).
    A direction :math:`v` with :math:`\|J v\| \le` :data:`~stackopt.inverse.RANK_RTOL`
    :math:`\cdot \|J\|_2` is not determined by the plays (a parameter that
    does not enter them, or two that enter only through their product): its
    entries are named in ``unidentifiable`` and their covariance is NaN.

    Parameters
    ----------
    game : LQGame, ConvexGame or NonlinearGame
        The game; its current values are the starting point (except those
        in ``initial``).  A ConvexGame or NonlinearGame is fitted in the
        parameters its models and dynamics declare (``parameters=`` of
        :class:`~stackopt.PlayerModel` and of the NonlinearGame) and a
        ConvexGame also in its matrices ``"A"``, ``"B_leader"``,
        ``"B_follower"`` (a time-varying one of shape (T, n, m) as a
        whole, also from plays with ``start``), solved by
        the ``casadi`` backend under open-loop information; see
        :func:`~stackopt.inverse.fit_backend` for feedback.
    observations : sequence
        Each an ``(x0, x)`` pair, ``x`` the observed states of shape (T+1, n)
        (``x[0]`` is not fitted: the play starts from the given ``x0``),
        or a dict with keys ``x0``, ``x`` and optionally ``u_leader`` (T, m_L),
        ``u_follower`` (T, m_F; a list with several followers), ``noise``
        (the standard deviation of the observed entries), ``start``,
        ``steps`` and ``belief``.  A play that begins at stage ``start``
        (default 0) is the play of the remaining game (``game.remaining``)
        from ``x0``; with ``steps`` only its first ``steps`` steps are
        observed (``x`` of shape (steps+1, n), the controls (steps, m)), the
        remaining horizon ``T - start`` when not given; ``belief`` is the
        model the leader planned this play against (default: the ``belief``
        argument), as for a piece of a play with re-planning.
    wrt : str or list of str
        The parameter names to fit (``stackopt.sensitivity.parameters``),
        e.g. ``"follower.Q"`` (LQ), ``"follower.w"`` or ``"follower[1].w"``
        (general); ``"x0"`` is each observation's own and not fitted.
    info : {"open_loop", "feedback"}
        The information structure of the observed plays.
    initial : dict, optional
        Name -> starting value, for names of ``wrt``.
    belief : optional
        None (default): the leader knows the follower (the fitted follower is
        also its model); otherwise the fixed model the leader planned against.
    max_nfev : int
        The least-squares solver's evaluation limit.
    **options
        Passed unchanged to every model solve (:func:`stackopt.solve`), e.g.
        ``tol``; the backend is :func:`~stackopt.inverse.fit_backend`'s.

    Returns
    -------
    FollowerFit
        ``.game``, ``.estimate``, ``.covariance``, ``.status``, ``.residual``,
        ``.unidentifiable`` (with a :class:`~stackopt.StackoptWarning` when
        not empty).

    Raises
    ------
    GameError
        For a game that is not an LQGame, ConvexGame or NonlinearGame, a
        general game without parameters, feedback on a general game while no
        differentiator of its feedback results exists, an unknown ``info``
        or name (with a "did you mean"), or a malformed observation (naming
        it and its key).

    Notes
    -----
    The fit is local, as any Gauss-Newton method: from a start far from the
    truth it can end in another local minimum of the residual (``optimal``
    then means converged there; ``residual`` shows the misfit).  A start in
    the region where the follower's problem is convex keeps the model solves
    meaningful.

    Examples
    --------
    The follower's control weight from one noiseless play (a ConvexGame or
    NonlinearGame is fitted the same way in the names of its ``parameters=``;
    see the user guide's page on sensitivity):

    >>> import stackopt as so
    >>> game = so.LQGame(A=1.2, B_leader=1.0, B_follower=0.5,
    ...                  leader=so.QuadraticCost(1, 1), follower=so.QuadraticCost(2, 1),
    ...                  horizon=6)
    >>> x = so.solve(game, x0=1.0).x
    >>> guess = so.LQGame(1.2, 1.0, 0.5, so.QuadraticCost(1, 1), so.QuadraticCost(2, 3), 6)
    >>> fit = so.fit_follower(guess, [(1.0, x)], "follower.R")
    >>> round(float(fit.estimate["follower.R"][0, 0]), 6), fit.status.value
    (1.0, 'optimal')
    """
    backend = fit_backend(game, info)
    obs = _observations(game, observations, belief)
    everything = parameters_of(game, obs[0].x0, belief)
    known = [n for n in everything if n != "x0"]
    if not known:
        raise GameError(f"fit_follower: the {type(game).__name__} has no parameters to fit: "
                        "declare them with parameters={name: value} on the follower's "
                        "PlayerModel (or on the game's dynamics)")
    names = check_names(wrt, known)
    start = {n: np.asarray(v, dtype=float) for n, v in everything.items() if n in names}
    if initial is not None:
        if not isinstance(initial, dict):
            raise GameError(f"initial must be a dict of parameter name -> value, got "
                            f"{type(initial).__name__}")
        for name in check_names(list(initial), names, "initial"):
            try:
                start[name] = np.asarray(initial[name], dtype=float).reshape(start[name].shape)
            except (TypeError, ValueError):
                raise GameError(f"initial[{name!r}] must be numeric of shape "
                                f"{start[name].shape}, got {initial[name]!r:.60}") from None
    symmetric = {n for n in names if isinstance(game, LQGame) and n.rsplit(".", 1)[-1]
                 in SYMMETRIC and np.ndim(start[n]) == 2}
    layout = _Layout(names, start, symmetric)
    model = _Model(game, info, backend, obs, layout, options)
    import scipy.optimize  # here: importing it costs a study that never fits a second

    fit = scipy.optimize.least_squares(model.residual, layout.pack(start), jac=model.jacobian,
                                       method="trf", x_scale="jac", max_nfev=max_nfev,
                                       xtol=1e-15, ftol=1e-15, gtol=1e-15)
    estimate = layout.unpack(fit.x)
    fitted, _, _ = candidate(game, obs[0].x0, belief, estimate)
    J, r = model.jacobian(fit.x), model.residual(fit.x)
    covariance, lost = _covariance(J, r, layout.entries, all(o.noise is not None for o in obs))
    if lost:
        warnings.warn(f"fit_follower: the plays do not determine {', '.join(lost)} (a singular "
                      "information matrix); their covariance is NaN", StackoptWarning,
                      stacklevel=2)
    ok = fit.success and model.all_optimal
    status = Status.OPTIMAL if ok else Status.USER_LIMIT if fit.status == 0 \
        else Status.SOLVER_ERROR
    return FollowerFit(fitted, estimate, covariance, layout.entries, status, r, lost,
                       str(fit.message))


# --------------------------------------------------------------------------
# What differs between the game types: the backend, the names, the candidate
# --------------------------------------------------------------------------

def fit_backend(game: Any, info: str) -> str:
    """The backend that solves ``game``'s model plays under ``info`` in a fit.

    ``lq`` for an LQGame; for a ConvexGame or NonlinearGame ``casadi`` under
    open-loop information and :data:`~stackopt.inverse.FEEDBACK_BACKEND` under
    feedback (the backends :func:`stackopt.sensitivity` differentiates).

    Parameters
    ----------
    game : LQGame, ConvexGame or NonlinearGame
    info : {"open_loop", "feedback"}

    Returns
    -------
    str
        The backend's registry name.

    Raises
    ------
    GameError
        For another kind of game or an unknown ``info``.
    """
    if info not in INFOS:
        raise GameError(f"info must be one of {INFOS}, got {info!r}")
    if isinstance(game, LQGame):
        return "lq"
    if not isinstance(game, (ConvexGame, NonlinearGame)):
        raise GameError(f"fit_follower needs an LQGame, ConvexGame or NonlinearGame, got "
                        f"{type(game).__name__}")
    if info == "open_loop":
        return "casadi"
    return FEEDBACK_BACKEND


def parameters_of(game: Any, x0: Any, belief: Any) -> dict[str, Any]:
    """Every parameter name of ``game`` solved from ``x0`` under ``belief``, with its value."""
    if isinstance(game, LQGame):
        return lq_parameters(game, x0, belief)
    return general_parameters(game, x0, belief)


def candidate(game: Any, x0: Any, belief: Any, values: dict[str, Any]) -> tuple[Any, Any, Any]:
    """``(game, x0, belief)`` with the named parameters set to ``values`` (validated anew).

    An LQ game through ``stackopt.sensitivity.parameters.with_values``; a
    general one by :meth:`~stackopt.PlayerModel.with_parameters` of its
    models (and :meth:`~stackopt.NonlinearGame.with_parameters` of its
    dynamics, ``stackopt.sensitivity.parameters.with_matrices`` of a
    ConvexGame's matrices), with the names' meaning of :func:`stackopt.sensitivity`:
    without a belief of its own ``"follower.<name>"`` moves the truth and the
    leader's model together, and a ``"belief.<name>"`` makes the leader's
    model its own (the follower's model with that parameter moved).
    """
    if isinstance(game, LQGame):
        return with_values(game, x0, belief, values)
    check_names(list(values), list(general_parameters(game, x0, belief)), "parameters")
    k = game.n_followers if game.has_follower_sequence else None

    def moved(model: Any, who: str) -> Any:
        new = {name.split(".", 1)[1]: value for name, value in values.items()
               if name.split(".", 1)[0] == who}
        return model.with_parameters(**new) if new else model

    truths = [moved(f, role("follower", j, k)) for j, f in enumerate(game.followers)]
    models: list[Any] = []
    for j, model in enumerate(game.check_beliefs(belief)):
        who = role("belief", j, k)
        mine = belief_given(game, belief, j) or any(n.startswith(who + ".") for n in values)
        models.append(moved(model, who) if mine else None)
    dynamics = {name.split(".", 1)[1]: value for name, value in values.items()
                if name.startswith("dynamics.")}
    if dynamics:
        game = game.with_parameters(**dynamics)
    if isinstance(game, ConvexGame):
        game = with_matrices(game, values)
    new_game = dataclasses.replace(game, leader=moved(game.leader, "leader"),
                                   follower=truths[0] if k is None else truths)
    x0 = values.get("x0", x0)
    if k is None:
        return new_game, x0, models[0]
    return new_game, x0, None if all(m is None for m in models) else models


class _Layout:
    """The fitted entries as one vector: the ``symmetric`` matrices by their upper triangle."""

    def __init__(self, names: list[str], values: dict[str, FloatArray],
                 symmetric: set[str]) -> None:
        self.names, self.shapes = names, {n: np.shape(values[n]) for n in names}
        self.symmetric_names = symmetric
        self.entries: list[str] = []
        self.index: dict[str, list[tuple[int, ...]]] = {}
        for name in names:
            shape = self.shapes[name]
            cells = [i for i in np.ndindex(*shape)
                     if not (self.symmetric(name) and i[0] > i[1])]
            self.index[name] = cells
            self.entries += [f"{name}[{','.join(map(str, i))}]" if i else name for i in cells]

    def symmetric(self, name: str) -> bool:
        return name in self.symmetric_names

    def pack(self, values: dict[str, FloatArray]) -> FloatArray:
        return np.array([values[n][i] for n in self.names for i in self.index[n]], dtype=float)

    def unpack(self, theta: FloatArray) -> dict[str, FloatArray]:
        out, k = {}, 0
        for name in self.names:
            value = np.zeros(self.shapes[name])
            for i in self.index[name]:
                value[i] = theta[k]
                if self.symmetric(name):
                    value[i[::-1]] = theta[k]
                k += 1
            out[name] = value
        return out

    def columns(self, derivative: dict[str, FloatArray], rows: int) -> FloatArray:
        """Per fitted entry, the derivative of ``rows`` outputs (an off-diagonal pair summed)."""
        cols = []
        for name in self.names:
            D = derivative[name].reshape(rows, *self.shapes[name])
            for i in self.index[name]:
                col = D[(slice(None),) + i]
                if self.symmetric(name) and i[0] != i[1]:
                    col = col + D[(slice(None),) + i[::-1]]
                cols.append(col)
        return np.stack(cols, axis=1) if cols else np.zeros((rows, 0))


class _Model:
    """The weighted residuals of the observations and their Jacobian, one solve per point.

    Each observation carries the leader's model it was planned against.
    """

    def __init__(self, game: Any, info: str, backend: str, obs: list[_Observation],
                 layout: _Layout, options: dict[str, Any]) -> None:
        self.game, self.info, self.obs, self.layout = game, info, obs, layout
        self.backend, self.options = backend, options
        self.point: FloatArray | None = None
        self.results: list[Any] | None = None
        self.all_optimal = True
        self.size = sum(o.x[1:].size + (0 if o.u_leader is None else o.u_leader.size)
                        + sum(u.size for u in o.u_follower or []) for o in obs)

    def _solve(self, theta: FloatArray) -> list[Any] | None:
        if self.point is not None and np.array_equal(theta, self.point):
            return self.results
        values = self.layout.unpack(theta)
        try:
            results = []
            for o in self.obs:
                # the candidate first, then its remaining game: a time-varying matrix's
                # value is the whole horizon's
                g, x0, b = candidate(self.game, o.x0, o.belief, values)
                g = g.remaining(o.start) if o.start else g
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", StackoptWarning)
                    results.append(solve(g, x0, self.info, backend=self.backend, belief=b,
                                         **self.options))
        except GameError:
            results = None
        if results is not None and not all(r.status is Status.OPTIMAL for r in results):
            results = None
        self.point, self.results = theta.copy(), results
        return results

    def residual(self, theta: FloatArray) -> FloatArray:
        results = self._solve(theta)
        if results is None:
            return np.full(self.size, REFUSED)
        parts = []
        for o, r in zip(self.obs, results):
            w, s = 1.0 if o.noise is None else 1.0 / o.noise, o.steps
            parts.append(w * (r.x[1:s + 1] - o.x[1:]).ravel())
            if o.u_leader is not None:
                parts.append(w * (r.u_leader[:s] - o.u_leader).ravel())
            for mine, seen in zip(_listed(r.u_follower), o.u_follower or []):
                parts.append(w * (mine[:s] - seen).ravel())
        return np.concatenate(parts)

    def jacobian(self, theta: FloatArray) -> FloatArray:
        results = self._solve(theta)
        if results is None:
            self.all_optimal = False
            return np.zeros((self.size, len(self.layout.entries)))
        blocks = []
        for o, r in zip(self.obs, results):
            w, s = 1.0 if o.noise is None else 1.0 / o.noise, o.steps
            d = sensitivity(r, self.layout.names)
            if o.start:
                d = {n: self._whole(d[n], n, o.start) for n in self.layout.names}
            blocks.append(w * self.layout.columns(
                {n: d[n]["x"][1:s + 1] for n in self.layout.names}, o.x[1:].size))
            if o.u_leader is not None:
                blocks.append(w * self.layout.columns(
                    {n: d[n]["u_leader"][:s] for n in self.layout.names}, o.u_leader.size))
            for j, seen in enumerate(o.u_follower or []):
                blocks.append(w * self.layout.columns(
                    {n: _listed(d[n]["u_follower"])[j][:s] for n in self.layout.names},
                    seen.size))
        return np.concatenate(blocks, axis=0)


    def _whole(self, d: dict[str, Any], name: str, start: int) -> dict[str, Any]:
        """A remaining game's derivatives along a time-varying matrix, on the whole horizon.

        The remaining game's matrix is the whole one's stages ``start..T-1``:
        the stages before ``start`` do not move its play (zero derivatives).
        """
        shape = self.layout.shapes[name]
        if len(shape) != 3 or not name.startswith(("A", "B_")):
            return d

        def pad(v: Any) -> Any:
            if isinstance(v, list):
                return [pad(e) for e in v]
            v = np.asarray(v)
            width = [(0, 0)] * v.ndim
            width[v.ndim - 3] = (start, 0)
            return np.pad(v, width)

        return {key: pad(value) for key, value in d.items()}


def _listed(value: Any) -> list[Any]:
    return value if isinstance(value, list) else [value]


def _covariance(J: FloatArray, r: FloatArray, entries: list[str], noise_given: bool
                ) -> tuple[FloatArray, list[str]]:
    r""":math:`\hat\sigma^2 (J^\top J)^{-1}` on the identified directions, and the lost entries."""
    p = J.shape[1]
    _, s, Vt = np.linalg.svd(J, full_matrices=False)
    keep = s > RANK_RTOL * (s[0] if s.size and s[0] > 0 else 1.0)
    lost: list[str] = []
    for v in Vt[~keep]:
        lost += [entries[i] for i in np.flatnonzero(np.abs(v) > 0.1 * np.max(np.abs(v)))
                 if entries[i] not in lost]
    dof = J.shape[0] - int(keep.sum())
    sigma2 = 1.0 if noise_given else (float(r @ r) / dof if dof > 0 else float("nan"))
    V = Vt[keep].T
    cov = sigma2 * (V / s[keep] ** 2) @ V.T if p else np.zeros((0, 0))
    bad = [entries.index(e) for e in lost]
    cov[bad, :] = np.nan
    cov[:, bad] = np.nan
    return cov, lost


def _observations(game: Any, observations: Any, belief: Any) -> list[_Observation]:
    """The observations checked against the game's sizes, one-line errors naming each."""
    if not isinstance(observations, (list, tuple)) or not observations:
        raise GameError(f"observations must be a non-empty sequence of (x0, x) pairs or dicts, "
                        f"got {type(observations).__name__}")
    T, n = game.horizon, game.n
    out = []
    for k, item in enumerate(observations):
        where = f"observations[{k}]"
        if isinstance(item, dict):
            unknown = set(item) - {"x0", "x", "u_leader", "u_follower", "noise", "start",
                                   "steps", "belief"}
            if unknown or "x0" not in item or "x" not in item:
                raise GameError(f"{where} must have keys x0, x and optionally u_leader, "
                                f"u_follower, noise, start, steps, belief; got {sorted(item)}")
            data = item
        elif isinstance(item, (list, tuple)) and len(item) == 2:
            data = {"x0": item[0], "x": item[1]}
        else:
            raise GameError(f"{where} must be an (x0, x) pair or a dict, got {item!r:.60}")
        x0 = game.check_x0(data["x0"])
        start = _stage(data.get("start", 0), f"{where}['start']", 0, T - 1)
        steps = _stage(data.get("steps", T - start), f"{where}['steps']", 1, T - start)
        S, rows = (T, "T") if start == 0 and "steps" not in data else (steps, "steps")
        x = _array(data["x"], f"{where}['x']", (S + 1, n), f"({rows}+1, n)")
        uL = None if data.get("u_leader") is None else _array(
            data["u_leader"], f"{where}['u_leader']", (S, game.m_leader), f"({rows}, m_L)")
        uF = None
        if data.get("u_follower") is not None:
            given = _listed(data["u_follower"]) if game.has_follower_sequence \
                else [data["u_follower"]]
            if len(given) != game.n_followers:
                raise GameError(f"{where}['u_follower'] has {len(given)} entries, expected "
                                f"one per follower ({game.n_followers})")
            uF = [_array(u, f"{where}['u_follower']", (S, m), f"({rows}, m_F)")
                  for u, m in zip(given, game.m_followers)]
        noise = data.get("noise")
        if noise is not None and not (isinstance(noise, (int, float, np.floating))
                                      and np.isfinite(noise) and noise > 0):
            raise GameError(f"{where}['noise'] (the observation's noise std) must be a "
                            f"positive number, got {noise!r}")
        planned = belief
        if data.get("belief") is not None:
            planned = data["belief"]
            try:
                game.check_beliefs(planned)
            except GameError as exc:
                raise GameError(f"{where}['belief']: {exc}") from None
        out.append(_Observation(x0, x, uL, uF, None if noise is None else float(noise), start,
                                steps, planned))
    return out


def _stage(value: Any, name: str, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) \
            or not low <= value <= high:
        raise GameError(f"{name} must be an integer in {low}..{high}, got {value!r}")
    return int(value)


def _array(value: Any, name: str, shape: tuple[int, ...], what: str) -> FloatArray:
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise GameError(f"{name} must be numeric, got {type(value).__name__}") from None
    if a.shape != shape:
        raise GameError(f"{name} has shape {a.shape}, expected {shape} {what}")
    if not np.all(np.isfinite(a)):
        raise GameError(f"{name} has non-finite entries")
    return a


__all__ = ["FEEDBACK_BACKEND", "RANK_RTOL", "REFUSED", "FollowerFit", "fit_backend",
           "fit_follower"]
