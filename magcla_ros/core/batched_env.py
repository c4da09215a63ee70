"""BatchedHandEnv: N :class:`HandEnv` instances stepped together on all cores.

Each env keeps its own ``MjModel``/``MjData`` and RNG, so env ``i`` produces exactly the numbers
of a separate ``HandEnv`` (and of the reference env) with the same seeds and actions, whatever
steps it. Two backends spread the batch over the cores:

``'thread'`` (the default): a pool of threads in the calling process, which works too. MuJoCo's
bindings release the GIL inside ``mj_step``; the envs are handed out one at a time, costliest
first, so a thread that is descheduled or meets costly contacts takes fewer.

``'process'``: the calling process steps the first block of envs and one worker process per
further core owns each other block. Per step the calling process writes the position targets
into shared memory and sends each worker one byte over a socket; the workers step their envs,
write the observations into shared memory and answer one byte. No GIL is shared, but the
blocks are fixed, and a worker costs about a second to start.

On the 2-core VM both reach about 1.5x the single env at 8 envs (``bench/README.md``): the
hand-out costs 16-23 us per batch step for either, so the gap to the cores' ceiling (1.8x, bare
``mj_step`` in independent processes) is uneven work and other load, where the threads' dynamic
hand-out does better at larger batches; hence threads are the default.

With ``n_threads=1`` either backend steps every env in the calling thread. Validation, the
action-to-ctrl mapping and the rewards are computed for the whole batch in the calling process.
"""
from __future__ import annotations

import concurrent.futures
import itertools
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
from typing import Any, Callable, Sequence

import numpy as np

from magcla_ros.core.hand import HandPartition
from magcla_ros.core.hand_env import (
    ACTION_DIM,
    EPISODE_STEPS,
    GOAL_DIM,
    HandEnv,
    HandEnvState,
    OBS_DIM,
    check_seed,
    is_success,
)
from magcla_ros.core.tasks import get_task, TaskSpec

BACKENDS = ('process', 'thread')
DEFAULT_BACKEND = 'thread'  # as fast or faster on 2 cores by measurement: bench/README.md
WORKER_START_TIMEOUT_S = 120.0  # spawn + import + compiling the models; generous for a busy box
WORKER_STOP_TIMEOUT_S = 5.0
PARENT_CHECK_S = 1.0  # an idle worker looks this often whether its parent still lives

# One-byte commands to a worker; reset and get_states carry a pickled payload after the byte.
_STEP, _RESET, _GET_STATES, _PING, _QUIT = b's', b'r', b'g', b'p', b'q'
_OK = b''  # the reply to a step that went well; anything else is a pickled error


def available_cpus() -> int:
    """Return the number of CPUs this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


class WorkerError(RuntimeError):
    """An env worker process failed (its traceback is in the message) or died."""


class BatchedHandEnv:
    """``n_envs`` independent hand envs of one task, reset and stepped as one batch.

    ``reset(seeds)`` returns a dict of ``(n, ...)`` arrays; ``step(actions (n, 20))`` returns
    ``(obs, rewards (n,), terminated (n,), truncated (n,), {'is_success': (n,)})``. Rewards and
    success flags are float32 (like the reference env), the flags bool. There is no automatic
    reset: every env runs its own 100-step episode and the caller resets the batch.

    ``backend`` is ``'thread'`` (default) or ``'process'`` (see the module docstring);
    ``n_threads`` is how many workers (threads or processes) step the batch, by default one per
    CPU. Close the env (or use it as a context manager) to stop the workers; they also stop when
    it is garbage collected or when the calling process dies.

    Attributes:
        envs: the ``HandEnv`` of each batch entry, in order, where they live in this process
            (the thread backend or one worker); the process backend raises AttributeError.
        n_envs, n_threads, backend: batch size, number of workers, backend.
        partition, obs_dim, goal_dim, action_dim: as on :class:`HandEnv`.
    """

    obs_dim: int = OBS_DIM
    goal_dim: int = GOAL_DIM
    action_dim: int = ACTION_DIM

    def __init__(self, task: str | TaskSpec, n_envs: int, n_threads: int | None = None,
                 backend: str | None = None) -> None:
        if isinstance(n_envs, bool) or not isinstance(n_envs, (int, np.integer)) or n_envs < 1:
            raise ValueError(f'n_envs must be a positive integer, got {n_envs!r}')
        if n_threads is None:
            n_threads = available_cpus()
        if isinstance(n_threads, bool) or not isinstance(n_threads, (int, np.integer)) \
                or n_threads < 1:
            raise ValueError(f'n_threads must be a positive integer or None, got {n_threads!r}')
        backend = DEFAULT_BACKEND if backend is None else backend
        if backend not in BACKENDS:
            raise ValueError(f'backend must be one of {BACKENDS}, got {backend!r}')
        self.task: TaskSpec = get_task(task)  # unknown tasks fail here, before any worker
        self.n_envs = int(n_envs)
        self.n_threads = min(int(n_threads), self.n_envs)
        self.backend = backend
        self._closed = True  # until construction went through
        # The calling process keeps one env for the ctrl mapping and the partition.
        self._template = HandEnv(self.task)
        self.partition: HandPartition = self._template.partition
        self._goals = np.zeros((self.n_envs, GOAL_DIM))
        self._has_reset = False
        self._local_envs: tuple[HandEnv, ...] | None = None
        self._pool: concurrent.futures.ThreadPoolExecutor | None = None
        self._workers: _WorkerGroup | None = None
        if backend == 'process' and self.n_threads > 1:
            blocks = [(int(b[0]), int(b[-1]) + 1)
                      for b in np.array_split(np.arange(self.n_envs), self.n_threads)]
            # The calling process steps the first block itself: it is running already, while a
            # woken worker may wait for a core, and it saves one round trip.
            self._own_envs = (self._template,) + tuple(
                HandEnv(self.task) for _ in range(blocks[0][1] - 1))
            self._workers = _WorkerGroup(self.task, self.n_envs, blocks[1:])
        else:
            self._local_envs = (self._template,) + tuple(
                HandEnv(self.task) for _ in range(self.n_envs - 1))
            if self.n_threads > 1:
                self._pool = concurrent.futures.ThreadPoolExecutor(
                    max_workers=self.n_threads - 1, thread_name_prefix='hand-env')
        # Seconds each local env's last step took; the next step hands out the slowest first.
        self._step_seconds = np.zeros(self.n_envs)
        self._closed = False

    # ------------------------------------------------------------------ public API

    @property
    def envs(self) -> tuple[HandEnv, ...]:
        """The ``HandEnv`` of each batch entry, where they live in this process."""
        if self._local_envs is None:
            raise AttributeError(
                'the envs of a process-backend BatchedHandEnv live in its worker processes; '
                'use get_states()')
        return self._local_envs

    @property
    def step_counts(self) -> np.ndarray:
        """Steps since the last reset, per env (n,)."""
        if self._workers is not None:
            return self._workers.step_counts.copy()
        return np.array([env.step_count for env in self.envs], dtype=np.int64)

    @property
    def goals(self) -> np.ndarray:
        """Desired object poses (n, 7) of the current episodes (a copy)."""
        return self._goals.copy()

    def reset(self, seeds: Sequence[int | None] | None = None) -> dict[str, np.ndarray]:
        """Reset every env; ``seeds[i]`` seeds env ``i`` (``None``: continue its RNG)."""
        self._check_open()
        if seeds is None:
            seeds = [None] * self.n_envs
        seeds = [check_seed(seed) for seed in seeds]  # all checked before any env resets
        if len(seeds) != self.n_envs:
            raise ValueError(f'expected {self.n_envs} seeds (one per env), got {len(seeds)}')
        if self._workers is not None:
            workers = self._workers

            def reset_own_envs() -> None:
                for k, env in enumerate(self._own_envs):
                    workers.obs[k] = env.reset(seeds[k])['observation']
                    workers.goals[k] = env.goal
                    workers.step_counts[k] = 0

            workers.run(_RESET + pickle.dumps(seeds), reset_own_envs)
            obs = workers.obs.copy()
            self._goals = workers.goals.copy()
        else:
            obs = np.empty((self.n_envs, OBS_DIM))

            def reset_env(i: int) -> None:
                obs[i] = self.envs[i].reset(seeds[i])['observation']

            self._run_all(reset_env)
            self._goals = np.stack([env.goal for env in self.envs])
        self._has_reset = True
        return self._obs_dict(obs)

    def step(self, actions: np.ndarray) -> tuple[
            dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        """Step every env with its row of ``actions`` (n, 20).

        A wrong shape or a NaN/inf entry raises ``ValueError`` before any env moves.
        """
        self._check_open()
        actions = self.check_actions(actions)
        if not self._has_reset:
            raise RuntimeError('BatchedHandEnv.step() called before reset()')
        ctrl = self._template.action_to_ctrl(actions)
        if self._workers is not None:
            workers = self._workers
            workers.ctrl[:] = ctrl

            def step_own_envs() -> None:
                for k, env in enumerate(self._own_envs):
                    env._advance(ctrl[k], workers.obs[k])
                    workers.step_counts[k] = env.step_count

            workers.run(_STEP, step_own_envs)
            obs = workers.obs.copy()
        else:
            obs = np.empty((self.n_envs, OBS_DIM))
            envs, step_seconds, clock = self.envs, self._step_seconds, time.perf_counter

            def step_env(i: int) -> None:
                start = clock()
                envs[i]._advance(ctrl[i], obs[i])
                step_seconds[i] = clock() - start

            self._run_all(step_env, order=np.argsort(-step_seconds, kind='stable').tolist())
        result = self._obs_dict(obs)
        success = is_success(result['achieved_goal'], self._goals)
        truncated = self.step_counts >= EPISODE_STEPS
        return (result, success - 1.0, np.zeros(self.n_envs, dtype=bool), truncated,
                {'is_success': success})

    def get_states(self, with_rng: bool = False) -> list[HandEnvState]:
        """Return :meth:`HandEnv.get_state` of every env, in order (for either backend)."""
        self._check_open()
        if self._workers is not None:
            own_states: list[HandEnvState] = []

            def get_own_states() -> None:
                own_states.extend(env.get_state(with_rng) for env in self._own_envs)

            replies = self._workers.run(_GET_STATES + pickle.dumps(with_rng), get_own_states)
            return own_states + [state for block in replies for state in block]
        return [env.get_state(with_rng) for env in self.envs]

    def check_actions(self, actions: Any) -> np.ndarray:
        """Return ``actions`` as float64 (n, 20); ``ValueError`` for a wrong shape or NaN/inf."""
        try:
            array = np.asarray(actions, dtype=np.float64)
        except (TypeError, ValueError) as error:
            raise ValueError(f'actions must be a ({self.n_envs}, {ACTION_DIM}) array: {error}'
                             ) from None
        if array.shape != (self.n_envs, ACTION_DIM):
            raise ValueError(
                f'actions must have shape ({self.n_envs}, {ACTION_DIM}), got {array.shape}')
        finite = np.isfinite(array)
        if not finite.all():
            bad_envs = np.flatnonzero(~finite.all(axis=1)).tolist()
            raise ValueError(f'actions have NaN or inf entries for envs {bad_envs}')
        return array

    def close(self) -> None:
        """Stop the worker threads or processes; the env cannot be used afterwards."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
        if self._workers is not None:
            self._workers.close()
        self._closed = True

    def __enter__(self) -> BatchedHandEnv:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # ------------------------------------------------------------------ internals

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError('BatchedHandEnv is closed')

    def _run_all(self, work: Callable[[int], None], order: list[int] | None = None) -> None:
        """Run ``work(i)`` for every local env (in ``order``) on all threads; re-raise errors.

        Threads take the next env from a shared counter rather than a fixed block, so a thread
        that wakes late or meets costly contacts takes fewer envs, and the costliest envs (by
        their last step) go first: the batch ends soon after its slowest env, not its slowest
        block. ``next`` on ``itertools.count`` is atomic under the GIL.
        """
        n_envs = self.n_envs
        order = list(range(n_envs)) if order is None else order
        counter = itertools.count()

        def drain() -> None:
            for k in iter(counter.__next__, None):
                if k >= n_envs:
                    return
                work(order[k])

        if self._pool is None:
            drain()
            return
        futures = [self._pool.submit(drain) for _ in range(self.n_threads - 1)]
        try:
            drain()  # the calling thread works too instead of waiting
        finally:
            errors = [future.exception() for future in futures]
        for error in errors:
            if error is not None:
                raise error

    def _obs_dict(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        return {
            'observation': obs,
            'achieved_goal': obs[:, OBS_DIM - GOAL_DIM:].copy(),
            'desired_goal': self._goals.copy(),
        }


# ---------------------------------------------------------------------- the process backend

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


class _WorkerGroup:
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
        package_root = str(pathlib.Path(__file__).resolve().parents[2])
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


_WORKER_COMMAND = ('import sys; from magcla_ros.core.batched_env import _worker_main; '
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
