"""The process backend of :class:`~magcla_ros.core.env.batched_env.BatchedHandEnv`.

The calling process steps the first block of envs itself; one worker process per further core
owns each other block. Per step the calling process writes the position targets into shared
memory and sends each worker one byte over a socket; the workers step their envs, write the
observations into shared memory and answer one byte. No GIL is shared, but the blocks are
fixed, and a worker costs about a second to start.
"""
from __future__ import annotations

import mmap
import multiprocessing.connection
import os
import pathlib
import pickle
import socket
import subprocess
import sys
import time
import traceback
import weakref
from typing import Any, Callable

import numpy as np

from magcla_ros.core.env.hand_env import ACTION_DIM, GOAL_DIM, HandEnv, HandEnvState, OBS_DIM
from magcla_ros.core.env.tasks import TaskSpec

WORKER_START_TIMEOUT_S = 120.0  # spawn + import + compiling the models; generous for a busy box
WORKER_STOP_TIMEOUT_S = 5.0
PARENT_CHECK_S = 1.0  # an idle worker looks this often whether its parent still lives

# One-byte commands to a worker; reset and get_states carry a pickled payload after the byte.
_STEP, _RESET, _GET_STATES, _PING, _QUIT = b's', b'r', b'g', b'p', b'q'
_OK = b''  # the reply to a step that went well; anything else is a pickled error


class WorkerError(RuntimeError):
    """An env worker process failed (its traceback is in the message) or died."""


def _shared_views(buffer: Any, n_envs: int) -> dict[str, np.ndarray]:
    """Lay the shared arrays out in ``buffer``: ctrl, obs, goals (float64), step counts."""
    views, offset = {}, 0
    for name, dtype, width in _SHARED_LAYOUT:
        count = n_envs * width
        array = np.frombuffer(buffer, dtype=dtype, count=count, offset=offset)
        views[name] = array.reshape(n_envs, width) if width > 1 else array
        offset += count * np.dtype(dtype).itemsize
    return views


_SHARED_LAYOUT = (('ctrl', np.float64, ACTION_DIM), ('obs', np.float64, OBS_DIM),
                  ('goals', np.float64, GOAL_DIM), ('step_counts', np.int64, 1))


def _shared_size(n_envs: int) -> int:
    return sum(n_envs * width * np.dtype(dtype).itemsize for _, dtype, width in _SHARED_LAYOUT)


class WorkerGroup:
    """The worker processes of a process-backend batch and the shared arrays they fill.

    ``ctrl`` (n, 20) is written by the calling process before a step; ``obs`` (n, 61),
    ``goals`` (n, 7) and ``step_counts`` (n,) by the workers, each in its own rows. The memory
    is an anonymous ``memfd`` mapped by every process: no name to unlink, nothing to leak.

    The workers are plain ``python -c`` subprocesses rather than ``multiprocessing`` ones:
    spawn would re-run the caller's main module in every worker (failing for scripts without a
    main guard) and fork is unsafe next to the trainer's torch threads. Each gets one end of a
    socket pair; when the calling process dies, the worker reads EOF and exits.
    """

    def __init__(self, task: TaskSpec, n_envs: int, blocks: list[tuple[int, int]]) -> None:
        size = _shared_size(n_envs)
        memory_fd = os.memfd_create('magcla-hand-env-batch')
        try:
            os.ftruncate(memory_fd, size)
            self._memory = mmap.mmap(memory_fd, size)
        except BaseException:
            os.close(memory_fd)
            raise
        views = _shared_views(self._memory, n_envs)
        self.ctrl, self.obs = views['ctrl'], views['obs']
        self.goals, self.step_counts = views['goals'], views['step_counts']
        self.blocks = blocks  # (start, stop) of each worker's envs
        self.connections: list[multiprocessing.connection.Connection] = []
        self.processes: list[subprocess.Popen] = []
        # Stops the workers when this group is collected without close() or at interpreter exit.
        self._finalizer = weakref.finalize(self, _stop_workers, self.processes, self.connections)
        environment = dict(os.environ)
        # This file is magcla_ros/core/env/env_workers.py: parents[3] holds the package.
        package_root = str(pathlib.Path(__file__).resolve().parents[3])
        environment['PYTHONPATH'] = os.pathsep.join(
            [package_root] + [p for p in environment.get('PYTHONPATH', '').split(os.pathsep) if p])
        try:
            for start, stop in self.blocks:
                parent_socket, child_socket = socket.socketpair()
                with child_socket:
                    self.connections.append(
                        multiprocessing.connection.Connection(parent_socket.detach()))
                    self.processes.append(subprocess.Popen(
                        [sys.executable, '-c', _WORKER_COMMAND,
                         str(child_socket.fileno()), str(memory_fd)],
                        pass_fds=(child_socket.fileno(), memory_fd), env=environment,
                        stdin=subprocess.DEVNULL))
                self.connections[-1].send_bytes(
                    pickle.dumps((task, n_envs, start, stop, os.getpid())))
            for connection in self.connections:
                self._receive(connection, WORKER_START_TIMEOUT_S)
        except BaseException:
            self.close()
            raise
        finally:
            os.close(memory_fd)  # the mapping and the workers keep the memory alive

    def run(self, message: bytes, own_work: Callable[[], None] = lambda: None) -> list[Any]:
        """Send ``message`` to every worker, run ``own_work`` meanwhile, return the replies.

        Every worker is waited for, even after ``own_work`` or one worker failed, so that none
        is left in the middle of a command; then the first error is raised.
        """
        try:
            for connection in self.connections:
                connection.send_bytes(message)
        except OSError as error:
            raise WorkerError(f'an env worker process is gone ({error})') from None
        try:
            own_work()
        finally:
            replies = self._collect()
        return replies

    def reset(self, seeds: list[int | None], own_work: Callable[[], None]) -> None:
        """Reset every worker's envs with their ``seeds`` (of the whole batch)."""
        self.run(_RESET + pickle.dumps(seeds), own_work)

    def step(self, own_work: Callable[[], None]) -> None:
        """Step every worker's envs with their rows of ``ctrl``."""
        self.run(_STEP, own_work)

    def get_states(self, with_rng: bool, own_work: Callable[[], None]) -> list[HandEnvState]:
        """Return the states of every worker's envs, in batch order."""
        replies = self.run(_GET_STATES + pickle.dumps(with_rng), own_work)
        return [state for block in replies for state in block]

    def ping(self) -> None:
        """Do a round trip to every worker with no work: the synchronisation cost of a step."""
        self.run(_PING)

    def close(self) -> None:
        """Stop the workers (asked to quit, then killed if they do not)."""
        self._finalizer()

    def _collect(self) -> list[Any]:
        replies, failure = [], None
        for connection in self.connections:
            try:
                replies.append(self._receive(connection))
            except WorkerError as error:
                failure = failure or error
        if failure is not None:
            raise failure
        return replies

    @staticmethod
    def _receive(connection: multiprocessing.connection.Connection,
                 timeout: float | None = None) -> Any:
        """Return a worker's reply (``None`` for a step), raising its error as WorkerError."""
        try:
            if timeout is not None and not connection.poll(timeout):
                raise WorkerError(f'an env worker did not answer within {timeout:.0f} s')
            reply = connection.recv_bytes()
        except (EOFError, OSError):
            raise WorkerError('an env worker process died') from None
        if reply == _OK:
            return None
        status, payload = pickle.loads(reply)
        if status == 'error':
            raise WorkerError(f'an env worker failed:\n{payload}')
        return payload


def _stop_workers(processes: list[subprocess.Popen],
                  connections: list[multiprocessing.connection.Connection]) -> None:
    """Ask the workers to quit, wait a little, kill the ones still running."""
    for connection in connections:
        try:
            connection.send_bytes(_QUIT)
        except OSError:
            pass  # already gone
    deadline = time.monotonic() + WORKER_STOP_TIMEOUT_S
    for process in processes:
        try:
            process.wait(max(0.01, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
    for connection in connections:
        connection.close()
    processes.clear()
    connections.clear()


_WORKER_COMMAND = ('import sys; from magcla_ros.core.env.env_workers import _worker_main; '
                   '_worker_main(int(sys.argv[1]), int(sys.argv[2]))')


def _worker_main(socket_fd: int, memory_fd: int) -> None:
    """Own a block of a batch's envs and run the commands of the calling process."""
    connection = multiprocessing.connection.Connection(socket_fd)
    try:
        task, n_envs, start, stop, parent_pid = pickle.loads(connection.recv_bytes())
        memory = mmap.mmap(memory_fd, _shared_size(n_envs))
        os.close(memory_fd)
        views = {name: view[start:stop] for name, view in _shared_views(memory, n_envs).items()}
        ctrl, obs, goals, counts = (views[k] for k in ('ctrl', 'obs', 'goals', 'step_counts'))
        envs = [HandEnv(task) for _ in range(start, stop)]
    except EOFError:
        return
    except Exception:
        connection.send_bytes(pickle.dumps(('error', traceback.format_exc())))
        return
    connection.send_bytes(pickle.dumps(('ok', None)))
    while True:
        # Block on the socket, waking now and then to exit if the parent died unnoticed.
        if not connection.poll(PARENT_CHECK_S):
            if os.getppid() != parent_pid:
                return
            continue
        try:
            message = connection.recv_bytes()
        except (EOFError, OSError):  # the calling process closed or died
            return
        command, payload = message[:1], message[1:]
        if command == _QUIT:
            return
        try:
            if command == _PING:
                reply = _OK
            elif command == _STEP:
                for k, env in enumerate(envs):
                    env._advance(ctrl[k], obs[k])
                    counts[k] = env.step_count
                reply = _OK
            elif command == _RESET:
                for k, (env, seed) in enumerate(zip(envs, pickle.loads(payload)[start:stop])):
                    obs[k] = env.reset(seed)['observation']
                    goals[k] = env.goal
                    counts[k] = 0
                reply = pickle.dumps(('ok', None))
            elif command == _GET_STATES:
                with_rng = pickle.loads(payload)
                reply = pickle.dumps(('ok', [env.get_state(with_rng) for env in envs]))
            else:
                raise ValueError(f'unknown command {command!r}')
        except Exception:
            reply = pickle.dumps(('error', traceback.format_exc()))
        connection.send_bytes(reply)
