"""The former module and function names still import, warning with the new place."""

from __future__ import annotations

import importlib
import sys

import pytest

from stackopt import _moved


@pytest.mark.parametrize("old", sorted(_moved.MOVED))
def test_a_former_module_forwards_to_its_new_place(old: str) -> None:
    sys.modules.pop(old, None)
    with pytest.warns(DeprecationWarning, match=old.replace(".", r"\.") + " is now"):
        module = importlib.import_module(old)
    new = importlib.import_module(_moved.MOVED[old][0])
    public = [n for n in getattr(new, "__all__", dir(new)) if not n.startswith("_")]
    assert public, f"{new.__name__} defines no public name"
    assert getattr(module, public[0]) is getattr(new, public[0])
    with pytest.raises(AttributeError, match="no attribute 'not_a_name'"):
        module.not_a_name  # noqa: B018


@pytest.mark.parametrize(("module", "name"), sorted(
    (m, n) for m, names in _moved.MOVED_NAMES.items() for n in names))
def test_a_former_function_name_forwards(module: str, name: str) -> None:
    old = importlib.import_module(module)
    with pytest.warns(DeprecationWarning, match=f"{module}.{name} is now"):
        moved = getattr(old, name)
    assert moved is getattr(importlib.import_module(_moved.MOVED_NAMES[module][name]), name)


def test_a_name_that_never_was_there_is_an_attribute_error() -> None:
    import stackopt.sweep

    with pytest.raises(AttributeError, match="has no attribute 'reproduced'"):
        stackopt.sweep.reproduced  # noqa: B018
