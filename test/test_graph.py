"""Real multi-process graphs: lockstep equals the evaluator; killed, hung and bad processes.

Every graph runs on its own ROS_DOMAIN_ID with localhost discovery, started by the same
launcher as ``magcla launch``, with the session's untrained model (random actors: the hand
moves, so the executed actions are a sharp check of bit-exactness). The tests that start
nodes are ``slow``; those of the launch specs and of the launcher alone are not.
"""
from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import pathlib
import re
import signal
import subprocess
import sys
import threading
import time
from typing import Any, Callable, Iterator

import numpy as np
from domains import new_domain
import pytest

from magcla_ros.commands.launch import graph_specs, GraphOptions
from magcla_ros.launcher import graph_environment, Launcher

FINGERS = ('wrist', 'thumb', 'index', 'middle', 'ring', 'little')


def export_untrained_model(directory: pathlib.Path, algo: str = 'magcla',
                           fault_input: bool = False) -> pathlib.Path:
    """A randomly initialized learner exported as a model (what training would write)."""
    from magcla_ros.core.env.hand import partition_from_model
    from magcla_ros.core.env.tasks import load_hand_model
    from magcla_ros.core.learning.layout import ObservationLayout
    from magcla_ros.core.learning.learner import MultiAgentDDPG
    from magcla_ros.core.learning.policy import export_policy
    from magcla_ros.core.learning.train_config import load_train_config

    partition = partition_from_model(load_hand_model('block'))
    layout = ObservationLayout(partition, algo, 61, 7, fault_input=fault_input)
    learner = MultiAgentDDPG(layout, load_train_config('smoke', {
        'seed': 3, 'algo': algo, 'fault_input': fault_input}), device='cpu')
    return export_policy(learner, directory, {'task': 'block', 'replay': 'sher'})


class Graph:
    """A running graph: its launcher, output lines, results file, domain."""

    def __init__(self, options: GraphOptions, tmp: pathlib.Path) -> None:
        self.results = tmp / f'results-{time.monotonic_ns()}.jsonl'
        options.results_path = str(self.results)
        specs, _ = graph_specs(options)
        self.domain = new_domain()
        self.env = graph_environment(self.domain)
        self.output = io.StringIO()
        self.launcher = Launcher(specs, self.env, stop_timeout=5.0, output=self.output)

    def text(self) -> str:
        return self.output.getvalue()

    def episodes(self) -> list[dict[str, Any]]:
        if not self.results.exists():
            return []
        records = [json.loads(line) for line in self.results.read_text().splitlines() if line]
        return [r for r in records if 'summary' not in r]

    def wait_until(self, condition: Callable[[], bool], timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not condition():
            self.launcher.poll()
            assert time.monotonic() < deadline, \
                f'timed out waiting for {what}:\n{self.text()}\n{self.processes()}'
            time.sleep(0.1)

    def processes(self) -> str:
        """Each child's state, policy, CPU seconds and kernel wait channel: why a wait timed out.

        (A realtime graph under SCHED_FIFO once sat 240 s without its simulator printing a
        line, 2026-12-22; this tells the next such time whether it ran or slept, and on what.
        The next time, the same day, two agents had used 226 s of CPU each, the two cores,
        while the simulator had 0.6 s: a process that busy, the threads it spins in.)
        """
        lines = []
        for name, child in self.launcher.children.items():
            pid = child.process.pid
            try:
                fields = pathlib.Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
                wchan = pathlib.Path(f'/proc/{pid}/wchan').read_text()
                tasks = len(list(pathlib.Path(f'/proc/{pid}/task').iterdir()))
                policy = {os.SCHED_OTHER: 'other', os.SCHED_FIFO: 'fifo'}.get(
                    os.sched_getscheduler(pid), '?')
            except (OSError, IndexError):
                lines.append(f'  {name} (pid {pid}): gone, exit code {child.process.poll()}')
                continue
            cpu = (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')
            lines.append(f'  {name} (pid {pid}): state {fields[0]}, {policy}, {cpu:.1f} s CPU, '
                         f'{tasks} threads, '
                         + ('on a CPU' if wchan in ('', '0') else f'waiting in {wchan}'))
            if cpu > 20.0:  # far more than a node's start-up: say which threads, where
                lines.extend(f'    {line}' for line in busy_threads(pid))
        return 'processes:\n' + '\n'.join(lines)

    def pid(self, name: str) -> int:
        return self.launcher.children[name].process.pid


def thread_pc(tid: int) -> int | None:
    """The user-space pc of thread ``tid`` now: stopped for a moment with ptrace (x86-64, root).

    PTRACE_SEIZE and PTRACE_INTERRUPT stop that one thread without a signal; it runs on after
    PTRACE_DETACH. None where that is not possible.
    """
    import ctypes
    import platform

    if platform.machine() != 'x86_64':
        return None
    seize, interrupt, getregs, detach, all_threads = 0x4206, 0x4207, 12, 17, 0x40000000
    libc = ctypes.CDLL(None, use_errno=True)
    libc.ptrace.restype = ctypes.c_long
    libc.ptrace.argtypes = (ctypes.c_long, ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p)
    regs = (ctypes.c_ulonglong * 27)()  # user_regs_struct; rip is its 17th field
    if libc.ptrace(seize, tid, None, None) != 0:
        return None
    try:
        if libc.ptrace(interrupt, tid, None, None) != 0:
            return None
        status = ctypes.c_int()
        if libc.waitpid(tid, ctypes.byref(status), all_threads) != tid:
            return None
        if libc.ptrace(getregs, tid, None, ctypes.byref(regs)) != 0:
            return None
        return int(regs[16])
    finally:
        libc.ptrace(detach, tid, None, None)


def busy_threads(pid: int, count: int = 3, samples: int = 20) -> list[str]:
    """The ``count`` threads of ``pid`` with the most CPU, and the code each was seen in.

    Each is sampled ``samples`` times (:func:`thread_pc`); a pc is named by the mapped file it
    lies in (/proc/PID/maps), so a spinning thread shows in which library it spins.
    """
    ticks = os.sysconf('SC_CLK_TCK')
    threads = []
    for task in pathlib.Path(f'/proc/{pid}/task').iterdir():
        try:
            name = (task / 'comm').read_text().strip()
            fields = (task / 'stat').read_text().rsplit(')', 1)[1].split()
        except OSError:
            continue
        threads.append(((int(fields[11]) + int(fields[12])) / ticks, int(task.name), name,
                        fields[0]))
    try:
        maps = []
        for line in pathlib.Path(f'/proc/{pid}/maps').read_text().splitlines():
            parts = line.split(maxsplit=5)
            low, high = (int(x, 16) for x in parts[0].split('-'))
            maps.append((low, high, int(parts[2], 16),
                         parts[5] if len(parts) > 5 else '[anonymous]'))
    except OSError:
        maps = []

    def where(pc: int) -> str:
        for low, high, offset, path in maps:
            if low <= pc < high:
                return f'{pathlib.Path(path).name}+{pc - low + offset:#x}'
        return f'{pc:#x}'

    lines = []
    for cpu, tid, name, state in sorted(threads, reverse=True)[:count]:
        seen: dict[str, int] = {}
        for _ in range(samples):
            pc = thread_pc(tid)
            if pc is not None:
                seen[where(pc)] = seen.get(where(pc), 0) + 1
            time.sleep(0.01)
        top = ', '.join(f'{place} x{n}' for place, n in
                        sorted(seen.items(), key=lambda item: -item[1])[:4])
        lines.append(f'thread {tid} {name!r}: {cpu:.1f} s CPU, state {state}; '
                     f'pc in {top or "(not sampled)"}')
    return lines


@pytest.fixture
def graph(tmp_path: pathlib.Path) -> Iterator[Callable[[GraphOptions], Graph]]:
    started: list[Graph] = []

    def start(options: GraphOptions) -> Graph:
        running = Graph(options, tmp_path)
        running.launcher.start()
        started.append(running)
        return running

    yield start
    for running in started:
        running.launcher.stop()
        # Restarted processes included: nothing of a graph outlives its test.
        assert all(c.process.poll() is not None for c in running.launcher.children.values())


class Listener:
    """A node in the test process on the graph's domain, recording some topics."""

    def __init__(self, domain: int) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor

        os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node('graph_test_listener', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.lock = threading.Lock()
        self.messages: dict[str, list[Any]] = {}
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self) -> None:
        while self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception:  # noqa: B902 - shutdown races end the thread
                return

    def listen(self, message_type: Any, topic: str, qos: Any) -> None:
        def keep(message: Any) -> None:
            with self.lock:
                self.messages.setdefault(topic, []).append(message)

        self.node.create_subscription(message_type, topic, keep, qos)

    def got(self, topic: str) -> list[Any]:
        with self.lock:
            return list(self.messages.get(topic, []))

    def close(self) -> None:
        import rclpy

        rclpy.try_shutdown(context=self.context)
        self.thread.join(timeout=2.0)


def replay_in_process(model: pathlib.Path, seeds: list[int],
                      faults_at: Callable[[int], frozenset[str]],
                      tell_faults: bool = True) -> list[dict[str, Any]]:
    """The evaluator's trial loop with a per-step fault set (for the schedule).

    A ``fault_input`` model is told each step's set unless ``tell_faults`` is False.
    """
    from magcla_ros.core.env.hand_env import HandEnv, is_success
    from magcla_ros.core.learning.policy import load_policy

    policy = load_policy(model)
    env = HandEnv('block')
    out = []
    for seed in seeds:
        obs = env.reset(seed)
        previous = np.zeros(20, dtype=np.float32)
        rows = []
        for step in range(100):
            disabled = (np.array([agent in faults_at(step) for agent in policy.fault_agents],
                                 np.float32) if policy.fault_input and tell_faults else None)
            action = policy(obs['observation'], obs['desired_goal'], previous, disabled)
            executed = env.partition.apply_faults(action, faults_at(step)).astype(np.float32)
            obs, *_ = env.step(executed)
            previous = executed
            rows.append(executed)
        out.append({'success': bool(is_success(obs['achieved_goal'], obs['desired_goal']) > 0.5),
                    'actions_sha256': hashlib.sha256(np.stack(rows).tobytes()).hexdigest(),
                    'final_achieved_goal': obs['achieved_goal'].tolist()})
    return out


@pytest.mark.slow
def test_lockstep_graph_gives_the_evaluators_episodes_bit_for_bit(
        graph: Callable[[GraphOptions], Graph], model: pathlib.Path) -> None:
    from magcla_ros.core.env.hand_env import HandEnv, is_success
    from magcla_ros.core.evaluation.evaluate import run_trial, test_seeds
    from magcla_ros.core.learning.policy import load_policy

    episodes = 3
    # A generous timeout: on a loaded machine a late agent would be (rightly) a malfunction.
    plain = graph(GraphOptions(model=str(model), episodes=episodes, record=False,
                               agent_timeout=5.0))
    plain.wait_until(lambda: plain.launcher.exit_codes.get('sim') is not None, 150,
                     'the fault-free run')
    assert plain.launcher.exit_codes['sim'] == 0, plain.text()
    got = plain.episodes()
    seeds = test_seeds(episodes)
    assert [e['seed'] for e in got] == seeds
    policy, env = load_policy(model), HandEnv('block')
    for episode, seed in zip(got, seeds):
        trial = run_trial(policy, env, seed, (), 100, is_success, record=True)
        assert episode['success'] == trial.success
        assert episode['actions_sha256'] == hashlib.sha256(
            trial.executed_actions.tobytes()).hexdigest(), f'seed {seed}'
        assert episode['stale_agents'] == [] and episode['faults'] == 'none'
    assert 'episode 3/3 seed' in plain.text()

    # Faults: index disabled from the start (parameter) and thumb from step 30 (schedule);
    # the agents read the human-readable topics here (inputs:=topics), so both input paths
    # are checked against the evaluator.
    faulty = graph(GraphOptions(model=str(model), episodes=2, record=False, faults='index',
                                fault_schedule='30:thumb', agent_timeout=5.0,
                                agent_overrides={'inputs': 'topics'}))
    faulty.wait_until(lambda: faulty.launcher.exit_codes.get('sim') is not None, 150,
                      'the faulty run')
    expected = replay_in_process(
        model, seeds[:2],
        lambda step: frozenset({'index', 'thumb'} if step >= 30 else {'index'}))
    got = faulty.episodes()
    assert [e['actions_sha256'] for e in got] == [e['actions_sha256'] for e in expected]
    assert [e['success'] for e in got] == [e['success'] for e in expected]
    assert {e['faults'] for e in got} == {'thumb,index'}
    assert got[0]['actions_sha256'] != plain.episodes()[0]['actions_sha256']
    assert 'inputs topics' in faulty.text() and 'inputs observation' in plain.text()


@pytest.mark.slow
def test_lockstep_graph_tells_a_fault_input_model_the_fault_set_of_each_step(
        graph: Callable[[GraphOptions], Graph], tmp_path: pathlib.Path) -> None:
    from magcla_ros.core.evaluation.evaluate import test_seeds

    # Untrained, its mask weights are random: the mask it is told moves every action.
    model = export_untrained_model(tmp_path / 'fault-input', fault_input=True)
    seeds = test_seeds(2)
    faults_at = (lambda step: frozenset({'index', 'thumb'} if step >= 30 else {'index'}))
    running = graph(GraphOptions(model=str(model), episodes=2, record=False, faults='index',
                                 fault_schedule='30:thumb', agent_timeout=5.0))
    running.wait_until(lambda: running.launcher.exit_codes.get('sim') is not None, 150,
                       'the run')
    assert running.launcher.exit_codes['sim'] == 0, running.text()
    expected = replay_in_process(model, seeds, faults_at)
    untold = replay_in_process(model, seeds, faults_at, tell_faults=False)
    got = running.episodes()
    assert [e['actions_sha256'] for e in got] == [e['actions_sha256'] for e in expected]
    assert [e['success'] for e in got] == [e['success'] for e in expected]
    assert all(e['actions_sha256'] != u['actions_sha256'] for e, u in zip(expected, untold))


@pytest.mark.slow
def test_dead_or_hung_agent_is_held_open_reported_stale_and_rejoins(
        graph: Callable[[GraphOptions], Graph], model: pathlib.Path) -> None:
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import JointState

    from magcla_ros.core.env.hand import partition_from_model
    from magcla_ros.core.env.tasks import load_hand_model
    from magcla_ros.nodes import conversions, topics

    running = graph(GraphOptions(model=str(model), episodes=0, record=False,
                                 agent_timeout=1.0))
    listener = Listener(running.domain)
    try:
        listener.listen(DiagnosticArray, topics.DIAGNOSTICS, topics.COMMAND_QOS)
        listener.listen(JointState, topics.effective_topic('index'), topics.STEP_QOS)
        listener.listen(JointState, topics.EFFECTIVE, topics.STEP_QOS)
        running.wait_until(lambda: len(running.episodes()) >= 1, 120, 'the first episode')

        os.kill(running.pid('index'), signal.SIGKILL)
        killed_at = len(running.episodes())
        running.wait_until(lambda: len(running.episodes()) >= killed_at + 2, 120,
                           'episodes without the index agent')
        assert 'index' in running.episodes()[-1]['stale_agents'], running.text()
        stale = [s for m in listener.got(topics.DIAGNOSTICS) for s in m.status
                 if s.name == 'magcla/agent/index' and s.level == s.STALE]
        assert stale and 'stale' in stale[-1].message
        # While it is dead its finger is commanded open.
        partition = partition_from_model(load_hand_model('block'))
        open_index = partition.open_action[[2, 3, 4]].astype(np.float32)
        last = listener.got(topics.effective_topic('index'))[-1]
        assert np.array(last.position, dtype=np.float32).tolist() == open_index.tolist()
        # The agents' combined topic carries the same executed action, all actuators named.
        tick = conversions.stamp_to_tick(last.header.stamp)

        def combined() -> list[Any]:
            return [m for m in listener.got(topics.EFFECTIVE)
                    if conversions.stamp_to_tick(m.header.stamp) == tick]
        running.wait_until(lambda: bool(combined()), 10, 'the combined effective action')
        whole = combined()[-1]
        assert tuple(whole.name) == partition.actuator_names
        assert [whole.position[i] for i in partition.actuators_of('index')] == list(
            last.position)

        running.launcher.restart('index')
        running.wait_until(lambda: 'agent index is back' in running.text(), 60,
                           'the restarted agent to rejoin')
        rejoined_at = len(running.episodes())
        running.wait_until(lambda: len(running.episodes()) >= rejoined_at + 2, 120,
                           'episodes after the restart')
        # (Only index is checked: on a loaded machine another agent may be late once.)
        assert 'index' not in running.episodes()[-1]['stale_agents']

        # A hung agent (stopped, not dead) is the same malfunction; it resumes when continued.
        os.kill(running.pid('ring'), signal.SIGSTOP)
        hung_at = len(running.episodes())
        running.wait_until(lambda: len(running.episodes()) >= hung_at + 2, 120,
                           'episodes with a hung ring agent')
        assert 'ring' in running.episodes()[-1]['stale_agents']
        os.kill(running.pid('ring'), signal.SIGCONT)
        running.wait_until(lambda: 'agent ring is back' in running.text(), 60,
                           'the continued agent to rejoin')
        resumed_at = len(running.episodes())
        running.wait_until(lambda: len(running.episodes()) >= resumed_at + 2, 120,
                           'episodes after SIGCONT')
        assert 'ring' not in running.episodes()[-1]['stale_agents']
        assert all(code is None for code in
                   (running.launcher.children[n].process.poll() for n in ('sim', *FINGERS)))
    finally:
        listener.close()


@pytest.mark.slow
def test_dead_simulator_agents_wait_and_resume(
        graph: Callable[[GraphOptions], Graph], model: pathlib.Path) -> None:
    running = graph(GraphOptions(model=str(model), episodes=0, record=False,
                                 agent_timeout=5.0))
    running.wait_until(lambda: len(running.episodes()) >= 1, 120, 'the first episode')
    os.kill(running.pid('sim'), signal.SIGKILL)
    running.wait_until(lambda: running.launcher.exit_codes.get('sim') is not None, 10,
                       'the simulator to die')
    time.sleep(1.0)
    assert all(running.launcher.children[f].process.poll() is None for f in FINGERS)
    before = len(running.episodes())
    running.launcher.restart('sim')
    running.wait_until(lambda: len(running.episodes()) >= before + 2, 120,
                       'episodes of the new simulator')
    # The restarted simulator starts over at the test set's first seed; agents followed it.
    new = running.episodes()[before:]
    assert new[0]['seed'] == running.episodes()[0]['seed']
    assert new[0]['actions_sha256'] == running.episodes()[0]['actions_sha256']
    assert all(e['stale_agents'] == [] for e in new)


@pytest.mark.slow
def test_malformed_messages_are_rejected_and_faults_are_requested_by_cli(
        graph: Callable[[GraphOptions], Graph], model: pathlib.Path,
        tmp_path: pathlib.Path) -> None:
    import math

    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray, String

    from magcla_ros.core.env import observation
    from magcla_ros.nodes import conversions, topics

    running = graph(GraphOptions(model=str(model), episodes=0, record=True,
                                 bag_dir=str(tmp_path / 'bags')))
    listener = Listener(running.domain)
    try:
        listener.listen(DiagnosticStatus, topics.FAULT_STATE, topics.LATCHED_QOS)
        listener.listen(DiagnosticArray, topics.EPISODE_STATUS, topics.STEP_QOS)
        running.wait_until(lambda: len(running.episodes()) >= 1, 120, 'the first episode')
        node = listener.node
        bad_command = node.create_publisher(JointState, topics.command_topic('thumb'),
                                            topics.COMMAND_QOS)
        bad_state = node.create_publisher(Float64MultiArray, topics.OBSERVATION,
                                          topics.STEP_QOS)
        faults = node.create_publisher(String, topics.FAULT_INPUT, topics.FAULT_INPUT_QOS)
        running.wait_until(lambda: all(publisher.get_subscription_count() > 0
                                       for publisher in (bad_command, bad_state, faults)),
                           60, 'the graph to match the test publishers')
        names = ['A_THJ4', 'A_THJ3', 'A_THJ2', 'A_THJ1', 'A_THJ0']
        tick = observation.tick_of(10 ** 6, 0)
        for message in (
                JointState(name=names[:4], position=[0.0] * 4),
                JointState(name=names, position=[0.0, math.nan, 0.0, 0.0, 0.0]),
                JointState(name=names, position=[0.0, 5.0, 0.0, 0.0, 0.0]),
                conversions.action_message(names, np.zeros(5), tick)):
            bad_command.publish(message)
        bad_state.publish(Float64MultiArray(data=[0.0, math.inf]))
        faults.publish(String(data='pinky'))
        refusals = ('rejected command of thumb: command: names do not match',
                    "ignored /fault 'pinky'",
                    'dropped observation: observation: layout must be')  # agents refused it
        running.wait_until(lambda: all(said in running.text() for said in refusals), 60,
                           'the bad messages refused')

        result = subprocess.run(
            [sys.executable, '-m', 'magcla_ros.cli', 'fault', 'thumb',
             '--domain-id', str(running.domain)],
            env=running.env, capture_output=True, text=True, timeout=60)
        assert result.returncode == 0, result.stdout + result.stderr

        def thumb_in_status() -> bool:
            statuses = listener.got(topics.EPISODE_STATUS)
            return bool(statuses) and conversions.episode_status_values(
                statuses[-1])['faults'] == 'thumb'

        running.wait_until(thumb_in_status, 30, 'the thumb fault to apply')
        assert listener.got(topics.FAULT_STATE)[-1].message == 'thumb'
        refused = subprocess.run(
            [sys.executable, '-m', 'magcla_ros.cli', 'fault', 'pinky',
             '--domain-id', str(running.domain)],
            env=running.env, capture_output=True, text=True, timeout=60)
        assert refused.returncode == 2 and 'pinky' in refused.stderr
        assert all(child.process.poll() is None for child in running.launcher.children.values())
        # The recorder saw it all, bad messages included (a bag is a record, not a filter).
        running.launcher.stop()
        bags = list((tmp_path / 'bags').glob('magcla_block_*.mcap'))
        assert len(bags) == 1
        from magcla_ros.bag import reader

        contents = reader.scan(bags[0])
        assert contents.finalized and contents.stopped == ''
        run_info = contents.metadata['magcla']
        assert run_info['task'] == 'block' and run_info['mode'] == 'lockstep'
        assert run_info['model'] == str(model) and run_info['algo'] == 'magcla'
        assert {c.topic for c in contents.channels.values()} >= {
            topics.JOINT_STATES, topics.FAULT_INPUT, topics.FAULT_STATE, topics.MARKERS,
            topics.command_topic('thumb'), topics.effective_topic('little'), topics.CLOCK}
    finally:
        listener.close()


def test_fifo_priority_goes_to_the_step_path_only_and_is_checked(model: pathlib.Path) -> None:
    from magcla_ros.core.files.config import ConfigError

    specs, _ = graph_specs(GraphOptions(model=str(model), fifo_priority=40))
    priorities = {spec.name: spec.fifo_priority for spec in specs}
    assert priorities == {'recorder': 0, 'fault': 0, 'sim': 40, **dict.fromkeys(FINGERS, 40)}
    specs, _ = graph_specs(GraphOptions(model=str(model)))
    assert all(spec.fifo_priority == 0 for spec in specs)  # graph.yaml: off
    for bad in (-1, 100):
        with pytest.raises(ConfigError, match='fifo_priority'):
            graph_specs(GraphOptions(model=str(model), fifo_priority=bad))


@pytest.mark.parametrize('option, message', [
    ({'seed': -1}, 'sim_node: seed must not be negative, got -1'),
    ({'episodes': -2}, 'sim_node: episodes must not be negative, got -2'),
    ({'agent_timeout': 0.0}, 'sim_node: agent_timeout must be positive, got 0.0'),
    ({'agent_timeout': float('nan')}, 'sim_node: agent_timeout must be positive, got nan'),
    ({'noise': -0.5}, 'agent_node: noise must not be negative, got -0.5'),
    ({'sim_overrides': {'period': -0.04}}, 'sim_node: period must be positive, got -0.04'),
    ({'sim_overrides': {'startup_timeout': -1.0}}, 'sim_node: startup_timeout must be 0'),
    ({'sim_overrides': {'markers_every': -1}}, 'sim_node: markers_every must not be negative'),
    ({'sim_overrides': {'recorder_timeout': -2.0}}, 'sim_node: recorder_timeout must not be'),
    ({'agent_overrides': {'discovery_wait': -1.0}}, 'agent_node: discovery_wait must not be'),
])
def test_launch_refuses_node_values_out_of_range_before_anything_starts(
        model: pathlib.Path, option: dict, message: str) -> None:
    # Was: the graph started, the node the value reached exited 2, the rest waited for it.
    from magcla_ros.core.files.config import ConfigError

    with pytest.raises(ConfigError, match=re.escape(message)):
        graph_specs(GraphOptions(model=str(model), **option))
    graph_specs(GraphOptions(model=str(model), seed=0, episodes=0, noise=0.0))  # the edges


def test_launcher_lines_line_up_after_their_labels() -> None:
    from magcla_ros.launcher import ProcessSpec

    output = io.StringIO()
    launcher = Launcher([ProcessSpec('a', [sys.executable, '-c', 'print("hello")'])],
                        dict(os.environ), output=output)
    launcher.start()
    assert launcher.wait_for('a', timeout=30) == 0
    lines = output.getvalue().splitlines()
    assert '[a]      hello' in lines, lines  # '[launch] ' is as wide
    assert lines[0].startswith('[launch] started a (pid ')


def test_a_refused_fifo_priority_starts_nothing() -> None:
    from magcla_ros.launcher import ProcessSpec, SchedulingError

    # Priority 150 is outside SCHED_FIFO's 1..99 for root and not allowed for anyone else.
    marker = f'refused-fifo-{os.getpid()}-{time.monotonic_ns()}'
    launcher = Launcher([ProcessSpec('sleeper', [sys.executable, '-c', 'import time; '
                                                 'time.sleep(60)', marker], fifo_priority=150)],
                        dict(os.environ), output=io.StringIO())
    with pytest.raises(SchedulingError, match='150'):
        launcher.start()
    assert 'sleeper' not in launcher.children
    # The process it had spawned is gone (killed and reaped), not left sleeping.
    alive = []
    for cmdline in pathlib.Path('/proc').glob('[0-9]*/cmdline'):
        with contextlib.suppress(OSError):
            if marker.encode() in cmdline.read_bytes():
                alive.append(cmdline.parent.name)
    assert alive == []


@contextlib.contextmanager
def started_agents(model: pathlib.Path, fingers: tuple[str, ...],
                   fifo_priority: int = 0) -> Iterator[Launcher]:
    """Agent nodes of ``fingers`` alone on a fresh domain, each up (its start line printed)."""
    specs, _ = graph_specs(GraphOptions(model=str(model), fifo_priority=fifo_priority))
    domain = new_domain()
    output = io.StringIO()
    launcher = Launcher([spec for spec in specs if spec.name in fingers],
                        graph_environment(domain), stop_timeout=5.0, output=output)
    launcher.start()
    try:
        deadline = time.monotonic() + 120
        while output.getvalue().count(': magcla actor of') < len(fingers):
            assert not launcher.poll(), output.getvalue()
            assert time.monotonic() < deadline, output.getvalue()
            time.sleep(0.1)
        yield launcher
    finally:
        launcher.stop()


def shm_files_owned_by(pid: int | None = None) -> set[str]:
    """The /dev/shm Fast DDS files of process ``pid``: those whose ``_el`` lock it holds.

    (Not the files it maps: a participant maps the segments of the others it talks to.)
    None: those of every live process.
    """
    inodes = set()
    for line in pathlib.Path('/proc/locks').read_text().splitlines():
        fields = line.split()
        if 'FLOCK' in fields and pid in (None, int(fields[fields.index('FLOCK') + 3])):
            inodes.add(int(fields[fields.index('FLOCK') + 4].rsplit(':', 1)[1]))
    owned = set()
    for path in pathlib.Path('/dev/shm').glob('fastrtps_*_el'):
        with contextlib.suppress(OSError):
            if path.stat().st_ino in inodes:
                owned |= {path.name, path.name[:-len('_el')]}
    return owned


@pytest.mark.slow
def test_the_launcher_removes_what_a_killed_node_left_in_dev_shm(model: pathlib.Path) -> None:
    """A kill -9'd agent's segment goes, a live agent's stays, ports stay; the stop says so."""
    from magcla_ros.launcher import remove_abandoned_shm, shm_file_names

    def segments(names: set[str]) -> set[str]:
        return {name for name in names if not name.startswith('fastrtps_port')}

    before = shm_file_names()
    with started_agents(model, ('thumb', 'index')) as launcher:
        index = shm_files_owned_by(launcher.children['index'].process.pid) - before
        thumb = shm_files_owned_by(launcher.children['thumb'].process.pid) - before
        assert len(segments(index)) == len(segments(thumb)) == 2, (index, thumb)  # and _el
        os.kill(launcher.children['index'].process.pid, signal.SIGKILL)
        launcher.wait_for('index', timeout=10)
        time.sleep(1.5)  # older than remove_abandoned_shm's min_age
        # Only abandoned files go: index's, and any a node that another test (another xdist
        # worker) killed meanwhile left; none that a live process holds.
        # (A live peer's Fast DDS sometimes removes a dead one's segment itself.)
        held = shm_files_owned_by()
        removed = set(remove_abandoned_shm(before))
        assert not removed & held, removed & held
        assert not segments(index) & shm_file_names() and thumb <= shm_file_names()
        # Ports are opened by name again by a node that comes back: the launcher leaves them.
        # (Not that they are still there: a live peer's Fast DDS may reset a dead one's port,
        # CI 2026-12-25: fastrtps_port7003_el gone with nothing of ours removing it.)
        ports = index - segments(index)
        assert ports and not ports & removed, (ports, removed)
        # The last one of the domain killed: nobody is left to tidy up but the launcher,
        # stopped at once (another test's launcher, stopping meanwhile, would tidy up too).
        os.kill(launcher.children['thumb'].process.pid, signal.SIGKILL)
        launcher.wait_for('thumb', timeout=10)
        assert thumb <= shm_file_names()
    assert not segments(thumb) & shm_file_names()
    # thumb's, and any that another test's killed node left meanwhile.
    said = re.search(r'\[launch\] removed (\d+) shared-memory (segments?) that killed nodes left',
                     launcher.output.getvalue())
    assert said and int(said[1]) >= 1, launcher.output.getvalue()
    assert said[2] == ('segment' if int(said[1]) == 1 else 'segments')


def test_launch_warns_when_fifo_processes_outnumber_the_cores(model: pathlib.Path) -> None:
    from magcla_ros.launcher import fifo_core_warning

    def fifo_names(specs: list) -> list[str]:  # what magcla launch passes
        return [spec.name for spec in specs if spec.fifo_priority > 0]

    specs, _ = graph_specs(GraphOptions(model=str(model), fifo_priority=40))
    warning = fifo_core_warning(fifo_names(specs), 2)
    assert warning is not None and '7 processes' in warning and '2 cores' in warning
    assert 'sim' in warning and 'fault' not in warning and 'recorder' not in warning
    assert fifo_core_warning(fifo_names(specs), 7) is None
    assert fifo_core_warning(fifo_names(graph_specs(GraphOptions(model=str(model)))[0]), 1) is None


@pytest.mark.skipif(os.geteuid() != 0, reason='SCHED_FIFO needs root here')
def test_the_launcher_gives_fifo_to_the_step_path_only(model: pathlib.Path) -> None:
    """A FIFO graph's specs started by the launcher, each node's command a sleeper.

    The simulator and the six agents run under SCHED_FIFO at the graph's priority, the
    recorder and the fault node under ordinary scheduling; sleepers cannot take the cores,
    so this holds on any number of them.
    """
    import dataclasses

    specs, _ = graph_specs(GraphOptions(model=str(model), fifo_priority=40))
    sleeper = [sys.executable, '-c', 'import time; time.sleep(120)']
    launcher = Launcher([dataclasses.replace(spec, argv=sleeper) for spec in specs],
                        dict(os.environ), output=io.StringIO())
    launcher.start()
    try:
        policies = {name: (os.sched_getscheduler(child.process.pid),
                           os.sched_getparam(child.process.pid).sched_priority)
                    for name, child in launcher.children.items()}
    finally:
        launcher.stop()
    assert policies == {'recorder': (os.SCHED_OTHER, 0), 'fault': (os.SCHED_OTHER, 0),
                        **dict.fromkeys(('sim', *FINGERS), (os.SCHED_FIFO, 40))}


@pytest.mark.slow
@pytest.mark.skipif(os.geteuid() != 0, reason='SCHED_FIFO needs root here')
def test_a_fifo_agent_runs_every_thread_under_fifo(model: pathlib.Path) -> None:
    """One real agent node under SCHED_FIFO: its DDS and executor threads inherit the policy.

    One FIFO process only, so it cannot take every core (see the realtime test below).
    """
    with started_agents(model, ('thumb',), fifo_priority=30) as launcher:
        assert launcher.children['thumb'].spec.fifo_priority == 30
        pid = launcher.children['thumb'].process.pid
        tasks = [int(t.name) for t in pathlib.Path(f'/proc/{pid}/task').iterdir()]
        # rclpy's node: the interpreter plus Fast DDS's event, receive and discovery threads.
        assert len(tasks) > 3
        assert {tid: os.sched_getscheduler(tid) for tid in tasks} == dict.fromkeys(
            tasks, os.SCHED_FIFO)
        assert {tid: os.sched_getparam(tid).sched_priority for tid in tasks} == dict.fromkeys(
            tasks, 30)


FIFO_GRAPH_CORES = 1 + len(FINGERS)
"""Cores a graph under SCHED_FIFO needs: one for each of its seven FIFO processes."""


@pytest.mark.slow
@pytest.mark.xdist_group('timing')  # conftest.TIMING_GROUP: real time, measured
@pytest.mark.parametrize('scheduling', ['ordinary', 'fifo'])
def test_realtime_counts_the_steps_a_paused_agent_answers_late(
        graph: Callable[[GraphOptions], Graph], model: pathlib.Path, scheduling: str) -> None:
    """A paused agent (shorter than agent_timeout): late commands, no timeout, steps on time.

    Under ordinary scheduling, as docs/graph.md advises for fewer cores than FIFO processes;
    and under SCHED_FIFO (the benchmark's setting, checked per process and thread) as root
    with a core for each of its seven FIFO processes. On this 2-core machine the FIFO graph
    twice sat with two agents spinning on both cores (226 s of CPU each) before they had
    started: there it is skipped, and test_the_launcher_gives_fifo_to_the_step_path_only and
    test_a_fifo_agent_runs_every_thread_under_fifo check FIFO in forms that cannot take every
    core.
    """
    fifo = 0
    if scheduling == 'fifo':
        if os.geteuid() != 0:
            pytest.skip('SCHED_FIFO needs root here')
        if len(os.sched_getaffinity(0)) < FIFO_GRAPH_CORES:
            pytest.skip(f'a graph under SCHED_FIFO needs {FIFO_GRAPH_CORES} cores, one per FIFO '
                        f'process (here {len(os.sched_getaffinity(0))}): two spinning agents '
                        'can hold every core (docs/graph.md, scheduling)')
        fifo = 30
    running = graph(GraphOptions(model=str(model), episodes=3, mode='realtime', record=False,
                                 agent_timeout=0.5, fifo_priority=fifo))
    # Generous waits: seven processes importing torch under SCHED_FIFO leave the test process
    # (SCHED_OTHER) only the kernel's 5 % RT-throttling share of the cores (one CI run timed out).
    running.wait_until(lambda: len(running.episodes()) >= 1, 240, 'the first episode')
    if fifo:
        for name in ('sim', *FINGERS):
            assert os.sched_getscheduler(running.pid(name)) == os.SCHED_FIFO, name
            # The threads started after the exec (DDS, executor) inherited it.
            tasks = pathlib.Path(f'/proc/{running.pid(name)}/task').iterdir()
            assert all(os.sched_getscheduler(int(t.name)) == os.SCHED_FIFO for t in tasks)
        assert os.sched_getscheduler(running.pid('fault')) == os.SCHED_OTHER
    os.kill(running.pid('thumb'), signal.SIGSTOP)
    time.sleep(0.3)
    os.kill(running.pid('thumb'), signal.SIGCONT)
    assert running.launcher.wait_for('sim', timeout=120) == 0, running.text()
    summary = json.loads(running.results.read_text().splitlines()[-1])['summary']
    assert summary['steps'] == 300 and summary['timeouts']['thumb'] == 0, running.text()
    # 0.3 s is 7.5 periods: at least 6 steps executed an older answer of the thumb.
    assert 6 <= summary['late_commands'] < 300
    assert len(summary['late_command_times']) == summary['late_commands']
    assert abs(summary['period_ms_p50'] - 40.0) < 4.0  # the median: 10 %, however loaded
