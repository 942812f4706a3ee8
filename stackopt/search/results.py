r"""Result types of the belief search (dataclasses, no computation)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..games.quadratic import QuadraticCost
from ..result import Status

FloatArray = NDArray[np.float64]

CERTIFICATE_RTOL = 1e-8


# --------------------------------------------------------------------------
# Result types
# --------------------------------------------------------------------------

@dataclass
class Evaluation:
    """One evaluated pair: indices (finite) or parameters (continuous), and its cost.

    ``gradient`` says how the search differentiated at this point: ``"exact"``
    (algorithmic / implicit differentiation), ``"fd"`` (a value of the
    finite-difference mode: scipy differences such values), ``"<reason>/fd"``
    (the exact mode found no exact gradient there, e.g. ``"degenerate/fd"``,
    and used central differences instead, counted in
    ``SearchResult.gradient_fallbacks``), ``"failed"`` (a solve failed);
    empty for a finite family (no gradient).
    """

    b1: Any
    b2: Any
    cost: float
    gradient: str = ""


@dataclass
class Certificate:
    r"""The best pair re-simulated through a second, independent code path.

    Attributes
    ----------
    first_path, second_path : str
        Names of the two evaluations.
    first_cost, second_cost : float
        Their realized totals.
    rel_diff : float
        :math:`|J_1 - J_2| / \max(1, |J_1|)`.
    rtol : float
        Required agreement.
    passed : bool
        ``rel_diff <= rtol`` (false for non-finite numbers).
    """

    first_path: str
    second_path: str
    first_cost: float
    second_cost: float
    rel_diff: float
    rtol: float
    passed: bool


@dataclass
class LowerBound:
    r"""OL lower bound: the least leader cost of ANY plan with an update at :math:`\tau`.

    Attributes
    ----------
    value : float
        The QP's optimal value.
    plan : ndarray, shape (T, m_L)
        The optimal plan announced at 0 (only its first :math:`\tau` steps run;
        the follower responds to all of it).
    x_tau : ndarray, shape (n,)
        The state at :math:`\tau` it leads to.
    resimulated : float
        The plan re-played with the follower's Riccati response and then the
        OLSE under :math:`b^\star` from :math:`x_\tau` via :func:`stackopt.solve`
        (a check of ``value``).
    hessian_rank : int
        Rank of the QP Hessian (the tail of the plan may be free directions).
    """

    value: float
    plan: FloatArray
    x_tau: FloatArray
    resimulated: float
    hessian_rank: int


@dataclass
class GainSearch:
    """Best gain sequences found by a local NLP (IPOPT, multi-start): best-known, not a bound.

    Attributes
    ----------
    cost : float
        Best realized leader cost found.
    K_first : ndarray, shape (T, m_L, n)
        Gains announced at 0.
    K_second : ndarray or None, shape (T - tau, m_L, n)
        Gains announced at tau (None for the Markov check: one sequence).
    starts : int
        Number of IPOPT starts.
    statuses : list of str
        IPOPT return status of every start.
    """

    cost: float
    K_first: FloatArray
    K_second: FloatArray | None
    starts: int
    statuses: list[str]


@dataclass
class MarkovCheck:
    r"""Def. 3 at :math:`t = 0`: the FSE under :math:`b^\star` against all gain sequences.

    Attributes
    ----------
    fse_cost : float
        :math:`J^L_{0:T}` of the FSE under :math:`b^\star` from :math:`x_0`.
    best_cost : float
        The best cost over gain sequences found (true follower BR), local NLP.
    miss : float
        ``fse_cost - best_cost`` (>= 0 up to solver tolerance).
    markov_perfect : bool
        False when the FSE misses by more than ``rtol`` relative: then, by
        Prop. 2, some belief pair beats :math:`b^\star`.
    gains : GainSearch
        The NLP's best gain sequence.
    """

    fse_cost: float
    best_cost: float
    miss: float
    markov_perfect: bool
    gains: GainSearch


@dataclass
class InverseResult:
    r"""The belief in a family whose equilibrium reproduces a target best (least squares).

    Attributes
    ----------
    belief : QuadraticCost
    theta : ndarray or None
        Its parameters (None for a finite family: ``index`` then).
    residual : float
        :math:`\|s(b) - s_{target}\|_2` (plan or stacked gains).
    relative_residual : float
        ``residual / max(||target||, 1e-300)``.
    reproduced : ndarray
        The equilibrium strategy of ``belief`` (same shape as the target).
    target : str
        What the target was (set by :func:`search`; empty when called directly).
    """

    belief: QuadraticCost
    theta: FloatArray | None
    residual: float
    relative_residual: float
    reproduced: FloatArray
    target: str = ""

    #: A relative residual above this says the family cannot reproduce the target at all.
    UNINFORMATIVE_REL = 0.9

    @property
    def uninformative(self) -> bool:
        """True when the relative residual is ~1: the fit explains nothing of the target."""
        return not self.relative_residual < self.UNINFORMATIVE_REL


@dataclass
class SearchResult:
    r"""Outcome of :func:`search`.

    Attributes
    ----------
    info : str
    tau : int
    family : str
    b1, b2 : QuadraticCost, or tuple of QuadraticCost
        The best pair found; with k followers each is a tuple of k models
        (one per follower).
    theta1, theta2 : ndarray or None
        Their parameters (continuous families); indices for a finite family.
    best_cost : float
        Realized :math:`J^L_{0:\tau-1}(b^1) + J^L_{\tau:T}(b^2)` of the best pair.
    best_segments : tuple of float
        Its two segment costs.
    true_cost : float
        The realized cost under :math:`(b^\star, b^\star)`.
    improvement : float
        ``true_cost - best_cost``; >= 0 for the continuous families (built
        around the truth, whose point :math:`\theta = 0` is always evaluated),
        possibly negative for a finite family without the truth.
    improvement_pct : float
        ``100 * improvement / true_cost``.
    evaluations : list of Evaluation
        Every pair evaluated, in order.
    certificate : Certificate
    lower_bound : LowerBound or None
        OL only.
    gap_closed : float or None
        OL: ``improvement / (true_cost - lower_bound.value)``.
    best_known : GainSearch or None
        FB: best gains with an update at tau found by the NLP (not a bound).
    markov : MarkovCheck or None
        FB: the Def. 3 check.
    inverse : InverseResult or None
        OL: the belief reproducing the bound's first plan; FB: the one
        reproducing the best-known first gains.
    status : Status
        ``optimal`` when the certificate passed, ``solver_error`` otherwise.
    starts : list of dict
        Per start of a continuous search: final cost, iterations, message.
    at_bounds : int
        Coordinates of the best :math:`(\theta^1, \theta^2)` on the family's
        box bounds (then the family's infimum may lie beyond them).
    gradient : str
        The gradient mode of a continuous search (``"exact"``,
        ``"finite_difference"`` / ``"fd"``); empty for a finite family.
    gradient_fallbacks : int
        Points where the exact mode had no exact gradient (a degenerate active
        set, a singular KKT matrix, an MPCC belief) and used central finite
        differences instead; each such :class:`Evaluation` says so.
    notes : list of str
        Caveats in words: the best pair on the search box (a wider box may go
        lower), candidates whose certificate failed (then the best CERTIFIED
        pair, or the truth pair, is reported), an uninformative inverse
        construction.
    belief_names : tuple of str or None
        With k followers: the names of the best pair's joint beliefs
        (``"T,A"``: follower 0's model name, follower 1's, ...).
    """

    info: str
    tau: int
    family: str
    b1: Any   # a QuadraticCost, or with k followers a tuple of them
    b2: Any
    theta1: Any
    theta2: Any
    best_cost: float
    best_segments: tuple[float, float]
    true_cost: float
    improvement: float
    improvement_pct: float
    evaluations: list[Evaluation]
    certificate: Certificate
    lower_bound: LowerBound | None = None
    gap_closed: float | None = None
    best_known: GainSearch | None = None
    markov: MarkovCheck | None = None
    inverse: InverseResult | None = None
    status: Status = Status.OPTIMAL
    starts: list[dict[str, Any]] = field(default_factory=list)
    at_bounds: int = 0
    gradient: str = ""
    gradient_fallbacks: int = 0
    notes: list[str] = field(default_factory=list)
    belief_names: tuple[str, str] | None = None

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready summary (every evaluation is counted, not listed).

        Returns
        -------
        dict
            At least ``true_cost``, ``best_cost``, ``lower_bound`` (None where
            there is none), ``improvement_pct``, ``b1`` and ``b2`` (each
            ``{"Q", "R", "Q_terminal"}``), the certificate and ``notes``.
        """
        def cost_dict(c: Any) -> Any:
            if isinstance(c, tuple):  # k followers: one model each
                return [cost_dict(item) for item in c]
            return {"Q": c.Q.tolist(), "R": c.R.tolist(), "Q_terminal": c.Q_terminal.tolist()}

        def arr(a: Any) -> Any:
            return None if a is None else np.asarray(a).tolist()

        out: dict[str, Any] = {
            "info": self.info, "tau": self.tau, "family": self.family,
            "true_cost": self.true_cost, "best_cost": self.best_cost,
            "best_segments": list(self.best_segments),
            "improvement": self.improvement, "improvement_pct": self.improvement_pct,
            "lower_bound": None if self.lower_bound is None else self.lower_bound.value,
            "gap_closed": self.gap_closed,
            "best_known": None if self.best_known is None else self.best_known.cost,
            "b1": cost_dict(self.b1), "b2": cost_dict(self.b2),
            "theta1": arr(self.theta1), "theta2": arr(self.theta2),
            "n_evaluations": len(self.evaluations), "at_bounds": self.at_bounds,
            "certificate": {"passed": self.certificate.passed,
                            "rel_diff": self.certificate.rel_diff,
                            "first_path": self.certificate.first_path,
                            "second_path": self.certificate.second_path},
            "status": self.status.value,
            "gradient": self.gradient, "gradient_fallbacks": self.gradient_fallbacks,
            "notes": list(self.notes),
        }
        if self.belief_names is not None:
            out["belief_names"] = list(self.belief_names)
        if self.markov is not None:
            out["markov"] = {"fse_cost": self.markov.fse_cost,
                             "best_cost": self.markov.best_cost, "miss": self.markov.miss,
                             "markov_perfect": self.markov.markov_perfect}
        if self.inverse is not None:
            out["inverse"] = {"belief": cost_dict(self.inverse.belief),
                              "target": self.inverse.target,
                              "residual": self.inverse.residual,
                              "relative_residual": self.inverse.relative_residual,
                              "uninformative": self.inverse.uninformative}
        return out
