"""Bags -> training episodes: exactly what the env produced; damaged bags are reported.

Bags are synthesized with our writer from HandEnv rollouts, message by message as sim_node
publishes them (``conversions`` builds the messages, rclpy serializes them), so the reader
must give back the env's own observations, goals and executed actions, bit for bit (float32).
"""
from __future__ import annotations

import dataclasses
import pathlib
from typing import Callable

import numpy as np
import pytest

from magcla_ros.bag.episodes import (
    episode_batch, file_fingerprint, read_bag, read_episodes)
from magcla_ros.bag.writer import BagWriter, qos_dict
from magcla_ros.core.env.hand import AGENT_NAMES

FINGERS = AGENT_NAMES


@dataclasses.dataclass
class Rollout:
    """One HandEnv episode as the trainer would store it (float64 here)."""

    seed: int
    obs: np.ndarray        # (101, 61)
    achieved: np.ndarray   # (101, 7)
    goal: np.ndarray       # (7,)
    actions: np.ndarray    # (100, 20) executed, float32 values
    faults: list[frozenset[str]]  # per state step 0..100


def rollout(env, seed: int, fault_from: int | None = None, fault: str = 'thumb') -> Rollout:
    rng = np.random.default_rng(seed)
    obs = env.reset(seed)
    observations, achieved = [obs['observation']], [obs['achieved_goal']]
    actions, faults = [], []
    for step in range(100):
        active = frozenset({fault}) if fault_from is not None and step >= fault_from \
            else frozenset()
        faults.append(active)
        action = rng.uniform(-1, 1, 20)
        executed = env.partition.apply_faults(action, active).astype(np.float32)
        obs, *_ = env.step(executed)
        observations.append(obs['observation'])
        achieved.append(obs['achieved_goal'])
        actions.append(executed)
    faults.append(faults[-1])
    return Rollout(seed, np.stack(observations), np.stack(achieved), obs['desired_goal'].copy(),
                   np.stack(actions), faults)


@pytest.fixture(scope='module')
def hand():
    from magcla_ros.core.env.hand_env import HandEnv
    from magcla_ros.core.env.observation import HandNames

    env = HandEnv('block')
    return env, HandNames.from_model(env.model).joints


@pytest.fixture(scope='module')
def rollouts(hand) -> list[Rollout]:
    env, _ = hand
    return [rollout(env, 11), rollout(env, 12, fault_from=30)]


def write_bag(path: pathlib.Path, rollouts: list[Rollout], joint_names, first_episode: int = 0,
              drop: Callable[[str, int, int], bool] = lambda topic, episode, step: False,
              change: Callable[[str, int, int, object], object] | None = None,
              foreign: bool = False, flushed_sizes: list[int] | None = None,
              run_info: dict[str, str] | None = None) -> BagWriter:
    """Write the rollouts as sim_node publishes them; ``drop``/``change`` damage messages."""
    from rclpy.serialization import serialize_message

    from magcla_ros.core.env import observation
    from magcla_ros.core.env.fault_schedule import format_faults
    from magcla_ros.core.env.hand import partition_from_model
    from magcla_ros.core.env.hand_env import is_success
    from magcla_ros.core.env.tasks import load_hand_model
    from magcla_ros.nodes import conversions, topics
    from std_msgs.msg import String

    partition = partition_from_model(load_hand_model('block'))
    writer = BagWriter(path, flush_period_s=1e9)
    if run_info is not None:
        writer.add_metadata('magcla', run_info)
    if foreign:
        writer.add_topic('/someone/else', 'std_msgs/msg/String', [qos_dict()])
        # A graph topic name carrying another type (someone else's publisher).
        writer.add_topic(topics.MARKERS, 'std_msgs/msg/String', [qos_dict()])
    for topic, (type_name, profile) in topics.graph_topics(FINGERS, FINGERS).items():
        durability = profile.durability.name.lower()  # as the recorder stores it
        writer.add_topic(topic, type_name, [qos_dict(depth=profile.depth,
                                                     durability=durability)])
    clock = [0]

    def put(topic: str, message: object, episode: int, step: int) -> None:
        if drop(topic, episode, step):
            return
        if change is not None:
            message = change(topic, episode, step, message)
        clock[0] += 1000
        writer.write(topic, bytes(serialize_message(message)), clock[0])

    for index, r in enumerate(rollouts):
        episode = first_episode + index
        for step in range(101):
            tick = observation.tick_of(episode, step)
            if step > 0:
                for finger in FINGERS:
                    put(topics.effective_topic(finger), conversions.action_message(
                        partition.actuator_names_of(finger),
                        r.actions[step - 1, partition.actuators_of(finger)], tick - 1),
                        episode, step - 1)
            joints, odom, goal = conversions.state_messages(r.obs[step], r.goal, tick,
                                                            joint_names)
            put(topics.JOINT_STATES, joints, episode, step)
            put(topics.OBJECT_ODOM, odom, episode, step)
            put(topics.GOAL_POSE, goal, episode, step)
            put(topics.EPISODE_STATUS, conversions.episode_status_message(tick, {
                'seed': r.seed, 'success': bool(is_success(r.achieved[step], r.goal) > 0.5),
                'done': step == 100, 'mode': 'lockstep',
                'faults': format_faults(r.faults[step], partition),
                'stale_agents': 'none'}), episode, step)
            if foreign and step == 5:
                clock[0] += 1000
                writer.write('/someone/else', bytes(serialize_message(String(data='hi'))),
                             clock[0])
                writer.write(topics.MARKERS, bytes(serialize_message(String(data='x'))),
                             clock[0])
        if flushed_sizes is not None:
            writer.flush()
            writer._stream.flush()
            flushed_sizes.append(path.stat().st_size)
    return writer


def expected_batch(rollouts: list[Rollout]):
    from magcla_ros.core.learning.replay import EpisodeBatch

    return EpisodeBatch(np.stack([r.obs for r in rollouts]),
                        np.stack([r.achieved for r in rollouts]),
                        np.stack([np.tile(r.goal, (100, 1)) for r in rollouts]),
                        np.stack([r.actions for r in rollouts]))


def assert_same_batch(got, want) -> None:
    for name in ('obs', 'achieved_goal', 'desired_goal', 'actions'):
        a, b = getattr(got, name), getattr(want, name)
        assert a.dtype == np.float32 and a.shape == b.shape, name
        assert np.array_equal(a, b), name


def test_bag_gives_back_exactly_the_envs_episodes(tmp_path, hand, rollouts) -> None:
    _, joints = hand
    write_bag(tmp_path / 'run.mcap', rollouts, joints).close()
    batch, report = read_episodes([tmp_path / 'run.mcap'])
    assert report.skipped == [] and [r.seed for r in report.used] == [11, 12]
    assert_same_batch(batch, expected_batch(rollouts))
    # The achieved goal is the object pose part of the observation, as in HandEnv.
    assert np.array_equal(batch.achieved_goal, batch.obs[:, :, 54:61])
    # The fault timeline of the second episode: thumb from step 30 to the end.
    first, second = report.used
    assert first.fault_intervals() == []
    assert second.fault_intervals() == [(30, 100, 'thumb')]
    assert second.faults[29] == 'none' and second.faults[30] == 'thumb'
    # The executed thumb actions from step 30 on are the open pose, not the policy's.
    from magcla_ros.core.env.hand import partition_from_model
    from magcla_ros.core.env.tasks import load_hand_model
    partition = partition_from_model(load_hand_model('block'))
    thumb = partition.actuators_of('thumb')
    assert np.array_equal(batch.actions[1, 30:, thumb].T,
                          np.broadcast_to(partition.open_action[thumb].astype(np.float32),
                                          (70, len(thumb))))


def test_cut_off_bag_keeps_the_whole_episodes_and_reports_the_rest(
        tmp_path, hand, rollouts) -> None:
    _, joints = hand
    sizes: list[int] = []
    writer = write_bag(tmp_path / 'full.mcap', rollouts + rollouts[:1], joints,
                       flushed_sizes=sizes)
    writer.close()
    data = (tmp_path / 'full.mcap').read_bytes()
    # Killed while writing the third episode's chunk: the file ends inside it.
    cut = tmp_path / 'cut.mcap'
    cut.write_bytes(data[:(sizes[1] + sizes[2]) // 2])
    report = read_bag(cut)
    assert not report.finalized
    assert [r.seed for r in report.used] == [11, 12] and report.skipped == []
    # Garbage after the first episode: that episode is kept, no exception.
    (tmp_path / 'garbage.mcap').write_bytes(data[:sizes[0]] + b'\x00\xff' * 3000)
    assert [r.seed for r in read_bag(tmp_path / 'garbage.mcap').used] == [11]
    (tmp_path / 'empty.mcap').write_bytes(b'')
    empty = read_bag(tmp_path / 'empty.mcap')
    assert empty.episodes == [] and empty.messages == 0


def test_run_info_is_kept_by_a_cut_off_bag_and_shown_by_bag_info(
        tmp_path, hand, rollouts) -> None:
    from magcla_ros.bag.report import info_text

    _, joints = hand
    sizes: list[int] = []
    path = tmp_path / 'run.mcap'
    writer = write_bag(path, rollouts, joints, flushed_sizes=sizes, run_info={
        'model': 'models/block-magcla-sher', 'noise': '0.2', 'faults': ''})
    writer.close()
    cut = tmp_path / 'cut.mcap'
    cut.write_bytes(path.read_bytes()[:sizes[0] + 10])
    report = read_bag(cut)
    assert report.run_info == {'model': 'models/block-magcla-sher', 'noise': '0.2',
                               'faults': ''}
    assert 'run       model models/block-magcla-sher, noise 0.2\n' in info_text(report)
    assert read_bag(path).run_info == report.run_info


def test_corrupt_record_length_or_bytes_stop_reading_with_a_reason(
        tmp_path, hand, rollouts) -> None:
    import struct

    from magcla_ros.bag import reader

    _, joints = hand
    sizes: list[int] = []
    write_bag(tmp_path / 'full.mcap', rollouts, joints, flushed_sizes=sizes).close()
    data = (tmp_path / 'full.mcap').read_bytes()
    # After the first episode's chunk: a chunk record claiming 2**62 bytes. Refused at once
    # (no record is longer than the file), never allocated.
    huge = tmp_path / 'huge.mcap'
    huge.write_bytes(data[:sizes[0]] + b'\x06' + struct.pack('<Q', 2 ** 62) + data[sizes[0]:])
    contents = reader.scan(huge)
    assert contents.stopped.startswith('corrupt record') and 'Length' in contents.stopped
    report = read_bag(huge)
    assert [r.seed for r in report.used] == [11]
    assert any('reading stopped: corrupt record' in e for e in report.first_errors)
    assert 'reading stopped: corrupt record' in '\n'.join(report.lines())
    # A flipped byte inside the second episode's chunk: its CRC no longer matches.
    flipped = bytearray(data)
    flipped[(sizes[0] + sizes[1]) // 2] ^= 0xFF
    (tmp_path / 'flipped.mcap').write_bytes(bytes(flipped))
    contents = reader.scan(tmp_path / 'flipped.mcap')
    assert contents.stopped.startswith('corrupt record'), contents.stopped
    assert [r.seed for r in read_bag(tmp_path / 'flipped.mcap').used] == [11]
    # A finalized bag reads to its end.
    assert reader.scan(tmp_path / 'full.mcap').stopped == ''


def test_episode_cut_off_inside_is_skipped_with_the_reason(tmp_path, hand, rollouts) -> None:
    _, joints = hand
    # The recorder stopped at step 57 of the second episode (its messages end there).
    write_bag(tmp_path / 'stopped.mcap', rollouts, joints,
              drop=lambda topic, episode, step: episode == 1 and step > 57).close()
    batch, report = read_episodes([tmp_path / 'stopped.mcap'])
    assert batch.n_episodes == 1 and [r.seed for r in report.used] == [11]
    (skipped,) = report.skipped
    assert skipped.episode == 1 and skipped.steps_recorded == 58
    assert 'no joint state at steps 58-100' in skipped.skipped
    assert 'the bag ends here' in skipped.skipped
    assert 'skipped episode 1 (seed 12)' in report.text()


def test_missing_steps_and_foreign_topics_are_reported(tmp_path, hand, rollouts) -> None:
    from magcla_ros.nodes import topics
    _, joints = hand
    write_bag(tmp_path / 'gaps.mcap', rollouts, joints, foreign=True,
              drop=lambda topic, episode, step: (
                  episode == 0 and step == 50 and topic == topics.OBJECT_ODOM)
              or (episode == 1 and step == 7 and topic == topics.effective_topic('ring'))).close()
    batch, report = read_episodes([tmp_path / 'gaps.mcap', tmp_path / 'nonexistent.mcap'])
    assert batch.n_episodes == 0
    reasons = {r.episode: r.skipped for r in report.skipped}
    assert 'no object odometry at steps 50' in reasons[0]
    assert 'no effective action of ring at steps 7' in reasons[1]
    bag = report.bags[0]
    assert bag.foreign_topics == {
        '/someone/else': 'not a topic of the graph',
        topics.MARKERS: 'type std_msgs/msg/String, the graph publishes '
                        'visualization_msgs/msg/MarkerArray'}
    assert report.bags[1].read_error == 'no such file'
    text = report.text()
    assert 'skipped topic /someone/else (2 messages)' in text and 'nonexistent.mcap' in text


def test_wrong_type_bad_values_and_changing_goal_are_skipped(tmp_path, hand, rollouts) -> None:
    from magcla_ros.nodes import topics
    _, joints = hand

    def damage(topic: str, episode: int, step: int, message):
        if topic == topics.JOINT_STATES and episode == 0 and step == 3:
            message.position[5] = float('nan')
        if topic == topics.GOAL_POSE and episode == 1 and step == 60:
            message.pose.position.x += 0.01
        return message

    write_bag(tmp_path / 'bad.mcap', rollouts, joints, change=damage).close()
    batch, report = read_episodes([tmp_path / 'bad.mcap'])
    assert batch.n_episodes == 0
    bag = report.bags[0]
    assert bag.rejected == {topics.JOINT_STATES: 1}
    assert 'NaN or inf' in bag.first_errors[0]
    reasons = {r.episode: r.skipped for r in report.skipped}
    assert 'no joint state at steps 3' in reasons[0]
    assert reasons[1] == 'the goal changes within the episode (first at step 60)'


def test_simulator_restart_inside_a_bag_starts_a_new_segment(tmp_path, hand, rollouts) -> None:
    _, joints = hand
    writer = write_bag(tmp_path / 'restart.mcap', rollouts, joints)
    writer.close()
    # Two bags' worth: the second simulator starts at tick 0 again (same episode numbers).
    second = write_bag(tmp_path / 'b.mcap', rollouts[::-1], joints)
    second.close()
    from magcla_ros.bag import reader

    combined = tmp_path / 'combined.mcap'
    with BagWriter(combined) as out:
        offset = 0
        for path in (tmp_path / 'restart.mcap', tmp_path / 'b.mcap'):
            contents = reader.BagContents()
            for m in reader.read_messages(path, contents):
                if m.topic not in out.topics:
                    out.add_topic(m.topic, m.type_name, [qos_dict()])
                out.write(m.topic, m.data, m.log_time_ns + offset)
            offset = 10 ** 12
    report = read_bag(combined)
    assert report.segments == 2
    assert [(r.segment, r.episode, r.seed) for r in report.used] == \
        [(0, 0, 11), (0, 1, 12), (1, 0, 12), (1, 1, 11)]
    assert_same_batch(episode_batch(report.used), expected_batch(rollouts + rollouts[::-1]))


def test_fingerprint_names_size_and_hash(tmp_path) -> None:
    import hashlib

    path = tmp_path / 'x.mcap'
    path.write_bytes(b'abc' * 1000)
    assert file_fingerprint(path) == {'path': str(path.resolve()), 'bytes': 3000,
                                      'sha256': hashlib.sha256(b'abc' * 1000).hexdigest()}


# ------------------------------------------------------------------- the trainer, offline

def toy_recorded(n: int, seed: int = 5):
    """Toy-task episodes recorded by running the env (as a bag would hold them)."""
    from magcla_ros.core.env.toy_task import BatchedToyEnv
    from magcla_ros.core.learning.replay import EpisodeBatch
    from magcla_ros.core.training.recorded import RecordedEpisodes

    env = BatchedToyEnv(n)
    rng = np.random.default_rng(seed)
    obs = env.reset(list(range(n)))
    T = env.episode_steps
    o = np.zeros((n, T + 1, env.obs_dim))
    ag = np.zeros((n, T + 1, env.goal_dim))
    dg = np.zeros((n, T, env.goal_dim))
    a = rng.uniform(-1, 1, (n, T, env.action_dim))
    for t in range(T):
        o[:, t], ag[:, t], dg[:, t] = obs['observation'], obs['achieved_goal'], \
            obs['desired_goal']
        obs, *_ = env.step(a[:, t])
    o[:, T], ag[:, T] = obs['observation'], obs['achieved_goal']
    return RecordedEpisodes(EpisodeBatch(o, ag, dg, a),
                            [{'path': '/data/toy.mcap', 'bytes': 123, 'sha256': 'ab' * 32,
                              'episodes': n}])


def test_offline_training_uses_only_recorded_episodes_and_resumes_exactly(tmp_path) -> None:
    import json

    import torch

    from magcla_ros.core.files import checkpoint
    from magcla_ros.core.files.checkpoint import CheckpointError
    from magcla_ros.core.files.run_files import CHECKPOINT_FILE
    from magcla_ros.core.learning.train_config import load_train_config
    from magcla_ros.core.training.loop import train

    config = load_train_config('smoke', {
        'task': 'toy', 'epochs': 3, 'cycles_per_epoch': 2, 'batches_per_cycle': 3,
        'validate_every': 1, 'validation_trials': 2, 'buffer_transitions': 400,
        'threads': 1})
    recorded = toy_recorded(6)
    straight = train(config, tmp_path / 'straight', progress_bar=False, recorded=recorded,
                     collect=False, export_dir=tmp_path / 'model')
    assert straight.env_steps == 0 and straight.steps_collected == 0
    assert straight.updates == 18 and straight.validation_success is not None
    run = json.loads((tmp_path / 'straight' / 'run.json').read_text())
    assert run['collect'] is False and run['recorded']['episodes'] == 6
    assert run['recorded']['sources'][0]['sha256'] == 'ab' * 32
    manifest = json.loads((tmp_path / 'model' / 'manifest.json').read_text())
    assert manifest['training']['recorded']['episodes'] == 6

    train(config, tmp_path / 'resumed', progress_bar=False, recorded=recorded, collect=False,
          stop_after_epoch=1)
    with pytest.raises(CheckpointError, match='recorded episodes differ'):
        changed = toy_recorded(6)
        changed.sources[0]['sha256'] = 'cd' * 32
        train(config, tmp_path / 'resumed', resume=True, progress_bar=False,
              recorded=changed, collect=False)
    with pytest.raises(CheckpointError, match='collect'):
        train(config, tmp_path / 'resumed', resume=True, progress_bar=False,
              recorded=recorded, collect=True)
    train(config, tmp_path / 'resumed', resume=True, progress_bar=False, recorded=recorded,
          collect=False)
    a = checkpoint.load_tensors(tmp_path / 'straight' / CHECKPOINT_FILE)[0]
    b = checkpoint.load_tensors(tmp_path / 'resumed' / CHECKPOINT_FILE)[0]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_online_training_adds_collected_episodes_to_recorded_ones(tmp_path) -> None:
    from magcla_ros.core.learning.train_config import load_train_config
    from magcla_ros.core.training.loop import train

    config = load_train_config('smoke', {'task': 'toy', 'epochs': 1, 'cycles_per_epoch': 2,
                                         'validation_trials': 2, 'threads': 1})
    result = train(config, tmp_path / 'run', progress_bar=False, recorded=toy_recorded(3),
                   collect=True)
    assert result.env_steps == 2 * config.episodes_per_cycle * 20
    # The ring holds the 3 recorded episodes first, then the collected ones.
    import safetensors.numpy

    chunk = safetensors.numpy.load_file(str(next((tmp_path / 'run' / 'replay').rglob(
        '*.safetensors'))))
    assert chunk['episodes.numbers'].tolist() == [3, 4]
