"""Fixtures shared by several test files."""

import importlib.util
import os
import pathlib
import sys
import uuid
from types import ModuleType
from typing import Callable, Iterator

import domains
import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]


def pytest_configure(config: pytest.Config) -> None:
    """Name the session for domains.py (before pytest-xdist starts its workers)."""
    if not hasattr(config, 'workerinput'):  # the main process, not an xdist worker
        os.environ[domains.RUN_VARIABLE] = uuid.uuid4().hex


TIMING_GROUP = 'timing'
"""The xdist group of the tests that measure wall-clock time of graphs (real time, stops).

``make test`` runs the suite on pytest-xdist workers with ``--dist loadgroup``: these tests
run one after the other on one worker, never two such graphs at once.
"""


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Keep each module's tests on one xdist worker (its module fixtures: one graph, one run).

    A test with an ``xdist_group`` of its own (``TIMING_GROUP``) goes with its group instead.
    """
    for item in items:
        if item.get_closest_marker('xdist_group') is None:
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))


def pytest_unconfigure(config: pytest.Config) -> None:
    """Remove the session's domain claims once every worker is done."""
    if not hasattr(config, 'workerinput'):
        domains.claims_file().unlink(missing_ok=True)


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


@pytest.fixture(scope='session')
def model(tmp_path_factory: pytest.TempPathFactory) -> pathlib.Path:
    """An untrained block model (random actors), exported once for the whole session.

    What the graph tests run (the hand moves, so executed actions are a sharp check). Read
    only: a test that changes a model copies it first. test_policy and test_partition have
    a ``model`` fixture of their own. With pytest-xdist the first worker to need it exports it
    into the session's temporary folder, which the workers share; the others wait for it.
    """
    import fcntl

    from test_graph import export_untrained_model

    session = tmp_path_factory.getbasetemp()
    if os.environ.get('PYTEST_XDIST_WORKER'):  # an xdist worker: its folder is in the session's
        session = session.parent
    exported = session / 'untrained-model'
    with open(session / 'untrained-model.lock', 'w') as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # until the file is closed
        if not exported.is_dir():
            export_untrained_model(exported)
    return exported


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
