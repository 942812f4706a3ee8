"""Agreement tolerances, one table per backend (relative unless named *_abs)."""

from __future__ import annotations

#: Closed-form LQ: recursion vs sparse solve vs batch formula.
LQ = {
    "recursion_vs_sparse": 1e-9,
    "batch_vs_recursion": 1e-7,  # the batch formula squares condition numbers
    "stationarity_rel": 1e-8,
}

#: Paper digits: the appendix prints 2 decimals (NOTES.md: J_{0:2} from rounded inputs).
PAPER = {
    "two_decimals_abs": 0.006,
    "J_first_segment_abs": 0.1,
    "J_abs": 0.01,
}
