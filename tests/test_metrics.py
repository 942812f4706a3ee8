"""The Sec. V metrics and the Sec. V-D claim checks on hand-made cost arrays with known answers."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from stackopt.exceptions import GameError
from stackopt.metrics import (
    TIE_RTOL,
    check_claims,
    excess_cost_pct,
    lowest_cost_share,
    outperformed_pct,
    report_markdown,
    summarize,
    tie_count,
    winners,
)

# Three runs x three policies. Run 0: policy 0 alone; run 1: 0 and 1 tie exactly;
# run 2: policy 1 is within 1e-10 relative (a tie), policy 2 is 1e-8 above (not a tie).
COSTS = np.array([[1.0, 2.0, 3.0],
                  [2.0, 2.0, 5.0],
                  [3.0, 3.0 * (1 + 1e-10), 3.0 * (1 + 1e-8)]])


def test_winners_and_ties() -> None:
    expected = np.array([[True, False, False], [True, True, False], [True, True, False]])
    np.testing.assert_array_equal(winners(COSTS), expected)
    assert tie_count(COSTS) == 2
    # a looser tolerance makes run 2 a three-way tie, a zero one keeps only exact ties
    assert winners(COSTS, rtol=1e-7)[2].all()
    np.testing.assert_array_equal(winners(COSTS, rtol=0.0)[2], [True, False, False])


def test_lowest_cost_share_counts_every_tied_policy() -> None:
    np.testing.assert_allclose(lowest_cost_share(COSTS), [100.0, 200.0 / 3, 0.0], rtol=1e-15)
    np.testing.assert_allclose(outperformed_pct(COSTS, 1), 100.0 / 3, rtol=1e-15)


def test_excess_cost_pct_known_values() -> None:
    # run 0: (0, 100, 200) %, run 1: (0, 0, 150) %, run 2: (0, 1e-8, 1e-6) %
    expected = [0.0, (100.0 + 0.0 + 1e-8) / 3, (200.0 + 150.0 + 1e-6) / 3]
    np.testing.assert_allclose(excess_cost_pct(COSTS), expected, rtol=1e-9)


def test_metrics_keep_leading_axes() -> None:
    stacked = np.stack([COSTS, COSTS[:, ::-1]], axis=1)  # (runs, 2, policies)
    share = lowest_cost_share(stacked)
    assert share.shape == (2, 3)
    np.testing.assert_allclose(share[1], share[0][::-1])
    np.testing.assert_array_equal(tie_count(stacked), [2, 2])


@pytest.mark.parametrize("bad, message", [
    (np.array([1.0, 2.0]), "shape"),
    (np.array([[1.0, np.nan]]), "finite"),
])
def test_bad_cost_arrays(bad: np.ndarray, message: str) -> None:
    with pytest.raises(GameError, match=message):
        winners(bad)


def test_excess_needs_positive_minimum() -> None:
    with pytest.raises(GameError, match="positive minimum"):
        excess_cost_pct(np.array([[0.0, 1.0]]))
    with pytest.raises(GameError, match="rtol"):
        winners(COSTS, rtol=-1.0)


# ----------------------------------------------------------------- a study-shaped array

INFOS = ("open_loop", "feedback")
TAUS = (1, 2, 5, 10, 20)
TRUTHS = ("T", "I", "A")
POLICIES = ("T", "I", "A", "Ad")
AXES = {"infos": INFOS, "taus": TAUS, "truths": TRUTHS, "policies": POLICIES}
RUNS = 10


def study() -> np.ndarray:
    """Every claim holds by construction.

    The true belief costs 1, another fixed belief 2, Ad 1.02. Under OL with truth T or A,
    Ad costs 0.99 in the first 4, 3, 2, 1, 0 runs for tau = 1, 2, 5, 10, 20; under FB with
    truth T or A the fixed belief I costs 0.99 in run 0 at every tau.
    """
    c = np.full((RUNS, 2, len(TAUS), 3, 4), 2.0)
    for s in range(3):
        c[:, :, :, s, s] = 1.0
    c[..., 3] = 1.02
    for k in range(len(TAUS)):
        for s in (0, 2):
            c[: 4 - k, 0, k, s, 3] = 0.99
    c[0, 1, :, [0, 2], 1] = 0.99
    return c


def test_summarize_known_answers() -> None:
    s = summarize(study(), **AXES)
    assert s["runs"] == RUNS and s["reference_tau"] == 1
    ol, fb = s["open_loop"], s["feedback"]
    assert ol["lowest_cost_share"]["A"] == {"T": 0.0, "I": 0.0, "A": 60.0, "Ad": 40.0}
    assert ol["lowest_cost_share"]["I"]["I"] == 100.0
    assert [ol["outperformed_pct"][str(k)]["A"] for k in TAUS] == [40, 30, 20, 10, 0]
    assert fb["update_time"]["20"]["T"] == {"T": 90.0, "I": 10.0, "A": 0.0, "Ad": 0.0}
    assert ol["ties"]["1"] == {"T": 0, "I": 0, "A": 0}
    # truth T, tau = 1, OL: T exceeds by 1/0.99 - 1 in 4 runs, Ad by 2 % in the other 6
    assert ol["excess_cost_pct"]["T"]["T"] == pytest.approx(100 * 4 * (1 / 0.99 - 1) / 10)
    assert ol["excess_cost_pct"]["T"]["Ad"] == pytest.approx(100 * 6 * 0.02 / 10)
    assert set(ol["update_time"]) == {str(k) for k in TAUS}


def test_summarize_counts_ties() -> None:
    c = study()
    c[:3, 1, 2, 1, 3] = 1.0  # Ad ties I (truth I) in three FB runs at tau = 5
    s = summarize(c, **AXES)
    assert s["feedback"]["ties"]["5"]["I"] == 3
    assert s["feedback"]["update_time"]["5"]["I"] == {"T": 0.0, "I": 100.0, "A": 0.0,
                                                      "Ad": 30.0}


def test_summarize_checks_shape() -> None:
    with pytest.raises(GameError, match="leader_cost must have shape"):
        summarize(study()[:, :, :3], **AXES)


def verdicts(c: np.ndarray) -> list[bool]:
    return [claim["holds"] for claim in check_claims(c, **AXES)]


def test_every_claim_holds_on_the_constructed_study() -> None:
    claims = check_claims(study(), **AXES)
    assert len(claims) == 6
    assert all(c["holds"] for c in claims), claims
    assert all(c["evidence"] for c in claims)


def _no_alternative(c: np.ndarray) -> None:
    c[..., 3] = 1.02
    c[:, 1, :, :, 1] = np.where(c[:, 1, :, :, 1] < 1, 2.0, c[:, 1, :, :, 1])


def _indifferent_loses(c: np.ndarray) -> None:
    c[5, 1, 0, 1, 3] = 0.5


def _fb_depends_on_tau(c: np.ndarray) -> None:
    c[7, 1, 3, 2, 0] *= 1 + 1e-6


def _ol_not_monotone(c: np.ndarray) -> None:
    c[:, 0, 3, 2, 3] = 0.99  # truth A, tau = 10: Ad beats A in every run


def _ad_closest(c: np.ndarray) -> None:
    c[:, 0, 0, 1, 1] = 1.05  # truth I: the true belief is now above Ad's 1.02


def _ad_far(c: np.ndarray) -> None:
    c[:, 1, 0, 1, 3] = 1.2  # Ad 20 % above the minimum under FB, truth I


@pytest.mark.parametrize("breaker, index", [
    (_no_alternative, 0), (_indifferent_loses, 1), (_fb_depends_on_tau, 2),
    (_ol_not_monotone, 3), (_ad_closest, 4), (_ad_far, 5),
])
def test_each_claim_can_fail(breaker: Callable[[np.ndarray], None], index: int) -> None:
    c = study()
    breaker(c)
    result = verdicts(c)
    assert not result[index]
    assert sum(result) >= 4  # the breaker targets its claim, not everything


def closest(c: np.ndarray) -> dict:
    return check_claims(c, **AXES)[4]


def test_closest_to_minimum_states_a_tie_and_why() -> None:
    c = study()
    # truth T, OL, tau = 1: Ad equals the true belief up to rounding in every run (as when
    # the MMAE's tie-break picks T at t = 0 and never leaves it), so Ad's mean excess is 0
    # and T's about 1e-13 %: numerically T > Ad, yet no run separates them.
    c[:, 0, 0, 0, 3] = c[:, 0, 0, 0, 0] * (1 - 1e-15)
    excess = summarize(c, **AXES)["open_loop"]["excess_cost_pct"]["T"]
    assert excess["Ad"] == 0.0 and 0.0 < excess["T"] < 1e-12
    claim = closest(c)
    assert claim["holds"]
    ev = claim["evidence"]
    assert f"open_loop truth T: {excess['T']:.4g} % vs best other Ad 0 % (a TIE with Ad)" in ev
    assert f"Ad's cost equals T's within {TIE_RTOL:g} in all {RUNS} runs under truth T " \
           "(open_loop)" in ev
    assert "tie-break picks T at t = 0" in ev and "holds only as a tie" in ev
    assert ev.count("TIE with") == 1  # the other cells are wins, not ties


def test_closest_to_minimum_wins_are_not_called_ties() -> None:
    ev = closest(study())["evidence"]
    assert "TIE" not in ev
    # truth T, OL: T exceeds in 4 runs by 1/0.99 - 1, Ad in the other 6 by 2 %
    assert f"open_loop truth T: {100 * 4 * (1 / 0.99 - 1) / 10:.4g} % vs best other Ad " \
           f"{100 * 6 * 0.02 / 10:.4g} %" in ev


@pytest.mark.parametrize("factor", [1 - 1e-6, 1 - 1e-12])
def test_closest_to_minimum_is_strict_beyond_ties(factor: float) -> None:
    # Ad tied with the true belief in every run but run 3, where it is below it by a real
    # amount (1e-6 relative, beyond the 1e-9 tie tolerance) or by 1e-12 (within it).
    c = study()
    c[:, 0, 0, 0, 3] = c[:, 0, 0, 0, 0] * (1 - 1e-15)   # tied everywhere ...
    c[3, 0, 0, 0, 3] = c[3, 0, 0, 0, 0] * factor        # ... but in run 3
    claim = closest(c)
    if factor < 1 - TIE_RTOL:  # a real win of Ad in one run: T's mean excess is larger
        assert not claim["holds"]
        assert "[beaten by Ad]" in claim["evidence"] and "TIE" not in claim["evidence"]
    else:                      # still within the tie tolerance in every run
        assert claim["holds"] and "(a TIE with Ad)" in claim["evidence"]


def test_a_tie_with_a_fixed_belief_is_stated_without_the_estimator_reason() -> None:
    c = study()
    c[:, 1, 0, 2, 1] = 1.0  # FB, truth A: belief I costs exactly what A costs, every run
    claim = closest(c)
    assert claim["holds"]
    assert "feedback truth A: 0 % vs best other I 0 % (a TIE with I)" in claim["evidence"]
    assert "tie-break" not in claim["evidence"]


def test_indifferent_claim_is_checked_at_every_tau() -> None:
    c = study()
    c[3, 0, 2, 1, 0] = 0.5  # OL, tau = 5 (not the reference tau): T beats I in run 3
    claim = check_claims(c, **AXES)[1]
    assert not claim["holds"]
    assert "open_loop: I lowest in 100/100/90/100/100 % of runs under truth I " \
           "[not at tau = 5]" in claim["evidence"]
    assert "feedback: I lowest in 100/100/100/100/100 %" in claim["evidence"]
    # a tie with I still counts as I winning
    c[3, 0, 2, 1, 0] = 1.0
    assert check_claims(c, **AXES)[1]["holds"]


def test_fb_spread_uses_tie_tolerance() -> None:
    c = study()
    c[7, 1, 3, 2, 0] *= 1 + TIE_RTOL / 10  # below the tolerance: still "independent"
    assert verdicts(c)[2]


def test_report_lists_every_claim_and_table() -> None:
    c = study()
    s = summarize(c, **AXES)
    claims = check_claims(c, **AXES)
    text = report_markdown({"config": {"seed": 0, "horizon": 20}, **s}, claims,
                           figures=["fig2_ol_lowest_cost.png"])
    assert text.count("**holds**") == 6 and "does not hold" not in text
    assert "## Open loop (OLSE)" in text and "## Feedback (FSE)" in text
    assert "| A | 0.0 | 0.0 | 60.0 | 40.0 | 0 |" in text
    assert "![fig2_ol_lowest_cost.png](fig2_ol_lowest_cost.png)" in text
