"""plot_trajectory and plot_costs: what they draw, checked on the figure's artists."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from matplotlib.transforms import Bbox
from stackopt.problems import get

import stackopt as so
from stackopt.plotting import plot_costs, plot_trajectory

pytestmark = pytest.mark.plot


@pytest.fixture(scope="module")
def runs() -> dict[str, so.SimulationResult]:
    prob = get("appendix_b")
    return {label: so.simulate_belief_update(prob.game, prob.x0, "open_loop", b, b, tau=3)
            for label, b in (("b*", None), ("b'", prob.alternative))}


def update_lines(ax: object) -> list[float]:
    return [line.get_xdata()[0] for line in ax.get_lines()  # type: ignore[attr-defined]
            if line.get_label() == "belief update" or line.get_linestyle() == ":"]


def test_trajectory_draws_states_controls_and_update_times(
        runs: dict[str, so.SimulationResult]) -> None:
    sim = runs["b*"]
    fig = plot_trajectory(sim)
    states, leader, follower = fig.axes
    n = sim.x.shape[1]
    drawn = [line for line in states.get_lines() if line.get_linestyle() != ":"]
    assert len(drawn) == n
    np.testing.assert_array_equal(drawn[0].get_ydata(), sim.x[:, 0])
    assert len(leader.get_lines()) == sim.u_leader.shape[1] + 1  # + the update line
    for ax in (states, leader, follower):
        assert update_lines(ax) == [3]


def test_trajectory_of_several_results_is_labelled(runs: dict[str, so.SimulationResult]) -> None:
    fig = plot_trajectory(runs, states=[0], state_labels=["p"], title="App. B")
    labels = [line.get_label() for line in fig.axes[0].get_lines()]
    assert labels[:2] == ["b*: p", "b': p"]
    assert fig.get_suptitle() == "App. B"


def test_trajectory_of_a_solve_has_no_update_lines() -> None:
    prob = get("appendix_c")
    res = so.solve(prob.game, prob.x0, info="feedback")
    fig = plot_trajectory(res)
    assert all(update_lines(ax) == [] for ax in fig.axes)


def test_positions_panel_draws_each_path_in_the_plane() -> None:
    prob = get("collision_avoidance")
    res = so.solve(prob.game, prob.x0, info="open_loop")
    fig = plot_trajectory(res, positions={"leader": (0, 1), "follower": (2, 3)})
    assert len(fig.axes) == 4 and fig.axes[3].get_title() == "positions"
    paths = [line for line in fig.axes[3].get_lines() if line.get_label() == "follower"]
    np.testing.assert_array_equal(paths[0].get_xdata(), res.x[:, 2])
    np.testing.assert_array_equal(paths[0].get_ydata(), res.x[:, 3])


def test_wrong_number_of_state_labels_is_refused(runs: dict[str, so.SimulationResult]) -> None:
    with pytest.raises(ValueError, match="state_labels has 2 names for 1 states"):
        plot_trajectory(runs["b*"], state_labels=["p", "v"])


def test_costs_stack_the_segments_to_the_total(runs: dict[str, so.SimulationResult]) -> None:
    fig = plot_costs(runs)
    ax = fig.axes[0]
    for x, sim in enumerate(runs.values()):
        bars = [p for p in ax.patches if abs(p.get_x() + p.get_width() / 2 - x) < 1e-9]
        np.testing.assert_allclose([b.get_height() for b in bars], sim.segment_costs)
        assert bars[-1].get_y() + bars[-1].get_height() == pytest.approx(sim.leader_cost)
    assert [t.get_text() for t in ax.texts] == [f"{s.leader_cost:.3f}" for s in runs.values()]
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert legend == ["$J_{0:2}$", "$J_{3:5}$"]


def test_costs_of_a_solve_is_one_bar() -> None:
    prob = get("appendix_b")
    res = so.solve(prob.game, prob.x0, info="open_loop")
    ax = plot_costs(res).axes[0]
    assert len(ax.patches) == 1
    assert ax.patches[0].get_height() == pytest.approx(res.leader_cost)


# --- readability, measured on the rendered figure (the renderer's window extents) ---

def rendered(fig: Any) -> Any:
    """Draw ``fig`` on an Agg canvas (as savefig does) and return its renderer."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    return canvas.get_renderer()


def overlap(a: Any, b: Any) -> bool:
    """Whether two window extents share an area of more than a pixel's width."""
    inter = Bbox.intersection(a, b)
    return inter is not None and inter.width > 1.0 and inter.height > 1.0


def assert_apart(extents: list[Any], what: str) -> None:
    for i, a in enumerate(extents):
        for b in extents[i + 1:]:
            assert not overlap(a, b), f"{what} overlap: {a} and {b}"


def text_extents(texts: list[Any], renderer: Any) -> list[Any]:
    return [t.get_window_extent(renderer) for t in texts if t.get_visible() and t.get_text()]


def several(count: int) -> dict[str, so.SimulationResult]:
    prob = get("appendix_b")
    return {f"a run with a long label {k}": so.simulate_belief_update(
        prob.game, prob.x0 * (1 + 0.2 * k), "open_loop",
        *(2 * (None if k % 2 == 0 else prob.alternative,)), tau=3) for k in range(count)}


def assert_legends_clear(fig: Any) -> None:
    """Every legend lies outside every axes, apart from tick labels, titles and x labels."""
    renderer = rendered(fig)
    page = fig.bbox
    boxes = []
    for ax in fig.axes:
        boxes.append(ax.get_window_extent(renderer))
        boxes += text_extents([*ax.get_xticklabels(), *ax.get_yticklabels(), ax.xaxis.label,
                               ax.title], renderer)
    legends = [ax.get_legend() for ax in fig.axes if ax.get_legend() is not None] + fig.legends
    assert legends
    for legend in legends:
        box = legend.get_window_extent(renderer)
        assert all(not overlap(box, other) for other in boxes), "a legend covers the axes"
        assert page.x0 - 1 <= box.x0 and box.x1 <= page.x1 + 1, "a legend leaves the figure"
        assert page.y0 - 1 <= box.y0 and box.y1 <= page.y1 + 1, "a legend leaves the figure"
    assert_apart([lg.get_window_extent(renderer) for lg in legends], "legends")


@pytest.mark.parametrize("count", [1, 4, 12])
def test_trajectory_legends_stay_off_the_data(count: int) -> None:
    runs = several(count)
    assert_legends_clear(plot_trajectory(runs if count > 1 else runs[next(iter(runs))]))


def test_trajectory_legends_clear_with_many_states_and_positions() -> None:
    prob = get("collision_avoidance")
    runs = {f"x0 #{k}": so.solve(prob.game, prob.x0 * (1 + 0.1 * k), info="open_loop")
            for k in range(4)}
    fig = plot_trajectory(runs, positions={"leader": (0, 1), "follower": (2, 3)})
    assert_legends_clear(fig)
    # the legend under the states panel names each of the 8 states once, not run x state
    names = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert names == [f"x[{i}]" for i in range(prob.game.n)]


def test_trajectory_colour_is_the_run_and_style_the_state() -> None:
    prob = get("collision_avoidance")
    runs = {f"x0 #{k}": so.solve(prob.game, prob.x0 * (1 + 0.1 * k), info="open_loop")
            for k in range(4)}
    fig = plot_trajectory(runs, states=[0, 1, 2, 3, 4, 5])
    lines = [ln for ln in fig.axes[0].get_lines() if ln.get_linestyle() != ":"]
    look = {ln.get_label(): (ln.get_color(), ln.get_linestyle(), ln.get_marker())
            for ln in lines}
    assert len(look) == 4 * 6
    for run in runs:
        assert len({look[f"{run}: x[{i}]"][0] for i in range(6)}) == 1
    assert len({look[f"{run}: x[0]"][0] for run in runs}) == 4
    for i in range(6):
        assert len({look[f"{run}: x[{i}]"][1:] for run in runs}) == 1
    assert len({look[f"x0 #0: x[{i}]"][1:] for i in range(6)}) == 6
    # one run: the colour follows the state too
    single = plot_trajectory(runs["x0 #0"], states=[0, 1, 2])
    assert len({ln.get_color() for ln in single.axes[0].get_lines()}) == 3


def test_trajectory_of_two_followers_names_each_follower_control() -> None:
    from stackopt.problems import collision_two_drivers as c2

    prob = get("collision_two_drivers")
    res = so.solve(prob.game, prob.x0, info="open_loop")
    fig = plot_trajectory(res, states=[0, 2, 4], state_labels=c2.STATE_NAMES)
    names = [t.get_text() for t in fig.axes[2].get_legend().get_texts()]
    assert names == [f"$u^{{F_{j}}}$" for j in range(2)]
    assert_legends_clear(fig)


@pytest.mark.parametrize("count", [1, 4, 12, 80])
def test_cost_tick_labels_and_totals_do_not_overlap(count: int) -> None:
    runs = several(min(count, 12))
    if count > 12:  # many runs: the same results again under new labels
        runs = {f"{label} #{k}": res for k in range(-(-count // 12))
                for label, res in runs.items()}
        runs = dict(list(runs.items())[:count])
    fig = plot_costs(runs if count > 1 else runs[next(iter(runs))])
    renderer = rendered(fig)
    ax = fig.axes[0]
    ticks = text_extents(ax.get_xticklabels(), renderer)
    assert len(ticks) >= min(count - 1, 20), "too few runs labelled"
    assert_apart(ticks, "tick labels")
    totals = text_extents(ax.texts, renderer)
    assert len(totals) == len(ax.get_xticks())  # a total over each labelled bar
    assert_apart(totals, "totals")
    frame = ax.get_window_extent(renderer)
    for box in totals:  # inside the axes, clear of the title
        assert frame.y0 <= box.y0 and box.y1 <= frame.y1 + 1
        assert not overlap(box, ax.title.get_window_extent(renderer))
    legend = ax.get_legend().get_window_extent(renderer)
    assert not overlap(legend, ax.get_window_extent(renderer))
    assert fig.get_figwidth() <= 12.0


# --- the study's figures: the tie convention, and readability for 1, 4 and many labels ---

def synthetic_summary(truths: list[str], policies: list[str], taus: list[int],
                      tied: int, runs: int = 40) -> dict[str, Any]:
    """A summary of random costs in which policies 0 and 1 tie in the first ``tied`` runs
    under truth 0 only (random costs in [1, 2) tie with probability zero)."""
    from stackopt.metrics import summarize

    rng = np.random.default_rng(3)
    cost = 1.0 + rng.random((runs, 2, len(taus), len(truths), len(policies)))
    if len(policies) > 1:
        cost[:tied, :, :, 0, :2] = 0.5
    return summarize(cost, infos=("open_loop", "feedback"), taus=taus, truths=truths,
                     policies=policies)


SIZES = {"one": (["T"], ["T"], [1]),
         "four": (["T", "I", "A", "B"], ["T", "I", "A", "Ad"], [1, 2, 5, 10]),
         "many": ([f"truth{i}" for i in range(9)], [f"policy {i}" for i in range(12)],
                  list(range(1, 13)))}


@pytest.mark.parametrize("size", list(SIZES))
def test_study_figures_mark_the_ties_and_stay_readable(size: str) -> None:
    from stackopt.plotting import figures

    truths, policies, taus = SIZES[size]
    tied = 7 if len(policies) > 1 else 0
    summary = synthetic_summary(truths, policies, taus, tied)
    for name, fig in figures(summary).items():
        renderer = rendered(fig)
        page = fig.bbox
        caption = next((t for t in fig.texts if t.get_text() == fig.get_supxlabel()), None)
        if "lowest_cost" in name or "update_time" in name:
            assert caption is not None, name
            text = caption.get_text()
            assert "counts for every tied policy" in text
            shown = truths if "lowest_cost" in name or "all_truths" in name else \
                [("A" if "A" in truths else truths[0])]
            at = taus[:1] if "lowest_cost" in name else taus
            counts = ", ".join(f"{t} " + "/".join(str(tied if t == truths[0] else 0)
                                                  for _ in at) for t in shown)
            assert " ".join(counts.split()) in " ".join(text.split()), (name, text)
            box = caption.get_window_extent(renderer)
            assert page.x0 - 1 <= box.x0 and box.x1 <= page.x1 + 1, name
            assert all(not overlap(box, ax.get_window_extent(renderer)) for ax in fig.axes)
        for ax in fig.axes:
            assert_apart(text_extents(ax.get_xticklabels(), renderer), f"{name} x ticks")
            assert_apart(text_extents(ax.get_yticklabels(), renderer), f"{name} y ticks")
            assert_apart(text_extents(ax.texts, renderer), f"{name} cells / bar labels")
        legends = [ax.get_legend() for ax in fig.axes if ax.get_legend() is not None]
        for legend in legends:
            box = legend.get_window_extent(renderer)
            assert all(not overlap(box, ax.get_window_extent(renderer)) for ax in fig.axes)


def test_the_paper_study_figures_state_the_t_ad_ties() -> None:
    """The tie counts printed under Figs. 2 and 4 are the summary's, whose rows pass 100 %."""
    from stackopt.plotting import lowest_cost_matrix

    # the study's own structure: Ad ties with T whenever the truth is T (a 2-policy tie)
    summary = synthetic_summary(["T", "I", "A"], ["T", "Ad", "I", "A"], [1, 2], tied=30)
    row = summary["open_loop"]["lowest_cost_share"]["T"]
    assert sum(row.values()) > 100.0
    for info in ("open_loop", "feedback"):
        text = lowest_cost_matrix(summary, info).get_supxlabel()
        assert "Runs with a tie, of 40: T 30, I 0, A 0." in " ".join(text.split())
