r"""Counterexample search: belief pairs :math:`(b^1, b^2)` that beat the true BR :math:`b^\star`.

The paper's Problem 1 asks whether believing the true follower best response
gives the leader its least realized cost

.. math::

    J(b^1, b^2) = J^L_{0:\tau-1}(b^1) + J^L_{\tau:T}(b^2),

the follower always playing its TRUE best response (the semantics of
:func:`stackopt.simulate_belief_update`).  This module searches a *belief
family* for the pair that minimizes :math:`J`:

* a :class:`FiniteFamily` (a list of follower models): all pairs;
* a continuous family :math:`\theta \mapsto (Q^F(\theta), R^F(\theta))`,
  positive (semi)definite by construction (:class:`DiagonalFamily`,
  :class:`CholeskyFamily`, or a user-defined :class:`ParametricFamily`):
  multi-start L-BFGS-B with EXACT gradients, obtained by CasADi algorithmic
  differentiation through a symbolic copy of the LQ solution maps (the OLSE
  recursion or the FSE recursion, and the true follower's responses).

It reports the best pair with a :class:`Certificate` (the pair re-simulated by
a second, independent code path), lower bounds (OL: :func:`ol_lower_bound`,
an exact convex QP over ALL leader plans with an update at :math:`\tau`; FB:
:func:`fb_best_gains`, a best-known local optimum over gain sequences, and the
Markov-perfectness check :func:`markov_perfect_check` of Def. 3), and the
inverse construction of Prop. 2 (:func:`inverse_belief`).  General games
(:class:`~stackopt.games.convex.ConvexGame`, :class:`~stackopt.NonlinearGame`) are
searched through a backend by :func:`search_convex`, under either
information structure, over the same families (a belief is the follower
:class:`~stackopt.PlayerModel` with the family's quadratic cost): in open
loop on a ConvexGame with exact gradients by implicit differentiation of the
backend's NLP solutions (:mod:`stackopt.backends.casadi.sensitivity`), else
with finite differences.  The lower bound, the best-known FB gains, the
Markov check and the inverse construction are results of the LQ closed form:
LQ games only.

Modules (one concern each): :mod:`.families` (belief families),
:mod:`.objective` (the CasADi realized-cost maps), :mod:`.results` (result
types), :mod:`.certificate` (the numpy evaluations and the certificate),
:mod:`.core` (the search),
:mod:`.convex` (convex games), :mod:`.bounds` (OL bound, FB best-known gains,
Markov check), :mod:`.inverse` (Prop. 2's construction) and :mod:`.report`
(table, JSON, the CLI).  This package re-exports their public names.

CasADi is imported lazily: ``import stackopt`` never loads it.
"""

from .. import _moved
from .bounds import fb_best_gains, markov_perfect_check, ol_bound_qp, ol_lower_bound
from .certificate import (
    CERTIFICATE_RTOL,
    certify,
    finite_second_cost,
    followers_second_cost,
    simulated_cost,
)
from .convex import ConvexObjective, search_convex
from .core import Progress, SecondPath, search
from .families import (
    FAMILIES,
    CholeskyFamily,
    DiagonalFamily,
    FiniteFamily,
    Matrices,
    ParametricFamily,
    make_family,
)
from .followers import joint_beliefs, search_followers
from .inverse import inverse_belief
from .objective import Objective, Realized
from .report import format_cost, format_table
from .results import (
    Certificate,
    Evaluation,
    GainSearch,
    InverseResult,
    LowerBound,
    MarkovCheck,
    SearchResult,
)

__all__ = [
    "CERTIFICATE_RTOL", "FAMILIES", "Certificate", "CholeskyFamily", "DiagonalFamily",
    "Evaluation", "FiniteFamily", "GainSearch", "InverseResult", "LowerBound", "MarkovCheck",
    "Matrices", "ParametricFamily", "Progress", "SearchResult", "SecondPath", "certify",
    "fb_best_gains", "finite_second_cost", "format_table", "inverse_belief", "make_family",
    "markov_perfect_check",
    "ol_bound_qp", "ol_lower_bound", "search", "search_convex", "simulated_cost",
    "followers_second_cost", "joint_beliefs", "search_followers",
    # private helpers the notebook, benchmark and tests reach for
    "ConvexObjective", "Objective", "Realized", "format_cost",
]


def __getattr__(name: str) -> object:
    """The names that moved to the command line, with a warning (:mod:`stackopt._moved`)."""
    return _moved.moved_attribute(__name__, name)
