"""Markers and skips: a test is skipped only when its optional package is missing.

``make test`` sets ``STACKOPT_REQUIRE_ALL=1``: there every optional package must
be installed, and a missing one fails the run instead of skipping tests.
"""

from __future__ import annotations

import importlib.util
import os

import pytest
from hypothesis import settings

# CI and `make test` run the property tests derandomized: the same examples every
# run, so a green run is reproducible (HYPOTHESIS_PROFILE=dev draws new ones).
settings.register_profile("ci", derandomize=True, deadline=None)
settings.register_profile("dev", deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

_NEEDS = {
    "casadi": ("casadi",),
    "qp": ("cvxpy", "clarabel"),
    "global": ("pyscipopt", "casadi"),
    "dask": ("dask", "distributed"),
    "plot": ("matplotlib", "jupytext", "nbclient"),
}


def pytest_configure(config: pytest.Config) -> None:
    if os.environ.get("STACKOPT_REQUIRE_ALL") == "1":
        missing = sorted({m for mods in _NEEDS.values() for m in mods
                          if importlib.util.find_spec(m) is None})
        if missing:
            raise pytest.UsageError(
                f"STACKOPT_REQUIRE_ALL=1 but optional packages are missing: {', '.join(missing)}")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        for marker, modules in _NEEDS.items():
            if marker in item.keywords:
                missing = [m for m in modules if importlib.util.find_spec(m) is None]
                if missing:
                    item.add_marker(pytest.mark.skip(
                        reason=f"optional package missing: {', '.join(missing)} "
                               f"(pip install 'stackopt[{marker}]')"))
