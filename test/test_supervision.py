"""How the graph's processes come together and go away (issues #14 and #15).

- The design's own commands, each its own process: ``sim_node`` with an episode count, six
  ``agent_node --ros-args -p finger:=<f>`` with no other parameter, started later than the
  launcher's bounded start-up wait, ``fault_node``, and a plain rclpy publisher sending
  ``{data: thumb}`` once on ``/fault`` with the default QoS of ``ros2 topic pub --once``
  (later ``none``): the episodes are the evaluator's with the shipped model, bit for bit, the
  thumb held open from the step the fault came in to the step it was cleared.
- One graph per domain: a second simulator, a second agent of a finger and a second
  ``magcla launch`` are refused with one line naming the domain; the first graph runs on
  unharmed (its episodes are still the evaluator's).
- Children die with their supervisor: ``kill -9`` of ``magcla launch`` (lockstep; realtime
  with ``--respawn-agents``) leaves no node 2 s later; a launcher that inherited SIGINT
  ignored (a background job of a non-interactive shell) still stops on SIGINT, with its bag
  finalized. The measured times are printed (``pytest -s``; docs/reliability.md).

The hand-started simulator is started by the first test and waits through the others, so its
long wait costs the suite little time; the last test starts its agents.
"""
from __future__ import annotations

import hashlib
import json
import os
import pathlib
import re
import signal
import subprocess
import sys
import threading
import time
from typing import Any, Callable, Collection, Iterator, Sequence

import numpy as np
from domains import new_domain
import pytest
from test_graph import FINGERS, Listener

from magcla_ros.launcher import graph_environment

pytestmark = pytest.mark.slow
BIN = pathlib.Path(sys.executable).parent
STARTED = re.compile(r'^\[launch\]\s+started (\w+) \(pid (\d+)\)')
PUBLISH_ONCE = '''
import sys, time
import rclpy
from std_msgs.msg import String
rclpy.init()
print('ready', flush=True)
data = sys.stdin.readline().strip()
# As `ros2 topic pub --once /fault std_msgs/msg/String "{data: ...}"`: rclpy's default QoS
# (reliable, volatile, depth 10), wait for one subscriber, publish once, linger 0.1 s, exit.
node = rclpy.create_node('fault_request')
publisher = node.create_publisher(String, '/fault', 10)
while publisher.get_subscription_count() < 1:
    time.sleep(0.01)
publisher.publish(String(data=data))
time.sleep(0.1)
print('published', data, flush=True)
'''
GONE_WITHIN_S = 2.0
"""kill -9 of the launcher: every node of its graph is gone this long after (issue #15)."""
TIMINGS: dict[str, float] = {}


class Spawned:
    """A process whose output lines are kept with their arrival times."""

    def __init__(self, argv: Sequence[str], env: dict[str, str], **kwargs: Any) -> None:
        self.process = subprocess.Popen(
            list(argv), env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            start_new_session=True, **kwargs)
        self.lines: list[tuple[float, str]] = []
        self.reader = threading.Thread(target=self._pump, daemon=True)
        self.reader.start()

    def _pump(self) -> None:
        for line in self.process.stdout:
            self.lines.append((time.monotonic(), line))

    def text(self) -> str:
        return ''.join(line for _, line in list(self.lines))

    def times_of(self, text: str) -> list[float]:
        return [at for at, line in list(self.lines) if text in line]

    def wait_for(self, condition: Callable[[], bool], timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not condition():
            assert self.process.poll() is None, f'exited before {what}:\n{self.text()}'
            assert time.monotonic() < deadline, f'timed out waiting for {what}:\n{self.text()}'
            time.sleep(0.05)

    def stop(self, timeout: float = 20.0) -> int:
        """SIGINT, then SIGKILL if it does not end; its exit code."""
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)
            try:
                self.process.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        self.reader.join(timeout=5)
        return self.process.returncode


def alive(pid: int) -> bool:
    """Whether ``pid`` is a live process (a zombie is not: it only waits to be reaped)."""
    try:
        state = pathlib.Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != 'Z'


def child_pids(launcher: Spawned) -> dict[str, list[int]]:
    """Name -> pids of the children a ``magcla launch`` said it started."""
    pids: dict[str, list[int]] = {}
    for _, line in list(launcher.lines):
        started = STARTED.match(line)
        if started:
            pids.setdefault(started.group(1), []).append(int(started.group(2)))
    return pids


def episodes_in(path: pathlib.Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    return [r for r in (json.loads(line) for line in path.read_text().splitlines() if line)
            if 'summary' not in r]


class HandGraph:
    """The simulator started by hand, waiting on its own domain for agents nobody started."""

    def __init__(self) -> None:
        self.domain = new_domain()
        self.env = graph_environment(self.domain)
        self.sim = Spawned([str(BIN / 'sim_node'), '--ros-args', '-p', 'episodes:=50'],
                           self.env)
        self.started = time.monotonic()


@pytest.fixture(scope='module')
def hand_graph() -> Iterator[HandGraph]:
    graph = HandGraph()
    try:
        yield graph
    finally:
        graph.sim.stop()


def test_a_second_simulator_on_the_domain_is_refused(hand_graph: HandGraph) -> None:
    sim = hand_graph.sim
    sim.wait_for(lambda: bool(sim.times_of('waiting for agents')), 120,
                 'the simulator to wait for its agents')
    second = subprocess.run([str(BIN / 'sim_node')], env=hand_graph.env, capture_output=True,
                            text=True, timeout=120)
    assert second.returncode == 2, second.stdout + second.stderr
    said = second.stderr.strip().splitlines()
    assert len(said) == 1 and said[0].startswith('sim_node: another simulator'), said
    assert f'ROS_DOMAIN_ID={hand_graph.domain}' in said[0] and '/sim_node' in said[0]
    assert sim.process.poll() is None


def test_an_agent_without_its_finger_says_how_to_name_it() -> None:
    result = subprocess.run([str(BIN / 'agent_node')], env=graph_environment(0),
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    assert result.stderr.strip() == (
        'agent_node: parameter finger is required, e.g. --ros-args -p finger:=thumb (wrist, '
        'thumb, index, middle, ring or little; all for a single-policy model)')


@pytest.mark.xdist_group('timing')  # conftest.TIMING_GROUP: how fast a graph goes, measured
@pytest.mark.parametrize('mode', ['lockstep', 'realtime'])
def test_killed_launcher_leaves_no_node_of_its_graph(
        model: pathlib.Path, tmp_path: pathlib.Path, mode: str) -> None:
    domain = new_domain()
    results = tmp_path / 'results.jsonl'
    command = [str(BIN / 'magcla'), 'launch', '--model', str(model), '--mode', mode,
               '--no-record', '--episodes', '0', '--domain-id', str(domain),
               '--results', str(results)]
    if mode == 'realtime':
        command.append('--respawn-agents')
    launcher = Spawned(command, graph_environment(domain))
    try:
        launcher.wait_for(lambda: len(episodes_in(results)) >= 1, 180, 'the first episode')
        pids = child_pids(launcher)
        assert set(pids) == {'fault', 'sim', *FINGERS}
        names = {pid: name for name, ids in pids.items() for pid in ids}
        assert all(os.getpgid(pid) == launcher.process.pid for pid in names)  # its group
        killed_at = time.monotonic()
        launcher.process.kill()
        launcher.process.wait()
        gone: dict[str, float] = {}
        while len(gone) < len(names) and time.monotonic() < killed_at + 30:
            gone.update({names[pid]: time.monotonic() - killed_at for pid in names
                         if names[pid] not in gone and not alive(pid)})
            time.sleep(0.005)
        order = sorted(gone.items(), key=lambda item: item[1])
        when = ', '.join(f'{name} {at:.2f} s' for name, at in order)
        print(f'{mode}: kill -9 of magcla launch: nodes gone after {when}')
        assert len(gone) == len(names), launcher.text()
        TIMINGS[f'kill -9 launcher ({mode}): last node gone after'] = max(gone.values())
        assert max(gone.values()) <= GONE_WITHIN_S, when
    finally:
        if launcher.process.poll() is None:
            launcher.process.kill()
        for ids in child_pids(launcher).values():  # never leave a graph behind
            for pid in ids:
                if alive(pid):
                    os.kill(pid, signal.SIGKILL)
        launcher.stop()


def replay(model: pathlib.Path, seeds: Sequence[int],
           faults_at: Callable[[int], frozenset[str]],
           episodes: Sequence[int] | None = None) -> list[np.ndarray]:
    """The evaluator's trials with a per-tick fault set: each episode's executed actions.

    ``episodes``: the graph's episode number of each seed, for the ticks (default 0, 1, ...).
    """
    from magcla_ros.core.env.hand_env import HandEnv
    from magcla_ros.core.env.observation import tick_of
    from magcla_ros.core.learning.policy import load_policy

    policy, env = load_policy(model), HandEnv('block')
    out = []
    for episode, seed in zip(episodes if episodes is not None else range(len(seeds)), seeds):
        obs = env.reset(seed)
        previous = np.zeros(env.partition.n_actuators, dtype=np.float32)
        rows = []
        for step in range(100):
            action = policy(obs['observation'], obs['desired_goal'], previous)
            executed = env.partition.apply_faults(
                action, faults_at(tick_of(episode, step))).astype(np.float32)
            obs, *_ = env.step(executed)
            previous = executed
            rows.append(executed)
        out.append(np.stack(rows))
    return out


@pytest.mark.xdist_group('timing')  # conftest.TIMING_GROUP: the SIGINT's stop, measured
def test_a_second_launch_on_a_domain_is_refused_and_sigint_stops_the_first(
        model: pathlib.Path, tmp_path: pathlib.Path) -> None:
    from magcla_ros.bag import reader
    from magcla_ros.core.evaluation.evaluate import test_seeds

    # What a background job of a non-interactive shell gets: SIGINT ignored.
    probe = 'import signal; print(signal.getsignal(signal.SIGINT) is signal.SIG_IGN)'
    ignored = subprocess.run(['sh', '-c', f'trap "" INT; exec {sys.executable} -c "{probe}"'],
                             capture_output=True, text=True, timeout=60)
    assert ignored.stdout.strip() == 'True', ignored.stdout + ignored.stderr
    domain = new_domain()
    env = graph_environment(domain)
    results, bags = tmp_path / 'results.jsonl', tmp_path / 'bags'
    first = Spawned(['sh', '-c', f'trap "" INT; exec {BIN / "magcla"} launch --model {model} '
                     f'--episodes 0 --agent-timeout 5 --bag-dir {bags} --domain-id {domain} '
                     # Nine nodes stopping at once on two loaded cores: one may take more than
                     # graph.yaml's 5 s to exit cleanly (CI, 2026-12-25: index was SIGKILLed).
                     f'--stop-timeout 30 --results {results}'], env)
    try:
        first.wait_for(lambda: len(episodes_in(results)) >= 1, 180, 'the first episode')
        second = subprocess.run(
            [str(BIN / 'magcla'), 'launch', '--model', str(model), '--episodes', '1',
             '--no-record', '--domain-id', str(domain)],
            env=env, capture_output=True, text=True, timeout=120)
        assert second.returncode == 2, second.stdout + second.stderr
        assert f'ROS_DOMAIN_ID={domain} is busy' in second.stderr, second.stderr
        assert 'started' not in second.stdout  # it started nothing
        agent = subprocess.run(
            [str(BIN / 'agent_node'), '--ros-args', '-p', 'finger:=thumb', '-p',
             f'model:={model}'], env=env, capture_output=True, text=True, timeout=120)
        assert agent.returncode == 2, agent.stdout + agent.stderr
        said = agent.stderr.strip().splitlines()
        assert len(said) == 1 and said[0].startswith('agent_node: another agent for thumb')
        assert f'ROS_DOMAIN_ID={domain}' in said[0] and '/agent_thumb' in said[0], said

        # The first ran on unharmed: two more episodes, and all are the evaluator's.
        done = len(episodes_in(results))
        first.wait_for(lambda: len(episodes_in(results)) >= done + 2, 180, 'more episodes')
        got = episodes_in(results)
        expected = replay(model, test_seeds(len(got)), lambda tick: frozenset())
        assert [e['actions_sha256'] for e in got] == [
            hashlib.sha256(actions.tobytes()).hexdigest() for actions in expected]
        assert all(e['stale_agents'] == [] for e in got)

        nodes = [pid for ids in child_pids(first).values() for pid in ids]
        assert len(nodes) == 9  # recorder, fault, six agents, sim
        signalled_at = time.monotonic()
        os.kill(first.process.pid, signal.SIGINT)
        first.process.wait(timeout=60)
        stopped_after = time.monotonic() - signalled_at
        TIMINGS['SIGINT to a launcher with SIGINT ignored: launcher exited after'] = \
            stopped_after
        print(f'SIGINT to magcla launch (inherited SIGINT ignored): exited after '
              f'{stopped_after:.3f} s')
        assert first.process.returncode == 130, first.text()
        assert not [pid for pid in nodes if alive(pid)]
    finally:
        first.stop()
        for ids in child_pids(first).values():
            for pid in ids:
                if alive(pid):
                    os.kill(pid, signal.SIGKILL)
    text = first.text()
    assert 'SIGINT: stopping the graph' in text
    assert 'exit codes: ' in text and all(
        f'{name} 0' in text.split('exit codes: ')[1]
        for name in ('recorder', 'fault', 'sim', *FINGERS)), text
    recorded = list(bags.glob('*.mcap'))
    assert len(recorded) == 1 and reader.scan(recorded[0]).finalized


def test_the_designs_commands_started_by_hand_come_together(hand_graph: HandGraph) -> None:
    """sim_node, six agents started long after it, fault_node, /fault from a plain publisher."""
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import JointState

    from magcla_ros.core.env import observation
    from magcla_ros.core.env.hand import partition_from_model
    from magcla_ros.core.env.tasks import load_hand_model
    from magcla_ros.core.evaluation.evaluate import TEST_SEED_BASE
    from magcla_ros.core.files.config import load_yaml
    from magcla_ros.core.files.shipped import default_model
    from magcla_ros.nodes import conversions, topics

    # Later than the launcher's bounded start-up wait (graph.yaml): a sim with that bound
    # would have given up on the agents and held every finger open.
    bound = float(load_yaml('graph.yaml')['sim_node']['ros__parameters']['startup_timeout'])
    sim, env = hand_graph.sim, hand_graph.env
    requests = {data: Spawned([sys.executable, '-c', PUBLISH_ONCE], env,
                              stdin=subprocess.PIPE) for data in ('thumb', 'none')}
    listener = Listener(hand_graph.domain)
    others: list[Spawned] = []
    try:
        listener.listen(JointState, topics.EFFECTIVE, topics.STEP_QOS)
        listener.listen(DiagnosticArray, topics.EPISODE_STATUS, topics.STEP_QOS)
        # From the simulator's first 'waiting' line (it starts waiting only once it has loaded,
        # seconds after its process on loaded cores), past the bound.
        waiting = 'waiting for agents: wrist, thumb, index, middle, ring, little'
        sim.wait_for(lambda: bool(sim.times_of(waiting)), 120, 'the simulator to wait')
        time.sleep(max(0.0, sim.times_of(waiting)[0] + bound + 2.0 - time.monotonic()))
        assert sim.process.poll() is None and not listener.got(topics.EFFECTIVE)
        agents_started = time.monotonic()
        others = [Spawned([str(BIN / 'agent_node'), '--ros-args', '-p', f'finger:={finger}'],
                          env) for finger in FINGERS]
        others.append(Spawned([str(BIN / 'fault_node')], env))

        parsed: list[tuple[int, dict[str, Any]]] = []

        def statuses() -> list[tuple[int, dict[str, Any]]]:
            """(tick, values) of every /episode/status so far (parsed once: this polls)."""
            for message in listener.got(topics.EPISODE_STATUS)[len(parsed):]:
                values = conversions.episode_status_values(message)
                parsed.append((int(values['tick']), values))
            return parsed

        def reached(episode: int) -> Callable[[], bool]:
            return lambda: any(observation.split_tick(t)[0] >= episode for t, _ in statuses())

        def whole_episodes(ticks: Collection[int]) -> list[int]:
            """The episodes every one of whose 100 steps' ticks is in ``ticks``."""
            return [e for e in range(observation.split_tick(max(ticks))[0] + 1)
                    if all(observation.tick_of(e, s) in ticks for s in range(100))]

        def first_tick(faults: str, after: int = -1) -> int | None:
            return next((t for t, v in statuses() if t > after and v['faults'] == faults), None)

        sim.wait_for(reached(1), 240, 'the first episode')
        requests['thumb'].process.stdin.write('thumb\n')
        requests['thumb'].process.stdin.flush()
        sim.wait_for(lambda: first_tick('thumb') is not None, 60, 'the thumb fault')
        faulted = first_tick('thumb')
        sim.wait_for(reached(observation.split_tick(faulted)[0] + 2), 60,
                     'a whole episode without the thumb')
        requests['none'].process.stdin.write('none\n')
        requests['none'].process.stdin.flush()
        sim.wait_for(lambda: first_tick('none', faulted) is not None, 60, 'the fault cleared')
        cleared = first_tick('none', faulted)

        def healthy_episode_received_whole() -> bool:
            """Whether an episode after the one the fault was cleared in came here whole."""
            ticks = {conversions.stamp_to_tick(m.header.stamp)
                     for m in listener.got(topics.EFFECTIVE)}
            return any(e > observation.split_tick(cleared)[0] for e in whole_episodes(ticks))

        # Not only its first status: a starved test process can miss steps of an episode
        # (CI, 2026-12-15: the one healthy episode it had received whole was the first).
        sim.wait_for(healthy_episode_received_whole, 60, 'a healthy episode received whole')
        assert sim.stop() == 0, sim.text()
    finally:
        listener.close()
        codes = [process.stop() for process in [*others, *requests.values()]]
    assert codes == [0] * len(codes), [p.text() for p in others]

    # The simulator waited for its agents however long they took, saying so.
    waits = sim.times_of(waiting)
    assert waits and agents_started - waits[0] > bound and len(waits) >= bound / 5.0
    shipped = default_model().resolve()
    for finger, agent in zip(FINGERS, others):
        assert f'{finger}: magcla actor of {shipped} (the shipped default)' in agent.text()
    assert all(f'published {data}' in p.text() for data, p in requests.items())

    # Every whole episode is the evaluator's with the shipped model, bit for bit, the thumb
    # disabled from the tick the fault came in to the tick it was cleared.
    status = dict(statuses())
    executed = {conversions.stamp_to_tick(m.header.stamp): np.asarray(m.position, np.float32)
                for m in listener.got(topics.EFFECTIVE)}
    assert all(v['stale_agents'] == 'none' for v in status.values())
    assert {v['faults'] for t, v in status.items() if faulted <= t < cleared} == {'thumb'}
    assert {v['faults'] for t, v in status.items() if t < faulted or t >= cleared} == {'none'}
    whole = whole_episodes(executed)
    # The episodes this process received whole: the simulator does not wait for it, so a
    # starved test process can lose steps from the writer's 100-deep history (CI, 2026-12-15:
    # episodes 2 and 3 came with gaps). Those it has must hold healthy and faulted steps.
    faulted_whole = [e for e in whole
                     if any(faulted <= observation.tick_of(e, s) < cleared for s in range(100))]
    assert len(whole) >= 3 and faulted_whole and len(faulted_whole) < len(whole), \
        (whole, faulted_whole)
    expected = replay(shipped, [TEST_SEED_BASE + e for e in whole],
                      lambda t: frozenset({'thumb'}) if faulted <= t < cleared else frozenset(),
                      episodes=whole)
    for episode, actions in zip(whole, expected):
        got = np.stack([executed[observation.tick_of(episode, s)] for s in range(100)])
        assert np.array_equal(got, actions), f'episode {episode}'
    partition = partition_from_model(load_hand_model('block'))
    thumb = partition.actuators_of('thumb')
    held = [executed[t][thumb] for t in executed if faulted <= t < cleared]
    assert len(held) >= 100 and all(np.array_equal(
        a, partition.open_action[thumb].astype(np.float32)) for a in held)
    before = [executed[t][thumb] for t in executed if t < faulted]
    assert not all(np.array_equal(a, held[0]) for a in before)  # the policy moved it before
