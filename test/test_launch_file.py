"""launch/magcla.launch.py without ROS 2 launch: its nodes, parameters and priorities.

There is no launch or launch_ros wheel here, so the file's own logic (which nodes, with which
graph.yaml parameters, which under ``chrt -f``) is run against small stand-ins that record what
it builds. What launch itself does with them is launch's business.
"""
from __future__ import annotations

import importlib.util
import pathlib
import sys
import types
from typing import Any

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
FINGERS = ('wrist', 'thumb', 'index', 'middle', 'ring', 'little')


class Recorded:
    """A launch action: the keyword arguments it was built with."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.args, self.kwargs = args, kwargs


class LaunchConfiguration:
    """``LaunchConfiguration(name).perform(context)``: the context is a plain dict here."""

    def __init__(self, name: str) -> None:
        self.name = name

    def perform(self, context: dict[str, str]) -> str:
        return context[self.name]


@pytest.fixture
def launch_file(monkeypatch: pytest.MonkeyPatch) -> types.ModuleType:
    kinds = {'launch': {'LaunchDescription': type('LaunchDescription', (Recorded,), {})},
             'launch.actions': {name: type(name, (Recorded,), {}) for name in (
                 'DeclareLaunchArgument', 'EmitEvent', 'LogInfo', 'OpaqueFunction',
                 'RegisterEventHandler')},
             'launch.event_handlers': {'OnProcessExit': type('OnProcessExit', (Recorded,), {})},
             'launch.events': {'Shutdown': type('Shutdown', (Recorded,), {})},
             'launch.substitutions': {'LaunchConfiguration': LaunchConfiguration},
             'launch_ros': {},
             'launch_ros.actions': {'Node': type('Node', (Recorded,), {})},
             'ament_index_python.packages': {
                 # The checkout is laid out as the installed share folder (config/graph.yaml).
                 'get_package_share_directory': lambda package: str(ROOT)}}
    for name, members in kinds.items():
        module = types.ModuleType(name)
        module.__dict__.update(members)
        monkeypatch.setitem(sys.modules, name, module)
    spec = importlib.util.spec_from_file_location('magcla_launch_file',
                                                  ROOT / 'launch' / 'magcla.launch.py')
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def nodes(launch_file: types.ModuleType, **values: str) -> list[Recorded]:
    context = {name: default for name, (default, _) in launch_file.ARGUMENTS.items()}
    context.update(values)
    return launch_file._nodes(context)


def by_name(actions: list[Recorded]) -> dict[str, Recorded]:
    return {a.kwargs['name']: a for a in actions if type(a).__name__ == 'Node'}


def test_the_launch_file_starts_the_graph_of_magcla_launch(launch_file: types.ModuleType) -> None:
    actions = nodes(launch_file, episodes='3', faults='thumb')
    named = by_name(actions)
    assert set(named) == {'sim_node', 'fault_node', 'recorder_node',
                          *(f'agent_{finger}' for finger in FINGERS)}
    assert {n.kwargs['executable'] for n in named.values()} == {
        'sim_node', 'fault_node', 'recorder_node', 'agent_node'}
    sim = named['sim_node'].kwargs['parameters'][0]
    assert sim['episodes'] == 3 and sim['task'] == 'block'
    assert sim['agents'] == ','.join(FINGERS)
    assert named['fault_node'].kwargs['parameters'][0]['faults'] == 'thumb'
    seeds = [named[f'agent_{f}'].kwargs['parameters'][0]['seed'] for f in FINGERS]
    assert seeds == sorted(seeds) and len(set(seeds)) == 6  # one stream per agent
    agent = named['agent_thumb'].kwargs['parameters'][0]
    assert agent['finger'] == 'thumb' and pathlib.Path(agent['model'], 'manifest.json').exists()
    # graph.yaml's fifo_priority is 0: nothing under chrt, no warning.
    assert all(n.kwargs['prefix'] is None for n in named.values() if 'prefix' in n.kwargs)
    assert not [a for a in actions if type(a).__name__ == 'LogInfo']
    # The simulator's exit shuts the launch down.
    handler = next(a for a in actions if type(a).__name__ == 'RegisterEventHandler')
    assert handler.args[0].kwargs['target_action'] is named['sim_node']
    assert 'recorder_node' not in by_name(nodes(launch_file, record='false'))
    assert 'camera_node' in by_name(nodes(launch_file, camera='true'))


@pytest.mark.parametrize('cores, warned', [(2, True), (8, False)])
def test_fifo_priority_prefixes_the_step_path_and_warns_without_a_core_each(
        launch_file: types.ModuleType, monkeypatch: pytest.MonkeyPatch, cores: int,
        warned: bool) -> None:
    monkeypatch.setattr(launch_file.os, 'sched_getaffinity', lambda pid: set(range(cores)))
    actions = nodes(launch_file, fifo_priority='40')
    prefixes = {name: n.kwargs.get('prefix') for name, n in by_name(actions).items()}
    assert prefixes == {'sim_node': 'chrt -f 40', 'fault_node': None, 'recorder_node': None,
                        **{f'agent_{f}': 'chrt -f 40' for f in FINGERS}}
    logs = [a.kwargs['msg'] for a in actions if type(a).__name__ == 'LogInfo']
    if warned:
        assert len(logs) == 1 and '7 processes under SCHED_FIFO' in logs[0], logs
        assert f'on {cores} cores' in logs[0]
    else:
        assert logs == []
