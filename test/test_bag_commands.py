"""``magcla bag info|report|replay``, ``magcla train --bags`` and ``magcla collect``.

Fast tests use bags synthesized from HandEnv rollouts (see test_bag_episodes.py); the slow ones
run the real graph (``magcla collect``) or publish over DDS (``magcla bag replay``), each on its
own ROS_DOMAIN_ID with localhost discovery.
"""
from __future__ import annotations

import json
import pathlib

import numpy as np
from domains import new_domain
import pytest

from magcla_ros.cli import main
from test_bag_episodes import rollout, write_bag


@pytest.fixture(scope='module')
def fault_bag(tmp_path_factory: pytest.TempPathFactory) -> pathlib.Path:
    """A bag of two episodes; in the second the thumb is disabled from step 30."""
    from magcla_ros.core.env.hand_env import HandEnv
    from magcla_ros.core.env.observation import HandNames

    env = HandEnv('block')
    joints = HandNames.from_model(env.model).joints
    path = tmp_path_factory.mktemp('bags') / 'faulty.mcap'
    write_bag(path, [rollout(env, 21), rollout(env, 22, fault_from=30)], joints).close()
    return path


def test_bag_info_lists_topics_episodes_and_the_fault(fault_bag, capsys) -> None:
    assert main(['bag', 'info', str(fault_bag)]) == 0
    out = capsys.readouterr().out
    assert 'profile   ros2; finalized' in out
    assert '/hand/joint_states' in out and '202' in out
    assert 'episodes  2 whole, 0 skipped' in out
    assert 'seed 22: failure; faults thumb at steps 30-100' in out
    assert 'seed 21: failure; faults none' in out
    assert main(['bag', 'info', str(fault_bag.parent / 'missing.mcap')]) == 2


def test_bag_report_writes_plots_and_a_summary_naming_the_fault(
        fault_bag, tmp_path, capsys) -> None:
    out_dir = tmp_path / 'report'
    assert main(['bag', 'report', str(fault_bag), '--out', str(out_dir)]) == 0
    pngs = sorted(out_dir.glob('*.png'))
    assert [p.name for p in pngs] == ['faulty_episode0.png', 'faulty_episode1.png']
    for png in pngs:
        assert png.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n' and png.stat().st_size > 10_000
    text = (out_dir / 'faulty_report.md').read_text()
    assert '| episode 1 | 22 | no |' in text and 'thumb at steps 30-100' in text
    assert '| episode 0 | 21 | no |' in text and '0/2 whole episodes succeeded' in text
    # One chosen episode only.
    assert main(['bag', 'report', str(fault_bag), '--out', str(tmp_path / 'one'),
                 '--episode', '1']) == 0
    assert [p.name for p in (tmp_path / 'one').glob('*.png')] == ['faulty_episode1.png']


def test_report_and_replay_refuse_what_the_bag_does_not_hold_before_any_work(
        fault_bag, tmp_path, capsys) -> None:
    # Each was exit 0 before 2026-12-24: a report of no plots, a replay of 0 messages, a replay
    # at NaN speed (never sleeping) and one that did not wait.
    out = tmp_path / 'report'
    assert main(['bag', 'report', str(fault_bag), '--episode', '1', '--episode', '5',
                 '--out', str(out)]) == 2
    assert f'magcla bag report: {fault_bag}: no episode [5] (episodes: 0, 1)' \
        in capsys.readouterr().err
    assert not out.exists()
    for verb, arguments, message in (
            ('replay', ['--topic', '/hand/joint_states', '--topic', '/no/such'],
             "no topic ['/no/such']"),
            ('replay', ['--rate', 'nan'], 'rate must be positive, got nan'),
            ('replay', ['--rate', '0'], 'rate must be positive, got 0.0'),
            ('replay', ['--wait', '-1'], 'the wait for subscribers must not be negative, got -1'),
            ('replay', ['--wait-for-all-acked', '0'],
             'the wait for acknowledgements must be positive, got 0.0'),
            # ros2 bag play's spellings reach the same checks.
            ('play', ['--topics', '/hand/joint_states', '/no/such'], "no topic ['/no/such']"),
            ('play', ['--topics', '/no/such', '--topic', '/hand/joint_states'],
             "no topic ['/no/such']"),
            ('play', ['-r', '0'], 'rate must be positive, got 0.0'),
            ('play', ['-d', '-1'], 'the wait for subscribers must not be negative, got -1.0'),
            ('play', ['--delay', '-2'], 'the wait for subscribers must not be negative, got -2')):
        assert main(['bag', verb, str(fault_bag), *arguments]) == 2
        captured = capsys.readouterr()
        assert f'magcla bag replay: {message}' in captured.err and captured.out == ''


def test_bag_play_and_record_take_ros2_bags_arguments() -> None:
    from magcla_ros.cli import build_parser

    parser = build_parser()
    ours = vars(parser.parse_args(['bag', 'replay', 'x.mcap', '--rate', '2', '--topic', '/a',
                                   '--topic', '/b', '--wait', '0.5']))
    theirs = vars(parser.parse_args(['bag', 'play', 'x.mcap', '-r', '2', '--topics', '/a', '/b',
                                     '-d', '0.5']))
    assert ours.pop('bag_command') == 'replay' and theirs.pop('bag_command') == 'play'
    assert theirs == ours and ours['topic'] == ['/a', '/b'] and ours['wait'] == 0.5
    assert ours['run'].__name__ == 'run_replay'
    recorded = vars(parser.parse_args(['bag', 'record', '-a', '-o', 'x.mcap']))
    assert (recorded['all'], recorded['output']) == (True, 'x.mcap')


def test_bag_report_shows_who_touches_the_object(fault_bag, tmp_path) -> None:
    from PIL import Image

    from magcla_ros.bag.episodes import hand_names, read_bag
    from magcla_ros.bag.report import plot_episode
    from magcla_ros.core.env.posed_hand import PosedHand

    partition, joints = hand_names('block')
    record = read_bag(fault_bag, partition, joints, with_commands=True).used[1]
    hand = PosedHand('block')
    hand.pose_observation(record.obs[0])
    assert 'wrist' in hand.object_contacts()  # the block starts on the palm
    heights = []
    for name, with_hand in (('plain.png', None), ('contacts.png', hand)):
        with Image.open(plot_episode(record, tmp_path / name, partition, with_hand)) as image:
            heights.append(image.size[1])
    assert heights[1] - heights[0] == 160  # one more 2-inch panel at 80 dpi


def test_train_from_bags_exports_a_loadable_policy(fault_bag, tmp_path, capsys) -> None:
    from magcla_ros.core.learning.policy import load_policy

    run_dir, model = tmp_path / 'run', tmp_path / 'model'
    args = ['train', '--bags', str(fault_bag.parent / '*.mcap'), '--preset', 'smoke',
            '--run-dir', str(run_dir), '--export', str(model), '--validation-trials', '1',
            '--no-progress', '--threads', '1', '--env-threads', '1']
    assert main(args) == 0
    out = capsys.readouterr()
    assert 'offline: no env steps collected' in out.out
    assert '2 episodes used, 0 skipped' in out.err
    # The epoch profile: offline, the time goes to updates and validation, none to collecting.
    assert 'where the time went' in out.out and '  update ' in out.out
    assert '\n  env step' not in out.out and 'collector: env' not in out.out
    policy = load_policy(model, expect={'task': 'block', 'algo': 'magcla'})
    action = policy(np.zeros(61, np.float32), np.zeros(7, np.float32), np.zeros(20, np.float32))
    assert action.shape == (20,) and np.isfinite(action).all()
    run = json.loads((run_dir / 'run.json').read_text())
    (source,) = run['recorded']['sources']
    assert source['path'] == str(fault_bag.resolve()) and source['episodes'] == 2
    assert source['bytes'] == fault_bag.stat().st_size and len(source['sha256']) == 64
    assert run['collect'] is False
    # Resuming re-reads the bags of run.json; a changed bag is refused.
    assert main(['train', '--preset', 'smoke', '--epochs', '2', '--run-dir', str(run_dir),
                 '--resume', '--validation-trials', '1', '--no-progress', '--threads',
                 '1']) == 0
    copy = tmp_path / 'copy.mcap'
    copy.write_bytes(fault_bag.read_bytes())
    assert main(['train', '--bags', str(copy), '--preset', 'smoke', '--epochs', '3',
                 '--run-dir', str(run_dir), '--resume', '--no-progress']) == 2
    assert 'recorded episodes differ' in capsys.readouterr().err
    # Without bags there is nothing to be offline about.
    assert main(['train', '--offline', '--preset', 'smoke', '--run-dir',
                 str(tmp_path / 'x')]) == 2


def _domain() -> int:

    domain = new_domain()
    return domain


@pytest.mark.slow
def test_collected_bag_holds_the_evaluators_episode_and_the_disabled_finger(
        tmp_path, capsys) -> None:
    """A lockstep run without noise, thumb disabled: the bag gives run_trial's episode."""
    import yaml
    from mcap.reader import make_reader
    from rosbags.highlevel import AnyReader

    from magcla_ros.bag.episodes import read_episodes
    from magcla_ros.commands.collect import collect, CollectOptions, export_untrained_model
    from magcla_ros.core.env.hand_env import HandEnv, is_success
    from magcla_ros.core.evaluation.evaluate import run_trial
    from magcla_ros.core.learning.policy import load_policy

    model = export_untrained_model(tmp_path / 'model', 'block', 'magcla', 4)
    result = collect(CollectOptions(episodes=1, noise=0.0, model=str(model), seed=1234,
                                    faults='thumb', bag_dir=str(tmp_path / 'bags'),
                                    agent_timeout=5.0, domain_id=_domain()))
    assert result.sim_exit_code == 0 and len(result.episodes) == 1
    batch, report = read_episodes([result.bag])
    assert batch.n_episodes == 1 and report.skipped == []
    (record,) = report.used
    assert record.seed == 1234 and record.fault_intervals() == [(0, 100, 'thumb')]
    env = HandEnv('block')
    trial = run_trial(load_policy(model), env, 1234, {'thumb'}, 100, is_success, record=True)
    assert np.array_equal(batch.actions[0], trial.executed_actions)
    # Replaying the executed actions in the env gives the recorded states, bit for bit.
    obs = env.reset(1234)
    states = [obs['observation']]
    for action in trial.executed_actions:
        obs, *_ = env.step(action)
        states.append(obs['observation'])
    assert np.array_equal(batch.obs[0], np.stack(states).astype(np.float32))
    assert np.array_equal(batch.desired_goal[0, 0], obs['desired_goal'].astype(np.float32))
    assert json.loads(result.bag.with_suffix('.collect.json').read_text())['noise'] == 0.0

    # The recorder's bag, read by others: profile, QoS metadata, rosbag2 record, rosbags.
    with open(result.bag, 'rb') as stream:
        mcap = make_reader(stream)
        assert mcap.get_header().profile == 'ros2'
        channels = {c.topic: c for c in mcap.get_summary().channels.values()}
        qos = yaml.safe_load(channels['/agents/thumb/effective'].metadata[
            'offered_qos_profiles'])
        assert qos[0]['durability'] == 'transient_local'
        metadata = {m.name: m.metadata for m in mcap.iter_metadata()}
    assert 'serialized_metadata' in metadata['rosbag2']
    with AnyReader([result.bag]) as bag:
        counts = {}
        for connection, _, _ in bag.messages():
            counts[connection.topic] = counts.get(connection.topic, 0) + 1
    assert counts['/hand/joint_states'] == 101 and counts['/agents/thumb/effective'] == 100

    # The report names the disabled finger.
    assert main(['bag', 'report', str(result.bag), '--out', str(tmp_path / 'report')]) == 0
    assert 'thumb at steps 0-100' in capsys.readouterr().out


@pytest.mark.slow
def test_replay_publishes_the_recorded_bytes_with_the_recorded_qos(fault_bag) -> None:
    import os
    import threading
    import time

    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile
    from sensor_msgs.msg import JointState

    from magcla_ros.bag import reader
    from magcla_ros.bag.replay import replay
    from magcla_ros.nodes import topics

    domain = _domain()
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    context = Context()
    rclpy.init(context=context, domain_id=domain)
    got: list[bytes] = []
    try:
        node = rclpy.create_node('replay_listener', context=context)
        # The synthesized bag's messages are 1 us apart: keep them all for the callback.
        qos = QoSProfile(depth=1000, reliability=topics.STEP_QOS.reliability,
                         durability=topics.STEP_QOS.durability)
        node.create_subscription(JointState, topics.JOINT_STATES, got.append, qos, raw=True)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)

        def spin() -> None:
            while context.ok():
                try:
                    executor.spin_once(timeout_sec=0.05)
                except Exception:  # noqa: B902 - shutdown races end the thread
                    return

        thread = threading.Thread(target=spin, daemon=True)
        thread.start()
        result = replay(fault_bag, rate=20.0, domain_id=domain, topics=[topics.JOINT_STATES],
                        discovery_wait_s=30.0, wait_for_subscribers=True, wait_acked_s=5.0,
                        say=lambda line: None)
        # replay() returns once the last message is written; the spinning thread may still
        # be taking the last ones from DDS (seen on a loaded CI machine).
        deadline = time.monotonic() + 30.0
        while len(got) < result.published.get(topics.JOINT_STATES, 0) \
                and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        rclpy.try_shutdown(context=context)
        thread.join(timeout=2.0)
    want = [m.data for m in reader.read_messages(fault_bag) if m.topic == topics.JOINT_STATES]
    assert result.published == {topics.JOINT_STATES: 202}
    # The subscription is transient local: it only matches the recorded (offered) QoS.
    # Compared decoded: serialize_message leaves padding bytes unset, DDS may not keep them.
    from rclpy.serialization import deserialize_message

    def fields(data: bytes) -> tuple:
        m = deserialize_message(bytes(data), JointState)
        return (m.header.stamp.sec, m.header.stamp.nanosec, tuple(m.name),
                tuple(m.position), tuple(m.velocity))

    assert [fields(b) for b in got] == [fields(b) for b in want]
