"""The ``stackopt`` command: ``reproduce``, ``search`` and ``appendix``."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from .exceptions import StackoptError


def appendix_table() -> str:
    """The paper's App. B (OL) and App. C (FB) examples, re-computed, as a text table."""
    from .problems import get
    from .simulate import simulate_belief_update

    lines = [f"{'example':<12} {'info':<10} {'belief':<8} {'J_0:tau-1':>12} {'J_tau:T':>12} "
             f"{'J_0:T':>12}"]
    for name in ("appendix_b", "appendix_c"):
        prob = get(name)
        for label, belief in (("b*", None), ("b'", prob.alternative)):
            sim = simulate_belief_update(prob.game, prob.x0, prob.info, belief, belief, prob.tau)
            first = prob.game.leader.segment(sim.x, sim.u_leader, 0, prob.tau)
            rest = prob.game.leader.segment(sim.x, sim.u_leader, prob.tau)
            lines.append(f"{name:<12} {prob.info:<10} {label:<8} {first:>12.3f} {rest:>12.3f} "
                         f"{sim.leader_cost:>12.3f}")
    return "\n".join(lines)


def _nonnegative_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0, got {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``stackopt`` command."""
    parser = argparse.ArgumentParser(prog="stackopt", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    sub.add_parser("appendix", help="print the paper's App. B and App. C examples as a table")

    rep = sub.add_parser("reproduce", help="reproduce the paper's Monte Carlo study (Sec. V)")
    rep.add_argument("--out", required=True, help="output folder")
    rep.add_argument("--runs", type=int, default=1000, help="Monte Carlo runs (default 1000)")
    rep.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    rep.add_argument("--executor", default="serial",
                     help="serial | processes | dask (default serial)")
    rep.add_argument("--scheduler", default=None,
                     help="dask scheduler address (default: a LocalCluster)")
    rep.add_argument("--workers", type=int, default=None, help="worker processes")
    rep.add_argument("--chunk-size", type=int, default=None,
                     help="runs per chunk (default: about 10 chunks, at most 100 runs; "
                          "a resumed folder keeps its own)")
    rep.add_argument("--taus", type=int, nargs="+", default=None,
                     help="re-planning periods, each in 1..T (default 1 2 5 10 20)")
    rep.add_argument("--no-progress", action="store_true", help="no progress bar")

    srch = sub.add_parser("search", help="search belief pairs (b1, b2) that beat the true BR")
    srch.add_argument("problem", help="registered problem name or path to a .py file")
    srch.add_argument("--info", required=True, choices=["open_loop", "feedback"])
    srch.add_argument("--tau", required=True, type=int, help="update time, 1..T")
    srch.add_argument("--family", default="diagonal", choices=["finite", "diagonal", "cholesky"])
    srch.add_argument("--seed", type=_nonnegative_int, default=0,
                      help="random seed of the multi-start (default 0)")
    srch.add_argument("--json", action="store_true", help="print one JSON object")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the process exit code.

    Parameters
    ----------
    argv : sequence of str, optional
        The arguments after the program name; default None: ``sys.argv[1:]``.

    Returns
    -------
    int
        0 on success, 2 when stackopt raised a :class:`~stackopt.StackoptError`
        (its message is printed to stderr), 130 on a keyboard interrupt.
        Invalid arguments exit through argparse (``SystemExit`` with code 2).
    """
    args = build_parser().parse_args(argv)
    try:
        if args.command == "appendix":
            print(appendix_table())
        elif args.command == "reproduce":
            from .sweep import reproduce_cli

            reproduce_cli(args)
        elif args.command == "search":
            from .search import search_cli

            search_cli(args)
    except StackoptError as exc:
        print(f"stackopt {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"stackopt {args.command}: interrupted; re-run the same command to resume",
              file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
