"""The figures of the paper's Sec. V (Figs. 2-6) from a sweep summary (matplotlib, lazily).

Every function takes the summary of :func:`stackopt.metrics.summarize` (the content
of summary.json) and returns a :class:`matplotlib.figure.Figure` built without
pyplot, so no GUI backend is touched; :func:`save_figures` writes them all as PNG.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # matplotlib is the optional "plot" extra: imported only when drawing
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

_TITLES = {"open_loop": "OL", "feedback": "FB"}
_NAMES = {"T": "tracking (T)", "I": "indifferent (I)", "A": "avoiding (A)",
          "Ad": "adaptive (Ad)"}
#: One colour per policy, the same in every figure.
_COLORS = {"T": "#1f77b4", "I": "#2ca02c", "A": "#d62728", "Ad": "#9467bd"}


def _figure(width: float, height: float) -> Figure:
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height), layout="constrained")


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
