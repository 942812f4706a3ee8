r"""Intention estimation: a multiple-model adaptive estimator (MMAE, paper Sec. V-A).

The leader keeps a probability :math:`P(b \mid x_t)` for each follower model
:math:`b` of a finite set.  After each step it compares the observed state
with the one-step prediction of every model,

.. math::

    e_t(b) = x_t - \hat x_t(b), \qquad
    \hat x_t(b) = A x_{t-1} + B^L u^L_{t-1} + B^F \hat u^F_{t-1}(b),

where :math:`\hat u^F(b)` is model :math:`b`'s response to the strategy the
leader currently announces (OL: model :math:`b`'s best response to the
announced remaining plan, a control sequence fixed at the last re-plan; FB:
model :math:`b`'s feedback response gains to the announced leader gains,
:math:`\hat u^F_{t-1}(b) = -K^F_{t-1}(b) (A x_{t-1} + B^L u^L_{t-1})`).
The likelihood is the softmin of the residual norms with temperature
:math:`\theta > 0`, and the update is Bayes' rule:

.. math::

    P(x_t \mid b) = \frac{\exp(-\|e_t(b)\|_2 / \theta)}
                         {\sum_\beta \exp(-\|e_t(\beta)\|_2 / \theta)}, \qquad
    P(b \mid x_t) = \frac{P(x_t \mid b) P(b \mid x_{t-1})}
                         {\sum_\beta P(x_t \mid \beta) P(\beta \mid x_{t-1})}.

The softmin's normalizer cancels in Bayes' rule, so the update is
:math:`\log P(b \mid x_t) = \log P(b \mid x_{t-1}) - \|e_t(b)\|/\theta + c_t`.
It is carried out in log space (:func:`bayes_update`): a model whose
probability underflows to 0.0 in floating point keeps its rank and can
recover, and the argmax never ties spuriously at 0.

The belief is :math:`b_t = \arg\max_b P(b \mid x_t)`.  Tie-break: the FIRST
model in the order of ``models`` among the maximizers (``np.argmax``).  At
:math:`t = 0` the uniform prior ties every model, so the belief is the first
model (for the paper's ``("T", "I", "A")``: tracking, T).
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .exceptions import GameError
from .games.quadratic import QuadraticCost

FloatArray = NDArray[np.float64]

#: Default softmin temperature, in state units.  One step of a wrong model
#: moves the follower's position and velocity by :math:`B^F \Delta u^F`, of
#: the order of the control itself (units of the state); a temperature of 1
#: makes a residual of 1 cost a factor e in likelihood, so a consistently
#: wrong model loses quickly without a single step deciding everything.
DEFAULT_TEMPERATURE = 1.0


def check_temperature(temperature: Any) -> float:
    r"""Return ``temperature`` as a float, or raise GameError unless it is finite and > 0.

    Parameters
    ----------
    temperature : float
        The softmin temperature :math:`\theta`.

    Returns
    -------
    float

    Raises
    ------
    GameError
        If it is not a number, not finite or not > 0.
    """
    try:
        value = float(temperature)
    except (TypeError, ValueError):
        raise GameError(f"temperature must be a positive number, got {temperature!r}") from None
    if not (np.isfinite(value) and value > 0.0):
        raise GameError(f"temperature must be a finite number > 0, got {temperature!r}")
    return value


def log_normalize(log_p: FloatArray) -> FloatArray:
    r"""Subtract :math:`\log \sum_b \exp(\log p_b)` along the last axis (stable).

    The sum runs model by model in a fixed order, so the result for one
    item of a stack never depends on the other items (bit-reproducible
    batching).

    Parameters
    ----------
    log_p : ndarray, shape (..., M)
        Unnormalized log-probabilities.

    Returns
    -------
    ndarray, shape (..., M)
        Log-probabilities whose exponentials sum to 1 along the last axis.
    """
    top = np.max(log_p, axis=-1, keepdims=True)
    shifted = np.exp(log_p - top)
    total = shifted[..., 0]
    for k in range(1, shifted.shape[-1]):
        total = total + shifted[..., k]
    return log_p - (top + np.log(total)[..., None])


def bayes_update(log_p: FloatArray, residual_norms: FloatArray, temperature: float) -> FloatArray:
    r"""One MMAE step in log space on a stack ``(..., M)``.

    .. math::

        \log P_t(b) = \log P_{t-1}(b) - \|e_t(b)\| / \theta
        - \log \sum_\beta \exp\big(\log P_{t-1}(\beta) - \|e_t(\beta)\| / \theta\big).

    Parameters
    ----------
    log_p : ndarray, shape (..., M)
        :math:`\log P_{t-1}(b)`.
    residual_norms : ndarray, shape (..., M)
        :math:`\|e_t(b)\|`.
    temperature : float
        :math:`\theta > 0`.

    Returns
    -------
    ndarray, shape (..., M)
        :math:`\log P_t(b)`.
    """
    return log_normalize(log_p - residual_norms / temperature)


def residual_norms(x: FloatArray, predictions: FloatArray) -> FloatArray:
    r""":math:`\|x - \hat x(b)\|_2` for predictions stacked as ``(..., M, n)``, x ``(..., n)``.

    Parameters
    ----------
    x : ndarray, shape (..., n)
        The observed state.
    predictions : ndarray, shape (..., M, n)
        Each model's one-step prediction.

    Returns
    -------
    ndarray, shape (..., M)
    """
    e = x[..., None, :] - predictions
    return np.asarray(np.sqrt(np.matmul(e[..., None, :], e[..., :, None])[..., 0, 0]))


class MMAE:
    r"""Multiple-model adaptive estimator over a finite set of follower models.

    Parameters
    ----------
    models : mapping of str to QuadraticCost
        The candidate follower models, in tie-break order (first wins ties).
    temperature : float
        Softmin temperature :math:`\theta > 0` (state units), default
        :data:`~stackopt.estimation.DEFAULT_TEMPERATURE`.
    prior : array_like or mapping, optional
        Initial probabilities (positive, normalized here); default uniform,
        the paper's :math:`P(b \mid x_0) = 1/|\mathcal F|`.

    Attributes
    ----------
    names : tuple of str
        Model names in order.
    history : ndarray, shape (k+1, M)
        Probabilities after 0, 1, ..., k updates (row 0 is the prior).
    residual_history : ndarray, shape (k, M)
        The residual norms of every update.

    Examples
    --------
    >>> import numpy as np
    >>> from stackopt import QuadraticCost
    >>> est = MMAE({"a": QuadraticCost(1, 1), "b": QuadraticCost(2, 1)})
    >>> est.belief  # the uniform prior ties: the first model
    'a'
    >>> _ = est.update(np.array([1.0]), np.array([[0.0], [1.0]]))
    >>> est.belief
    'b'
    """

    def __init__(self, models: Mapping[str, QuadraticCost],
                 temperature: float = DEFAULT_TEMPERATURE,
                 prior: ArrayLike | Mapping[str, float] | None = None) -> None:
        _check_models(models, "models")
        self.models: dict[str, Any] = dict(models)
        self.names: tuple[str, ...] = tuple(self.models)
        self.temperature = check_temperature(temperature)
        self.prior = self._check_prior(prior)
        self.reset()

    def _check_prior(self, prior: ArrayLike | Mapping[str, float] | None) -> FloatArray:
        M = len(self.names)
        if prior is None:
            return np.full(M, 1.0 / M)
        if isinstance(prior, Mapping):
            missing = [n for n in self.names if n not in prior]
            if missing or len(prior) != M:
                raise GameError(f"prior must give a probability for exactly the models "
                                f"{self.names}, got keys {tuple(prior)}")
            prior = [prior[n] for n in self.names]
        p = np.asarray(prior, dtype=float).reshape(-1)
        if p.shape != (M,):
            raise GameError(f"prior has {p.size} entries, expected {M} (one per model)")
        if not (np.all(np.isfinite(p)) and np.all(p > 0.0)):
            raise GameError(f"prior must be finite and > 0 for every model, got {p.tolist()}")
        return np.asarray(p / p.sum())

    def reset(self) -> None:
        """Forget every observation: back to the prior."""
        self._log_p = np.log(self.prior)
        self._history: list[FloatArray] = [self.probabilities]
        self._residuals: list[FloatArray] = []

    @property
    def probabilities(self) -> FloatArray:
        r"""Current :math:`P(b \mid x_t)`, shape (M,), in model order."""
        return np.asarray(np.exp(self._log_p))

    @property
    def log_probabilities(self) -> FloatArray:
        """Current log-probabilities (exact ranking even where probabilities underflow)."""
        return np.asarray(self._log_p.copy())

    @property
    def belief_index(self) -> int:
        """Index of the argmax; ties go to the first model in order."""
        return int(np.argmax(self._log_p))

    @property
    def belief(self) -> str:
        """Name of the current most probable model (documented tie-break: first in order)."""
        return self.names[self.belief_index]

    @property
    def belief_model(self) -> Any:
        """The current most probable follower model (a tuple of models for :class:`JointMMAE`)."""
        return self.models[self.belief]

    @property
    def history(self) -> FloatArray:
        """Probabilities after each update, shape (k+1, M); row 0 is the prior."""
        return np.array(self._history)

    @property
    def residual_history(self) -> FloatArray:
        """Residual norms of each update, shape (k, M)."""
        return np.array(self._residuals).reshape(-1, len(self.names))

    def update(self, x: ArrayLike, predictions: ArrayLike | Mapping[str, ArrayLike]) -> FloatArray:
        r"""Observe :math:`x_t` given each model's one-step prediction :math:`\hat x_t(b)`.

        Parameters
        ----------
        x : array_like, shape (n,)
            The observed state.
        predictions : array_like, shape (M, n), or mapping name -> (n,)
            The models' predictions in model order (or by name).

        Returns
        -------
        ndarray, shape (M,)
            The updated probabilities.
        """
        xv = np.asarray(x, dtype=float).reshape(-1)
        if isinstance(predictions, Mapping):
            missing = [n for n in self.names if n not in predictions]
            if missing:
                raise GameError(f"predictions lack the models {missing}")
            pred = np.array([np.asarray(predictions[n], dtype=float) for n in self.names])
        else:
            pred = np.asarray(predictions, dtype=float)
        if pred.shape != (len(self.names), xv.size):
            raise GameError(f"predictions have shape {pred.shape}, expected "
                            f"({len(self.names)}, {xv.size})")
        if not (np.all(np.isfinite(xv)) and np.all(np.isfinite(pred))):
            raise GameError("x and predictions must be finite")
        norms = residual_norms(xv, pred)
        self._log_p = bayes_update(self._log_p, norms, self.temperature)
        self._residuals.append(norms)
        self._history.append(self.probabilities)
        return self.probabilities

    def settings(self) -> dict[str, Any]:
        """JSON-safe description: models in order, temperature, prior, tie-break.

        Returns
        -------
        dict
            ``estimator, models, temperature, prior, likelihood, tie_break``.
        """
        return {"estimator": "MMAE", "models": list(self.names),
                "temperature": self.temperature, "prior": self.prior.tolist(),
                "likelihood": "softmin of ||x_t - xhat_t(b)||_2 / temperature",
                "tie_break": "first model in order among the maximizers"}

    def __repr__(self) -> str:
        probs = ", ".join(f"{n}={p:.3g}" for n, p in zip(self.names, self.probabilities))
        return f"MMAE({probs}; belief={self.belief!r}, temperature={self.temperature:g})"


def _check_models(models: Any, name: str) -> None:
    """Raise a GameError unless ``models`` is a non-empty mapping of name -> QuadraticCost."""
    if not isinstance(models, Mapping) or len(models) == 0:
        raise GameError(f"{name} must be a non-empty mapping of name -> QuadraticCost")
    for key, cost in models.items():
        if not isinstance(cost, QuadraticCost):
            raise GameError(f"{name}[{key!r}] must be a QuadraticCost, "
                            f"got {type(cost).__name__}")


class JointMMAE(MMAE):
    r"""An MMAE over joint hypotheses: one model per follower, every combination.

    With k followers in Nash among themselves, the state a hypothesis
    predicts depends on every follower's model at once: follower j's
    response to the leader's strategy changes with what the others are
    (their Nash equilibrium couples them).  The hypotheses are therefore the
    tuples :math:`b = (b_1, \dots, b_k) \in \mathcal F_1 \times \dots \times
    \mathcal F_k`, each predicting with the followers' Nash response of the
    tuple; the update is the MMAE's (softmin likelihood, Bayes' rule) over
    these :math:`\prod_j |\mathcal F_j|` hypotheses.

    Why joint and not one estimator per follower: a per-follower estimator
    scoring follower j's models must fix the other followers' models to
    predict the state (e.g. at their current argmax), so a wrong belief about
    one follower biases the evidence about the other, and the product of
    per-follower posteriors is not the posterior.  The joint estimator is
    exact Bayes for the model set; its cost is :math:`\prod_j |\mathcal F_j|`
    Nash responses per re-plan (9 for two followers with three intentions
    each, each an :math:`O(T)` sweep), affordable for a few followers.  The
    per-follower beliefs are the marginals (:meth:`marginals`); the belief
    used to plan is the argmax TUPLE (not the tuple of marginal argmaxes).

    Parameters
    ----------
    models : sequence of mapping of str to QuadraticCost
        ``models[j]``: follower j's candidate models, in tie-break order.
        Hypotheses are ordered as :func:`itertools.product` of the mappings
        (the last follower varies fastest) and named ``"A,I"`` (follower
        names joined by commas); ties go to the first hypothesis.
    temperature : float
        Softmin temperature :math:`\theta > 0` (state units).
    prior : array_like or mapping, optional
        Over the hypotheses (by joint name); default uniform.

    Attributes
    ----------
    follower_names : tuple of tuple of str
        Each follower's model names.
    combinations : tuple of tuple of str
        Each hypothesis as a tuple of per-follower names, in hypothesis order.

    Examples
    --------
    >>> from stackopt import QuadraticCost
    >>> a, b = QuadraticCost(1, 1), QuadraticCost(2, 1)
    >>> est = JointMMAE([{"a": a, "b": b}, {"a": a, "b": b}])
    >>> est.names
    ('a,a', 'a,b', 'b,a', 'b,b')
    >>> est.belief_model == (a, a)
    True
    """

    def __init__(self, models: Sequence[Mapping[str, QuadraticCost]],
                 temperature: float = DEFAULT_TEMPERATURE,
                 prior: ArrayLike | Mapping[str, float] | None = None) -> None:
        if isinstance(models, Mapping) or not isinstance(models, Sequence) or not models:
            raise GameError("models must be a non-empty sequence with one mapping of name -> "
                            "QuadraticCost per follower")
        for j, mapping in enumerate(models):
            _check_models(mapping, f"models[{j}]")
        self.follower_models: tuple[dict[str, QuadraticCost], ...] = tuple(
            dict(m) for m in models)
        self.follower_names = tuple(tuple(m) for m in self.follower_models)
        self.combinations = tuple(itertools.product(*self.follower_names))
        self.models = {",".join(combo): tuple(m[name] for m, name in
                                             zip(self.follower_models, combo))
                       for combo in self.combinations}
        if len(self.models) != len(self.combinations):
            raise GameError("model names must not contain ',' (it joins the followers' names)")
        self.names = tuple(self.models)
        self.temperature = check_temperature(temperature)
        self.prior = self._check_prior(prior)
        self.reset()

    @property
    def belief_names(self) -> tuple[str, ...]:
        """The current argmax hypothesis as one name per follower."""
        return self.combinations[self.belief_index]

    def marginals(self, follower: int) -> FloatArray:
        r"""Follower ``follower``'s marginal :math:`P(b_j \mid x_t)` over its own models.

        Parameters
        ----------
        follower : int
            The follower's index j.

        Returns
        -------
        ndarray, shape (M_j,)
            One per model of follower j (M_j of them), in the order of
            ``follower_names[j]``.
        """
        names = self.follower_names[follower]
        p = self.probabilities
        return np.array([sum(p[i] for i, combo in enumerate(self.combinations)
                             if combo[follower] == name) for name in names])

    def settings(self) -> dict[str, Any]:
        """JSON-safe description, with the per-follower model names."""
        out = super().settings()
        out.update(estimator="JointMMAE", followers=[list(n) for n in self.follower_names],
                   hypotheses="every combination of one model per follower")
        return out


__all__ = ["DEFAULT_TEMPERATURE", "MMAE", "JointMMAE", "bayes_update", "check_temperature",
           "log_normalize", "residual_norms"]
