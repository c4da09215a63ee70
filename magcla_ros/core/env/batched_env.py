"""BatchedHandEnv: N :class:`HandEnv` instances stepped together on all cores.

Each env keeps its own ``MjModel``/``MjData`` and RNG, so env ``i`` produces exactly the numbers
of a separate ``HandEnv`` (and of the reference env) with the same seeds and actions, whatever
steps it. Two backends spread the batch over the cores:

``'thread'`` (the default): a pool of threads in the calling process, which works too. MuJoCo's
bindings release the GIL inside ``mj_step``; the envs are handed out one at a time, costliest
first, so a thread that is descheduled or meets costly contacts takes fewer.

``'process'`` (:mod:`~magcla_ros.core.env.env_workers`): the calling process steps the first
block of envs and one worker process per further core owns each other block. Per step the
calling process writes the position targets into shared memory and sends each worker one byte
over a socket; the workers step their envs, write the observations into shared memory and
answer one byte. No GIL is shared, but the blocks are fixed, and a worker costs about a second
to start.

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
import os
import time
from typing import Any, Callable, Sequence

import numpy as np

from magcla_ros.core.env.env_workers import WorkerError, WorkerGroup
from magcla_ros.core.env.hand import HandPartition
from magcla_ros.core.env.hand_env import (
    ACTION_DIM,
    EPISODE_STEPS,
    GOAL_DIM,
    HandEnv,
    HandEnvState,
    OBS_DIM,
    check_seed,
    is_success,
)
from magcla_ros.core.env.tasks import get_task, TaskSpec

__all__ = ['available_cpus', 'BACKENDS', 'BatchedHandEnv', 'DEFAULT_BACKEND', 'WorkerError']

BACKENDS = ('process', 'thread')
DEFAULT_BACKEND = 'thread'  # as fast or faster on 2 cores by measurement: bench/README.md


def available_cpus() -> int:
    """Return the number of CPUs this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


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
        self._workers: WorkerGroup | None = None
        if backend == 'process' and self.n_threads > 1:
            blocks = [(int(b[0]), int(b[-1]) + 1)
                      for b in np.array_split(np.arange(self.n_envs), self.n_threads)]
            # The calling process steps the first block itself: it is running already, while a
            # woken worker may wait for a core, and it saves one round trip.
            self._own_envs = (self._template,) + tuple(
                HandEnv(self.task) for _ in range(blocks[0][1] - 1))
            self._workers = WorkerGroup(self.task, self.n_envs, blocks[1:])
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

            workers.reset(seeds, reset_own_envs)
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

            workers.step(step_own_envs)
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

            return own_states + self._workers.get_states(with_rng, get_own_states)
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
