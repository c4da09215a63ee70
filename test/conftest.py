"""Fixtures shared by several test files."""

import importlib.util
import pathlib
import sys
from types import ModuleType
from typing import Callable, Iterator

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


@pytest.fixture(scope='session', autouse=True)
def no_abandoned_shared_memory() -> Iterator[None]:
    """Remove the Fast DDS files that nodes killed by the tests left in /dev/shm.

    Graphs started by the Launcher clean up after their killed nodes themselves; this is for
    the nodes tests start and kill -9 on their own (recorder_node, the supervision tests).
    """
    from magcla_ros.launcher import remove_abandoned_shm, shm_file_names

    before = shm_file_names()
    yield
    remove_abandoned_shm(before)
