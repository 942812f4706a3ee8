"""One residual schema: every residual has one kind, the grading and the docs read one table."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from strategies import random_followers_game, random_game
from tolerances import GRADED

import stackopt as so
from stackopt.pipeline.grading import grade
from stackopt.residuals import GROSS_TOL, KINDS, RESIDUALS, SCALINGS, residual_kind

DOCS = Path(__file__).resolve().parents[1] / "docs" / "user_guide" / "backends.md"


def test_every_residual_has_one_of_the_kinds() -> None:
    assert {row.kind for row in RESIDUALS.values()} <= set(KINDS)
    assert all(row.meaning for row in RESIDUALS.values())


def test_every_residual_has_one_of_the_scalings() -> None:
    assert {row.scaling for row in RESIDUALS.values()} <= set(SCALINGS)


def test_the_guide_lists_exactly_the_table() -> None:
    text = DOCS.read_text()
    table = text[text.index("| residual | kind |"):]
    table = table[:table.index("\n\n")]
    listed: dict[str, tuple[str, str]] = {}
    for row in table.splitlines()[2:]:
        names, kind, scaling, _ = (cell.strip() for cell in row.strip("|").split("|"))
        for name in re.findall(r"`([a-z_]+)`", names):
            listed[name] = (kind, scaling)
    assert listed == {name: (row.kind, row.scaling) for name, row in RESIDUALS.items()}


@pytest.mark.parametrize("name,kind", [
    ("follower_feasibility", "feasibility"), ("follower[1]_feasibility", "feasibility"),
    ("belief[0]_stationarity", "stationarity"), ("follower[12]_value", "stationarity"),
    ("leader_realized_feasibility", "outcome"), ("dynamics", "dynamics")])
def test_indexed_names_have_the_kind_of_their_base(name: str, kind: str) -> None:
    assert residual_kind(name) == kind


def test_an_undocumented_residual_is_refused() -> None:
    with pytest.raises(KeyError):
        residual_kind("follower_happiness")


@pytest.mark.parametrize("name,status", [
    ("follower_feasibility", so.Status.INFEASIBLE),
    ("follower[1]_feasibility", so.Status.INFEASIBLE),  # was solver_error
    ("follower[1]_stationarity", so.Status.SOLVER_ERROR),
    ("leader_realized_feasibility", so.Status.OPTIMAL_INACCURATE),
    ("dynamics", so.Status.SOLVER_ERROR)])
def test_a_gross_residual_is_graded_by_its_kind(name: str, status: so.Status) -> None:
    assert grade({"dynamics": 0.0, name: 10 * GROSS_TOL}, 1e-7)[0] is status


def test_every_residual_a_solve_reports_is_in_the_table() -> None:
    game, beliefs, x0 = random_followers_game(3, 3, 2, 6, 1.5)
    results = [so.solve(game, x0, backend=b, belief=beliefs) for b in ("lq", "casadi", "qp")]
    results.append(so.solve(game, x0, "feedback", belief=beliefs))
    single, _, x0 = random_game(4, 3, 1, 2, 8, 3.5)
    for info in ("open_loop", "feedback"):
        results.append(so.solve(single, x0, info))
    for res in results:
        assert res.status.ok and res.residuals
        for name in res.residuals:
            assert residual_kind(name) in KINDS
            assert np.isfinite(res.residuals[name])
            if res.status is so.Status.OPTIMAL:
                assert res.residuals[name] <= GRADED[re.sub(r"\[\d+\]", "", name)], name
