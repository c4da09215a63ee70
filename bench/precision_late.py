"""bf16 against fp32 late in training: N more epochs of a long run in each, from the same state.

The campaign trains in bf16 (AMX) by default, which was compared with fp32 only over the first
10 epochs from scratch. This takes a long run's latest checkpoint, copies the run folder twice
(replay buffer included) and trains both copies ``--epochs`` more epochs side by side, one in
bf16 and one in fp32, each on one torch thread and one env thread. Then, on one fixed batch
(hindsight-sampled with a fixed seed from 20 exploring episodes of the start policy):

- critic loss and mean Q of the start learner and of each end learner (computed in fp32);
- the TD target error of bf16 arithmetic: |target(bf16) - target(fp32)| of the same learner;
- the cosine between the bf16 and the fp32 gradient of the same learner on that batch (critic
  and actor, all agents together and the lowest agent), next to the cosine between the fp32
  gradients of two different minibatches (the sampling noise of every update);

and the 100-trial test success (healthy hand) of each end policy, with the N-1 chi-squared
test between them, next to the two runs' own progress.csv rows.

    .venv/bin/python bench/precision_late.py --run runs/block-magcla-sher-s0 --epochs 10 \\
        --out /tmp/precision-late          # trains (minutes per epoch), then measures
    .venv/bin/python bench/precision_late.py --out /tmp/precision-late --measure-only
"""
from __future__ import annotations

import argparse
import csv
import datetime
import json
import os
import pathlib
import shutil
import subprocess
import sys
import time

import numpy as np
import torch

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from magcla_ros.core.evaluation import evaluate  # noqa: E402
from magcla_ros.core.evaluation.stats import generalizability_p  # noqa: E402
from magcla_ros.core.learning.learner import MultiAgentDDPG  # noqa: E402
from magcla_ros.core.learning.replay import (  # noqa: E402
    EpisodeReplayBuffer, HindsightSampler, TransitionBatch)
from magcla_ros.core.training.collection import collect_episodes  # noqa: E402
from magcla_ros.core.training.warm_start import (  # noqa: E402
    learner_from_checkpoint, read_init_source)

PRECISIONS = ('bf16', 'fp32')
BATCH, EPISODES, SEED = 2048, 20, 1234


def copy_run(run: pathlib.Path, out: pathlib.Path) -> int:
    """Copy ``run`` to ``out/start``, ``out/bf16`` and ``out/fp32``; return its epoch."""
    out.mkdir(parents=True, exist_ok=True)
    for name in ('start', *PRECISIONS):
        if (out / name).exists():
            shutil.rmtree(out / name)
        shutil.copytree(run, out / name, ignore=shutil.ignore_patterns('tb'))
    for precision in PRECISIONS:
        # Each copy goes on in its precision from the same state (the checkpoint holds fp32
        # master weights either way); 'auto' on an AMX CPU is bf16.
        manifest = json.loads((out / precision / 'run.json').read_text())
        manifest['config']['precision'] = precision
        (out / precision / 'run.json').write_text(json.dumps(manifest, indent=1))
    # The checkpoint's epoch, not progress.csv's last row: a live run may have logged an epoch
    # whose checkpoint was not written yet (resume drops it).
    return read_init_source(out / 'start').epoch


def train_both(out: pathlib.Path, start_epoch: int, epochs: int) -> None:
    """Train both copies ``epochs`` more epochs, side by side, and export each."""
    children = []
    for precision in PRECISIONS:
        manifest = json.loads((out / precision / 'run.json').read_text())
        config = manifest['config']
        command = [str(REPO / '.venv' / 'bin' / 'magcla'), 'train', '--task', config['task'],
                   '--algo', config['algo'], '--replay', config['replay'], '--seed',
                   str(config['seed']), '--preset', manifest.get('preset') or 'paper',
                   '--run-dir', str(out / precision), '--resume', '--epochs',
                   str(start_epoch + epochs), '--threads', '1', '--env-threads', '1',
                   '--no-progress', '--export', str(out / f'{precision}-model'),
                   '--precision', precision]
        print('$', ' '.join(command), flush=True)
        log = open(out / f'{precision}.log', 'w')
        children.append(subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT,
                                         cwd=REPO))
    for child in children:
        if child.wait() != 0:
            raise SystemExit(f'a training run failed; see {out}/*.log')


def fixed_batches(learner: MultiAgentDDPG, task: str
                  ) -> tuple[TransitionBatch, TransitionBatch]:
    """Two hindsight batches from ``EPISODES`` exploring episodes of ``learner`` (fixed seeds).

    The second one is the yardstick: how far apart the fp32 gradients of two minibatches are,
    the sampling noise every update has anyway.
    """
    steps = evaluate.episode_steps(task)
    env = evaluate.make_batched_env(task, EPISODES, 1)
    try:
        episodes, _ = collect_episodes(env, learner, [10_000_000 + i for i in range(EPISODES)],
                                       steps, explore=True, rng=np.random.default_rng(SEED))
        buffer = EpisodeReplayBuffer(EPISODES * steps, steps, env.obs_dim, env.goal_dim,
                                     env.action_dim)
    finally:
        env.close()
    buffer.store(episodes)
    sampler = HindsightSampler(evaluate.reward_function(task), learner.config.replay_k,
                               synchronized=learner.config.replay == 'sher',
                               n_agents=learner.layout.n_agents)
    return (sampler.sample(buffer, BATCH, np.random.default_rng(SEED)),
            sampler.sample(buffer, BATCH, np.random.default_rng(SEED + 1)))


def use_precision(learner: MultiAgentDDPG, precision: str) -> None:
    """Make ``learner`` compute in ``precision`` (its fp32 master weights unchanged)."""
    learner.amp_dtype = torch.bfloat16 if precision == 'bf16' else None
    learner._target_cache = None        # the cast copies of the targets are per dtype


def losses_and_grads(learner: MultiAgentDDPG, batch: TransitionBatch, precision: str
                     ) -> tuple[float, float, torch.Tensor, torch.Tensor]:
    """Critic loss, mean Q and the per-agent critic / actor gradients in ``precision``."""
    use_precision(learner, precision)
    critic_losses, actor_losses, q_mean = learner._losses(batch)
    critic_params, actor_params = list(learner.critic.parameters()), \
        list(learner.actor.parameters())
    grads = torch.autograd.grad(critic_losses.sum() + actor_losses.sum(),
                                critic_params + actor_params)
    return (float(critic_losses.mean()), float(q_mean),
            per_agent_flat(list(grads[:len(critic_params)])),
            per_agent_flat(list(grads[len(critic_params):])))


def per_agent_flat(grads: list[torch.Tensor]) -> torch.Tensor:
    """Stacked per-agent gradients ``(n_agents, ...)`` flattened to ``(n_agents, P)``."""
    return torch.cat([g.reshape(g.shape[0], -1).float() for g in grads], 1)


def td_targets(learner: MultiAgentDDPG, batch: TransitionBatch, precision: str) -> torch.Tensor:
    """The critics' clipped TD targets ``(G, B)`` on ``batch`` in ``precision``."""
    use_precision(learner, precision)
    target_actor, target_critic = learner._bound_targets()
    obs, goal, actions, next_obs = (learner._tensor(v) for v in (
        batch.obs, batch.goal, batch.actions, batch.next_obs))
    rewards = learner._tensor(batch.rewards)
    groups, batch_size = rewards.shape
    with torch.no_grad():
        next_obs_goal = learner._obs_goal(next_obs, goal)
        flat = (1, groups * batch_size)
        padded = target_actor(learner._actor_input(next_obs_goal.reshape(*flat, -1),
                                                   actions.reshape(*flat, -1)))
        next_actions = learner._full_actions(padded).reshape(groups, batch_size, -1)
        next_q = target_critic(learner._critic_input(next_obs_goal, next_actions))
        target = rewards + learner.gamma * next_q.squeeze(-1).float()
        return target.clamp(-learner.clip_return, 0.0)


def cosine(a: torch.Tensor, b: torch.Tensor) -> float:
    """Cosine similarity of two flat tensors."""
    return float(torch.nn.functional.cosine_similarity(a.reshape(1, -1), b.reshape(1, -1)))


def measure(learner: MultiAgentDDPG, batch: TransitionBatch,
            other_batch: TransitionBatch) -> dict[str, float]:
    """Every fixed-batch figure of one learner."""
    _, _, critic16, actor16 = losses_and_grads(learner, batch, 'bf16')
    critic_loss, q_mean, critic32, actor32 = losses_and_grads(learner, batch, 'fp32')
    _, _, critic32_other, actor32_other = losses_and_grads(learner, other_batch, 'fp32')
    error = (td_targets(learner, batch, 'bf16') - td_targets(learner, batch, 'fp32')).abs()
    per_agent_critic = [cosine(critic16[i], critic32[i]) for i in range(critic16.shape[0])]
    per_agent_actor = [cosine(actor16[i], actor32[i]) for i in range(actor16.shape[0])]
    return {'critic_loss_fp32': critic_loss, 'q_mean_fp32': q_mean,
            'td_target_error_mean': float(error.mean()), 'td_target_error_max': float(error.max()),
            'grad_cosine_critic': cosine(critic16, critic32),
            'grad_cosine_actor': cosine(actor16, actor32),
            'grad_cosine_critic_min_agent': min(per_agent_critic),
            'grad_cosine_actor_min_agent': min(per_agent_actor),
            'grad_cosine_critic_two_batches_fp32': cosine(critic32, critic32_other),
            'grad_cosine_actor_two_batches_fp32': cosine(actor32, actor32_other)}


def progress_rows(run: pathlib.Path, after: int) -> list[dict[str, str]]:
    """progress.csv rows of ``run`` after epoch ``after``."""
    return [row for row in csv.DictReader(open(run / 'progress.csv'))
            if int(row['epoch']) > after]


def main() -> int:
    """Copy, train both, measure; print and write ``out/precision_late.json``."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--run', type=pathlib.Path, help='the long run folder (not changed)')
    parser.add_argument('--epochs', type=int, default=10)
    parser.add_argument('--out', type=pathlib.Path, required=True)
    parser.add_argument('--measure-only', action='store_true',
                        help='the copies are trained already: only measure')
    parser.add_argument('--trials', type=int, default=100)
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f'date: {datetime.datetime.now().isoformat(timespec="seconds")}; load '
          f'{os.getloadavg()[0]:.2f}; command: {" ".join(sys.argv)}', flush=True)
    if not args.measure_only:
        if args.run is None:
            parser.error('--run is required unless --measure-only')
        start_epoch = copy_run(args.run, args.out)
        begin = time.monotonic()
        train_both(args.out, start_epoch, args.epochs)
        print(f'trained {args.epochs} epochs from epoch {start_epoch} in '
              f'{(time.monotonic() - begin) / 60:.1f} min (both side by side)', flush=True)
    start_epoch = read_init_source(args.out / 'start').epoch
    start = learner_from_checkpoint(args.out / 'start')
    task = start.config.task
    batches = fixed_batches(start, task)
    report: dict[str, object] = {'start_epoch': start_epoch, 'epochs': args.epochs,
                                 'start': measure(start, *batches)}
    for precision in PRECISIONS:
        learner = learner_from_checkpoint(args.out / precision)
        report[precision] = measure(learner, *batches)
        report[f'{precision}_progress'] = progress_rows(args.out / precision, start_epoch)
        results = evaluate.evaluate_model(args.out / f'{precision}-model', trials=args.trials,
                                          malfunctions='none', workers=1)
        report[f'{precision}_test_successes'] = results['malfunctions']['none']['successes']
    report['test_success_p'] = generalizability_p(
        report['bf16_test_successes'], args.trials, report['fp32_test_successes'], args.trials)
    (args.out / 'precision_late.json').write_text(json.dumps(report, indent=1))
    print(json.dumps(report, indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(main())
