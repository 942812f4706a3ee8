"""plot_trajectory and plot_costs: what they draw, checked on the figure's artists."""

from __future__ import annotations

import numpy as np
import pytest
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
