"""A small process supervisor for the graph: start, prefix output, stop cleanly, report.

This is what ``ros2 launch`` does for us on a ROS install, for this machine where there is no
``launch`` package: each node runs as its own process (``python -m magcla_ros.nodes.<node>``)
in its own session, so a Ctrl-C in the terminal reaches only the launcher, which then stops
the children in order: SIGINT, and after ``stop_timeout`` SIGTERM, then SIGKILL. Every output
line of a child is printed with its name (``[sim] ...``, ``[thumb] ...``); exit codes are
reported at the end. No rclpy here: the launcher is not a node.
"""
from __future__ import annotations

import dataclasses
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from typing import IO, Mapping, Sequence

# Fast DDS ports (RTPS spec defaults): participant p of domain d listens on unicast UDP port
# 7400 + 250 d + 10 + 2 p for discovery.
DDS_PORT_BASE = 7400
DDS_DOMAIN_GAIN = 250
DDS_UNICAST_OFFSET = 10
MAX_DOMAIN_ID = 101  # the largest id that Fast DDS' default port mapping allows on Linux
PROBED_PARTICIPANTS = 32
"""Participant indices probed: a graph that lost its first participant still holds others."""


def domain_is_free(domain_id: int) -> bool:
    """Tell whether no DDS participant here uses ``domain_id`` (none of its ports is bound)."""
    for participant in range(PROBED_PARTICIPANTS):
        port = (DDS_PORT_BASE + DDS_DOMAIN_GAIN * domain_id + DDS_UNICAST_OFFSET
                + 2 * participant)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            try:
                probe.bind(('127.0.0.1', port))
            except OSError:
                return False
    return True


def free_domain_id(start: int = 1, avoid: Sequence[int] = ()) -> int:
    """Return a ROS_DOMAIN_ID in ``start..101`` that no local participant uses."""
    offset = os.getpid() % (MAX_DOMAIN_ID - start + 1)  # spread parallel launchers
    for i in range(MAX_DOMAIN_ID - start + 1):
        candidate = start + (offset + i) % (MAX_DOMAIN_ID - start + 1)
        if candidate not in avoid and domain_is_free(candidate):
            return candidate
    raise RuntimeError('no free ROS_DOMAIN_ID on this machine')


def graph_environment(domain_id: int, base: Mapping[str, str] | None = None) -> dict[str, str]:
    """Return the children's environment: domain id, localhost discovery, unbuffered output."""
    env = dict(os.environ if base is None else base)
    env['ROS_DOMAIN_ID'] = str(domain_id)
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    env['PYTHONUNBUFFERED'] = '1'
    # Each node is one Python thread of work: keep BLAS/OpenMP from spawning a pool per process.
    env.setdefault('OMP_NUM_THREADS', '1')
    env.setdefault('OPENBLAS_NUM_THREADS', '1')
    # Child log lines are prefixed here; rcutils' own colours would only add noise in pipes.
    env.setdefault('RCUTILS_COLORIZED_OUTPUT', '0')
    return env


def node_command(node: str, parameters: Mapping[str, object], name: str | None = None
                 ) -> list[str]:
    """Build ``python -m magcla_ros.nodes.<node> --ros-args [-r __node:=name] -p k:=v``."""
    argv = [sys.executable, '-m', f'magcla_ros.nodes.{node}', '--ros-args']
    if name:
        argv += ['-r', f'__node:={name}']
    for key, value in parameters.items():
        argv += ['-p', f'{key}:={format_parameter(value)}']
    return argv


def format_parameter(value: object) -> str:
    """Write a parameter value as ``--ros-args -p`` parses it (YAML): strings stay strings."""
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, (int, float)):
        return repr(value)
    text = str(value)
    # Quoted, so that 'none', '30:thumb' or '' are not read as YAML null, a map or nothing.
    return "'" + text.replace("'", "''") + "'"


@dataclasses.dataclass
class ProcessSpec:
    """One child: a label, its command line, whether to restart it, its FIFO priority.

    ``fifo_priority`` > 0 runs the child under SCHED_FIFO at that priority (what
    ``chrt -f <priority> ros2 run ...`` does on a ROS install): a process with work on the
    step's path then runs before every ordinary one that wants the same CPU.
    """

    name: str
    argv: list[str]
    respawn: bool = False
    fifo_priority: int = 0


class SchedulingError(RuntimeError):
    """A child could not get the real-time scheduling it was asked for."""


def set_fifo_priority(pid: int, priority: int) -> None:
    """Put process ``pid`` under SCHED_FIFO at ``priority`` (SchedulingError if not allowed).

    Set right after the child's exec, before Python has started any thread: the DDS and
    executor threads it starts later inherit the policy of its main thread.
    """
    try:
        os.sched_setscheduler(pid, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        raise SchedulingError(
            f'SCHED_FIFO priority {priority} is not allowed for this user: run as root, '
            'give CAP_SYS_NICE, or raise the real-time priority limit (ulimit -r)') from None
    except (OSError, ValueError) as error:  # e.g. a priority outside 1..99
        raise SchedulingError(f'cannot set SCHED_FIFO priority {priority}: {error}') from None


@dataclasses.dataclass
class Child:
    """A running (or finished) child process."""

    spec: ProcessSpec
    process: subprocess.Popen
    reader: threading.Thread
    restarts: int = 0


class Launcher:
    """Start the specs, stream their output with prefixes, stop them, report exit codes."""

    def __init__(self, specs: Sequence[ProcessSpec], env: Mapping[str, str],
                 stop_timeout: float = 5.0, output: IO[str] | None = None,
                 respawn_delay: float = 1.0) -> None:
        self.specs = list(specs)
        self.env = dict(env)
        self.stop_timeout = stop_timeout
        self.output = output or sys.stdout
        self.respawn_delay = respawn_delay
        self.children: dict[str, Child] = {}
        self.exit_codes: dict[str, int | None] = {}
        self._print_lock = threading.Lock()
        self._width = max((len(s.name) for s in specs), default=4)
        self._stopping = False

    def say(self, name: str, line: str) -> None:
        """Print one line with a ``[name]`` prefix (whole lines, never interleaved)."""
        with self._print_lock:
            self.output.write(f'[{name}]'.ljust(self._width + 3) + line.rstrip('\n') + '\n')
            self.output.flush()

    def start(self) -> None:
        """Start every child."""
        for spec in self.specs:
            self._spawn(spec)

    def _spawn(self, spec: ProcessSpec, restarts: int = 0) -> Child:
        process = subprocess.Popen(
            spec.argv, env=self.env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL, text=True, bufsize=1, start_new_session=True)
        if spec.fifo_priority > 0:
            try:
                set_fifo_priority(process.pid, spec.fifo_priority)
            except SchedulingError:
                process.kill()
                process.wait()
                raise
        reader = threading.Thread(target=self._pump, args=(spec.name, process.stdout),
                                  name=f'output-{spec.name}', daemon=True)
        reader.start()
        child = Child(spec, process, reader, restarts)
        self.children[spec.name] = child
        self.say('launch', f'started {spec.name} (pid {process.pid})')
        return child

    def _pump(self, name: str, stream: IO[str]) -> None:
        for line in stream:
            self.say(name, line)

    def restart(self, name: str) -> None:
        """Start child ``name`` again (it must have exited)."""
        child = self.children[name]
        if child.process.poll() is None:
            raise RuntimeError(f'{name} is still running')
        self.exit_codes.pop(name, None)  # running again: stop() must stop it too
        self._spawn(child.spec, child.restarts + 1)

    def poll(self) -> dict[str, int]:
        """Exit codes of the children that exited since the last poll; respawns those asked."""
        exited = {}
        for name, child in list(self.children.items()):
            code = child.process.poll()
            if code is None or name in self.exit_codes:
                continue
            child.reader.join(timeout=1.0)
            self.say('launch', f'{name} exited with {describe_exit(code)}')
            if child.spec.respawn and not self._stopping:
                time.sleep(self.respawn_delay)
                self._spawn(child.spec, child.restarts + 1)
                continue
            self.exit_codes[name] = code
            exited[name] = code
        return exited

    def wait_for(self, name: str, timeout: float | None = None) -> int | None:
        """Block until child ``name`` exits (others are polled meanwhile); its exit code."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while name not in self.exit_codes:
            self.poll()
            if deadline is not None and time.monotonic() > deadline:
                return None
            time.sleep(0.1)
        return self.exit_codes[name]

    def stop(self) -> dict[str, int | None]:
        """Stop every running child: SIGINT, then SIGTERM, then SIGKILL; all exit codes."""
        self._stopping = True
        running = [c for c in self.children.values() if c.process.poll() is None]
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            running = [c for c in running if c.process.poll() is None]
            if not running:
                break
            for child in running:
                if sig != signal.SIGINT:
                    self.say('launch', f'{child.spec.name} did not stop; sending {sig.name}')
                try:
                    child.process.send_signal(sig)
                except ProcessLookupError:
                    pass
            deadline = time.monotonic() + self.stop_timeout
            while time.monotonic() < deadline and any(c.process.poll() is None
                                                      for c in running):
                time.sleep(0.05)
        self.poll()
        for name, child in self.children.items():
            self.exit_codes.setdefault(name, child.process.poll())
        return dict(self.exit_codes)


def describe_exit(code: int | None) -> str:
    """Describe an exit code: ``0``, ``1``, or ``signal SIGKILL`` for a negative one."""
    if code is None:
        return 'no exit code (still running)'
    if code < 0:
        try:
            return f'signal {signal.Signals(-code).name}'
        except ValueError:
            return f'signal {-code}'
    return str(code)
