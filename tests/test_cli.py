"""The ``stackopt`` command as a user meets it: help, version, progress bars, one-line errors."""

from __future__ import annotations

import argparse
import io
import subprocess
import sys
from pathlib import Path

import pytest
import tqdm

import stackopt
from stackopt import sweep
from stackopt.cli import build_parser, main
from stackopt.cli import commands as cli
from stackopt.cli import reproduce as study_command

REAL_TQDM = tqdm.tqdm


def subcommands() -> dict[str, argparse.ArgumentParser]:
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return dict(sub.choices)


def test_python_dash_m_runs_the_command() -> None:
    out = subprocess.run([sys.executable, "-m", "stackopt", "--version"], capture_output=True,
                         text=True, check=True)
    assert out.stdout == f"stackopt {stackopt.__version__}\n"


def test_top_level_help_is_plain_text_with_every_command(
        capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        main(["--help"])
    assert exit_.value.code == 0
    text = capsys.readouterr().out
    assert "``" not in text and ":func:" not in text  # no reStructuredText markup
    for name in subcommands():
        assert name in text


@pytest.mark.parametrize("name", ["appendix", "reproduce", "search"])
def test_every_subcommand_and_option_has_help_with_its_default(name: str) -> None:
    parser = subcommands()[name]
    assert parser.description and len(parser.description) > 40
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        assert action.help, f"{name} {action.dest} has no help"
        if action.option_strings:
            assert "default" in action.help or "required" in action.help, (name, action.dest)


@pytest.mark.parametrize("name", ["reproduce", "search"])
def test_commands_with_a_progress_bar_have_no_progress(name: str) -> None:
    assert any("--no-progress" in a.option_strings for a in subcommands()[name]._actions)


@pytest.mark.parametrize("argv", [
    ["search", "appendix_b", "--info", "closed_loop", "--tau", "3"],
    ["search", "appendix_b", "--tau", "3"],
    ["search", "appendix_b", "--info", "open_loop", "--tau", "3", "--seed", "-1"],
    ["reproduce"],
    ["frobnicate"],
    [],
])
def test_usage_errors_are_one_line_exit_2(argv: list[str],
                                          capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and ": error: " in err and err.startswith("stackopt")


def test_search_progress_bar_stays_out_of_a_file(capsys: pytest.CaptureFixture[str]) -> None:
    # under pytest stderr is no terminal: no bar, with or without --no-progress
    assert main(["search", "appendix_b", "--info", "open_loop", "--tau", "3",
                 "--family", "finite"]) == 0
    captured = capsys.readouterr()
    assert captured.err == "" and "best pair" in captured.out
    assert tqdm.tqdm is REAL_TQDM  # restored after the command


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.mark.parametrize("flags, drawn", [([], True), (["--no-progress"], False)])
def test_search_on_a_terminal_draws_a_bar_unless_no_progress(
        flags: list[str], drawn: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    term = Terminal()
    monkeypatch.setattr(sys, "stderr", term)
    assert main(["search", "appendix_b", "--info", "open_loop", "--tau", "3",
                 "--family", "finite", *flags]) == 0
    assert ("search appendix_b" in term.getvalue()) is drawn
    assert tqdm.tqdm is REAL_TQDM


@pytest.mark.parametrize("source, kind", [
    ("x = (\n", "SyntaxError"),
    ("raise ValueError('no such\\nmodel')\n", "ValueError: no such model"),
    ("def problem():\n    return 1 / 0\n", "ZeroDivisionError"),
])
def test_a_broken_problem_file_is_one_line(tmp_path: Path, source: str, kind: str,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.py"
    bad.write_text(source)
    assert main(["search", str(bad), "--info", "open_loop", "--tau", "1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert err.startswith(f"stackopt search: error: problem file {bad} failed: {kind}")


def test_reproduce_under_a_regular_file_is_one_line(tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    # tests run as root, so a folder without write permission is simulated by a path
    # that cannot be a folder
    (tmp_path / "somefile").write_text("")
    out = tmp_path / "somefile" / "sub"
    assert main(["reproduce", "--out", str(out), "--runs", "2"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("stackopt reproduce: error: ")
    assert str(out) in err


def test_reproduce_on_a_full_disk_is_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    def full(path: Path, write: object, **options: object) -> None:
        raise OSError(28, "No space left on device", str(path))

    monkeypatch.setattr(sweep, "atomic_write", full)
    assert main(["reproduce", "--out", str(tmp_path / "o"), "--runs", "2"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert err.startswith(f"stackopt reproduce: error: '{tmp_path / 'o'}")
    assert err.endswith(": No space left on device\n")


def test_an_oserror_without_a_path_names_the_output_folder(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    def full(args: argparse.Namespace) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(study_command, "reproduce_cli", full)
    assert main(["reproduce", "--out", str(tmp_path / "o")]) == 2
    assert capsys.readouterr().err == (f"stackopt reproduce: error: '{tmp_path / 'o'}': "
                                       "No space left on device\n")


def test_a_bug_keeps_its_traceback(monkeypatch: pytest.MonkeyPatch) -> None:
    # only faults of the input are turned into one line; stackopt's own bugs are not hidden
    def broken() -> str:
        raise RuntimeError("bug")

    monkeypatch.setattr(cli, "appendix_table", broken)
    with pytest.raises(RuntimeError, match="bug"):
        main(["appendix"])


def test_an_interrupted_search_says_so_without_a_resume_hint(
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    import stackopt.cli.search as search

    def interrupted(args: argparse.Namespace) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(search, "search_cli", interrupted)
    assert main(["search", "appendix_b", "--info", "open_loop", "--tau", "3"]) == 130
    assert capsys.readouterr().err == "stackopt search: interrupted\n"
