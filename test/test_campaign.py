"""Faults survived (issue #8): processes killed on purpose, with the figures docs/reliability.md.

- Every agent killed with ``kill -9`` in turn, in lockstep (all six, then restarted by the
  test) and in realtime (``magcla launch --respawn-agents`` restarts each): the simulator steps
  on, the finger is held open, ``/diagnostics`` reports it STALE within a measured bound
  (printed; ``pytest -s`` shows it), and the restarted agent's commands are executed again.
- The fault node killed: the simulator keeps the last fault set; a restarted fault node
  publishes its latched state again. Bad and rapid ``/fault`` requests change nothing else.
- The recorder's disk full (a file-size limit on its process): a clear error, exit code 1, and
  every flushed message readable.
- A training run killed with ``kill -9`` (during a checkpoint write, and between checkpoints):
  ``--resume`` completes with exactly the uninterrupted run's parameters; the half-written
  checkpoint is never loaded.

Every graph runs on its own ROS_DOMAIN_ID (``domains.new_domain``: never reused).
"""
from __future__ import annotations

import functools
import os
import pathlib
import re
import resource
import signal
import subprocess
import sys
import threading
import time
from typing import Any, Callable, Iterator

import numpy as np
from domains import new_domain
import pytest
from test_graph import FINGERS, Graph, Listener

from magcla_ros.commands.launch import GraphOptions
from magcla_ros.launcher import graph_environment

AGENT_TIMEOUT = 0.5
"""The shipped agent_timeout (config/graph.yaml): the bound is measured with the default."""
STALE_MARGIN = 4.0
"""Allowed on top of agent_timeout between a kill and its STALE status arriving here.

Gross on purpose: the wall time includes this process's and the simulator's scheduling on
two shared cores (1.51 s in a lockstep CI run, 2026-12-15; 2.37 s in realtime once another
graph competed). It catches a STALE that waits for ``startup_timeout`` (60 s) or never comes;
the times themselves are printed for docs/reliability.md, not asserted. (A check of the STALE
tick against the commands this process received failed in CI: a starved listener loses
commands, 2026-12-15.)
"""
BOUNDS: dict[str, list[float]] = {}
"""Measured kill -> STALE times per mode, printed at the end of each graph test."""


class TimedListener(Listener):
    """A Listener keeping ``(arrival time, message)`` pairs: the bounds are measured here."""

    def listen(self, message_type: Any, topic: str, qos: Any) -> None:
        def keep(message: Any) -> None:
            arrived = time.monotonic()
            with self.lock:
                self.messages.setdefault(topic, []).append((arrived, message))

        self.node.create_subscription(message_type, topic, keep, qos)


def start_listening(domain: int) -> TimedListener:
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import JointState

    from magcla_ros.nodes import topics

    listener = TimedListener(domain)
    listener.listen(DiagnosticArray, topics.DIAGNOSTICS, topics.COMMAND_QOS)
    listener.listen(JointState, topics.EFFECTIVE, topics.STEP_QOS)
    for finger in FINGERS:
        listener.listen(JointState, topics.command_topic(finger), topics.COMMAND_QOS)
    return listener


def agent_status(listener: TimedListener, finger: str, after: float, stale: bool
                 ) -> tuple[float, int] | None:
    """First ``/diagnostics`` status of ``finger`` (STALE or OK) arrived after ``after``."""
    from magcla_ros.nodes import conversions, topics

    for arrived, message in listener.got(topics.DIAGNOSTICS):
        if arrived <= after:
            continue
        for status in message.status:
            if status.name == f'magcla/agent/{finger}' and \
                    (status.level == status.STALE) == stale:
                return arrived, conversions.stamp_to_tick(message.header.stamp)
    return None


@functools.lru_cache(maxsize=1)
def hand_partition() -> Any:
    """The block hand's partition (loaded once: the checks below run in polling loops)."""
    from magcla_ros.core.env.hand import partition_from_model
    from magcla_ros.core.env.tasks import load_hand_model

    return partition_from_model(load_hand_model('block'))


def executed(listener: TimedListener, finger: str) -> dict[int, np.ndarray]:
    """Tick -> what the hand executed for ``finger``'s actuators (float32)."""
    from magcla_ros.nodes import conversions, topics

    columns = hand_partition().actuators_of(finger)
    return {conversions.stamp_to_tick(m.header.stamp):
            np.asarray(m.position, dtype=np.float32)[columns]
            for _, m in listener.got(topics.EFFECTIVE)}


class Kill:
    """One agent killed with ``kill -9``: when, and when and at which tick it was STALE."""

    def __init__(self, listener: TimedListener, finger: str, pid: int,
                 wait: Callable[..., None]) -> None:
        self.listener, self.finger = listener, finger
        self.killed_at = time.monotonic()
        os.kill(pid, signal.SIGKILL)
        wait(lambda: agent_status(listener, finger, self.killed_at, stale=True) is not None,
             30, f'{finger} reported STALE')
        self.stale_at, self.stale_tick = agent_status(listener, finger, self.killed_at,
                                                      stale=True)
        self.bound = self.stale_at - self.killed_at
        """Seconds from the kill to the STALE status arriving on /diagnostics."""
        self.restarted_at = 0.0

    def restarted(self) -> None:
        """Note that a new process of the agent has been started (from now on)."""
        self.restarted_at = time.monotonic()

    def check_rejoined(self, wait: Callable[..., None], same_tick: bool) -> None:
        """Held open while dead, the simulator stepping on; the new process's commands used.

        ``same_tick``: the command of a tick is what the hand executes at that tick
        (lockstep); in realtime the latest command is, whichever tick it answered.
        """
        from magcla_ros.nodes import conversions, topics

        listener, finger = self.listener, self.finger
        wait(lambda: agent_status(listener, finger, self.stale_at, stale=False) is not None,
             120, f'{finger} back (OK on /diagnostics)')
        _, back_tick = agent_status(listener, finger, self.stale_at, stale=False)

        def commands_used() -> list[int]:
            """Ticks from its return on where the hand executed a new process's command."""
            sent = [(conversions.stamp_to_tick(m.header.stamp),
                     np.asarray(m.position, np.float32))
                    for arrived, m in listener.got(topics.command_topic(finger))
                    if arrived > self.restarted_at]
            hand = executed(listener, finger)
            if same_tick:
                return [t for t, values in sent if t >= back_tick and t in hand
                        and np.array_equal(hand[t], values)]
            seen = {values.tobytes() for _, values in sent}
            return [t for t, values in hand.items()
                    if t >= back_tick and values.tobytes() in seen]

        wait(lambda: len(commands_used()) >= 3, 30, f"{finger}'s new commands executed")
        partition = hand_partition()
        open_pose = partition.open_action[partition.actuators_of(finger)].astype(np.float32)
        hand = executed(listener, finger)
        dead = [t for t in hand if self.stale_tick <= t < back_tick]
        # The simulator stepped on while the agent was dead, with the finger held open. On a
        # quiet machine the respawned agent (discovery ends once all is seen) can be back one
        # tick after it went stale: one held tick is the behaviour, more is only timing.
        assert len(dead) >= 1, (finger, self.stale_tick, back_tick)
        assert all(np.array_equal(hand[t], open_pose) for t in dead), finger


def report_bounds(mode: str) -> str:
    """Print (pytest -s shows it) and return the measured kill -> STALE times of a mode."""
    values = BOUNDS.get(mode, [])
    text = (f'{mode}: kill -9 -> STALE on /diagnostics, {len(values)} kills: max '
            f'{max(values):.3f} s, mean {np.mean(values):.3f} s (agent_timeout {AGENT_TIMEOUT} s)')
    print(text)
    return text


# ---------------------------------------------------------------- realtime, magcla launch

STARTED = re.compile(r'^\[launch\]\s+started (\w+) \(pid (\d+)\)')


@pytest.mark.slow
@pytest.mark.xdist_group('timing')  # conftest.TIMING_GROUP: real time, measured
def test_realtime_magcla_launch_respawns_each_killed_agent_which_rejoins(
        model: pathlib.Path, tmp_path: pathlib.Path) -> None:
    domain = new_domain()
    command = [sys.executable, '-m', 'magcla_ros.cli', 'launch', '--model', str(model),
               '--mode', 'realtime', '--no-record', '--respawn-agents', '--episodes', '0',
               '--agent-timeout', str(AGENT_TIMEOUT), '--domain-id', str(domain),
               '--results', str(tmp_path / 'results.jsonl')]
    launch = subprocess.Popen(command, env=graph_environment(domain), stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT, text=True, start_new_session=True)
    lines: list[str] = []
    pids: dict[str, list[int]] = {}

    def pump() -> None:
        for line in launch.stdout:
            lines.append(line)
            started = STARTED.match(line)
            if started:
                pids.setdefault(started.group(1), []).append(int(started.group(2)))

    reader = threading.Thread(target=pump, daemon=True)
    reader.start()

    def wait(condition: Callable[[], bool], timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not condition():
            assert launch.poll() is None, ''.join(lines)
            assert time.monotonic() < deadline, f'timed out waiting for {what}:\n' + \
                ''.join(lines)
            time.sleep(0.05)

    listener = start_listening(domain)
    try:
        wait(lambda: len(executed(listener, 'thumb')) > 50, 120, 'stepping')
        bounds = BOUNDS.setdefault('realtime', [])
        started_at = time.monotonic()
        first_tick = max(executed(listener, 'thumb'))
        # In turn: the next agent dies once the previous one, started again by the launcher
        # (1 s after its death), has rejoined. Not sooner: with up to five agents starting
        # (torch imports) on the two cores, the simulator itself was starved and one STALE
        # came 2.05 s after its kill (CI, 2026-12-13).
        kills = []
        for finger in FINGERS:
            count = len(pids[finger])
            kills.append(Kill(listener, finger, pids[finger][-1], wait))
            bounds.append(kills[-1].bound)
            wait(lambda: len(pids[finger]) > count, 30, f'{finger} respawned')
            kills[-1].restarted()
            kills[-1].check_rejoined(wait, same_tick=False)
        for kill in kills:
            assert f'{kill.finger} exited with signal SIGKILL' in ''.join(lines)
        assert max(bounds) <= AGENT_TIMEOUT + STALE_MARGIN, report_bounds('realtime')
        # Real time went on through six deaths and restarts: at least half of the 25 steps
        # per second (on two loaded cores; the bench measures jitter, not this test).
        steps = max(executed(listener, 'thumb')) - first_tick
        assert steps >= 0.5 * 25 * (time.monotonic() - started_at), steps
        assert len(pids['sim']) == 1
        report_bounds('realtime')
    finally:
        listener.close()
        launch.send_signal(signal.SIGINT)
        try:
            launch.wait(timeout=30)
        finally:
            if launch.poll() is None:  # never leave a graph behind
                for name, ids in pids.items():
                    for pid in ids:
                        try:
                            os.kill(pid, signal.SIGKILL)
                        except ProcessLookupError:
                            pass
                launch.kill()
                launch.wait()
            reader.join(timeout=5)
    text = ''.join(lines)
    assert launch.returncode == 130, text
    assert 'exit codes: ' in text and 'sim 0' in text.split('exit codes: ')[1]


# ---------------------------------------------------------------- recorder: disk full

@pytest.mark.slow
def test_recorder_with_a_full_disk_says_so_and_keeps_every_flushed_message(
        tmp_path: pathlib.Path) -> None:
    import rclpy
    from rclpy.context import Context
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState

    from magcla_ros.bag import reader
    from magcla_ros.launcher import node_command
    from magcla_ros.nodes import topics

    limit = 600_000  # bytes: the 'disk' fills after a few flushes

    def small_disk() -> None:  # in the recorder's process, before it starts
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # EFBIG instead of death
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    domain = new_domain()
    env = graph_environment(domain)
    path = tmp_path / 'full.mcap'
    recorder = subprocess.Popen(
        node_command('recorder_node', {'path': str(path), 'compression': 'none',
                                       'flush_period': 0.2, 'discover_period': 0.2}),
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        preexec_fn=small_disk)
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    context = Context()
    rclpy.init(context=context, domain_id=domain)
    try:
        node = rclpy.create_node('disk_full_publisher', context=context)
        states = node.create_publisher(JointState, topics.JOINT_STATES, topics.STEP_QOS)
        deadline = time.monotonic() + 30
        while states.get_subscription_count() == 0:
            assert time.monotonic() < deadline and recorder.poll() is None, 'no recorder'
            time.sleep(0.05)
        sent = 0
        deadline = time.monotonic() + 30
        while recorder.poll() is None:  # 4 kB messages at about 200 per second
            assert time.monotonic() < deadline, 'the recorder never filled its disk'
            states.publish(JointState(name=['n'], position=[float(sent)] + [0.5] * 499))
            sent += 1
            time.sleep(0.005)
        output = recorder.communicate(timeout=10)[0]
        node.destroy_node()
    finally:
        if recorder.poll() is None:
            recorder.kill()
        rclpy.try_shutdown(context=context)
    assert recorder.returncode == 1, output
    said = re.search(r'recorder_node: writing \S+ failed: \[Errno 27\] File too large; '
                     r'recording stopped. The bag keeps the (\d+) messages', output)
    assert said, output
    assert 'Traceback' not in output
    flushed = int(said.group(1))
    contents = reader.BagContents()
    got = [deserialize_message(m.data, JointState).position[0]
           for m in reader.read_messages(path, contents)]
    # Every flushed message is there, in order, nothing else; a cut chunk is dropped whole.
    # The chunk whose write failed can still be there whole: the write is chunk then message
    # index, and the limit may fall in the index (a CI run kept one chunk more, 2026-12-15).
    assert flushed > 0 and got == [float(i) for i in range(len(got))] and len(got) >= flushed
    assert len(got) <= sent
    assert path.stat().st_size <= limit and not contents.finalized
    assert contents.stopped.startswith('the file ends inside a record')
    recovered = reader.recover(path, tmp_path / 'recovered.mcap')
    assert recovered == len(got) and reader.scan(tmp_path / 'recovered.mcap').finalized


# ---------------------------------------------------------------- training: kill -9

TRAIN = ['--preset', 'smoke', '--epochs', '2', '--no-progress']
KILLED_IN_CHECKPOINT_WRITE = '''
import os, signal, sys
from magcla_ros.cli import main
real_replace, written = os.replace, []
def replace(source, target, *args, **kwargs):
    # The moment of maximum risk: checkpoint of epoch 2 complete in its temp file, not renamed.
    if os.path.basename(str(target)) == 'checkpoint.safetensors':
        written.append(target)
        if len(written) == 2:
            os.kill(os.getpid(), signal.SIGKILL)
    return real_replace(source, target, *args, **kwargs)
os.replace = replace
sys.exit(main(sys.argv[1:]))
'''


def train(run_dir: pathlib.Path, *extra: str, code: str | None = None) -> subprocess.Popen:
    head = [sys.executable, '-c', code] if code else [sys.executable, '-m', 'magcla_ros.cli']
    return subprocess.Popen([*head, 'train', *TRAIN, '--run-dir', str(run_dir), *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def final_state(run_dir: pathlib.Path) -> tuple[dict[str, Any], list[str]]:
    from magcla_ros.core.files.checkpoint import load_tensors
    from magcla_ros.core.files.run_files import CHECKPOINT_FILE

    tensors, _ = load_tensors(run_dir / CHECKPOINT_FILE)
    rows = (run_dir / 'progress.csv').read_text().splitlines()
    # Every column but the wall time is the same for a resumed run (run_folder.CSV_FIELDS).
    wall = rows[0].split(',').index('wall_time_s')
    return tensors, [','.join(v for i, v in enumerate(row.split(',')) if i != wall)
                     for row in rows]


@pytest.fixture(scope='module')
def straight_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], list[str]]:
    run_dir = tmp_path_factory.mktemp('train') / 'straight'
    process = train(run_dir)
    output = process.communicate(timeout=300)[0]
    assert process.returncode == 0, output
    return final_state(run_dir)


@pytest.mark.slow
@pytest.mark.parametrize('moment', ['during-checkpoint-write', 'between-checkpoints'])
def test_killed_training_resumes_to_the_same_parameters(
        straight_run: tuple[dict[str, Any], list[str]], tmp_path: pathlib.Path,
        moment: str) -> None:
    from magcla_ros.core.files.checkpoint import load_metadata
    from magcla_ros.core.files.run_files import CHECKPOINT_FILE

    run_dir = tmp_path / 'run'
    if moment == 'during-checkpoint-write':
        process = train(run_dir, code=KILLED_IN_CHECKPOINT_WRITE)
        output = process.communicate(timeout=300)[0]
    else:
        process = train(run_dir)
        deadline = time.monotonic() + 300
        while not (run_dir / CHECKPOINT_FILE).exists():  # epoch 1 checkpointed: kill now
            assert process.poll() is None and time.monotonic() < deadline
            time.sleep(0.01)
        process.send_signal(signal.SIGKILL)
        output = process.communicate(timeout=30)[0]
    assert process.returncode == -signal.SIGKILL, output
    assert load_metadata(run_dir / CHECKPOINT_FILE)['epoch'] == 1
    leftovers = list(run_dir.glob('.tmp-*'))
    if moment == 'during-checkpoint-write':
        # The epoch 2 checkpoint, never renamed; cut in half (as a kill during the write
        # itself leaves it), it would fail to load if anything ever read it.
        assert [p.name[:len('.tmp-checkpoint')] for p in leftovers] == ['.tmp-checkpoint']
        data = leftovers[0].read_bytes()
        leftovers[0].write_bytes(data[:len(data) // 2])

    resumed = train(run_dir, '--resume')
    output = resumed.communicate(timeout=300)[0]
    assert resumed.returncode == 0, output
    assert f'{run_dir}: 2 epochs' in output
    tensors, rows = final_state(run_dir)
    want_tensors, want_rows = straight_run
    assert sorted(tensors) == sorted(want_tensors)
    assert all(bool((tensors[k] == want_tensors[k]).all()) for k in tensors)
    assert rows == want_rows


@pytest.mark.slow
def test_a_stopped_recorder_holds_the_lockstep_graph_and_its_bag_loses_no_step(
        tmp_path: pathlib.Path, model: pathlib.Path) -> None:
    """SIGSTOP the recorder mid-run: the simulator waits for it, then every episode is whole.

    Timed against the same graph unheld (its second episode), not against a fixed rate: on a
    loaded machine it stepped 16 steps/s instead of 100-190 (2026-12-25).
    """
    from magcla_ros.bag.episodes import read_bag

    episodes, lag = 6, 50
    running = Graph(GraphOptions(model=str(model), episodes=episodes, record=True,
                                 bag_dir=str(tmp_path / 'bags'), agent_timeout=5.0,
                                 sim_overrides={'recorder_lag_steps': lag,
                                                'recorder_timeout': 60.0}), tmp_path)
    running.launcher.start()
    try:
        running.wait_until(lambda: len(running.episodes()) >= 1, 120, 'the first episode')
        first_done = time.monotonic()
        running.wait_until(lambda: len(running.episodes()) >= 2, 120, 'the second episode')
        unheld = time.monotonic() - first_done
        recorder = running.launcher.children['recorder'].process.pid
        os.kill(recorder, signal.SIGSTOP)
        try:
            before = len(running.episodes())
            time.sleep(3 * unheld)  # unheld, three episodes' time
            during = len(running.episodes())
        finally:
            os.kill(recorder, signal.SIGCONT)
        released = time.monotonic()
        # Held within lag steps (plus the step in progress) of where the recorder stopped.
        assert during - before <= 1, (unheld, running.text())
        running.wait_until(lambda: len(running.episodes()) >= episodes, 180, 'every episode')
        # The baseline that makes the hold a hold: released, the same graph ran faster than
        # the one episode at most in three episodes' time while the recorder slept.
        assert during < episodes, running.text()  # the hold began in the first episodes
        seconds_per_episode = (time.monotonic() - released) / (episodes - during)
        assert seconds_per_episode < 3 * unheld, (seconds_per_episode, unheld, running.text())
        running.wait_until(lambda: running.launcher.exit_codes.get('sim') is not None, 180,
                           'the run to end')
        assert running.launcher.exit_codes['sim'] == 0, running.text()
        assert 'going on without waiting' not in running.text()
    finally:
        running.launcher.stop()
    bags = list((tmp_path / 'bags').glob('magcla_block_*.mcap'))
    assert len(bags) == 1
    report = read_bag(bags[0])
    assert len(report.episodes) == episodes and report.skipped == [], report.text()


# ---------------------------------------------------------------- lockstep graph
# Last in the module: its graph runs until the module's end (a module fixture), and before
# the realtime test it competed with that test's simulator for the cores (one STALE came
# 2.37 s after its kill with it running, 2026-12-15; 0.52 s at most without).

@pytest.fixture(scope='module')
def lockstep(tmp_path_factory: pytest.TempPathFactory, model: pathlib.Path
             ) -> Iterator[tuple[Graph, TimedListener]]:
    """One lockstep graph (no recorder) for the agent and fault node campaigns."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus

    from magcla_ros.nodes import topics

    running = Graph(GraphOptions(model=str(model), episodes=0, record=False,
                                 agent_timeout=AGENT_TIMEOUT), tmp_path_factory.mktemp('lock'))
    running.launcher.start()
    listener = start_listening(running.domain)
    listener.listen(DiagnosticArray, topics.EPISODE_STATUS, topics.STEP_QOS)
    listener.listen(DiagnosticStatus, topics.FAULT_STATE, topics.LATCHED_QOS)
    try:
        yield running, listener
    finally:
        listener.close()
        running.launcher.stop()
        assert all(c.process.poll() is not None for c in running.launcher.children.values())


@pytest.mark.slow
def test_lockstep_each_agent_killed_in_turn_is_held_open_reported_and_rejoins(
        lockstep: tuple[Graph, TimedListener]) -> None:
    running, listener = lockstep
    running.wait_until(lambda: len(executed(listener, 'thumb')) > 50, 120, 'stepping')
    sim = running.pid('sim')
    bounds = BOUNDS.setdefault('lockstep', [])
    # In turn: each agent is killed once the previous one is STALE (no process starting
    # meanwhile, so the bounds are not stretched by start-ups), until the hand has no agent
    # left; then all six are started again together (a start takes seconds here).
    kills = []
    for finger in FINGERS:
        kills.append(Kill(listener, finger, running.pid(finger), running.wait_until))
        bounds.append(kills[-1].bound)
    for kill in kills:
        child = running.launcher.children[kill.finger]
        running.wait_until(lambda: child.process.poll() is not None, 10, 'the kill')
        running.launcher.restart(kill.finger)
        kill.restarted()
    for kill in kills:
        kill.check_rejoined(running.wait_until, same_tick=True)
    assert max(bounds) <= AGENT_TIMEOUT + STALE_MARGIN, report_bounds('lockstep')
    assert running.pid('sim') == sim and running.launcher.children['sim'].process.poll() is None
    assert running.text().count(' is back') >= len(FINGERS)
    report_bounds('lockstep')


def status_faults(listener: TimedListener, after: float) -> list[tuple[int, str]]:
    """(tick, faults applied) of every ``/episode/status`` arrived after ``after``."""
    from magcla_ros.nodes import conversions, topics

    out = []
    for arrived, message in listener.got(topics.EPISODE_STATUS):
        if arrived > after:
            values = conversions.episode_status_values(message)
            out.append((int(values['tick']), str(values['faults'])))
    return out


@pytest.mark.slow
def test_killed_fault_node_keeps_the_last_set_and_bad_requests_change_nothing(
        lockstep: tuple[Graph, TimedListener]) -> None:
    from diagnostic_msgs.msg import DiagnosticStatus
    from std_msgs.msg import String

    from magcla_ros.nodes import topics

    running, listener = lockstep
    requests = listener.node.create_publisher(String, topics.FAULT_INPUT,
                                              topics.FAULT_INPUT_QOS)
    running.wait_until(lambda: requests.get_subscription_count() > 0, 30, 'fault_node')

    def applied(faults: str, after: float, steps: int = 1) -> Callable[[], bool]:
        return lambda: sum(f == faults for _, f in status_faults(listener, after)) >= steps

    asked = time.monotonic()
    requests.publish(String(data='ring'))
    running.wait_until(applied('ring', asked), 30, 'ring disabled')

    # kill -9: the simulator goes on with the last set; a request meanwhile reaches nobody.
    killed_at = time.monotonic()
    os.kill(running.pid('fault'), signal.SIGKILL)
    running.wait_until(lambda: running.launcher.children['fault'].process.poll() is not None,
                       10, 'the fault node to die')
    requests.publish(String(data='thumb'))
    running.wait_until(lambda: len(status_faults(listener, killed_at)) >= 100, 60,
                       'steps without a fault node')
    assert {f for _, f in status_faults(listener, killed_at)} == {'ring'}

    # Restarted, it publishes its latched state again: its parameters' set ('none'; the
    # runtime request was not persisted), which the simulator applies, and which a
    # subscriber that joins later gets at once (transient local).
    restarted_at = time.monotonic()
    running.launcher.restart('fault')
    running.wait_until(applied('none', restarted_at, 10), 60, 'the restarted fault node')
    late: list[Any] = []
    listener.node.create_subscription(DiagnosticStatus, topics.FAULT_STATE, late.append,
                                      topics.LATCHED_QOS)
    # 30 s: once, in a clean-clone CI run beside training, 10 s went by without it.
    running.wait_until(lambda: bool(late), 30, 'the latched state for a late subscriber')
    assert late[-1].message == 'none'
    assert {kv.key: kv.value for kv in late[-1].values}['requested'] == 'none'

    # Bad requests: refused with one short line each, nothing changes.
    sent_bad = time.monotonic()
    for text in ('', ' , ,', 'pinky', 'thumb,pinky', 'x' * 1_000_000):
        requests.publish(String(data=text))
    running.wait_until(lambda: '1000000 characters' in running.text(), 30, 'the refusals')
    for text in ("ignored /fault ''", "ignored /fault ' , ,'", "ignored /fault 'pinky'",
                 "ignored /fault 'thumb,pinky'", 'empty request'):
        assert text in running.text()
    assert max(len(line) for line in running.text().splitlines()) < 1000
    # The refusals are logged at once; under load the simulator's next steps can come later,
    # so wait for some before checking that none of them changed the set.
    running.wait_until(lambda: len(status_faults(listener, sent_bad)) >= 10, 60,
                       'steps after the bad requests')
    assert {f for _, f in status_faults(listener, sent_bad)} == {'none'}

    # Rapid toggling (200 requests as fast as they go out) ends on the last one; a duplicate
    # names one finger once.
    toggled = time.monotonic()
    for i in range(200):
        requests.publish(String(data='index' if i % 2 else 'none'))
    requests.publish(String(data='middle,middle'))
    running.wait_until(applied('middle', toggled, 20), 30, 'the last request')
    states = [m for arrived, m in listener.got(topics.FAULT_STATE) if arrived > toggled]
    assert states[-1].message == 'middle'
    requests.publish(String(data='none'))
    cleared = time.monotonic()
    running.wait_until(applied('none', cleared, 5), 30, 'faults cleared')
    assert all(running.launcher.children[n].process.poll() is None
               for n in ('sim', 'fault', *FINGERS))
