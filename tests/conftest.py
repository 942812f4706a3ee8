"""Markers and skips: a test is skipped only when its optional package is missing."""

from __future__ import annotations

import importlib.util

import pytest

_NEEDS = {
    "casadi": ("casadi",),
    "qp": ("cvxpy", "clarabel"),
    "dask": ("dask", "distributed"),
    "plot": ("matplotlib",),
}


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        for marker, modules in _NEEDS.items():
            if marker in item.keywords:
                missing = [m for m in modules if importlib.util.find_spec(m) is None]
                if missing:
                    item.add_marker(pytest.mark.skip(
                        reason=f"optional package missing: {', '.join(missing)} "
                               f"(pip install 'stackopt[{marker}]')"))
