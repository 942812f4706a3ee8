r"""The Monte Carlo study's metrics (paper Sec. V) and the checks of its Sec. V-D claims.

Everything here is a function of the leader-cost array of a sweep,

.. math::

    J[r, i, k, s, p] = J^L_{0:T}\big(\text{run } r,\ \text{info } i,\ \tau_k,\
    \text{truth } s,\ \text{policy } p\big),

with the axes in the order of :mod:`stackopt.montecarlo` (``INFOS``, ``taus``,
``TRUTHS``, ``POLICIES``). The policy axis is always the last one, the run axis
the first; the helpers :func:`winners`, :func:`lowest_cost_share` and
:func:`excess_cost_pct` accept any array with that layout (a hand-made
``(runs, policies)`` array too).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .exceptions import GameError

#: Two costs tie when they differ by at most this much relative to the run's minimum.
TIE_RTOL = 1e-9
#: "Near-optimal on average" (Sec. V-D): mean excess over the run's minimum at most this, in %.
NEAR_OPTIMAL_PCT = 5.0


def _costs(costs: ArrayLike) -> np.ndarray:
    arr = np.asarray(costs, dtype=float)
    if arr.ndim < 2 or arr.shape[0] < 1 or arr.shape[-1] < 1:
        raise GameError(f"costs must have shape (runs, ..., policies) with runs, policies >= 1, "
                        f"got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise GameError("costs must be finite; a sweep produced NaN or inf")
    return arr


def winners(costs: ArrayLike, rtol: float = TIE_RTOL) -> np.ndarray:
    r"""Which policies have the run's lowest cost, ties included.

    .. math::

        w_p = \big[\,J_p - \min_q J_q \le \mathrm{rtol}\cdot|\min_q J_q|\,\big]

    Parameters
    ----------
    costs : array_like, shape (runs, ..., policies)
    rtol : float
        Relative tie tolerance; every policy within it of the minimum is a winner.

    Returns
    -------
    ndarray of bool, same shape as ``costs``
    """
    arr = _costs(costs)
    if not rtol >= 0:
        raise GameError(f"rtol must be >= 0, got {rtol}")
    best = arr.min(axis=-1, keepdims=True)
    return np.asarray(arr - best <= rtol * np.abs(best), dtype=bool)


def tie_count(costs: ArrayLike, rtol: float = TIE_RTOL) -> np.ndarray:
    """Number of runs in which two or more policies tie for the lowest cost.

    Parameters
    ----------
    costs : array_like, shape (runs, ..., policies)
    rtol : float
        Relative tie tolerance of :func:`winners`.

    Returns
    -------
    ndarray of int, shape ``costs.shape[1:-1]``
    """
    return np.asarray((winners(costs, rtol).sum(axis=-1) > 1).sum(axis=0), dtype=int)


def lowest_cost_share(costs: ArrayLike, rtol: float = TIE_RTOL) -> np.ndarray:
    r"""Percentage of runs in which each policy has the lowest cost (Figs. 2-5).

    .. math::

        S_p = \frac{100}{N} \sum_{r=1}^{N} w_p(r)

    A tie counts for every tied policy, so a row can sum to more than 100.

    Parameters
    ----------
    costs : array_like, shape (runs, ..., policies)
    rtol : float
        Relative tie tolerance of :func:`winners`.

    Returns
    -------
    ndarray, shape ``costs.shape[1:]``
    """
    return np.asarray(100.0 * winners(costs, rtol).mean(axis=0))


def excess_cost_pct(costs: ArrayLike) -> np.ndarray:
    r"""Average % by which each policy's cost exceeds the run's minimum (Fig. 6).

    .. math::

        E_p = \frac{100}{N} \sum_{r=1}^{N} \frac{J_p(r) - \min_q J_q(r)}{\min_q J_q(r)}

    Parameters
    ----------
    costs : array_like, shape (runs, ..., policies)

    Raises
    ------
    GameError
        If a run's minimum cost is not positive (the ratio is undefined).

    Returns
    -------
    ndarray, shape ``costs.shape[1:]``
    """
    arr = _costs(costs)
    best = arr.min(axis=-1, keepdims=True)
    if np.any(best <= 0):
        raise GameError("excess_cost_pct needs a positive minimum cost in every run, "
                        f"got min {float(best.min())!r}")
    return np.asarray(100.0 * ((arr - best) / best).mean(axis=0))


def outperformed_pct(costs: ArrayLike, true_index: int, rtol: float = TIE_RTOL) -> np.ndarray:
    """Percentage of runs in which some other policy beats policy ``true_index`` beyond ties.

    Parameters
    ----------
    costs : array_like, shape (runs, ..., policies)
    true_index : int
        The policy (index on the last axis) that is beaten or not.
    rtol : float
        Relative tie tolerance of :func:`winners`.

    Returns
    -------
    ndarray, shape ``costs.shape[1:-1]``
    """
    return np.asarray(100.0 - lowest_cost_share(costs, rtol)[..., true_index])


def _table(values: np.ndarray, rows: Sequence[Any], cols: Sequence[str]) -> dict[str, Any]:
    return {str(r): {c: float(values[i, j]) for j, c in enumerate(cols)}
            for i, r in enumerate(rows)}


def summarize(leader_cost: ArrayLike, *, infos: Sequence[str], taus: Sequence[int],
              truths: Sequence[str], policies: Sequence[str],
              rtol: float = TIE_RTOL) -> dict[str, Any]:
    """The summary of a sweep (summary.json): per info the paper's three metrics.

    Parameters
    ----------
    leader_cost : array_like, shape (runs, infos, taus, truths, policies)
    infos, taus, truths, policies : sequence
        Axis labels.
    rtol : float
        Tie tolerance of :func:`winners`.

    Returns
    -------
    dict
        ``{"runs", "tie_rtol", "reference_tau", info: {"lowest_cost_share"[truth][policy]
        (at the reference tau = 1), "update_time"[tau][truth][policy],
        "excess_cost_pct"[truth][policy] (reference tau), "excess_cost_pct_by_tau",
        "ties"[tau][truth], "outperformed_pct"[tau][truth]}}``. The reference tau is
        1 when the sweep has it, else the smallest tau.
    """
    cost = _costs(leader_cost)
    expected = (len(infos), len(taus), len(truths), len(policies))
    if cost.ndim != 5 or cost.shape[1:] != expected:
        raise GameError(f"leader_cost must have shape (runs, {', '.join(map(str, expected))}), "
                        f"got {cost.shape}")
    ref = list(taus).index(1) if 1 in taus else int(np.argmin(taus))
    share = lowest_cost_share(cost, rtol)
    excess = excess_cost_pct(cost)
    ties = tie_count(cost, rtol)
    true_idx = [list(policies).index(s) if s in policies else None for s in truths]
    out: dict[str, Any] = {"runs": int(cost.shape[0]), "tie_rtol": rtol,
                           "reference_tau": int(taus[ref])}
    for i, info in enumerate(infos):
        beaten = {str(tau): {s: float(100.0 - share[i, k, j, true_idx[j]])
                             for j, s in enumerate(truths) if true_idx[j] is not None}
                  for k, tau in enumerate(taus)}
        out[info] = {
            "lowest_cost_share": _table(share[i, ref], truths, policies),
            "update_time": {str(tau): _table(share[i, k], truths, policies)
                            for k, tau in enumerate(taus)},
            "excess_cost_pct": _table(excess[i, ref], truths, policies),
            "excess_cost_pct_by_tau": {str(tau): _table(excess[i, k], truths, policies)
                                       for k, tau in enumerate(taus)},
            "ties": {str(tau): {s: int(ties[i, k, j]) for j, s in enumerate(truths)}
                     for k, tau in enumerate(taus)},
            "outperformed_pct": beaten,
        }
    return out


def _fmt(x: float) -> str:
    return f"{x:.4g}"


def check_claims(leader_cost: ArrayLike, *, infos: Sequence[str], taus: Sequence[int],
                 truths: Sequence[str], policies: Sequence[str], rtol: float = TIE_RTOL,
                 near_optimal_pct: float = NEAR_OPTIMAL_PCT,
                 adaptive: str = "Ad") -> list[dict[str, Any]]:
    r"""Check each qualitative claim of the paper's Sec. V-D against a sweep.

    The claims and the exact test applied (tau_ref = 1, the setting of Figs. 2, 4, 6):

    1. *An alternative belief sometimes wins* (truths T and A, both infos): the true
       belief's lowest-cost share at tau_ref is below 100 %.
    2. *The true belief always wins when the follower is indifferent*: share of I under
       truth I is 100 % (ties count as wins) at EVERY tau, both infos; the evidence
       lists the share per tau and names any tau where it fails.
    3. *Under FB the fixed-belief results do not depend on tau*: every fixed-belief FB
       cost is the same for every tau, relative spread <= ``rtol``; then the fixed-belief
       lowest-cost shares (among the fixed beliefs) are the same for every tau.
    4. *Under OL more frequent updates give more runs in which another belief wins*:
       for truth A (the paper's Fig. 3), the share of runs in which the true belief is
       beaten (:func:`outperformed_pct`, the adaptive policy counts as "another") does
       not increase with tau and is larger at the smallest tau than at the largest.
       The other truths are reported alongside.
    5. *The true belief is closest to the minimum on average*: for every info and
       truth, the true belief's mean excess (Fig. 6) at tau_ref is <= that of every
       other policy, the adaptive one included.  The one exception to the numeric
       comparison is a *tie*: a policy whose cost equals the true belief's within
       ``rtol`` (relative, as in :func:`winners`) in EVERY run has the same mean
       excess up to rounding, and is not counted as beating it.  Each tie is stated
       in the evidence with its run count and, for the adaptive policy under the
       first truth (the MMAE's tie-break model), why: at :math:`t = 0` the uniform
       prior ties and the documented tie-break picks that model, which is then the
       truth, so its residual is zero and the estimator never leaves it.
    6. *Ad is near-optimal on average*: for every info and truth, the adaptive
       policy's mean excess at tau_ref is at most ``near_optimal_pct`` %.

    Parameters
    ----------
    leader_cost : array_like, shape (runs, infos, taus, truths, policies)
    infos, taus, truths, policies : sequence
        Axis labels (as for :func:`summarize`); the true belief of truth ``s`` is the
        policy named ``s``.
    rtol : float
        Tie tolerance of :func:`winners`.
    near_optimal_pct : float
        Claim 6's bound on the adaptive policy's mean excess, in %.
    adaptive : str
        The adaptive policy's name.

    Returns
    -------
    list of dict
        ``{"claim", "holds" (bool), "evidence" (str, the numbers)}`` per claim.
    """
    cost = _costs(leader_cost)
    s = summarize(cost, infos=infos, taus=taus, truths=truths, policies=policies, rtol=rtol)
    ref = str(s["reference_tau"])
    fixed = [p for p in policies if p != adaptive]
    claims: list[dict[str, Any]] = []

    def add(claim: str, holds: bool, evidence: str) -> None:
        claims.append({"claim": claim, "holds": bool(holds), "evidence": evidence})

    sometimes = [(info, t, s[info]["lowest_cost_share"][t][t])
                 for info in infos for t in truths if t != "I" and t in policies]
    add("An alternative belief sometimes yields the lowest cost (truths T and A)",
        all(v < 100.0 for _, _, v in sometimes),
        "; ".join(f"{info} truth {t}: true belief lowest in {_fmt(v)} %"
                  for info, t, v in sometimes) + f" (tau = {ref})")

    if "I" in truths and "I" in policies:
        indiff = {info: [s[info]["update_time"][str(k)]["I"]["I"] for k in taus]
                  for info in infos}
        add("The true belief always wins when the follower is indifferent",
            all(v == 100.0 for vals in indiff.values() for v in vals),
            "; ".join(f"{info}: I lowest in " + "/".join(_fmt(v) for v in vals)
                      + " % of runs under truth I"
                      + "".join(f" [not at tau = {k}]" for k, v in zip(taus, vals) if v != 100)
                      for info, vals in indiff.items())
            + " (tau = " + "/".join(map(str, taus)) + ", ties count as wins)")

    if "feedback" in infos:
        fb = cost[:, list(infos).index("feedback")][..., [list(policies).index(p) for p in fixed]]
        spread = float(np.max(np.abs(fb - fb[:, :1]) / np.abs(fb[:, :1])))
        fixed_share = lowest_cost_share(fb, rtol)  # (taus, truths, fixed)
        share_spread = float(np.max(fixed_share.max(axis=0) - fixed_share.min(axis=0)))
        all_share = np.array([[[s["feedback"]["update_time"][str(k)][t][p] for p in policies]
                               for t in truths] for k in taus])
        all_spread = float(np.max(all_share.max(axis=0) - all_share.min(axis=0)))
        add("Under FB the fixed-belief results do not depend on tau",
            spread <= rtol and share_spread == 0.0,
            f"max relative spread of fixed-belief FB costs over tau = {spread:.3g}; "
            f"spread of their lowest-cost shares among {', '.join(fixed)} = "
            f"{share_spread:.3g} points (with {adaptive} in the comparison, which does "
            f"re-plan with tau: {all_spread:.3g} points)")

    if "open_loop" in infos:
        ol = s["open_loop"]["outperformed_pct"]
        rows = {t: [ol[str(k)][t] for k in taus] for t in truths if t in policies}

        def decreasing(vals: list[float]) -> bool:
            return all(a >= b for a, b in zip(vals, vals[1:])) and vals[0] > vals[-1]

        key = "A" if "A" in rows else next(iter(rows))
        add("Under OL more frequent updates give more runs in which another belief wins",
            decreasing(rows[key]),
            "% of runs in which the true belief is beaten, tau = "
            + "/".join(map(str, taus)) + ": "
            + "; ".join(f"truth {t}{' (Fig. 3)' if t == key else ''}: "
                        + "/".join(_fmt(v) for v in vals)
                        + ("" if decreasing(vals) else
                           " [never beaten]" if max(vals) == 0 else " [not decreasing]")
                        for t, vals in rows.items()))

    k_ref = list(taus).index(int(ref))
    runs = cost.shape[0]
    closest_holds, closest_text = True, []
    tied: dict[tuple[str, str], list[str]] = {}  # (tied policy, truth) -> infos
    for i, info in enumerate(infos):
        for j, t in enumerate(truths):
            if t not in policies:
                continue
            ex = s[info]["excess_cost_pct"][t]
            mine = cost[:, i, k_ref, j, list(policies).index(t)]
            ties, beaten_by = [], []
            for p, w in ex.items():
                if p == t:
                    continue
                theirs = cost[:, i, k_ref, j, list(policies).index(p)]
                if np.all(np.abs(theirs - mine)
                          <= rtol * np.minimum(np.abs(theirs), np.abs(mine))):
                    ties.append(p)
                    tied.setdefault((p, t), []).append(info)
                elif not ex[t] <= w:
                    beaten_by.append(p)
            closest_holds = closest_holds and not beaten_by
            others = {p: v for p, v in ex.items() if p != t}
            best = min(others, key=others.__getitem__)
            closest_text.append(
                f"{info} truth {t}: {_fmt(ex[t])} % vs best other {best} {_fmt(others[best])} %"
                + "".join(f" (a TIE with {p})" for p in ties)
                + (f" [beaten by {', '.join(beaten_by)}]" if beaten_by else ""))
    evidence = "; ".join(closest_text) + f" (mean excess, tau = {ref})"
    for (p, t), where in tied.items():
        why = (f", because {p}'s documented tie-break picks {t} at t = 0 (uniform prior) and, "
               f"{t} being the truth, its residual is zero, so {p} never leaves it"
               if p == adaptive and t == truths[0] else "")
        evidence += (f". A TIE is not a win: {p}'s cost equals {t}'s within {rtol:g} in all "
                     f"{runs} runs under truth {t} ({', '.join(where)}){why}; there the claim "
                     f"holds only as a tie")
    add("The true belief is closest to the minimum on average", closest_holds, evidence)

    if adaptive in policies:
        ad = [(info, t, s[info]["excess_cost_pct"][t][adaptive]) for info in infos
              for t in truths]
        add(f"{adaptive} is near-optimal on average (mean excess <= {near_optimal_pct:g} %)",
            all(v <= near_optimal_pct for _, _, v in ad),
            "; ".join(f"{info} truth {t}: {_fmt(v)} %" for info, t, v in ad)
            + f" (tau = {ref})")
    return claims


def _md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return lines + [""]


def _tie_note(summary: dict[str, Any], block: dict[str, Any], tau: Any,
              truths: Sequence[str]) -> str:
    """The sentence under a lowest-cost table or figure: the ties and what they add up to."""
    share, ties = block["lowest_cost_share"], block["ties"][str(tau)]
    tied = [f"truth {t}: {ties[t]} of {summary['runs']} runs tie, the row adds up to "
            f"{sum(share[t].values()):.1f} %" for t in truths if ties[t]]
    return (f"Ties count for every tied policy (tau = {tau}); "
            + ("; ".join(tied) if tied else "no run has a tie, every row adds up to 100 %")
            + ".")


def report_markdown(summary: dict[str, Any], claims: Sequence[dict[str, Any]], *,
                    figures: Sequence[str] = ()) -> str:
    """report.md: the claim checks (holds / does not hold, with the numbers) and the tables.

    Parameters
    ----------
    summary : dict
        :func:`summarize` output with ``"config"`` (the study configuration) added.
    claims : sequence of dict
        :func:`check_claims` output.
    figures : sequence of str
        PNG file names to link.

    Returns
    -------
    str
        The Markdown text.
    """
    cfg = summary.get("config", {})
    ref = summary["reference_tau"]
    infos = [k for k in ("open_loop", "feedback") if k in summary]
    some = summary[infos[0]]
    truths = list(some["lowest_cost_share"])
    policies = list(some["lowest_cost_share"][truths[0]])
    taus = list(some["update_time"])
    lines = ["# Monte Carlo study of the paper's Sec. V, reproduced", "",
             f"{summary['runs']} runs, seed {cfg.get('seed')}, horizon T = "
             f"{cfg.get('horizon')}, re-planning periods tau = {', '.join(taus)}; "
             f"configuration: `{json.dumps(cfg, sort_keys=True)}`.", "",
             *([f"{len(summary['excluded_runs'])} more runs had a failed simulation (a "
                f"solve that did not converge: {summary.get('failed_cells')} NaN costs in "
                f"runs.csv) and are left out: runs "
                f"{', '.join(map(str, summary['excluded_runs']))}.", ""]
               if summary.get("excluded_runs") else []),
             f"A policy *wins* a run when its leader cost is within {summary['tie_rtol']:g} "
             "(relative) of the run's lowest cost; a tie counts for every tied policy, so a "
             "row of shares can add up to more than 100 %.", "",
             "## The claims of Sec. V-D", ""]
    lines += [f"- **{'holds' if c['holds'] else 'does not hold'}**: {c['claim']}. "
              f"{c['evidence']}." for c in claims]
    lines.append("")
    for info in infos:
        block = summary[info]
        title = "Open loop (OLSE)" if info == "open_loop" else "Feedback (FSE)"
        ties = block["ties"][str(ref)]
        lines += [f"## {title}", "",
                  f"### % of runs with the lowest cost, tau = {ref} (Fig. "
                  f"{2 if info == 'open_loop' else 4})", ""]
        lines += _md_table(["truth \\ policy", *policies, "ties"],
                           [[t, *(f"{block['lowest_cost_share'][t][p]:.1f}" for p in policies),
                             str(ties[t])] for t in truths])
        lines += [_tie_note(summary, block, ref, truths), ""]
        lines += [f"### % of runs with the lowest cost for each tau (Fig. "
                  f"{3 if info == 'open_loop' else 5})", ""]
        lines += _md_table(["truth", "tau", *policies, "true belief beaten", "ties"],
                           [[t, k, *(f"{block['update_time'][k][t][p]:.1f}" for p in policies),
                             f"{block['outperformed_pct'][k].get(t, float('nan')):.1f}",
                             str(block["ties"][k][t])] for t in truths for k in taus])
        lines += [f"### Mean % by which each policy's cost exceeds the run's minimum, tau = "
                  f"{ref} (Fig. 6)", ""]
        lines += _md_table(["truth \\ policy", *policies],
                           [[t, *(f"{block['excess_cost_pct'][t][p]:.3f}" for p in policies)]
                            for t in truths])
    if figures:
        lines += ["## Figures", ""]
        for f in figures:
            lines.append(f"![{f}]({f})")
            tagged = {"fig2_": "open_loop", "fig4_": "feedback"}
            of = next((i for tag, i in tagged.items() if f.startswith(tag)), "")
            if of in summary:  # the figure of the table with the ties, its note under it
                lines += ["", _tie_note(summary, summary[of], ref, truths)]
            lines.append("")
    return "\n".join(lines)
