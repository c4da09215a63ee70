"""A small process supervisor for the graph: start, prefix output, stop cleanly, report.

This is what ``ros2 launch`` does for us on a ROS install, for this machine where there is no
``launch`` package: each node runs as its own process (``python -m magcla_ros.nodes.<node>``)
in the supervisor's process group (a Ctrl-C in the terminal reaches every node, as with
``ros2 launch``), and the supervisor stops them all: SIGTERM, and after ``stop_timeout``
SIGKILL. Every output line of a child is printed with its name (``[sim] ...``,
``[thumb] ...``); exit codes are reported at the end. No rclpy here: the launcher is not a
node.

Children die with their supervisor, however it dies (``kill -9`` included): each one starts
through :data:`CHILD_PRELUDE`, which arms ``PR_SET_PDEATHSIG`` (``ProcessSpec.death_signal``:
SIGKILL, or SIGTERM for the recorder, whose clean stop still writes its bag's footer) before it
execs the node. A node started by hand
(``ros2 run``, ``sim_node`` from a shell) has none of this. The supervisor itself takes
SIGINT, SIGTERM and SIGHUP with its own handlers (:func:`stop_signals`), whatever it inherited:
a background job of a non-interactive shell starts with SIGINT ignored. Once they are all
stopped, it removes what killed ones left in ``/dev/shm`` (:func:`remove_abandoned_shm`).
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import fcntl
import os
import pathlib
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from typing import IO, Iterator, Mapping, Sequence

# Fast DDS ports (RTPS spec defaults): participant p of domain d listens on unicast UDP port
# 7400 + 250 d + 10 + 2 p for discovery.
DDS_PORT_BASE = 7400
DDS_DOMAIN_GAIN = 250
DDS_UNICAST_OFFSET = 10
MAX_DOMAIN_ID = 101  # the largest id that Fast DDS' default port mapping allows on Linux
MAX_ROS_DOMAIN_ID = 232
"""The largest id ROS 2 takes at all: above it the RTPS port mapping runs past port 65535.

Ids 102-232 work on Linux only with few participants (their ports reach into the ephemeral
range), so a free domain is picked from 1-:data:`MAX_DOMAIN_ID`; one asked for by hand may be
any of 0-232, as with ``ros2``.
"""
PROBED_PARTICIPANTS = 32
"""Participant indices probed: a graph that lost its first participant still holds others."""
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
"""What stops a supervisor (and, through it, its graph)."""
CHILD_PRELUDE = """
import ctypes, os, signal, sys
PR_SET_PDEATHSIG = 1
libc = ctypes.CDLL(None, use_errno=True)
if libc.prctl(PR_SET_PDEATHSIG, int(sys.argv[2]), 0, 0, 0) != 0:
    sys.exit('prctl(PR_SET_PDEATHSIG): ' + os.strerror(ctypes.get_errno()))
if os.getppid() != int(sys.argv[1]):
    sys.exit(0)  # the supervisor died before the signal was armed
signal.signal(signal.SIGINT, signal.SIG_IGN)  # rclpy's handler still stops the node
signal.signal(signal.SIGTERM, signal.SIG_DFL)  # not what the supervisor inherited
signal.signal(signal.SIGHUP, signal.SIG_IGN)  # a hang-up is the supervisor's to handle
os.execv(sys.argv[3], sys.argv[3:])
"""
"""What a child runs first: ``python -S -c CHILD_PRELUDE <supervisor pid> <signal> argv``.

The kernel sends the signal to the child when the thread that started it ends (the supervisor's
main thread: every child is started from there), so a child must be started from a thread that
lives as long as the supervisor. The parent check closes the race of a supervisor dying
between fork and prctl. SIGHUP is ignored: a closed terminal hangs up the whole process group,
and the nodes, which do not handle it, would die on the spot (the recorder without its bag's
footer); the supervisor takes it and stops them cleanly. SIGINT is ignored by Python: rclpy's
own handler still takes it as a stop (a Ctrl-C, which reaches the whole group, stops every
node at once), but no KeyboardInterrupt then lands in the middle of a node's shutdown (it had
cut the recorder's footer short after a Ctrl-C). ``-S``: no site packages to import for these
few lines.
"""


def domain_is_free(domain_id: int) -> bool:
    """Tell whether no DDS participant here uses ``domain_id`` (none of its ports is bound)."""
    return local_participant_count(domain_id) == 0


def local_participant_count(domain_id: int) -> int:
    """Count the DDS participants on this machine that use ``domain_id``: their ports bound.

    Each participant binds the discovery port of its participant index, the first one free.
    """
    count = 0
    for participant in range(PROBED_PARTICIPANTS):
        port = (DDS_PORT_BASE + DDS_DOMAIN_GAIN * domain_id + DDS_UNICAST_OFFSET
                + 2 * participant)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            try:
                probe.bind(('127.0.0.1', port))
            except OSError:
                count += 1
    return count


def parse_domain_id(text: str) -> int:
    """Return the ROS domain id ``text`` names; a ValueError says why it names none."""
    try:
        value = int(text.strip())
    except ValueError:
        raise ValueError(f'{text!r} is not a whole number') from None
    if not 0 <= value <= MAX_ROS_DOMAIN_ID:
        raise ValueError(f'{value} is not a ROS domain id (0-{MAX_ROS_DOMAIN_ID})')
    return value


def domain_id_argument(text: str) -> int:
    """Parse ``--domain-id`` (an argparse ``type``): a usage error rather than DDS' own.

    Without it, -1 raised a RuntimeError from rclpy and 300 left Fast DDS printing port errors
    while the command waited for a graph it could never reach.
    """
    try:
        return parse_domain_id(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def environment_domain_id() -> int | None:
    """Return ``$ROS_DOMAIN_ID`` as an id, None where it is unset or empty.

    Raises ValueError, naming the variable, for a value that is not an id.
    """
    text = os.environ.get('ROS_DOMAIN_ID', '').strip()
    if not text:
        return None
    try:
        return parse_domain_id(text)
    except ValueError as error:
        raise ValueError(f'ROS_DOMAIN_ID={text!r}: {error}') from None


def free_domain_id(start: int = 1, avoid: Sequence[int] = ()) -> int:
    """Return a ROS_DOMAIN_ID in ``start..101`` that no local participant uses."""
    offset = os.getpid() % (MAX_DOMAIN_ID - start + 1)  # spread parallel launchers
    for i in range(MAX_DOMAIN_ID - start + 1):
        candidate = start + (offset + i) % (MAX_DOMAIN_ID - start + 1)
        if candidate not in avoid and domain_is_free(candidate):
            return candidate
    raise RuntimeError('no free ROS_DOMAIN_ID on this machine')


def keep_discovery_local() -> None:
    """Give this process localhost-only discovery unless ``ROS_AUTOMATIC_DISCOVERY_RANGE`` is set.

    What :func:`graph_environment` gives the nodes, for a command that joins a graph itself
    (``magcla topic``, ``fault``, ``bag replay``): a machine's graph stays invisible to the
    subnet unless the user opened it (docs/reliability.md, Isolation).
    """
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')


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
    ``death_signal`` is what the kernel sends the child when the supervisor dies: SIGKILL for
    nodes with nothing to save (a clean rclpy shutdown took up to 3 s on loaded cores), SIGTERM
    for one that must finish a file (the recorder's bag footer).
    """

    name: str
    argv: list[str]
    respawn: bool = False
    fifo_priority: int = 0
    death_signal: int = signal.SIGKILL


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


def fifo_core_warning(fifo_names: Sequence[str], cores: int) -> str | None:
    """Say so when SCHED_FIFO processes outnumber the cores they may run on (else None).

    Processes at one FIFO priority never preempt each other: on a 2-core machine two busy
    agents held both cores for minutes while the rest of the graph waited (docs/graph.md).
    """
    if len(fifo_names) <= cores:
        return None
    return (f'warning: {len(fifo_names)} processes under SCHED_FIFO ({", ".join(fifo_names)}) '
            f'on {cores} core{"s" if cores != 1 else ""}: two that spin can hold every core; '
            'give each a core (docs/graph.md, scheduling)')


SHM_DIR = pathlib.Path('/dev/shm')
"""Where Fast DDS's shared-memory transport keeps its segments and ports (Linux)."""


def shm_file_names(directory: pathlib.Path = SHM_DIR) -> set[str]:
    """Return the names of the Fast DDS files in ``directory`` (none if it does not exist)."""
    try:
        return {path.name for path in directory.iterdir() if 'fastrtps_' in path.name}
    except OSError:
        return set()


SHM_SEGMENT = re.compile(r'fastrtps_[0-9a-f]{16}')
"""A participant's segment: a random name, never opened again once its owner is gone."""


def remove_abandoned_shm(before: set[str], directory: pathlib.Path = SHM_DIR,
                         min_age: float = 1.0) -> list[str]:
    """Remove the Fast DDS segments new since ``before`` whose owner is gone; their names.

    A participant's segment ``fastrtps_<16 hex digits>`` (0.5 MB of tmpfs, that is of memory)
    has a companion ``<segment>_el`` that Fast DDS keeps locked (flock) while the owner lives,
    which is how its own clean-up tells a zombie. A node that exits cleanly removes both; a
    killed one leaves them until the next boot. Only segments that appeared since ``before``
    (this launcher's) and are older than ``min_age`` seconds (not being created) are touched;
    one whose lock is held, or that has no lock file, is left alone. Ports
    (``fastrtps_port<n>``, 52 kB) are left too: a node started again on the same domain opens
    its port by the same name, which its peers may still have open; their number is bounded.
    """
    removed = []
    now = time.time()
    for owner in sorted(shm_file_names(directory) - before):
        lock_name = f'{owner}_el'
        if not SHM_SEGMENT.fullmatch(owner) or lock_name in before:
            continue
        try:
            if now - (directory / lock_name).stat().st_mtime < min_age:
                continue
            descriptor = os.open(directory / lock_name, os.O_RDONLY)
        except OSError:
            continue
        try:
            fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:  # held: its owner lives
            continue
        finally:
            os.close(descriptor)  # also lets the lock go
        for leftover in (owner, lock_name):
            with contextlib.suppress(FileNotFoundError):
                (directory / leftover).unlink()
                removed.append(leftover)
    return removed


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
        # The launcher's own lines ('[launch] ...') line up with its children's too.
        self._width = max((len(s.name) for s in specs), default=0)
        self._width = max(self._width, len('launch'))
        self._stopping = False
        self._shm_before: set[str] | None = None

    def say(self, name: str, line: str) -> None:
        """Print one line with a ``[name]`` prefix (whole lines, never interleaved)."""
        with self._print_lock:
            self.output.write(f'[{name}]'.ljust(self._width + 3) + line.rstrip('\n') + '\n')
            self.output.flush()

    def start(self) -> None:
        """Start every child."""
        if self._shm_before is None:
            self._shm_before = shm_file_names()
        for spec in self.specs:
            self._spawn(spec)

    def _spawn(self, spec: ProcessSpec, restarts: int = 0) -> Child:
        process = subprocess.Popen(
            supervised_argv(spec.argv, spec.death_signal), env=self.env, stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, text=True, bufsize=1)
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
        """Stop every running child: SIGTERM, then SIGKILL; all exit codes.

        SIGTERM, not SIGINT: the children ignore SIGINT until rclpy takes it over
        (:data:`CHILD_PRELUDE`), so a node still starting would not stop on it.
        """
        _STOPS_RUNNING.append(self)
        try:
            return self._stop()
        finally:
            _STOPS_RUNNING.remove(self)

    def _stop(self) -> dict[str, int | None]:
        self._stopping = True
        running = [c for c in self.children.values() if c.process.poll() is None]
        for sig in (signal.SIGTERM, signal.SIGKILL):
            running = [c for c in running if c.process.poll() is None]
            if not running:
                break
            for child in running:
                if sig != signal.SIGTERM:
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
        if self._shm_before is not None:
            left = [n for n in remove_abandoned_shm(self._shm_before) if not n.endswith('_el')]
            if left:
                self.say('launch', f'removed {len(left)} shared-memory segment'
                                   f'{"s" if len(left) != 1 else ""} that killed nodes left in '
                                   f'{SHM_DIR}')
        return dict(self.exit_codes)


def supervised_argv(argv: Sequence[str], death_signal: int = signal.SIGTERM) -> list[str]:
    """``argv`` run through :data:`CHILD_PRELUDE`: it gets ``death_signal`` when this dies.

    ``argv[0]`` must be a path (it is exec'd as is, without a PATH search).
    """
    return [sys.executable, '-S', '-c', CHILD_PRELUDE, str(os.getpid()), str(int(death_signal)),
            *argv]


_STOPS_RUNNING: list[object] = []
"""Launchers inside stop() (main thread only): a stop signal then must not cut it short."""


class StopRequested(KeyboardInterrupt):
    """A stop signal arrived (SIGINT, SIGTERM or SIGHUP): ``signum`` says which."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum

    @property
    def exit_code(self) -> int:
        """The shell's code for death by this signal: 128 + its number (130 for SIGINT)."""
        return 128 + self.signum


@contextlib.contextmanager
def stop_signals() -> Iterator[list[int]]:
    """Take SIGINT, SIGTERM and SIGHUP with our own handler for the block, whatever we inherited.

    The first raises :class:`StopRequested` (a KeyboardInterrupt) in the main thread, so the
    block's ``finally`` stops the graph; later ones, and any that comes while a
    :meth:`Launcher.stop` runs, are only noted in the yielded list (the stop goes on to its
    end). Previous handlers come back at the end. Outside the main thread (where Python cannot
    set handlers) nothing changes.
    """
    received: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield received
        return

    def handler(signum: int, frame: object) -> None:
        received.append(signum)
        if len(received) == 1 and not _STOPS_RUNNING:
            raise StopRequested(signum)

    previous = {number: signal.signal(number, handler) for number in STOP_SIGNALS}
    try:
        yield received
    finally:
        for number, action in previous.items():
            signal.signal(number, action)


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
