"""A stop signal in a spin slice, while a node is built or while it spins is a stop, not a crash.

Once in about ten CI runs, SIGINT reached ``sim_node`` inside ``EventsExecutor.spin_once``,
which raised pybind11's ``RuntimeError: Unable to convert call argument '0' to Python object``
after rclpy's handler had shut the context down; the simulator then exited 1 with a traceback.
"""
from __future__ import annotations

import os
import signal
import pathlib
import subprocess
import sys
import time
from typing import Iterator

from domains import new_domain
import pytest
import rclpy
from rclpy.context import Context
from rclpy.node import Node

from magcla_ros.nodes import spinning

PYBIND_ERROR = "Unable to convert call argument '0' to Python object"


class RaisingExecutor:
    """Stands in for the events executor: its slice raises what rclpy raised in CI."""

    def __init__(self) -> None:
        self.slices = 0

    def spin_once(self, timeout_sec: float) -> None:
        """Count the slice, then fail as the events executor did."""
        self.slices += 1
        raise RuntimeError(PYBIND_ERROR)


@pytest.fixture
def node() -> Iterator[Node]:
    """A node on a context of its own, on a domain no other test graph uses."""
    domain = new_domain()
    context = Context()
    rclpy.init(context=context, domain_id=domain)
    made = rclpy.create_node('spin_slice_test', context=context)
    yield made
    made.destroy_node()
    rclpy.try_shutdown(context=context)


def test_an_error_while_the_context_is_up_is_raised(node: Node) -> None:
    executor = RaisingExecutor()
    with pytest.raises(RuntimeError, match='Unable to convert'):
        spinning.spin_slice(executor, node, 0.01)
    assert executor.slices == 1


def test_an_error_after_the_context_shut_down_is_the_stop(node: Node) -> None:
    executor = RaisingExecutor()
    rclpy.shutdown(context=node.context)
    spinning.spin_slice(executor, node, 0.01)
    assert executor.slices == 1 and not node.context.ok()


def test_a_real_slice_returns_after_its_timeout(node: Node) -> None:
    executor = spinning.events_executor(node)
    durations = []
    try:
        for _ in range(5):
            start = time.monotonic()
            spinning.spin_slice(executor, node, 0.05)  # nothing to do: it waits it out
            durations.append(time.monotonic() - start)
    finally:
        executor.shutdown()
    assert node.context.ok()
    # Waited (not a busy return) and came back (not blocked); the upper bound is loose for
    # a loaded machine.
    assert min(durations) >= 0.04 and max(durations) < 5.0, durations


STOPPED_WHILE_BUILDING = '''
import os, signal, sys, time
import rclpy
from std_msgs.msg import String
from magcla_ros.nodes import recorder_node, sim_node, spinning

entry, case, bag = sys.argv[1:4]


def stop_or_fail() -> None:
    if case == 'stop':  # launch's SIGTERM arrives in the middle of the constructor
        os.kill(os.getpid(), signal.SIGTERM)
        deadline = time.monotonic() + 30
        while rclpy.ok() and time.monotonic() < deadline:
            time.sleep(0.01)
    else:
        raise RuntimeError('a real bug in the constructor')


def make_node():
    node = rclpy.create_node('stopped_while_building')
    stop_or_fail()
    node.create_publisher(String, 'made_after_the_signal', 10)
    return node


if entry == 'run_node':  # agent, fault and camera nodes
    spinning.exit_after(lambda: spinning.run_node('test_node', make_node, args=[]))
elif entry == 'sim':
    sim_node.SimNode = make_node
    spinning.exit_after(lambda: sim_node.run([]))
else:
    subscribe = recorder_node.RecorderNode.subscribe

    def stopped_subscribe(self, *args):
        stop_or_fail()
        subscribe(self, *args)

    recorder_node.RecorderNode.subscribe = stopped_subscribe
    sys.exit(recorder_node.main(['--ros-args', '-p', f'path:={bag}']))
'''


@pytest.mark.parametrize('case', ['stop', 'fail'])
@pytest.mark.parametrize('entry', ['run_node', 'sim', 'recorder'])
def test_a_stop_signal_while_the_node_is_built_is_a_stop_not_a_crash(
        entry: str, case: str, tmp_path: pathlib.Path) -> None:
    domain = new_domain()
    env = {**os.environ, 'ROS_DOMAIN_ID': str(domain),
           'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}
    bag = tmp_path / 'started.mcap'
    done = subprocess.run([sys.executable, '-c', STOPPED_WHILE_BUILDING, entry, case, str(bag)],
                          env=env, capture_output=True, text=True, timeout=120)
    if case == 'stop':  # was: RCLError "rcl node's context is invalid", a traceback, exit 1
        assert done.returncode == 0
        assert 'Traceback' not in done.stderr and 'Error' not in done.stderr
    else:  # the same path still reports a real error
        assert done.returncode == 1
        assert 'RuntimeError: a real bug in the constructor' in done.stderr
    if entry == 'recorder':  # finalized, not left open without its footer
        assert bag.read_bytes().endswith(b'\x89MCAP0\r\n')
        assert 'wrote 0 messages' in done.stdout


INTERRUPTED_WHILE_SPINNING = '''
import os, sys, threading, time
import rclpy
from rclpy.node import Node
from magcla_ros.nodes import recorder_node, sim_node, spinning

entry, bag = sys.argv[1:3]


def busy() -> None:
    """Run Python for most of the time, as a callback does, so that a SIGINT lands in it."""
    try:
        print('spinning', flush=True)
        start = time.monotonic()
        while time.monotonic() - start < 0.2:
            pass
    except KeyboardInterrupt:
        print('KeyboardInterrupt in a callback', flush=True)
        raise


class Spinning(Node):
    """A node with a busy timer; for the simulator's loop also what it reads of SimNode."""

    def __init__(self) -> None:
        super().__init__('interrupted_while_spinning')
        self.create_timer(0.25, busy)
        self.done, self.stopping = threading.Event(), threading.Event()
        self.cond, self.exit_code = threading.Condition(), 0
        self.step_thread = threading.Thread(target=self.stopping.wait)


if entry == 'run_node':  # agent, fault and camera nodes
    spinning.exit_after(lambda: spinning.run_node('test_node', Spinning, args=[]))
elif entry == 'sim':
    sim_node.SimNode = Spinning
    spinning.exit_after(lambda: sim_node.run([]))
else:
    init = recorder_node.RecorderNode.__init__

    def busy_init(self, *args, **kwargs):
        init(self, *args, **kwargs)
        self.create_timer(0.25, busy)

    recorder_node.RecorderNode.__init__ = busy_init
    sys.exit(recorder_node.main(['--ros-args', '-p', f'path:={bag}']))
'''


@pytest.mark.parametrize('entry', ['run_node', 'sim', 'recorder'])
def test_sigints_while_a_node_spins_stop_it_without_a_keyboard_interrupt(
        entry: str, tmp_path: pathlib.Path) -> None:
    """``ros2 run``'s Ctrl-C: rclpy stops the node; no KeyboardInterrupt lands in a callback.

    Before ``spinning.init_rclpy``, Python's own SIGINT handler raised KeyboardInterrupt
    wherever the main thread was, after rclpy's handler had run: in a callback, or while the
    events executor was built or shut down, where an agent aborted (SIGABRT) or exited 130.
    """
    domain = new_domain()
    env = {**os.environ, 'ROS_DOMAIN_ID': str(domain), 'PYTHONUNBUFFERED': '1',
           'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}
    bag = tmp_path / 'interrupted.mcap'
    process = subprocess.Popen(
        [sys.executable, '-c', INTERRUPTED_WHILE_SPINNING, entry, str(bag)], env=env,
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert process.stdout is not None
        seen = []
        for line in process.stdout:  # the first busy callback has started
            seen.append(line)
            if line.startswith('spinning'):
                break
        time.sleep(0.05)
        for _ in range(10):  # a burst, as from a held Ctrl-C or a script's retries
            if process.poll() is not None:
                break
            process.send_signal(signal.SIGINT)
            time.sleep(0.02)
        output = ''.join(seen) + process.communicate(timeout=60)[0]
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    assert 'KeyboardInterrupt' not in output, output
    assert 'Traceback' not in output and 'Fatal Python error' not in output, output
    assert process.returncode == 0, output
    if entry == 'recorder':
        assert bag.read_bytes().endswith(b'\x89MCAP0\r\n')


@pytest.mark.parametrize('node', ['fault_node', 'sim_node', 'recorder_node'])
def test_a_node_refuses_a_ros_domain_id_that_is_no_id_in_one_line(
        node: str, tmp_path: pathlib.Path) -> None:
    """``ROS_DOMAIN_ID=abc ros2 run ...``: exit code 2 and one line, not rcl's traceback."""
    env = {**os.environ, 'ROS_DOMAIN_ID': 'abc', 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}
    done = subprocess.run(
        [sys.executable, '-m', f'magcla_ros.nodes.{node}', '--ros-args',
         '-p', f'path:={tmp_path / "never.mcap"}'],
        env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done.stderr
    assert done.stderr == f"{node}: ROS_DOMAIN_ID='abc': 'abc' is not a whole number\n"
    assert not (tmp_path / 'never.mcap').exists()


def test_the_discovery_wait_ends_once_every_participant_here_is_seen(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Localhost discovery: the look for a second node ends when all there is has been seen.

    Three participants of this process (three contexts) on a fresh domain: the look of the
    third ends well within its 30 s bound once it has seen the other two, finds the one that
    publishes the topic, and is no shorter than ``DISCOVERY_SETTLE_S``. Where discovery may
    reach other machines, it cannot know it has seen everything: it looks the whole wait.
    """
    from std_msgs.msg import String

    from magcla_ros.launcher import local_participant_count

    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    monkeypatch.delenv('ROS_STATIC_PEERS', raising=False)
    domain = new_domain()
    contexts = []

    def joined(name: str) -> Node:
        context = Context()
        rclpy.init(context=context, domain_id=domain)
        contexts.append(context)
        return rclpy.create_node(name, context=context)

    try:
        started = time.monotonic()
        alone = joined('alone')
        spinning.refuse_if_taken(alone, 'a test node', '/taken', started, 30.0)
        looked = time.monotonic() - started
        assert spinning.DISCOVERY_SETTLE_S <= looked < 30.0, looked
        holder = joined('holder')
        holder.create_publisher(String, '/taken', 10)
        started = time.monotonic()
        third = joined('third')
        with pytest.raises(spinning.DomainTaken, match='/holder publishes /taken'):
            spinning.refuse_if_taken(third, 'a test node', '/taken', started, 30.0)
        assert local_participant_count(domain) == 3
        deadline = time.monotonic() + 30.0
        while not spinning.seen_whole(third):
            assert time.monotonic() < deadline, 'three participants, never all seen'
            time.sleep(0.05)
        spinning.refuse_if_taken(third, 'a test node', '/free', time.monotonic(), 30.0)

        monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'SUBNET')
        assert not spinning.every_local_participant_seen(third)
        started = time.monotonic()
        spinning.refuse_if_taken(third, 'a test node', '/free', started, 1.0)
        assert time.monotonic() - started >= 1.0
    finally:
        for context in contexts:
            rclpy.try_shutdown(context=context)
