"""Fixtures shared by several test files."""

import importlib.util
import pathlib
import sys
from types import ModuleType
from typing import Callable

import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture
def load_tool() -> Callable[[str], ModuleType]:
    """Return a loader for a script in tools/ (not a package, so not importable by name)."""
    def load(name: str) -> ModuleType:
        spec = importlib.util.spec_from_file_location(name, REPO / 'tools' / f'{name}.py')
        tool = importlib.util.module_from_spec(spec)
        # Dataclasses resolve the module's annotations through sys.modules.
        sys.modules[name] = tool
        spec.loader.exec_module(tool)
        return tool
    return load
