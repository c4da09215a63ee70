"""The evaluator: a fixed test set, the six malfunction tests and the paper's Table I.

Seed scheme (every episode of this package is one seeded reset; the three sets are disjoint
ranges of the env seed, so no test episode is ever trained or validated on):

- training episodes: ``[0, 2**30)``, drawn from ``SeedSequence((seed, rank, epoch, cycle))``
  (:func:`training_seeds`), so a resumed epoch replays the same episodes;
- validation (during training): ``VALIDATION_SEED_BASE + i`` = ``2**30 + i``, i < 50, the same
  50 trials for every run and every epoch, so curves are comparable;
- test set (this module): ``TEST_SEED_BASE + i`` = ``2**31 + i``, i < trials (100), fixed and
  reused for every model, as the paper reuses its test set.

A trial runs one seeded episode of 100 steps with batch size 1 through
:func:`magcla_ros.core.learning.policy.load_policy`, the computation the ROS agent nodes run. Under
a malfunction the disabled agent's actuators are overridden with ``partition.apply_faults`` on
every step; the overridden action is what the hand executes and what the actors see as the previous
action on the next step. A model trained with ``fault_input`` is also told, every step, which
agents are disabled (its ``disabled`` mask). Success is ``is_success`` at the last step.

``rd = 1 - sr_fault / sr`` (None where sr is 0). ``Ave rd`` averages the five finger tests (the
wrist is left out, as in the paper) with each rd clipped at 0 from below: the paper treats a
test where the success rate did not drop as "never reduced".
"""
from __future__ import annotations

import concurrent.futures
import dataclasses
import multiprocessing
import os
import pathlib
from typing import Any, Callable, Iterable, Mapping, Protocol, Sequence

import numpy as np

from magcla_ros.core.env.hand import HandPartition, NO_FAULT

TRAINING_SEED_SPACE = 2 ** 30
"""Training episode seeds lie in ``[0, TRAINING_SEED_SPACE)``."""
VALIDATION_SEED_BASE = 2 ** 30
"""Validation trial ``i`` uses env seed ``VALIDATION_SEED_BASE + i``."""
TEST_SEED_BASE = 2 ** 31
"""Test trial ``i`` uses env seed ``TEST_SEED_BASE + i``."""
MAX_TRIALS = 2 ** 30
"""Validation and test sets stay inside their own seed range."""
DEFAULT_TEST_TRIALS = 100
EVAL_FORMAT = 'magcla-eval/1'
EXCLUDED_FROM_AVERAGE = ('wrist',)
"""Malfunctions left out of the average rd (no configuration survives a disabled wrist)."""
TABLE_ORDER = ('thumb', 'index', 'middle', 'ring', 'little', 'wrist')
"""Malfunction columns in the order of the paper's Table I."""


def training_seeds(seed: int, rank: int, epoch: int, cycle: int, n: int) -> list[int]:
    """Return the env seeds of the ``n`` training episodes of one cycle on one worker."""
    state = np.random.SeedSequence((seed, rank, epoch, cycle)).generate_state(n, np.uint64)
    return [int(s % TRAINING_SEED_SPACE) for s in state]


def validation_seeds(n: int) -> list[int]:
    """Return the env seeds of the ``n`` validation trials (the same for every run)."""
    _check_trials(n)
    return [VALIDATION_SEED_BASE + i for i in range(n)]


def test_seeds(n: int = DEFAULT_TEST_TRIALS) -> list[int]:
    """Return the env seeds of the ``n`` test trials (the same for every model)."""
    _check_trials(n)
    return [TEST_SEED_BASE + i for i in range(n)]


def _check_trials(n: int) -> None:
    if not 0 < n <= MAX_TRIALS:
        raise ValueError(f'number of trials must lie in 1..{MAX_TRIALS}, got {n}')


StepResult = tuple[dict[str, np.ndarray], float, bool, bool, dict[str, float]]
"""``(obs, reward, terminated, truncated, info)`` of one env step."""


class SingleEnv(Protocol):
    """What a trial needs of an env: the HandEnv interface."""

    partition: HandPartition

    def reset(self, seed: int | None = None) -> dict[str, np.ndarray]:
        """Start a seeded episode; return the observation dict."""

    def step(self, action: np.ndarray) -> StepResult:
        """Apply one (n_actuators,) action."""


PolicyFunction = Callable[..., np.ndarray]
"""``policy(obs, goal, prev_actions)``; one with a true ``fault_input`` attribute (a
:class:`~magcla_ros.core.learning.policy.Policy` trained with it) is also given
``disabled=``, the mask over its ``fault_agents`` at that step."""


class BatchOfOne:
    """A batched env (toy task) with ``n_envs = 1`` seen through the single-env interface."""

    def __init__(self, batched_env: Any) -> None:
        self.batched_env = batched_env
        self.partition: HandPartition = batched_env.partition

    def reset(self, seed: int | None = None) -> dict[str, np.ndarray]:
        """Reset the one env with ``seed``."""
        return {k: v[0] for k, v in self.batched_env.reset([seed]).items()}

    def step(self, action: np.ndarray) -> StepResult:
        """Step the one env."""
        obs, reward, terminated, truncated, info = self.batched_env.step(
            np.asarray(action)[None])
        return ({k: v[0] for k, v in obs.items()}, float(reward[0]), bool(terminated[0]),
                bool(truncated[0]), {k: float(v[0]) for k, v in info.items()})


# Task plumbing shared by the trainer and the evaluator: 'toy' is the cheap test task, every
# other name a hand task of magcla_ros.core.env.tasks.

def make_single_env(task: str) -> SingleEnv:
    """Make a single env of ``task``: a :class:`HandEnv`, or the toy task as a batch of one."""
    if task == 'toy':
        from magcla_ros.core.env.toy_task import BatchedToyEnv

        return BatchOfOne(BatchedToyEnv(1))
    from magcla_ros.core.env.hand_env import HandEnv

    return HandEnv(task)


def make_batched_env(task: str, n_envs: int, n_threads: int | None = None) -> Any:
    """Make ``n_envs`` envs of ``task`` with the ``BatchedHandEnv`` interface."""
    if task == 'toy':
        from magcla_ros.core.env.toy_task import BatchedToyEnv

        return BatchedToyEnv(n_envs)
    from magcla_ros.core.env.batched_env import BatchedHandEnv

    return BatchedHandEnv(task, n_envs, n_threads)


def episode_steps(task: str) -> int:
    """Return the number of steps per episode of ``task``."""
    if task == 'toy':
        from magcla_ros.core.env.toy_task import EPISODE_STEPS as TOY_STEPS

        return int(TOY_STEPS)
    from magcla_ros.core.env.hand_env import EPISODE_STEPS

    return int(EPISODE_STEPS)


def success_function(task: str) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """Return ``is_success(achieved, desired)`` of ``task``."""
    if task == 'toy':
        from magcla_ros.core.env.toy_task import is_success as toy_is_success

        return toy_is_success
    from magcla_ros.core.env.hand_env import is_success

    return is_success


def reward_function(task: str) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """Return the vectorized ``compute_reward(achieved, desired)`` of ``task`` (for HER)."""
    if task == 'toy':
        from magcla_ros.core.env.toy_task import compute_reward as toy_compute_reward

        return toy_compute_reward
    from magcla_ros.core.env.hand_env import compute_reward

    return compute_reward


@dataclasses.dataclass
class TrialResult:
    """One test episode."""

    seed: int
    success: bool
    executed_actions: np.ndarray | None = None
    """(T, n_actuators) actions the env executed (after the fault override), if recorded."""
    policy_actions: np.ndarray | None = None
    """(T, n_actuators) actions the policy asked for, if recorded."""
    final_achieved_goal: np.ndarray | None = None
    """The achieved goal (object pose) after the last step: what success is judged on."""
    final_desired_goal: np.ndarray | None = None
    """The desired goal of the episode."""


FaultsAt = Callable[[int], Iterable[str]]
"""The fault set applied at an episode step (a finger that fails midway)."""
StateObserver = Callable[[int, dict[str, np.ndarray], frozenset[str]], None]
"""``observe(step, obs, faults)``: one state of an episode and the faults applied at its step."""


def run_trial(policy: PolicyFunction, env: SingleEnv, seed: int,
              faults: Iterable[str] | FaultsAt, steps: int,
              is_success: Callable[[np.ndarray, np.ndarray], np.ndarray],
              record: bool = False, observe: StateObserver | None = None) -> TrialResult:
    """Run one seeded episode with batch size 1; success is ``is_success`` at the last step.

    ``faults`` is one fault set for the whole episode or a function of the step. ``observe``
    sees every state, steps 0 (the reset) to ``steps``, with the fault set of its step, as
    sim_node's ``/episode/status`` reports it (the renderer draws the episode from these).
    """
    faults_at = faults if callable(faults) else _fixed_faults(frozenset(faults))
    partition = env.partition
    obs = env.reset(seed)
    previous = np.zeros(partition.n_actuators, dtype=np.float32)
    executed_log, policy_log = [], []
    for step in range(steps):
        active = frozenset(faults_at(step))
        if observe is not None:
            observe(step, obs, active)
        told = ({'disabled': np.array([a in active for a in policy.fault_agents], np.float32)}
                if getattr(policy, 'fault_input', False) else {})
        action = np.asarray(policy(obs['observation'], obs['desired_goal'], previous, **told))
        # The override is what the hand executes and what every actor sees next step.
        executed = partition.apply_faults(action, active).astype(np.float32)
        obs, _, _, _, _ = env.step(executed)
        previous = executed
        if record:
            executed_log.append(executed)
            policy_log.append(action.astype(np.float32))
    if observe is not None:
        observe(steps, obs, frozenset(faults_at(steps)))
    success = bool(is_success(obs['achieved_goal'], obs['desired_goal']) > 0.5)
    return TrialResult(seed, success,
                       np.stack(executed_log) if record else None,
                       np.stack(policy_log) if record else None,
                       np.array(obs['achieved_goal']), np.array(obs['desired_goal']))


def _fixed_faults(faults: frozenset[str]) -> FaultsAt:
    return lambda step: faults


def run_test_set(model_dir: str | os.PathLike[str], trials: int = DEFAULT_TEST_TRIALS
                 ) -> list[TrialResult]:
    """Run the first ``trials`` test trials of an exported model, healthy hand, in this process.

    The same deterministic episodes as :func:`evaluate_model`'s fault-free column, with each
    trial's final achieved and desired goal (for the final rotation error).
    """
    from magcla_ros.core.learning.policy import load_policy, read_manifest

    task = read_manifest(model_dir)['task']
    policy, env = load_policy(model_dir), make_single_env(task)
    steps, is_success = episode_steps(task), success_function(task)
    return [run_trial(policy, env, seed, (), steps, is_success) for seed in test_seeds(trials)]


# Per-process state of the trial pool: each worker loads the model and builds its env once.
_WORKER: dict[str, Any] = {}


def _init_worker(model_dir: str, task: str) -> None:
    from magcla_ros.core.learning.policy import load_policy

    _WORKER.update(policy=load_policy(model_dir), env=make_single_env(task),
                   steps=episode_steps(task), is_success=success_function(task))


def faults_from(faults: Iterable[str], first_step: int) -> FaultsAt:
    """Return the fault timeline 'healthy before ``first_step``, ``faults`` from it on'."""
    faults = frozenset(faults)
    return lambda step: faults if step >= first_step else frozenset()


def _run_in_worker(job: tuple[str, int, int]) -> bool:
    malfunction, seed, malfunction_at = job
    faults = () if malfunction == NO_FAULT else (malfunction,)
    return run_trial(_WORKER['policy'], _WORKER['env'], seed,
                     faults_from(faults, malfunction_at), _WORKER['steps'],
                     _WORKER['is_success']).success


def run_trials(model_dir: str | os.PathLike[str], task: str, malfunctions: Sequence[str],
               seeds: Sequence[int], workers: int = 1,
               progress: Callable[[int], None] | None = None,
               malfunction_at: int = 0) -> dict[str, list[bool]]:
    """Run every (malfunction, seed) trial; ``workers`` > 1 uses a process pool.

    Trials are independent seeded episodes, so the results do not depend on ``workers``.
    A malfunction starts at step ``malfunction_at`` (0: the whole episode, as in the paper);
    before it the hand is healthy.
    """
    jobs = [(m, s, malfunction_at) for m in malfunctions for s in seeds]
    if workers <= 1:
        _init_worker(str(model_dir), task)
        outcomes = []
        for job in jobs:
            outcomes.append(_run_in_worker(job))
            if progress:
                progress(1)
    else:
        # spawn: a fork would copy torch's thread pool and MuJoCo state of the parent.
        context = multiprocessing.get_context('spawn')
        with concurrent.futures.ProcessPoolExecutor(
                workers, mp_context=context, initializer=_init_worker,
                initargs=(str(model_dir), task)) as pool:
            outcomes = []
            for outcome in pool.map(_run_in_worker, jobs, chunksize=max(1, len(seeds) // 4)):
                outcomes.append(outcome)
                if progress:
                    progress(1)
    results: dict[str, list[bool]] = {m: [] for m in malfunctions}
    for (malfunction, _, _), outcome in zip(jobs, outcomes):
        results[malfunction].append(bool(outcome))
    return results


def parse_malfunctions(spec: str, partition: HandPartition) -> list[str]:
    """``'all'`` -> none + every agent; ``'none'``; or a comma list (``none`` added first)."""
    spec = spec.strip().lower()
    if spec == 'all':
        agents = list(partition.agents)
    else:
        agents = [a for a in partition.agents if a in partition.parse_faults(spec)]
    # The fault-free run is always there: every rd is relative to it.
    return [NO_FAULT, *agents]


def reduction(sr_fault: float, sr: float) -> float | None:
    """Return the performance reduction ``1 - sr_fault / sr``; None where ``sr`` is 0."""
    return None if sr <= 0 else 1.0 - sr_fault / sr


def summarize(outcomes: Mapping[str, Sequence[bool]]) -> dict[str, Any]:
    """Compute success rates, rd per malfunction and the average finger rd."""
    base = outcomes[NO_FAULT]
    sr = float(np.mean(base)) if base else 0.0
    table: dict[str, Any] = {}
    for malfunction, trials in outcomes.items():
        successes = int(sum(trials))
        entry: dict[str, Any] = {
            'successes': successes, 'trials': len(trials),
            'sr': successes / len(trials) if trials else 0.0,
            'per_trial': [int(t) for t in trials],
        }
        if malfunction != NO_FAULT:
            entry['rd'] = reduction(entry['sr'], sr)
        table[malfunction] = entry
    fingers = [m for m in outcomes if m not in (NO_FAULT, *EXCLUDED_FROM_AVERAGE)]
    finger_rd = [table[m]['rd'] for m in fingers]
    average = (float(np.mean([max(rd, 0.0) for rd in finger_rd]))
               if fingers and all(rd is not None for rd in finger_rd) else None)
    return {'malfunctions': table, 'average_rd': average, 'average_rd_over': fingers}


def check_request(model_dir: str | os.PathLike[str], trials: int, malfunction_at: int = 0
                  ) -> dict[str, Any]:
    """Refuse a model, a trial count or a malfunction step before any env is made.

    Loads (and so checks) every file of the model, without running it; returns its manifest.
    ``PolicyError`` for a bad model, ``ValueError`` for the rest.
    """
    from magcla_ros.core.learning.policy import load_policy

    manifest = dict(load_policy(model_dir).manifest)
    _check_trials(trials)
    task = manifest['task']
    if not 0 <= malfunction_at < episode_steps(task):
        raise ValueError(f'malfunction step must lie in 0..{episode_steps(task) - 1} (the '
                         f'steps of a {task} episode), got {malfunction_at}')
    return manifest


def evaluate_model(model_dir: str | os.PathLike[str], trials: int = DEFAULT_TEST_TRIALS,
                   malfunctions: str = 'all', workers: int = 1,
                   progress: Callable[[int], None] | None = None,
                   malfunction_at: int = 0) -> dict[str, Any]:
    """Evaluate an exported model on the test set; returns the JSON-able result.

    ``malfunction_at``: the step each malfunction starts at (the finger breaks while the
    object moves, as ``/fault`` does in the graph); 0, the paper's test, disables it from the
    start. ``ValueError`` unless it is a step of the episode.
    """
    from magcla_ros.core.evaluation.plots import configuration_label

    model_dir = pathlib.Path(model_dir)
    manifest = check_request(model_dir, trials, malfunction_at)
    task = manifest['task']
    seeds = test_seeds(trials)
    env = make_single_env(task)
    chosen = parse_malfunctions(malfunctions, env.partition)
    outcomes = run_trials(model_dir, task, chosen, seeds, workers, progress, malfunction_at)
    result = {
        'format': EVAL_FORMAT,
        'model': str(model_dir),
        'task': task,
        'algo': manifest['algo'],
        'replay': manifest['replay'],
        'seed': manifest.get('seed'),
        'label': configuration_label(manifest['algo'], manifest['replay']),
        'validation_success': manifest.get('validation_success'),
        'trials': trials,
        'seeds': f'test set: env seed {TEST_SEED_BASE} + i for i < {trials}',
        'malfunction_at': malfunction_at,
        **summarize(outcomes),
    }
    return result


def table_number(value: float | None, bold: bool = False) -> str:
    """Write a number as the paper's tables do: two decimals, no leading zero (``.83``, ``-.05``).

    None (nothing measured) is an en dash; ``bold`` marks the best of a column (``**.83**``).
    Table I here and the tables of ``tools/results_tables.py`` write every number with it.
    """
    if value is None:
        return '–'
    text = f'{value:.2f}'
    text = text[1:] if text.startswith('0.') else text.replace('-0.', '-.')
    return f'**{text}**' if bold else text


def table_markdown(results: Sequence[Mapping[str, Any]]) -> str:
    """Table I: rows are configurations; sr, then sr and rd per malfunction, then Ave rd.

    One section per task; the highest sr and the lowest Ave rd of a task are bold.
    """
    by_task: dict[str, list[Mapping[str, Any]]] = {}
    for result in results:
        by_task.setdefault(result['task'], []).append(result)
    malfunctions: list[str] = []
    for result in results:
        for m in result['malfunctions']:
            if m != NO_FAULT and m not in malfunctions:
                malfunctions.append(m)
    malfunctions.sort(key=lambda m: (TABLE_ORDER.index(m) if m in TABLE_ORDER
                                     else len(TABLE_ORDER), m))
    header = ['', 'sr'] + [f'No {m.capitalize()} {k}' for m in malfunctions
                           for k in ('sr', 'rd')] + ['Ave rd']
    lines = ['| ' + ' | '.join(header) + ' |', '|' + '---|' * len(header)]
    for task, rows in by_task.items():
        lines.append(f'| **{task}** ' + '| ' * (len(header) - 1) + '|')
        best_sr = max(r['malfunctions'][NO_FAULT]['sr'] for r in rows)
        averages = [r['average_rd'] for r in rows if r['average_rd'] is not None]
        best_rd = min(averages) if averages else None
        for row in rows:
            table = row['malfunctions']
            at = row.get('malfunction_at', 0)
            label = row['label'] + (f' (faults from step {at})' if at else '')
            cells = [label, table_number(table[NO_FAULT]['sr'],
                                         len(rows) > 1 and table[NO_FAULT]['sr'] == best_sr)]
            for m in malfunctions:
                entry = table.get(m)
                cells += ([table_number(entry['sr']), table_number(entry['rd'])] if entry
                          else ['', ''])
            cells.append(table_number(row['average_rd'],
                                      len(rows) > 1 and row['average_rd'] is not None
                                      and row['average_rd'] == best_rd))
            lines.append('| ' + ' | '.join(cells) + ' |')
    trials = sorted({r['trials'] for r in results})
    lines.append('')
    lines.append(f'sr: success rate on the fixed test set ({", ".join(map(str, trials))} '
                 'trials); rd: 1 - sr_fault / sr; Ave rd: mean rd of the finger malfunctions '
                 '(wrist left out, rd < 0 counted as 0). Bold: best of a task.')
    if any(r.get('malfunction_at', 0) for r in results):
        lines.append('Malfunctions last the whole episode unless the row says from which step '
                     'on (the finger breaks mid-episode; healthy before it).')
    return '\n'.join(lines) + '\n'
