"""Figures: solved games and the paper's Sec. V study (matplotlib, imported lazily).

:func:`plot_trajectory` and :func:`plot_costs` draw one or several results of
:func:`~stackopt.solve` and :func:`~stackopt.simulate`; the study's figures
(Figs. 2-6) take the summary of :func:`stackopt.metrics.summarize` (the content
of summary.json), and :func:`save_figures` writes them all as PNG.  Every
function returns a :class:`matplotlib.figure.Figure` built without pyplot, so
no GUI backend is touched; in Jupyter the figure shows as the cell's value.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # matplotlib is the optional "plot" extra: imported only when drawing
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    from .result import Result, SimulationResult

    AnyResult = Result | SimulationResult

_TITLES = {"open_loop": "OL", "feedback": "FB"}
_NAMES = {"T": "tracking (T)", "I": "indifferent (I)", "A": "avoiding (A)",
          "Ad": "adaptive (Ad)"}
#: One colour per policy, the same in every figure.
_COLORS = {"T": "#1f77b4", "I": "#2ca02c", "A": "#d62728", "Ad": "#9467bd"}


def _figure(width: float, height: float) -> Figure:
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height), layout="constrained")


def _named(results: Any) -> dict[str, Any]:
    """One result or a mapping label -> result, as a dict (a single result is unlabelled)."""
    return dict(results) if isinstance(results, Mapping) else {"": results}


def _mark_updates(axes: Sequence[Axes], runs: dict[str, Any]) -> None:
    """Dotted vertical lines at the belief-update times of the simulation results."""
    times = sorted({int(t) for res in runs.values()
                    for t in getattr(res, "update_times", [])[1:]})
    for ax in axes:
        for k, t in enumerate(times):
            ax.axvline(t, color="gray", ls=":", lw=1, label="belief update" if k == 0 else None)


def plot_trajectory(results: AnyResult | Mapping[str, AnyResult], *,
                    state_labels: Sequence[str] | None = None,
                    states: Sequence[int] | None = None,
                    positions: Mapping[str, tuple[int, int]] | None = None,
                    title: str | None = None) -> Figure:
    """States and both players' controls over time; belief updates and 2-D positions.

    Parameters
    ----------
    results : Result or SimulationResult, or a mapping of label to one
        What :func:`~stackopt.solve`, :func:`~stackopt.simulate` (and its
        variants) return; several results are drawn over each other, labelled.
    state_labels : sequence of str, optional
        A name for each state component; default ``x[0]``, ``x[1]``, ...
    states : sequence of int, optional
        The state components drawn; default all.
    positions : mapping of str to (int, int), optional
        For a game whose state holds planar positions: a name (e.g. ``"leader"``)
        to the indices of its two coordinates in ``x``.  Adds a panel with each
        path in the plane, its start marked by a circle.
    title : str, optional
        The figure's title.

    Returns
    -------
    Figure
        Panels: the states, the leader's and the follower's controls (drawn as
        steps, :math:`u_t` held over :math:`[t, t+1)`; with k followers all
        of theirs in the follower panel, labelled :math:`u^{F_j}`), then the
        positions if asked.  A simulation result's belief-update times are dotted lines.

    Examples
    --------
    >>> import stackopt as so
    >>> from stackopt.problems import get
    >>> prob = get("appendix_b")
    >>> sim = so.simulate_belief_update(prob.game, prob.x0, "open_loop", None, None, tau=3)
    >>> fig = plot_trajectory(sim)
    >>> [ax.get_title() for ax in fig.axes]
    ['state $x_t$', 'leader control $u^L_t$', 'follower control $u^F_t$']
    """
    runs = _named(results)
    first = next(iter(runs.values()))
    n = first.x.shape[1]
    shown = list(range(n)) if states is None else [int(i) for i in states]
    names = list(state_labels) if state_labels is not None else [f"x[{i}]" for i in range(n)]
    if len(names) != n:
        raise ValueError(f"state_labels has {len(names)} names for {n} states")
    fig = _figure(4.0 * (3 + (positions is not None)), 3.4)
    axes = fig.subplots(1, 3 + (positions is not None), squeeze=False)[0]
    for label, res in runs.items():
        t_x, t_u = np.arange(res.x.shape[0]), np.arange(res.u_leader.shape[0])
        prefix = f"{label}: " if label else ""
        for i in shown:
            axes[0].plot(t_x, res.x[:, i], marker=".", label=f"{prefix}{names[i]}")
        # k followers (a list of controls): all in the follower panel, as u^{F_j}
        followers = res.u_follower if isinstance(res.u_follower, list) else [res.u_follower]
        drawn = [(axes[1], res.u_leader, "u^L")] + [
            (axes[2], u, "u^F" if len(followers) == 1 else f"u^{{F_{j}}}")
            for j, u in enumerate(followers)]
        for ax, u, who in drawn:
            for j in range(u.shape[1]):
                part = f"[{j}]" if u.shape[1] > 1 else ""
                ax.step(t_u, u[:, j], where="post", label=f"{prefix}${who}{part}$")
        for who, (i, j) in (positions or {}).items():
            line, = axes[3].plot(res.x[:, i], res.x[:, j], label=f"{prefix}{who}")
            axes[3].plot(res.x[0, i], res.x[0, j], "o", color=line.get_color())
    _mark_updates(axes[:3], runs)
    for ax, name in zip(axes, ("state $x_t$", "leader control $u^L_t$",
                               "follower control $u^F_t$")):
        ax.set_title(name)
        ax.set_xlabel("t")
    if positions is not None:
        axes[3].set_title("positions")
        axes[3].set_aspect("equal", adjustable="datalim")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    if title:
        fig.suptitle(title)
    return fig


def plot_costs(results: AnyResult | Mapping[str, AnyResult], *,
               title: str | None = None) -> Figure:
    r"""The leader's cost of each result, split into its segments between belief updates.

    Parameters
    ----------
    results : Result or SimulationResult, or a mapping of label to one
        A :class:`~stackopt.SimulationResult` is drawn as a stack of its
        ``segment_costs`` (segment :math:`k` from ``update_times[k]`` to the next
        update, the last one with the terminal term); a :class:`~stackopt.Result`
        as one bar of its ``leader_cost``.
    title : str, optional
        The figure's title; default "leader cost by segment".

    Returns
    -------
    Figure
        One stacked bar per result, its total printed on top.

    Examples
    --------
    >>> import stackopt as so
    >>> from stackopt.problems import get
    >>> prob = get("appendix_b")
    >>> runs = {b: so.simulate_belief_update(prob.game, prob.x0, "open_loop", m, m, tau=3)
    ...         for b, m in (("b*", None), ("b'", prob.alternative))}
    >>> fig = plot_costs(runs)
    >>> [t.get_text() for t in fig.axes[0].get_xticklabels()]
    ['b*', "b'"]
    """
    runs = _named(results)
    fig = _figure(2.6 + 1.3 * len(runs), 3.4)
    ax = fig.add_subplot()
    colors = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b"]
    labelled: set[str] = set()
    for x, res in enumerate(runs.values()):
        segments = np.atleast_1d(getattr(res, "segment_costs", [res.leader_cost]))
        times = list(getattr(res, "update_times", [0]))
        horizon = res.u_leader.shape[0]
        bottom = 0.0
        for k, cost in enumerate(segments):
            # the paper's J_{0:tau-1}, J_{tau:T}: the last segment holds the terminal term
            stop = times[k + 1] - 1 if k + 1 < len(times) else horizon
            name = f"$J_{{{times[k]}:{stop}}}$"
            ax.bar(x, cost, 0.6, bottom=bottom, color=colors[k % len(colors)],
                   edgecolor="white", label=None if name in labelled else name)
            labelled.add(name)
            bottom += float(cost)
        ax.text(x, bottom, f"{res.leader_cost:.3f}", ha="center", va="bottom", fontsize=9)
    tops = [float(res.leader_cost) for res in runs.values()]
    ax.set_xticks(range(len(runs)), list(runs))
    ax.set_xlim(-0.6, len(runs) - 0.4)
    if all(np.isfinite(tops)) and min(tops) >= 0.0:  # room for the totals above the bars
        ax.set_ylim(0.0, 1.12 * max(tops) or 1.0)
    ax.set_ylabel("leader cost")
    ax.set_title(title or "leader cost by segment")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(title="segment", fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    return fig


def _labels(summary: dict[str, Any]) -> tuple[list[str], list[str], list[str]]:
    block = summary["open_loop" if "open_loop" in summary else "feedback"]
    truths = list(block["lowest_cost_share"])
    return truths, list(block["lowest_cost_share"][truths[0]]), list(block["update_time"])


def _annotated_matrix(ax: Axes, values: np.ndarray, truths: list[str], policies: list[str],
                      color: np.ndarray, vmax: float, fmt: str, cmap: str) -> Any:
    image = ax.imshow(color, cmap=cmap, vmin=0.0, vmax=vmax, aspect="auto")
    for i in range(values.shape[0]):
        for j in range(values.shape[1]):
            dark = color[i, j] > 0.6 * vmax
            ax.text(j, i, fmt.format(values[i, j]), ha="center", va="center", fontsize=11,
                    color="white" if dark else "black")
    ax.set_xticks(range(len(policies)), policies)
    ax.set_yticks(range(len(truths)), [_NAMES.get(t, t) for t in truths])
    ax.set_xlabel("leader's BR belief (policy)")
    ax.set_ylabel("follower's true BR")
    return image


def lowest_cost_matrix(summary: dict[str, Any], info: str) -> Figure:
    """Figs. 2 (OL) and 4 (FB): % of runs in which each belief has the lowest cost.

    Parameters
    ----------
    summary : dict
        :func:`stackopt.metrics.summarize` output (summary.json).
    info : {"open_loop", "feedback"}

    Returns
    -------
    Figure
        The truth x policy matrix at the reference tau, cells annotated.
    """
    truths, policies, _ = _labels(summary)
    table = summary[info]["lowest_cost_share"]
    values = np.array([[table[t][p] for p in policies] for t in truths])
    fig = _figure(6.2, 3.6)
    ax = fig.add_subplot()
    image = _annotated_matrix(ax, values, truths, policies, values, 100.0, "{:.1f} %", "Blues")
    fig.colorbar(image, ax=ax, label="% of runs with the lowest cost")
    ax.set_title(f"{_TITLES[info]}: % of runs with the lowest cost, "
                 f"τ = {summary['reference_tau']} (N = {summary['runs']})")
    return fig


def _pct_label(value: float) -> str:
    """Whole percentages without decimals, the rest with one (0.5 must not print as 0)."""
    return f"{value:.0f}" if value == round(value) else f"{value:.1f}"


def _bars(ax: Axes, update: dict[str, Any], truth: str, policies: list[str],
          taus: list[str]) -> None:
    width = 0.8 / len(policies)
    x = np.arange(len(taus))
    for j, p in enumerate(policies):
        heights = [update[k][truth][p] for k in taus]
        bars = ax.bar(x + (j - (len(policies) - 1) / 2) * width, heights, width,
                      label=_NAMES.get(p, p), color=_COLORS.get(p))
        ax.bar_label(bars, fmt=_pct_label, fontsize=7, padding=1)
    ax.set_xticks(x, [f"τ = {k}" for k in taus])
    ax.set_ylim(0, 112)
    ax.set_ylabel("% of runs with the lowest cost")
    ax.set_title(f"true BR: {_NAMES.get(truth, truth)}")
    ax.grid(axis="y", alpha=0.3)


def update_time_bars(summary: dict[str, Any], info: str,
                     truths: list[str] | None = None) -> Figure:
    """Figs. 3 (OL) and 5 (FB): grouped bars of the lowest-cost share over tau.

    Parameters
    ----------
    summary : dict
        :func:`stackopt.metrics.summarize` output (summary.json).
    info : {"open_loop", "feedback"}
    truths : list of str, optional
        ``None`` draws truth A alone, as the paper does; a list draws one panel each.

    Returns
    -------
    Figure
    """
    all_truths, policies, taus = _labels(summary)
    chosen = ["A" if "A" in all_truths else all_truths[0]] if truths is None else truths
    fig = _figure(9.0, 3.2 * len(chosen))
    axes = fig.subplots(len(chosen), 1, squeeze=False)[:, 0]
    for ax, truth in zip(axes, chosen):
        _bars(ax, summary[info]["update_time"], truth, policies, taus)
    axes[0].legend(title="leader's belief", loc="upper left", bbox_to_anchor=(1.01, 1.0),
                   fontsize=8, frameon=False)
    fig.suptitle(f"{_TITLES[info]}: lowest-cost share for each re-planning period τ "
                 f"(N = {summary['runs']})")
    return fig


def excess_cost_matrices(summary: dict[str, Any]) -> Figure:
    r"""Fig. 6: mean % by which each belief's cost exceeds the run's minimum, OL and FB.

    The colour is :math:`\log_{10}(1 + E)`, as the excess spans orders of magnitude;
    the cells print :math:`E` itself.

    Parameters
    ----------
    summary : dict
        :func:`stackopt.metrics.summarize` output (summary.json).

    Returns
    -------
    Figure
        One panel per information structure in the summary.
    """
    truths, policies, _ = _labels(summary)
    infos = [i for i in ("open_loop", "feedback") if i in summary]
    values = [np.array([[summary[i]["excess_cost_pct"][t][p] for p in policies]
                        for t in truths]) for i in infos]
    vmax = max(float(np.log10(1.0 + v).max()) for v in values) or 1.0
    fig = _figure(6.0 * len(infos) + 1.0, 3.6)
    axes = fig.subplots(1, len(infos), squeeze=False)[0]
    images = []
    for ax, info, val in zip(axes, infos, values):
        images.append(_annotated_matrix(ax, val, truths, policies, np.log10(1.0 + val), vmax,
                                        "{:.3f} %", "Oranges"))
        ax.set_title(f"{_TITLES[info]}: mean % above the run's minimum cost")
    fig.colorbar(images[0], ax=list(axes), label="log10(1 + excess %)")
    fig.suptitle(f"Cost excess, τ = {summary['reference_tau']} (N = {summary['runs']})")
    return fig


def figures(summary: dict[str, Any]) -> dict[str, Figure]:
    """Every figure of Sec. V by its PNG file name.

    Parameters
    ----------
    summary : dict
        As for :func:`lowest_cost_matrix`.

    Returns
    -------
    dict of str to Figure
        ``fig2_ol_lowest_cost.png`` ... ``fig6_cost_excess.png``.
    """
    truths, _, _ = _labels(summary)
    figs: dict[str, Figure] = {}
    for info, (matrix, bars) in (("open_loop", (2, 3)), ("feedback", (4, 5))):
        if info not in summary:
            continue
        tag = _TITLES[info].lower()
        figs[f"fig{matrix}_{tag}_lowest_cost.png"] = lowest_cost_matrix(summary, info)
        figs[f"fig{bars}_{tag}_update_time.png"] = update_time_bars(summary, info)
        figs[f"fig{bars}_{tag}_update_time_all_truths.png"] = update_time_bars(
            summary, info, truths)
    figs["fig6_cost_excess.png"] = excess_cost_matrices(summary)
    return figs


def save_figures(summary: dict[str, Any], out: str | os.PathLike[str],
                 dpi: int = 130) -> list[str]:
    """Write every figure as PNG into ``out`` (each atomically).

    Parameters
    ----------
    summary : dict
        :func:`stackopt.metrics.summarize` output (summary.json).
    out : path
        An existing folder.
    dpi : int
        Resolution.

    Returns
    -------
    list of str
        The file names written, in the order of :func:`figures`.
    """
    names = []
    for name, fig in figures(summary).items():
        tmp = Path(out) / f".{name}.tmp.png"
        fig.savefig(tmp, dpi=dpi)
        os.replace(tmp, Path(out) / name)  # readers never see a half-written PNG
        names.append(name)
    return names
