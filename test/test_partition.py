"""The hand's partition into agents, built from the real model and config/hand.yaml."""
from __future__ import annotations

import copy
from typing import Any

import mujoco
import numpy as np
import pytest

from magcla_ros.core.env.hand import (AGENT_NAMES, build_partition, HandPartition,
                                      partition_from_model)
from magcla_ros.core.env.hand_env import HandEnv
from magcla_ros.core.env.tasks import TASKS
from magcla_ros.core.files.config import ConfigError, load_yaml

EXPECTED_ACTUATORS = {
    'wrist': ('A_WRJ1', 'A_WRJ0'),
    'thumb': ('A_THJ4', 'A_THJ3', 'A_THJ2', 'A_THJ1', 'A_THJ0'),
    'index': ('A_FFJ3', 'A_FFJ2', 'A_FFJ1'),
    'middle': ('A_MFJ3', 'A_MFJ2', 'A_MFJ1'),
    'ring': ('A_RFJ3', 'A_RFJ2', 'A_RFJ1'),
    'little': ('A_LFJ4', 'A_LFJ3', 'A_LFJ2', 'A_LFJ1'),
}
# Sec. III.B of the paper: the wrist observes every finger, each finger its adjacent fingers.
EXPECTED_NEIGHBOURS = {
    'wrist': ('thumb', 'index', 'middle', 'ring', 'little'),
    'thumb': ('index',),
    'index': ('thumb', 'middle'),
    'middle': ('index', 'ring'),
    'ring': ('middle', 'little'),
    'little': ('ring',),
}


@pytest.fixture(scope='module')
def model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_path(str(TASKS['block'].model_path))


@pytest.fixture(scope='module')
def partition(model: mujoco.MjModel) -> HandPartition:
    return partition_from_model(model)


def model_actuator_names(model: mujoco.MjModel) -> list[str]:
    return [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, i) for i in range(model.nu)]


def test_agents_are_a_disjoint_cover_of_the_actuators(partition: HandPartition) -> None:
    assert partition.n_actuators == 20
    assert partition.agents == AGENT_NAMES
    indices = np.concatenate([partition.actuators_of(a) for a in partition.agents])
    assert len(indices) == len(set(indices.tolist())) == 20
    assert np.array_equal(np.sort(indices), np.arange(20))


@pytest.mark.parametrize('agent', AGENT_NAMES)
def test_agent_actuators(partition: HandPartition, model: mujoco.MjModel, agent: str) -> None:
    assert partition.actuator_names_of(agent) == EXPECTED_ACTUATORS[agent]
    assert partition.action_size(agent) == len(EXPECTED_ACTUATORS[agent])
    names = model_actuator_names(model)
    for index, name in zip(partition.actuators_of(agent), EXPECTED_ACTUATORS[agent]):
        assert names[index] == f'robot0:{name}'


def test_neighbour_graph_is_hand_yaml(partition: HandPartition) -> None:
    config = load_yaml('hand.yaml')
    assert {a: tuple(n) for a, n in config['neighbours'].items()} == EXPECTED_NEIGHBOURS
    assert dict(partition.neighbours) == EXPECTED_NEIGHBOURS
    assert partition.observed_agents('ring') == ('ring', 'middle', 'little')
    assert partition.observed_agents('ring', with_neighbours=False) == ('ring',)
    assert np.array_equal(partition.observed_actuators('wrist'), np.arange(20))
    thumb_and_index = np.sort(np.concatenate(
        [partition.actuators_of('thumb'), partition.actuators_of('index')]))
    assert np.array_equal(partition.observed_actuators('thumb'), thumb_and_index)


def test_hand_env_uses_the_model_partition(partition: HandPartition) -> None:
    env = HandEnv('egg')
    assert env.partition.actuator_names == partition.actuator_names
    for agent in AGENT_NAMES:
        assert np.array_equal(env.partition.actuators_of(agent), partition.actuators_of(agent))


@pytest.mark.parametrize('faults', [{'index'}, {'thumb', 'little'}, {'wrist'}, set(AGENT_NAMES)])
def test_apply_faults_overrides_only_faulty_agents(partition: HandPartition,
                                                   faults: set[str]) -> None:
    rng = np.random.default_rng(1)
    actions = rng.uniform(-1.0, 1.0, size=(5, 20))
    original = actions.copy()
    out = partition.apply_faults(actions, faults)
    assert np.array_equal(actions, original), 'the input must not change'
    faulty = partition.fault_mask(faults)
    assert faulty.sum() == sum(len(EXPECTED_ACTUATORS[a]) for a in faults)
    assert np.array_equal(out[:, faulty], np.broadcast_to(partition.open_action[faulty],
                                                          (5, int(faulty.sum()))))
    assert np.array_equal(out[:, ~faulty], actions[:, ~faulty])
    assert np.array_equal(partition.apply_faults(actions, ()), actions)
    with pytest.raises(ValueError, match='20 entries'):
        partition.apply_faults(actions[:, :19], faults)


@pytest.mark.parametrize('agent', AGENT_NAMES)
def test_open_pose_commands_zero_clipped_into_ctrlrange(agent: str) -> None:
    """A faulty agent's position targets are 0 rad clipped into ctrlrange, seen in data.ctrl."""
    env = HandEnv('block', seed=0)
    env.reset()
    rng = np.random.default_rng(2)
    action = env.partition.apply_faults(rng.uniform(-1.0, 1.0, 20), {agent})
    env.step(action)
    low, high = env.model.actuator_ctrlrange[:, 0], env.model.actuator_ctrlrange[:, 1]
    faulty = env.partition.actuators_of(agent)
    np.testing.assert_allclose(env.data.ctrl[faulty], np.clip(0.0, low, high)[faulty],
                               rtol=0, atol=1e-12)
    healthy = np.setdiff1d(np.arange(20), faulty)
    expected = np.clip(env.ctrl_center + action * env.ctrl_half_range, low, high)
    assert np.array_equal(env.data.ctrl[healthy], expected[healthy])


@pytest.mark.parametrize('spec, expected', [
    ('none', set()),
    ('', set()),
    ('  NONE ', set()),
    ('index', {'index'}),
    (' Index , THUMB ', {'index', 'thumb'}),
    ('ring,ring,', {'ring'}),
    (['Little', ' wrist'], {'little', 'wrist'}),
    ([], set()),
])
def test_parse_faults(partition: HandPartition, spec: Any, expected: set[str]) -> None:
    assert partition.parse_faults(spec) == frozenset(expected)


@pytest.mark.parametrize('spec', ['pinky', 'index,pinky', ['thumb', 'toe']])
def test_parse_faults_unknown_names_raise(partition: HandPartition, spec: Any) -> None:
    with pytest.raises(ValueError, match='unknown finger'):
        partition.parse_faults(spec)
    with pytest.raises(ValueError, match='unknown finger/agent'):
        partition.actuators_of('pinky')


def hand_config() -> dict[str, Any]:
    return copy.deepcopy(load_yaml('hand.yaml'))


def build(model: mujoco.MjModel, config: dict[str, Any]) -> HandPartition:
    return build_partition(model_actuator_names(model), np.array(model.actuator_ctrlrange), config)


def test_build_partition_from_dict_config(model: mujoco.MjModel) -> None:
    built = build(model, hand_config())
    assert built.agents == AGENT_NAMES
    assert np.array_equal(built.open_action, partition_from_model(model).open_action)


def test_overlapping_agents_raise_config_error(model: mujoco.MjModel) -> None:
    config = hand_config()
    config['agents']['thumb'] = [*config['agents']['thumb'], 'A_FFJ3']
    with pytest.raises(ConfigError, match=r"agents\.index.*'A_FFJ3'.*'thumb'"):
        build(model, config)


def test_missing_actuator_raises_config_error(model: mujoco.MjModel) -> None:
    config = hand_config()
    config['agents']['little'] = ['A_LFJ4', 'A_LFJ3', 'A_LFJ2']
    with pytest.raises(ConfigError, match=r"hand\.yaml: agents:.*A_LFJ1"):
        build(model, config)


def test_unknown_actuator_raises_config_error(model: mujoco.MjModel) -> None:
    config = hand_config()
    config['agents']['ring'] = ['A_RFJ3', 'A_RFJ2', 'A_RFJ9']
    with pytest.raises(ConfigError, match=r"agents\.ring.*'A_RFJ9'"):
        build(model, config)


def test_unknown_neighbour_raises_config_error(model: mujoco.MjModel) -> None:
    config = hand_config()
    config['neighbours']['index'] = ['thumb', 'pinky']
    with pytest.raises(ConfigError, match=r"neighbours\.index.*'pinky'"):
        build(model, config)
    config = hand_config()
    config['neighbours']['pinky'] = ['ring']
    with pytest.raises(ConfigError, match=r'neighbours:.*pinky'):
        build(model, config)


def test_single_agent_view(partition: HandPartition) -> None:
    single = partition.single_agent()
    assert single.agents == ('all',)
    assert np.array_equal(single.actuators_of('all'), np.arange(20))
    assert np.array_equal(single.open_action, partition.open_action)
