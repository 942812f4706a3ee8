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


#: Line styles of the components drawn in one panel, in order; past the third, a
#: marker is added (so many components stay apart).  No dotted style: the dotted
#: vertical lines are the belief updates.
_STYLES = ("-", "--", "-.")
_MARKERS = (None, "o", "s", "^", "v", "D", "P", "X")
#: Offset, in points, of a panel's legend below its axes: clear of the tick labels and "t".
_LEGEND_DROP = 34.0


def _style(i: int) -> dict[str, Any]:
    """The line style and marker of the i-th component of a panel."""
    marker = _MARKERS[(i // len(_STYLES)) % len(_MARKERS)]
    return {"ls": _STYLES[i % len(_STYLES)], "marker": marker, "markevery": 0.1,
            "markersize": 4.0}


def _run_colors(count: int) -> list[Any]:
    """One colour per run: the default cycle up to ten runs, evenly along viridis beyond."""
    if count <= 10:
        return [f"C{k}" for k in range(count)]
    from matplotlib import colormaps

    return [colormaps["viridis"](v) for v in np.linspace(0.0, 0.92, count)]


def _key(label: str, color: Any, style: dict[str, Any]) -> Any:
    """A legend entry (a line drawn nowhere) for a colour or a line style."""
    from matplotlib.lines import Line2D

    return Line2D([], [], color=color, label=label,
                  **{k: v for k, v in style.items() if k != "markevery"})


def _legend_below(fig: Figure, ax: Axes, handles: list[Any]) -> None:
    """The panel's legend under its axes (below the tick labels and the x label)."""
    from matplotlib.transforms import offset_copy

    below = offset_copy(ax.transAxes, fig, y=-_LEGEND_DROP, units="points")
    ax.legend(handles=handles, loc="upper center", fontsize=7, frameon=False,
              ncols=min(len(handles), 3), handlelength=2.6, bbox_to_anchor=(0.5, 0.0),
              bbox_transform=below)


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
        With several results the colour is the result and the line style the
        component (a figure legend of the results at the right, a legend of
        the components under each panel, none over the data); one result's
        components differ in colour and style.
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
    # each panel's components: (legend name, the values of a result), drawn in this order
    followers = first.u_follower if isinstance(first.u_follower, list) else [first.u_follower]

    def controls(who: str, get: Any, m: int) -> list[tuple[str, Any]]:
        return [(f"${who}[{c}]$" if m > 1 else f"${who}$",
                 lambda res, c=c: get(res)[:, c]) for c in range(m)]

    def follower(res: Any, j: int) -> Any:
        return res.u_follower[j] if isinstance(res.u_follower, list) else res.u_follower

    panels: list[list[tuple[str, Any]]] = [
        [(names[i], lambda res, i=i: res.x[:, i]) for i in shown],
        controls("u^L", lambda res: res.u_leader, first.u_leader.shape[1]),
        # k followers (a list of controls): all in the follower panel, as u^{F_j}
        [entry for j, u in enumerate(followers) for entry in controls(
            "u^F" if len(followers) == 1 else f"u^{{F_{j}}}",
            lambda res, j=j: follower(res, j), u.shape[1])]]
    if positions is not None:
        panels.append([(who, lambda res, ij=ij: (res.x[:, ij[0]], res.x[:, ij[1]]))
                       for who, ij in positions.items()])
    rows = max(-(-len(p) // 3) for p in panels)  # legend rows under the fullest panel
    fig = _figure(4.0 * len(panels) + 1.2 * (len(runs) > 1), 3.3 + 0.17 * rows)
    axes = fig.subplots(1, len(panels), squeeze=False)[0]
    # several runs: the colour is the run, the line style the component; one run: both
    # are the component
    colors = _run_colors(len(runs))
    for p, (ax, components) in enumerate(zip(axes, panels)):
        handles = []
        for c, (name, values) in enumerate(components):
            style = _style(c)
            if p == 0 and style["marker"] is None:  # the states' times marked as points
                style.update(marker=".", markevery=1)
            for k, (label, res) in enumerate(runs.items()):
                color = colors[k] if len(runs) > 1 else f"C{c % 10}"
                prefix = f"{label}: " if label else ""
                if p == 0:
                    ax.plot(values(res), color=color, label=prefix + name, **style)
                elif p < 3:
                    u = values(res)
                    ax.step(np.arange(u.shape[0]), u, where="post", color=color,
                            label=prefix + name, **style)
                else:
                    px, py = values(res)
                    ax.plot(px, py, color=color, label=prefix + name, **style)
                    ax.plot(px[0], py[0], "o", color=color)
            handles.append(_key(name, "black" if len(runs) > 1 else f"C{c % 10}", style))
        _legend_below(fig, ax, handles)
    _mark_updates(axes[:3], runs)
    keys = [_key(label, color, {"ls": "-", "lw": 2.0})
            for label, color in zip(runs, colors)] if len(runs) > 1 else []
    if any(len(getattr(res, "update_times", [])) > 1 for res in runs.values()):
        keys.append(_key("belief update", "gray", {"ls": ":", "lw": 1.0}))
    if keys:
        fig.legend(handles=keys, loc="outside right upper", fontsize=8, frameon=False,
                   ncols=-(-len(keys) // 16))
    for ax, name in zip(axes, ("state $x_t$", "leader control $u^L_t$",
                               "follower control $u^F_t$")):
        ax.set_title(name)
        ax.set_xlabel("t")
    if positions is not None:
        axes[3].set_title("positions")
        axes[3].set_aspect("equal", adjustable="datalim")
    for ax in axes:
        ax.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    return fig


#: The widest figure of :func:`plot_costs` (inches); more runs share it.
_MAX_WIDTH = 12.0
#: Width of a character per point of font size (inches): DejaVu Sans averages 0.6 em.
_CHAR = 0.6 / 72
#: Font sizes (points) of the run labels (matplotlib's default tick size) and the totals.
_TICK_SIZE, _TOTAL_SIZE = 10.0, 9.0


def _fits(texts: Sequence[str], size: float, slot: float) -> tuple[bool, int]:
    """How texts of one font size go in slots of ``slot`` inches along the axis.

    Level when the widest is narrower than ``slot``; else upright (90
    degrees), where a text needs only its line height, and where even that is
    more than ``slot``, on every k-th slot only.

    Returns
    -------
    level : bool
    every : int
        The stride of the slots that get a text.
    """
    if max(len(t) for t in texts) * _CHAR * size < 0.9 * slot:
        return True, 1
    return False, int(np.ceil(1.4 * size / 72 / slot))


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
        One stacked bar per result, its total printed on top.  The figure
        widens with the results up to 12 inches; labels and totals that
        would overlap level are set upright, and where even that does not
        fit only every k-th result is labelled.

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
    labels, totals = list(runs), [f"{res.leader_cost:.3f}" for res in runs.values()]
    width = min(2.6 + 1.3 * len(runs), _MAX_WIDTH)
    slot = (width - 2.3) / len(runs)  # inches a bar has (less the y label and the legend)
    level, every = _fits(labels, _TICK_SIZE, slot)
    level_totals, every_total = _fits(totals, _TOTAL_SIZE, slot)
    every = max(every, every_total)  # a total is printed over each labelled bar
    # upright labels take their length below the axes, upright totals theirs above the bars
    drop = 0.0 if level else max(map(len, labels)) * _CHAR * _TICK_SIZE
    rise = 0.0 if level_totals else max(map(len, totals)) * _CHAR * _TOTAL_SIZE + 0.1
    fig = _figure(width, 3.4 + drop + rise)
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
        if x % every == 0:
            ax.text(x, bottom, totals[x], ha="center", va="bottom", fontsize=_TOTAL_SIZE,
                    rotation=0 if level_totals else 90)
    tops = [float(res.leader_cost) for res in runs.values()]
    ticks = list(range(0, len(runs), every))
    ax.set_xticks(ticks, [labels[k] for k in ticks], rotation=0 if level else 90)
    ax.set_xlim(-0.6, len(runs) - 0.4)
    if all(np.isfinite(tops)) and min(tops) >= 0.0:  # room for the totals above the bars
        # the axes are about 2.4 inches high; upright totals take ``rise`` of them
        ax.set_ylim(0.0, 1.12 * max(tops) * (2.4 + rise) / 2.4 or 1.0)
    ax.set_ylabel("leader cost")
    ax.set_title(title or "leader cost by segment")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(title="segment", fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    return fig


def _labels(summary: dict[str, Any]) -> tuple[list[str], list[str], list[str]]:
    block = summary["open_loop" if "open_loop" in summary else "feedback"]
    truths = list(block["lowest_cost_share"])
    return truths, list(block["lowest_cost_share"][truths[0]]), list(block["update_time"])


#: Where the study figures' panel titles sit (axes fraction, the pad above it): where
#: matplotlib's automatic placement puts them over axes without ticks at the top and
#: without an offset text, given so that it is not searched at every layout pass.
_TITLE_Y = 1.0
#: Font size of a matrix cell's number (points).
_CELL_SIZE = 11.0


def _cell_width(values: Sequence[np.ndarray], fmt: str, policies: list[str]) -> float:
    """Inches a matrix column needs for its numbers and its (level) policy label."""
    widest = max(len(fmt.format(v)) for val in values for v in np.ravel(val))
    return max(widest * _CHAR * _CELL_SIZE, max(map(len, policies)) * _CHAR * _TICK_SIZE) + 0.2


def _matrix_figure(panels: int, cell: float, policies: list[str], truths: list[str],
                   side: float) -> Figure:
    """A figure for ``panels`` truth x policy matrices, at least the paper's size (Fig. 2)."""
    width = panels * max(side, 2.6 + cell * len(policies)) + 1.0
    return _figure(width, max(3.6, 2.5 + 0.45 * len(truths)))


def _annotated_matrix(ax: Axes, values: np.ndarray, truths: list[str], policies: list[str],
                      color: np.ndarray, vmax: float, fmt: str, cmap: str) -> Any:
    image = ax.imshow(color, cmap=cmap, vmin=0.0, vmax=vmax, aspect="auto")
    image.set_in_layout(False)  # fills the axes: nothing for the layout to measure
    for i in range(values.shape[0]):
        for j in range(values.shape[1]):
            dark = color[i, j] > 0.6 * vmax
            # inside its cell: the layout need not measure it (a third of its text work)
            ax.text(j, i, fmt.format(values[i, j]), ha="center", va="center",
                    fontsize=_CELL_SIZE, color="white" if dark else "black", in_layout=False)
    ax.set_xticks(range(len(policies)), policies)
    ax.set_yticks(range(len(truths)), [_NAMES.get(t, t) for t in truths])
    ax.set_xlabel("leader's BR belief (policy)")
    ax.set_ylabel("follower's true BR")
    return image


def _tie_caption(fig: Figure, summary: dict[str, Any], info: str, truths: list[str],
                 taus: list[str], what: str) -> None:
    """The tie convention under a lowest-cost figure, with the number of tied runs.

    A run in which several policies tie for the lowest cost counts as a win of
    each (:func:`stackopt.metrics.lowest_cost_share`), so the shares of a truth
    add up to more than 100 % exactly when some of its runs have a tie.
    """
    import textwrap

    ties = summary[info]["ties"]
    counts = ", ".join(f"{t} " + "/".join(str(ties[k][t]) for k in taus) for t in truths)
    at = f" at τ = {'/'.join(taus)}" if len(taus) > 1 else ""
    size = 8.0
    line = int(0.9 * fig.get_figwidth() / (_CHAR * size))  # characters a line holds
    fig.supxlabel(f"A tie (costs within {summary['tie_rtol']:g}, relative) counts for every "
                  f"tied policy,\nso {what} can add up to more than 100 %.\n"
                  + textwrap.fill(f"Runs with a tie{at}, of {summary['runs']}: {counts}.",
                                  line), fontsize=size, color="0.25")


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
        The truth x policy matrix at the reference tau, cells annotated; a
        caption states the tie convention (a tie counts for every tied
        policy, so a row can add up to more than 100 %) and the number of
        runs with a tie for each truth.
    """
    truths, policies, _ = _labels(summary)
    table = summary[info]["lowest_cost_share"]
    values = np.array([[table[t][p] for p in policies] for t in truths])
    fig = _matrix_figure(1, _cell_width([values], "{:.1f} %", policies), policies, truths, 5.2)
    ax = fig.add_subplot()
    image = _annotated_matrix(ax, values, truths, policies, values, 100.0, "{:.1f} %", "Blues")
    fig.colorbar(image, ax=ax, label="% of runs with the lowest cost")
    ax.set_title(f"{_TITLES[info]}: % of runs with the lowest cost, "
                 f"τ = {summary['reference_tau']} (N = {summary['runs']})", y=_TITLE_Y)
    _tie_caption(fig, summary, info, truths, [str(summary["reference_tau"])], "a row")
    return fig


def _pct_label(value: float) -> str:
    """Whole percentages without decimals, the rest with one (0.5 must not print as 0)."""
    return f"{value:.0f}" if value == round(value) else f"{value:.1f}"


#: Font size of a bar's percentage (points); a bar narrower than that needs is unlabelled.
_BAR_SIZE = 7.0
#: The widest figure of :func:`update_time_bars` (inches); more bars share it.
_MAX_BARS_WIDTH = 16.0


def _bars(ax: Axes, update: dict[str, Any], truth: str, policies: list[str],
          taus: list[str], bar: float) -> None:
    """One panel of grouped bars; ``bar`` is the inches a bar has, for its label.

    Each policy's bars are one polygon collection (one artist to create and draw,
    not a patch a bar), labelled where ``bar_label`` would put the labels.
    """
    from matplotlib.collections import PolyCollection

    width = 0.8 / len(policies)
    x = np.arange(len(taus))
    texts = [_pct_label(update[k][truth][p]) for k in taus for p in policies]
    level, every = _fits(texts, _BAR_SIZE, bar)
    cycled = 0  # a policy without a colour of its own takes the next of the cycle
    for j, p in enumerate(policies):
        heights = [update[k][truth][p] for k in taus]
        centers = x + (j - (len(policies) - 1) / 2) * width
        color = _COLORS.get(p)
        if color is None:
            color, cycled = f"C{cycled % 10}", cycled + 1
        bars = PolyCollection([[(c - width / 2, 0.0), (c - width / 2, h), (c + width / 2, h),
                                (c + width / 2, 0.0)] for c, h in zip(centers, heights)],
                              facecolors=color, edgecolors="none", linewidths=0.0,
                              label=_NAMES.get(p, p))
        bars.set_in_layout(False)  # clipped to the axes: nothing for the layout to measure
        ax.add_collection(bars)
        if every == 1:  # labels that would overlap are left out: the y axis reads them
            for c, h in zip(centers, heights):
                # below the top of the axes (the y limits leave room): out of the layout
                ax.annotate(_pct_label(h), (c, h), xytext=(0.0, 1.0), textcoords="offset points",
                            ha="center", va="bottom", fontsize=_BAR_SIZE,
                            rotation=0 if level else 90, in_layout=False)
    ax.set_xticks(x, [f"τ = {k}" for k in taus])
    ax.set_ylim(0, 112 if level or every > 1 else 125)
    ax.set_ylabel("% of runs with the lowest cost")
    ax.set_title(f"true BR: {_NAMES.get(truth, truth)}", y=_TITLE_Y)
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
        With the tie convention and the runs with a tie at each tau as caption.
    """
    all_truths, policies, taus = _labels(summary)
    chosen = ["A" if "A" in all_truths else all_truths[0]] if truths is None else truths
    # a level label "100" needs about 0.18 inch a bar; beyond the widest figure bars narrow
    width = min(_MAX_BARS_WIDTH, max(9.0, 2.4 + len(taus) * (0.18 * len(policies) + 0.3)))
    fig = _figure(width, 3.2 * len(chosen))
    axes = fig.subplots(len(chosen), 1, squeeze=False)[:, 0]
    bar = (width - 2.4) / len(taus) * 0.8 / len(policies)
    for ax, truth in zip(axes, chosen):
        _bars(ax, summary[info]["update_time"], truth, policies, taus, bar)
    axes[0].legend(title="leader's belief", loc="upper left", bbox_to_anchor=(1.01, 1.0),
                   fontsize=8, frameon=False)
    fig.suptitle(f"{_TITLES[info]}: lowest-cost share for each re-planning period τ "
                 f"(N = {summary['runs']})")
    _tie_caption(fig, summary, info, chosen, taus, "a group of bars")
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
    fig = _matrix_figure(len(infos), _cell_width(values, "{:.3f} %", policies), policies,
                         truths, 6.0)
    axes = fig.subplots(1, len(infos), squeeze=False)[0]
    images = []
    for ax, info, val in zip(axes, infos, values):
        images.append(_annotated_matrix(ax, val, truths, policies, np.log10(1.0 + val), vmax,
                                        "{:.3f} %", "Oranges"))
        ax.set_title(f"{_TITLES[info]}: mean % above the run's minimum cost", y=_TITLE_Y)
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


def continuous_excess(summary: dict[str, Any]) -> Figure:
    """The continuous-intentions study: the excess over the oracle and the share beating it.

    Parameters
    ----------
    summary : dict
        :func:`stackopt.intentions.summarize_continuous` output (continuous.json).

    Returns
    -------
    Figure
        One column per information structure: above, the mean % by which the
        MMAE's and the continuous estimator's leader cost exceeds the
        oracle's, for each re-planning period; below, the % of cells where it
        is lower than the oracle's (a wrong estimate beating the truth).
    """
    infos = [i for i in ("open_loop", "feedback") if i in summary]
    names = {"Ad": "MMAE over T, I, A (Ad)", "Ct": "continuous estimator (Ct)"}
    colors = {"Ad": _COLORS["Ad"], "Ct": "#ff7f0e"}
    fig = _figure(4.6 * len(infos) + 1.0, 6.0)
    axes = fig.subplots(2, len(infos), squeeze=False)
    for col, info in enumerate(infos):
        taus = list(summary[info])
        x = np.arange(len(taus))
        for row, key in enumerate(("mean_excess_pct", "beats_oracle_pct")):
            ax = axes[row, col]
            for j, p in enumerate(("Ad", "Ct")):
                heights = [summary[info][t][p][key] or 0.0 for t in taus]
                bars = ax.bar(x + (j - 0.5) * 0.4, heights, 0.4, color=colors[p],
                              label=names[p])
                ax.bar_label(bars, fmt="%.3g", fontsize=_BAR_SIZE, padding=1)
            ax.set_xticks(x, [f"τ = {t}" for t in taus])
            ax.set_ylabel("mean % above the oracle" if row == 0
                          else "% of cells below the oracle")
            ax.grid(axis="y", alpha=0.3)
            ax.margins(y=0.15)
            if row == 1:  # a share: from 0, with room when every bar is 0
                ax.set_ylim(0.0, max(5.0, 1.15 * ax.get_ylim()[1]))
        axes[0, col].set_title(f"{_TITLES[info]}: cost excess over the oracle")
        axes[1, col].set_title(f"{_TITLES[info]}: a wrong estimate beats the truth")
    axes[0, -1].legend(title="leader", loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8,
                       frameon=False)
    fig.suptitle(f"Continuous intentions: weights scaled in [1/{summary['spread']:g}, "
                 f"{summary['spread']:g}] (N = {summary['runs']} runs x 3 intentions)")
    return fig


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
    return _write_pngs(figures(summary), out, dpi)


#: The file name of :func:`continuous_excess` in a continuous study's folder.
CONTINUOUS_FIGURE = "fig_continuous_excess.png"


def save_continuous_figure(summary: dict[str, Any], out: str | os.PathLike[str],
                           dpi: int = 130) -> list[str]:
    """Write :func:`continuous_excess` as ``fig_continuous_excess.png`` into ``out``.

    Parameters
    ----------
    summary : dict
        :func:`stackopt.intentions.summarize_continuous` output.
    out : path
        An existing folder.
    dpi : int
        Resolution.

    Returns
    -------
    list of str
        The file name written.
    """
    return _write_pngs({CONTINUOUS_FIGURE: continuous_excess(summary)}, out, dpi)


def _write_pngs(figs: dict[str, Figure], out: str | os.PathLike[str], dpi: int) -> list[str]:
    """Write ``figs`` as PNG files into ``out`` (each printed once by its own canvas)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    names = []
    for name, fig in figs.items():
        tmp = Path(out) / f".{name}.tmp.png"
        # Printed by its own Agg canvas, which lays the figure out within its one draw
        # (savefig first draws it without rendering, for the layout, then draws it
        # again): the same pixels; zlib's fastest level writes them in about a third
        # of the time of the default, for files about 6 % larger.
        fig.set_dpi(dpi)
        FigureCanvasAgg(fig).print_png(tmp, pil_kwargs={"compress_level": 1})
        os.replace(tmp, Path(out) / name)  # readers never see a half-written PNG
        names.append(name)
    return names
