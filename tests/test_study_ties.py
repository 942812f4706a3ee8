"""report.md states the tie convention next to the tables and figures of Figs. 2 and 4."""

from __future__ import annotations

import numpy as np

from stackopt.metrics import check_claims, report_markdown, summarize


def test_report_states_the_ties_next_to_figs_2_and_4() -> None:
    # 20 runs: under truth T, policies T and Ad cost the same in the first 12 (a tie by
    # construction); every other cost is distinct (random in [1, 2))
    rng = np.random.default_rng(5)
    axes = {"infos": ("open_loop", "feedback"), "taus": (1, 2), "truths": ("T", "I", "A"),
            "policies": ("T", "I", "A", "Ad")}
    cost = 1.0 + rng.random((20, 2, 2, 3, 4))
    cost[:12, :, :, 0, 3] = cost[:12, :, :, 0, 0] = 0.25
    summary = summarize(cost, **axes)
    text = report_markdown({"config": {}, **summary}, check_claims(cost, **axes),
                           figures=["fig2_ol_lowest_cost.png", "fig3_ol_update_time.png",
                                    "fig4_fb_lowest_cost.png"])
    row = summary["open_loop"]["lowest_cost_share"]["T"]
    assert summary["open_loop"]["ties"]["1"]["T"] == 12
    assert sum(row.values()) == 100.0 + 60.0  # the 12 tied runs of 20 count twice
    note = (f"Ties count for every tied policy (tau = 1); truth T: 12 of 20 runs tie, "
            f"the row adds up to {sum(row.values()):.1f} %.")
    lines = text.splitlines()
    for fig, table in (("fig2_ol_lowest_cost.png", "(Fig. 2)"),
                       ("fig4_fb_lowest_cost.png", "(Fig. 4)")):
        image = lines.index(f"![{fig}]({fig})")
        assert lines[image + 2].startswith("Ties count for every tied policy (tau = 1); truth T")
        heading = next(k for k, line in enumerate(lines) if line.endswith(table))
        assert any(line.startswith("Ties count") for line in lines[heading:heading + 10])
    assert text.count(note) == 4  # OL and FB (the same ties): under each table and figure
    assert "fig3_ol_update_time.png)\n\nTies" not in text
