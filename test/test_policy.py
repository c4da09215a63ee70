"""Exported policies: round trip against the learner, and every refusal of a bad model."""
import json
import pathlib
import pickle
import shutil

import numpy as np
import pytest
import torch
from safetensors.numpy import save_file

from magcla_ros.core.env.hand_env import HandEnv
from magcla_ros.core.learning.layout import ObservationLayout
from magcla_ros.core.learning.learner import MultiAgentDDPG
from magcla_ros.core.learning.policy import (
    export_policy,
    load_agent_policy,
    load_policy,
    MANIFEST_FILE,
    NORMALIZER_FILE,
    PolicyError,
)
from magcla_ros.core.learning.replay import EpisodeBatch
from magcla_ros.core.learning.train_config import load_train_config


@pytest.fixture(scope='module')
def partition():
    return HandEnv('block').partition


def make_learner(partition, algo: str, seed: int = 0, fault_input: bool = False
                 ) -> MultiAgentDDPG:
    config = load_train_config('smoke', {'algo': algo, 'seed': seed, 'hidden_sizes': [32, 24],
                                         'fault_input': fault_input})
    learner = MultiAgentDDPG(ObservationLayout(partition, algo, 61, 7, fault_input=fault_input),
                             config)
    # Non-trivial normalizer statistics, so the exported normalization is really exercised.
    rng = np.random.default_rng(seed)
    episodes = EpisodeBatch(rng.normal(2.0, 3.0, (4, 11, 61)), rng.normal(0.5, 1.0, (4, 11, 7)),
                            rng.normal(0.5, 1.0, (4, 10, 7)), rng.uniform(-1, 1, (4, 10, 20)))
    learner.update_normalizers(episodes)
    return learner


def random_inputs(n: int, seed: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return (rng.normal(2.0, 4.0, (n, 61)).astype(np.float32),
            rng.normal(0.0, 1.0, (n, 7)).astype(np.float32),
            rng.uniform(-1, 1, (n, 20)).astype(np.float32))


def export(learner: MultiAgentDDPG, directory: pathlib.Path) -> pathlib.Path:
    return export_policy(learner, directory, {'task': 'block', 'replay': 'sher', 'seed': 0})


@pytest.mark.parametrize('algo', ['magcla', 'maddpg', 'ddpg'])
def test_round_trip_equals_the_learner_for_every_agent(partition, algo: str,
                                                       tmp_path: pathlib.Path) -> None:
    learner = make_learner(partition, algo)
    directory = export(learner, tmp_path / 'model')
    obs, goal, prev = random_inputs(16)
    expected = learner.act(obs, goal, prev, explore=False)
    policy = load_policy(directory)
    np.testing.assert_allclose(policy(obs, goal, prev), expected, atol=2e-6, rtol=0)
    for row in range(3):  # batch of one, as the ROS agent nodes call it
        np.testing.assert_allclose(policy(obs[row], goal[row], prev[row]), expected[row],
                                   atol=2e-6, rtol=0)
    agents = ['all'] if algo == 'ddpg' else list(partition.agents)
    assert [a.agent for a in policy.agents] == agents
    for agent in agents:
        agent_policy = load_agent_policy(directory, agent)
        assert list(agent_policy.actuators) == list(learner.layout.partition.actuators_of(agent))
        assert agent_policy.actuator_names == learner.layout.partition.actuator_names_of(agent)
        np.testing.assert_allclose(agent_policy(obs, goal, prev),
                                   expected[:, agent_policy.actuators], atol=2e-6, rtol=0)


def test_magcla_actor_reads_exactly_its_neighbours_previous_actions(partition,
                                                                    tmp_path: pathlib.Path
                                                                    ) -> None:
    directory = export(make_learner(partition, 'magcla'), tmp_path / 'model')
    thumb = load_agent_policy(directory, 'thumb')
    obs, goal, prev = random_inputs(1)
    base = thumb(obs[0], goal[0], prev[0])
    for agent in partition.agents:
        changed = prev[0].copy()
        changed[partition.actuators_of(agent)] += 0.5
        moved = not np.array_equal(thumb(obs[0], goal[0], changed), base)
        assert moved == (agent in ('thumb', 'index')), agent


def test_same_inputs_give_the_same_bits_whatever_the_batch(partition,
                                                           tmp_path: pathlib.Path) -> None:
    directory = export(make_learner(partition, 'magcla'), tmp_path / 'model')
    policy = load_policy(directory)
    obs, goal, prev = random_inputs(8)
    batch = policy(obs, goal, prev)
    assert batch.dtype == np.float32
    assert np.array_equal(batch, policy(obs, goal, prev))
    for row in range(8):
        assert np.array_equal(policy(obs[row], goal[row], prev[row]), batch[row])
    assert np.array_equal(load_policy(directory)(obs, goal, prev), batch)


def test_manifest_describes_the_model(partition, tmp_path: pathlib.Path) -> None:
    import magcla_ros

    directory = export_policy(make_learner(partition, 'magcla'), tmp_path / 'model',
                              {'task': 'block', 'replay': 'her', 'seed': 3,
                               'validation_success': 0.5, 'training': {'epochs': 2}})
    manifest = json.loads((directory / MANIFEST_FILE).read_text())
    assert manifest['format_version'] == 1
    assert manifest['package_version'] == magcla_ros.__version__
    assert (manifest['task'], manifest['algo'], manifest['replay'], manifest['seed']) == (
        'block', 'magcla', 'her', 3)
    assert manifest['agents'] == list(partition.agents)
    assert manifest['actuators']['thumb'] == list(partition.actuator_names_of('thumb'))
    assert manifest['neighbours']['thumb'] == ['index']
    assert manifest['layout']['agents']['wrist']['actor_input_dim'] == 61 + 7 + 20
    assert manifest['training'] == {'epochs': 2} and manifest['validation_success'] == 0.5
    assert sorted(p.name for p in directory.iterdir()) == sorted(
        [MANIFEST_FILE, NORMALIZER_FILE] + [f'{a}.safetensors' for a in partition.agents])


def test_export_replaces_a_model_atomically(partition, tmp_path: pathlib.Path) -> None:
    directory = tmp_path / 'model'
    export(make_learner(partition, 'maddpg', seed=0), directory)
    export(make_learner(partition, 'maddpg', seed=1), directory)
    obs, goal, prev = random_inputs(2)
    expected = make_learner(partition, 'maddpg', seed=1).act(obs, goal, prev, explore=False)
    np.testing.assert_allclose(load_policy(directory)(obs, goal, prev), expected, atol=2e-6)
    assert [p.name for p in tmp_path.iterdir()] == ['model']  # no staging or retired folders


def test_agent_policy_loads_only_its_own_file(partition, tmp_path: pathlib.Path) -> None:
    directory = export(make_learner(partition, 'magcla'), tmp_path / 'model')
    (directory / 'wrist.safetensors').unlink()
    assert load_agent_policy(directory, 'thumb').action_size == 5
    with pytest.raises(PolicyError, match='wrist.safetensors'):
        load_policy(directory)
    with pytest.raises(PolicyError, match="no agent 'pinky'"):
        load_agent_policy(directory, 'pinky')


@pytest.fixture
def model(partition, tmp_path: pathlib.Path) -> pathlib.Path:
    return export(make_learner(partition, 'magcla'), tmp_path / 'model')


def edit_manifest(directory: pathlib.Path, **changes: object) -> None:
    manifest = json.loads((directory / MANIFEST_FILE).read_text())
    manifest.update(changes)
    (directory / MANIFEST_FILE).write_text(json.dumps(manifest))


def test_missing_folder_and_manifest_are_refused(model: pathlib.Path) -> None:
    with pytest.raises(PolicyError, match='no such model folder'):
        load_policy(model.parent / 'nothing')
    (model / MANIFEST_FILE).unlink()
    with pytest.raises(PolicyError, match='missing manifest.json'):
        load_agent_policy(model, 'thumb')


def test_missing_normalizer_is_refused(model: pathlib.Path) -> None:
    (model / NORMALIZER_FILE).unlink()
    with pytest.raises(PolicyError, match='normalizer.safetensors'):
        load_agent_policy(model, 'thumb')


@pytest.mark.parametrize('text, message', [
    ('{not json', 'cannot parse'),
    ('[1, 2]', 'not a JSON object'),
])
def test_unparsable_manifest_is_refused(model: pathlib.Path, text: str, message: str) -> None:
    (model / MANIFEST_FILE).write_text(text)
    with pytest.raises(PolicyError, match=message):
        load_policy(model)


def test_unknown_format_version_and_missing_fields_are_refused(model: pathlib.Path) -> None:
    edit_manifest(model, format_version=99)
    with pytest.raises(PolicyError, match='format_version 99'):
        load_policy(model)
    edit_manifest(model, format_version=1, task=None)
    with pytest.raises(PolicyError, match="'task'"):
        load_policy(model)


@pytest.mark.parametrize('expect, message', [
    ({'task': 'egg'}, "model task is 'block', expected 'egg'"),
    ({'agents': ['wrist', 'thumb']}, 'model agents is'),
    ({'neighbours': {'thumb': ['little']}}, 'model neighbours is'),
    ({'algo': 'ddpg'}, "model algo is 'magcla', expected 'ddpg'"),
    ({'colour': 'red'}, "cannot expect 'colour'"),
])
def test_mismatched_expectations_are_refused(model: pathlib.Path, expect: dict,
                                             message: str) -> None:
    with pytest.raises(PolicyError, match=message):
        load_agent_policy(model, 'thumb', expect=expect)


def test_matching_expectations_are_accepted(partition, model: pathlib.Path) -> None:
    neighbours = {a: list(reversed(partition.neighbours[a])) for a in partition.agents}
    expect = {'task': 'block', 'agents': list(reversed(partition.agents)),
              'neighbours': neighbours}
    assert load_policy(model, expect=expect).n_actuators == 20


def test_wrong_shapes_and_dtypes_are_refused(model: pathlib.Path) -> None:
    good = model / 'thumb.safetensors'
    shutil.copy(good, model / 'kept')
    # The thumb file replaced by the index actor: 3 outputs where the layout says 5.
    shutil.copy(model / 'index.safetensors', good)
    with pytest.raises(PolicyError, match="shape"):
        load_agent_policy(model, 'thumb')
    save_file({'obs_mean': np.zeros(60, np.float32), 'obs_std': np.ones(61, np.float32),
               'goal_mean': np.zeros(7, np.float32), 'goal_std': np.ones(7, np.float32),
               'clip_obs': np.array(200, np.float32), 'norm_clip': np.array(5, np.float32)},
              str(model / NORMALIZER_FILE))
    shutil.copy(model / 'kept', good)
    with pytest.raises(PolicyError, match="'obs_mean' has shape"):
        load_agent_policy(model, 'thumb')
    save_file({'obs_mean': np.zeros(61, np.float64), 'obs_std': np.ones(61, np.float32),
               'goal_mean': np.zeros(7, np.float32), 'goal_std': np.ones(7, np.float32),
               'clip_obs': np.array(200, np.float32), 'norm_clip': np.array(5, np.float32)},
              str(model / NORMALIZER_FILE))
    with pytest.raises(PolicyError, match='dtype F64'):
        load_agent_policy(model, 'thumb')


def test_a_manifest_layout_that_does_not_fit_the_files_is_refused(model: pathlib.Path) -> None:
    manifest = json.loads((model / MANIFEST_FILE).read_text())
    manifest['actor']['hidden_sizes'] = [32, 25]
    (model / MANIFEST_FILE).write_text(json.dumps(manifest))
    with pytest.raises(PolicyError, match='layer1.weight'):
        load_agent_policy(model, 'index')


class _CreatesAFile:
    """Unpickling this runs ``open(path, 'w')``: the classic pickle payload."""

    def __init__(self, path: str) -> None:
        self.path = path

    def __reduce__(self):
        return (open, (self.path, 'w'))


@pytest.mark.parametrize('victim', ['thumb.safetensors', NORMALIZER_FILE])
def test_a_pickle_payload_is_never_executed(model: pathlib.Path, tmp_path: pathlib.Path,
                                            victim: str) -> None:
    marker = tmp_path / 'pwned'
    payload = pickle.dumps({'layer0.weight': _CreatesAFile(str(marker))})
    pickle.loads(payload)['layer0.weight'].close()  # the payload works when unpickled...
    assert marker.exists()
    marker.unlink()
    (model / victim).write_bytes(payload)
    with pytest.raises(PolicyError, match='not a safetensors file'):
        load_agent_policy(model, 'thumb')
    torch_payload = tmp_path / 'torch.pt'
    torch.save({'layer0.weight': _CreatesAFile(str(marker))}, torch_payload)
    shutil.copy(torch_payload, model / victim)
    with pytest.raises(PolicyError, match='not a safetensors file'):
        load_agent_policy(model, 'thumb')
    assert not marker.exists()  # ... but loading a model never unpickles it


def test_bad_inputs_are_refused(model: pathlib.Path) -> None:
    thumb = load_agent_policy(model, 'thumb')
    obs, goal, prev = random_inputs(1)
    with pytest.raises(ValueError, match='prev_actions must have 20'):
        thumb(obs[0], goal[0], prev[0, :19])
    with pytest.raises(ValueError, match='batch sizes differ'):
        thumb(obs, goal, np.zeros((2, 20), np.float32))


# --------------------------------------------------------------------------------------------
# fault_input: a model that reads the disabled mask


def random_masks(n: int, seed: int = 2) -> np.ndarray:
    masks = np.zeros((n, 6), dtype=np.float32)
    rng = np.random.default_rng(seed)
    masks[np.arange(n), rng.integers(0, 6, n)] = 1.0     # one agent disabled per row
    masks[: n // 4] = 0.0                                # and some healthy rows
    return masks


@pytest.mark.parametrize('algo', ['magcla', 'maddpg', 'ddpg'])
def test_a_fault_input_model_reads_the_mask_as_the_learner_does(
        partition, algo: str, tmp_path: pathlib.Path) -> None:
    learner = make_learner(partition, algo, fault_input=True)
    directory = export(learner, tmp_path / 'model')
    manifest = json.loads((directory / MANIFEST_FILE).read_text())
    assert manifest['fault_input'] is True
    assert manifest['layout']['fault_agents'] == list(partition.agents)
    obs, goal, prev = random_inputs(16)
    masks = random_masks(16)
    policy = load_policy(directory)
    assert policy.fault_input and policy.fault_agents == tuple(partition.agents)
    expected = learner.act(obs, goal, prev, explore=False, disabled=masks)
    np.testing.assert_allclose(policy(obs, goal, prev, masks), expected, atol=2e-6, rtol=0)
    for row in (0, 5, 9):
        np.testing.assert_allclose(policy(obs[row], goal[row], prev[row], masks[row]),
                                   expected[row], atol=2e-6, rtol=0)
    # No mask is the healthy hand, and the mask changes the actions.
    healthy = policy(obs, goal, prev)
    assert np.array_equal(healthy, policy(obs, goal, prev, np.zeros((16, 6))))
    faulted = masks.any(axis=1)
    assert not np.allclose(healthy[faulted], expected[faulted])
    first = policy.agents[0]
    np.testing.assert_allclose(first(obs, goal, prev, masks), expected[:, first.actuators],
                               atol=2e-6, rtol=0)


def test_a_mask_of_the_wrong_width_is_refused_by_the_policy(
        partition, tmp_path: pathlib.Path) -> None:
    directory = export(make_learner(partition, 'magcla', fault_input=True), tmp_path / 'model')
    policy, thumb = load_policy(directory), load_agent_policy(directory, 'thumb')
    obs, goal, prev = random_inputs(4)
    for call in (policy, thumb):
        with pytest.raises(PolicyError, match=r'disabled mask of shape \(4, 5\), expected '
                           r'\(4, 6\).*wrist, thumb'):
            call(obs, goal, prev, np.zeros((4, 5)))
        with pytest.raises(PolicyError, match=r'expected \(6,\)'):
            call(obs[0], goal[0], prev[0], np.zeros((4, 6)))


def test_a_model_from_before_fault_input_loads_and_acts_as_before(
        partition, tmp_path: pathlib.Path) -> None:
    learner = make_learner(partition, 'magcla')
    directory = export(learner, tmp_path / 'model')
    manifest = json.loads((directory / MANIFEST_FILE).read_text())
    assert manifest['fault_input'] is False and 'fault_agents' not in manifest['layout']
    del manifest['fault_input']                # what a model exported before the flag holds
    (directory / MANIFEST_FILE).write_text(json.dumps(manifest))
    policy = load_policy(directory)
    assert not policy.fault_input and policy.fault_agents == ()
    obs, goal, prev = random_inputs(8)
    expected = learner.act(obs, goal, prev, explore=False)
    np.testing.assert_allclose(policy(obs, goal, prev), expected, atol=2e-6, rtol=0)
    # It never saw a mask: one given is ignored.
    assert np.array_equal(policy(obs, goal, prev, random_masks(8)), policy(obs, goal, prev))


def test_a_bad_fault_input_manifest_is_refused(partition, tmp_path: pathlib.Path) -> None:
    directory = export(make_learner(partition, 'magcla', fault_input=True), tmp_path / 'model')
    manifest = json.loads((directory / MANIFEST_FILE).read_text())
    edit_manifest(directory, fault_input='yes')
    with pytest.raises(PolicyError, match="'fault_input' is not true or false"):
        load_policy(directory)
    del manifest['layout']['fault_agents']
    (directory / MANIFEST_FILE).write_text(json.dumps(manifest))
    with pytest.raises(PolicyError, match='needs layout.fault_agents'):
        load_policy(directory)
    # Files exported with the mask columns do not fit a manifest without fault_input.
    manifest['fault_input'] = False
    (directory / MANIFEST_FILE).write_text(json.dumps(manifest))
    with pytest.raises(PolicyError, match='layer0.weight.*shape'):
        load_policy(directory)
