"""The ``stackopt`` command: ``appendix``, ``reproduce`` and ``search``."""

from __future__ import annotations

import argparse
import contextlib
import functools
import os
import sys
import textwrap
import traceback
from collections.abc import Iterator, Sequence
from typing import NoReturn

from .. import __version__
from ..exceptions import StackoptError

DESCRIPTION = """\
Dynamic Stackelberg games with follower-intention (belief) updates.

  stackopt appendix                        the paper's App. B and C, re-computed
  stackopt reproduce --out results         the Monte Carlo study of Sec. V
  stackopt reproduce --problem collision_unicycle --out res
                                           the same study on a nonlinear game
  stackopt search appendix_b --info open_loop --tau 3
                                           beliefs (b1, b2) that beat the true BR

Run 'stackopt COMMAND --help' for the options of a command.
Errors print one line 'stackopt COMMAND: error: ...' and exit with code 2."""


class _Parser(argparse.ArgumentParser):
    """An argparse parser whose usage errors are one line, like stackopt's own errors."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


class _Formatter(argparse.RawDescriptionHelpFormatter):
    """Keep the descriptions' line breaks (the command table above), wrap option help."""

    def __init__(self, prog: str) -> None:
        super().__init__(prog, max_help_position=30)


def appendix_table() -> str:
    """The paper's App. B (OL) and App. C (FB) examples, re-computed, as a text table."""
    from ..problems import get
    from ..simulate import simulate_belief_update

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


def _subcommand(sub: argparse._SubParsersAction[_Parser], name: str, summary: str,
                description: str) -> _Parser:
    return sub.add_parser(name, help=summary, formatter_class=_Formatter,
                          description=f"{summary}.\n\n{textwrap.fill(description, 79)}")


def _add_progress_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--no-progress", action="store_true",
                        help="never show a progress bar (default: a bar on stderr only when "
                             "stderr is a terminal)")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``stackopt`` command."""
    parser = _Parser(prog="stackopt", description=DESCRIPTION, formatter_class=_Formatter)
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    _subcommand(sub, "appendix", "print the paper's App. B and App. C examples as a table",
                "For each example and for the true belief b* and the paper's alternative b', "
                "the leader's cost before the update time tau (J_0:tau-1), after it "
                "(J_tau:T) and in total (J_0:T), re-computed by the LQ backend.")

    rep = _subcommand(
        sub, "reproduce", "reproduce the paper's Monte Carlo study (Sec. V)",
        "Writes runs.csv, problem.json, summary.json, the figures fig2-fig6 (PNG) and "
        "report.md into --out. An interrupted run resumes from the chunks already there; "
        "a folder that holds another configuration is refused, never overwritten. "
        "--problem collision_unicycle runs the same study on the nonlinear unicycle game "
        "(each cell a simulation, open loop through the casadi backend and feedback "
        "through the ilq backend): its defaults, 2 runs at T = 10 with taus 1 2 5 10, "
        "take 5 to 10 seconds of CPU a run (see the user guide); larger runs belong on "
        "--executor dask.")
    rep.add_argument("--out", required=True, metavar="DIR",
                     help="output folder, created if missing (required)")
    rep.add_argument("--problem", default=None, metavar="NAME",
                     help="a problem of stackopt.problems with a study: collision_avoidance "
                          "(the paper's LQ game) or collision_unicycle (default: "
                          "collision_avoidance)")
    rep.add_argument("--runs", type=int, default=None,
                     help="Monte Carlo runs (default: the problem's, 1000 for "
                          "collision_avoidance, 2 for collision_unicycle)")
    rep.add_argument("--horizon", type=int, default=None, metavar="T",
                     help="horizon T (default: the problem's, 20 for collision_avoidance, "
                          "10 for collision_unicycle)")
    rep.add_argument("--seed", type=int, default=0,
                     help="random seed; run r draws from default_rng([seed, r]) (default: 0)")
    rep.add_argument("--executor", default="serial", metavar="{serial,processes,dask}",
                     help="where the chunks run (default: serial)")
    rep.add_argument("--scheduler", default=None, metavar="ADDRESS",
                     help="dask scheduler address (default: a local dask cluster)")
    rep.add_argument("--workers", type=int, default=None, metavar="K",
                     help="worker processes of the processes and dask executors "
                          "(default: the number of CPUs, at most 4 for a local dask cluster)")
    rep.add_argument("--chunk-size", type=int, default=None, metavar="N",
                     help="runs per chunk (default: about 10 chunks, at most 100 runs; "
                          "a resumed folder keeps its own)")
    rep.add_argument("--taus", type=int, nargs="+", default=None, metavar="TAU",
                     help="re-planning periods, each in 1..T (default: the problem's, "
                          "1 2 5 10 20 at T = 20; for another T those below T and T)")
    rep.add_argument("--intentions", default="paper", choices=["paper", "continuous"],
                     help="the TRUE follower: one of the paper's models (paper), or each "
                          "model's weights scaled by a random factor per run (continuous: "
                          "compares the MMAE, the continuous estimator and the oracle; writes "
                          "continuous.csv, continuous.json, fig_continuous_excess.png and "
                          "continuous_report.md; default 5 runs, taus 5 10, about 20 s) "
                          "(default: paper)")
    rep.add_argument("--spread", type=float, default=None, metavar="S",
                     help="with --intentions continuous: the factors are log-uniform in "
                          "[1/S, S] (default: 2)")
    _add_progress_option(rep)

    srch = _subcommand(
        sub, "search", "search belief pairs (b1, b2) that beat the true BR",
        "The leader believes b1 before the update time tau and b2 from tau on; the search "
        "looks for the pair with the lowest true leader cost and prints it with its "
        "certificate (a table, or one JSON object with --json).")
    srch.add_argument("problem", help="a registered problem (appendix_b, appendix_c, "
                                      "collision_avoidance, collision_unicycle) or the path "
                                      "of a .py file that defines problem()")
    srch.add_argument("--info", required=True, choices=["open_loop", "feedback"],
                      help="information structure (required)")
    srch.add_argument("--tau", required=True, type=int,
                      help="update time of the belief, 1..T (required)")
    srch.add_argument("--family", default="diagonal", choices=["finite", "diagonal", "cholesky"],
                      help="beliefs searched: the problem's finite set of models, or "
                           "continuous log-diagonal or Cholesky factors (default: diagonal)")
    srch.add_argument("--seed", type=_nonnegative_int, default=0,
                      help="random seed of the multi-start (default: 0)")
    srch.add_argument("--json", action="store_true",
                      help="print one JSON object instead of the table (default: the table)")
    _add_progress_option(srch)
    return parser


@contextlib.contextmanager
def _progress_bars(enabled: bool) -> Iterator[None]:
    """Turn tqdm bars off for the command unless enabled and stderr is a terminal.

    ``stackopt.search`` draws its bar with ``from tqdm import tqdm`` at call time
    and no switch of its own, so ``tqdm.tqdm`` is swapped for a disabled one while
    the command runs (``TQDM_DISABLE`` would not do: tqdm reads it once, at import).
    """
    try:
        import tqdm
    except ImportError:  # tqdm is the optional "progress" extra: without it no bar at all
        tqdm = None
    if tqdm is None or (enabled and sys.stderr.isatty()):
        yield
        return
    original = tqdm.tqdm
    tqdm.tqdm = functools.partial(original, disable=True)
    try:
        yield
    finally:
        tqdm.tqdm = original


def _raised_in_file(exc: BaseException, path: str) -> bool:
    """Whether ``exc`` was raised by the code of the file ``path`` (or is its syntax error)."""
    target = os.path.realpath(path)
    if isinstance(exc, SyntaxError) and exc.filename:
        return os.path.realpath(exc.filename) == target
    return any(os.path.realpath(frame.f_code.co_filename) == target
               for frame, _ in traceback.walk_tb(exc.__traceback__))


def _run(args: argparse.Namespace) -> None:
    if args.command == "appendix":
        print(appendix_table())
    elif args.command == "reproduce":
        from .reproduce import reproduce_cli

        reproduce_cli(args)
    elif args.command == "search":
        from .search import search_cli

        with _progress_bars(not args.no_progress):
            search_cli(args)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the process exit code.

    Parameters
    ----------
    argv : sequence of str, optional
        The arguments after the program name; default None: ``sys.argv[1:]``.

    Returns
    -------
    int
        0 on success; 2 on any fault, with one line ``stackopt COMMAND: error: ...``
        on stderr: a :class:`~stackopt.StackoptError`, an ``OSError`` while
        writing (the path named), a problem file that does not import; 130 on a
        keyboard interrupt.  Invalid arguments exit through argparse
        (``SystemExit`` with code 2), with one line too.
    """
    args = build_parser().parse_args(argv)
    prefix = f"stackopt {args.command}: "
    try:
        _run(args)
    except StackoptError as exc:
        print(f"{prefix}error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        where = exc.filename if exc.filename is not None else getattr(args, "out", None)
        print(f"{prefix}error: {str(where)!r}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        # only reproduce keeps its finished work (the chunks) to resume from
        hint = "; re-run the same command to resume" if args.command == "reproduce" else ""
        print(f"{prefix}interrupted{hint}", file=sys.stderr)
        return 130
    except Exception as exc:
        # A user's problem file that fails to import is a fault of the input, not of
        # stackopt: report it like one; anything else is a bug and keeps its traceback.
        problem = getattr(args, "problem", None)
        if problem is None or not _raised_in_file(exc, problem):
            raise
        print(f"{prefix}error: problem file {problem} failed: {type(exc).__name__}: "
              f"{' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
