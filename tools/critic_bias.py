"""How well each run's critics know the return of their own policy: Q against Monte Carlo.

The campaign's progress.csv shows the multi-agent critics' mean Q on replay batches near -9
where DDPG+HER's is near -5 at a similar success rate. Replay batches differ between runs
(hindsight goals, exploration), so this asks the question on the policy itself: from each
run's latest checkpoint, roll out ``--episodes`` test episodes with the deterministic policy
(no exploration noise, the fixed test seeds) and compare, at every step t of the task's
episode, every agent's critic Q_i(s_t, a_t) with the discounted return the policy actually got
from there, G_t = sum_k gamma^k r_{t+k}.

The critics are trained without episode ends (as baselines HER: the TD target always
bootstraps), so the return they estimate runs past the episode's T steps: each rollout goes
on for ``--extra`` more steps with the same goal, and G_t sums them all. What is cut off after
that weighs at most gamma^extra / (1 - gamma) (0.66 for the hand tasks' gamma 0.99, T = 100,
and 500 extra steps).
Past T the hand is where no critic was trained (no transition starts there), so a second
comparison stays inside the episode: G_t with the steps from T on replaced by the critic's own
value there, sum_{k<T-t} gamma^k r_{t+k} + gamma^(T-t) Q_i(s_T, a_T), the multi-step Bellman
residual of the critic along its policy's own trajectory (near 0 for a consistent critic).

Prints one row per run (success at T and at T + extra, mean G, mean Q, bias mean(Q - G), the
correlation of Q and G, the spread of the agents' biases, the in-episode residual) and, with
``--json``, writes them.

    .venv/bin/python tools/critic_bias.py runs/block-magcla-sher-s0 runs/block-ddpg-her-s0 \\
        --episodes 50 --json /tmp/critic-bias.json
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np
import torch

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from magcla_ros.core.evaluation import evaluate  # noqa: E402
from magcla_ros.core.evaluation.plots import configuration_label  # noqa: E402
from magcla_ros.core.files.atomic_files import (  # noqa: E402
    atomic_write_text, output_options_problem)
from magcla_ros.core.files.checkpoint import CheckpointError  # noqa: E402
from magcla_ros.core.files.config import ConfigError  # noqa: E402
from magcla_ros.core.files.run_files import CHECKPOINT_FILE  # noqa: E402
from magcla_ros.core.learning.learner import MultiAgentDDPG  # noqa: E402
from magcla_ros.core.training.collection import collect_episodes  # noqa: E402
from magcla_ros.core.training.warm_start import learner_from_checkpoint  # noqa: E402


def discounted_returns(rewards: np.ndarray, gamma: float) -> np.ndarray:
    """``G_t = r_t + gamma * G_{t+1}`` over the last axis (``G`` after the last step is 0)."""
    returns = np.zeros_like(rewards, dtype=np.float64)
    running = np.zeros(rewards.shape[:-1], dtype=np.float64)
    for t in range(rewards.shape[-1] - 1, -1, -1):
        running = rewards[..., t] + gamma * running
        returns[..., t] = running
    return returns


@torch.no_grad()
def critic_values(learner: MultiAgentDDPG, obs: np.ndarray, goal: np.ndarray,
                  actions: np.ndarray) -> np.ndarray:
    """Every agent's Q(s, a) in fp32: ``(n_agents, N)`` for ``(N, ...)`` inputs."""
    obs_goal = learner._obs_goal(learner._tensor(obs)[None], learner._tensor(goal)[None])
    critic = learner.critic.bind(None)  # fp32, whatever precision the run trained in
    q = critic(learner._critic_input(obs_goal, learner._tensor(actions)[None]))
    return q.squeeze(-1).double().cpu().numpy()


def measure(run: pathlib.Path, episodes: int, extra: int) -> dict[str, object]:
    """Q against the Monte Carlo return for one run folder's latest checkpoint."""
    learner = learner_from_checkpoint(run)
    task = learner.config.task
    horizon = evaluate.episode_steps(task)
    steps = horizon + extra
    env = evaluate.make_batched_env(task, episodes, 1)
    begin = time.perf_counter()
    try:
        batch, _ = collect_episodes(env, learner, evaluate.test_seeds(episodes), steps,
                                    explore=False, rng=None)
    finally:
        env.close()
    reward = evaluate.reward_function(task)
    # The reward of step t is judged on the state it leads to, as the replay's is.
    rewards = reward(batch.achieved_goal[:, 1:], batch.desired_goal)     # (N, steps)
    returns = discounted_returns(rewards, learner.gamma)[:, :horizon]     # (N, T)
    n, t = returns.shape
    q = critic_values(learner, batch.obs[:, :horizon].reshape(n * t, -1),
                      batch.desired_goal[:, :horizon].reshape(n * t, -1),
                      batch.actions[:, :horizon].reshape(n * t, -1))     # (agents, N*T)
    g = returns.reshape(-1)
    per_agent_bias = (q - g).mean(1)
    # In the episode only: the rewards up to T, then each critic's own value at s_T.
    q_at_horizon = critic_values(learner, batch.obs[:, horizon], batch.desired_goal[:, horizon],
                                 batch.actions[:, horizon])              # (agents, N)
    in_episode = discounted_returns(rewards[:, :horizon], learner.gamma)  # (N, T)
    tail = learner.gamma ** (horizon - np.arange(horizon))                 # (T,)
    bootstrapped = in_episode[None] + tail[None, None] * q_at_horizon[:, :, None]
    residual = q - bootstrapped.reshape(q.shape[0], -1)
    is_success = evaluate.success_function(task)
    success = is_success(batch.achieved_goal[:, horizon], batch.desired_goal[:, horizon - 1])
    success_end = is_success(batch.achieved_goal[:, steps], batch.desired_goal[:, steps - 1])
    return {
        'run': str(run), 'task': task,
        'configuration': configuration_label(learner.config.algo, learner.config.replay),
        'updates': int(learner.n_updates), 'episodes': episodes, 'extra_steps': extra,
        'gamma': learner.gamma, 'success_at_T': float(np.mean(success)),
        'success_at_end': float(np.mean(success_end)),
        'return_mean': float(g.mean()), 'q_mean': float(q.mean()),
        'bias_mean': float((q - g).mean()), 'abs_error_mean': float(np.abs(q - g).mean()),
        'correlation': float(np.corrcoef(q.mean(0), g)[0, 1]),
        'agents': list(learner.layout.agents),
        'bias_per_agent': [float(b) for b in per_agent_bias],
        'in_episode_residual_mean': float(residual.mean()),
        'in_episode_residual_abs_mean': float(np.abs(residual).mean()),
        'tail_bound': float(learner.gamma ** extra / (1.0 - learner.gamma)),
        'seconds': time.perf_counter() - begin,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('runs', nargs='+', type=pathlib.Path, help='run folders (runs/*)')
    parser.add_argument('--episodes', type=int, default=50)
    parser.add_argument('--extra', type=int, default=500,
                        help='steps past the episode length, for the return to converge')
    parser.add_argument('--json', type=pathlib.Path, help='write the rows here')
    args = parser.parse_args()
    if args.episodes < 1 or args.extra < 1:
        parser.error('--episodes and --extra must be at least 1')
    # Every input and the output up front, not after minutes of measuring the runs before.
    problems = [f'{run}: no {CHECKPOINT_FILE} (not a training run folder?)'
                for run in args.runs if not (run / CHECKPOINT_FILE).is_file()]
    unwritable = output_options_problem({'--json': args.json})
    if unwritable:
        problems.append(unwritable)
    if problems:
        print('critic_bias: ' + '; '.join(problems), file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    rows = []
    print('| run | updates | success at T, T + extra | mean G | mean Q | bias Q - G | '
          'corr(Q, G) | agents\' bias (min, max) | in-episode residual (mean, mean abs) |')
    print('|---|---|---|---|---|---|---|---|---|')
    for run in args.runs:
        try:
            row = measure(run, args.episodes, args.extra)
        except (CheckpointError, ConfigError) as error:
            print(f'critic_bias: {error}', file=sys.stderr)
            return 2
        rows.append(row)
        biases = row['bias_per_agent']
        print(f'| {row["configuration"]} ({run.name}) | {row["updates"]} | '
              f'{row["success_at_T"]:.2f}, {row["success_at_end"]:.2f} | '
              f'{row["return_mean"]:.2f} | {row["q_mean"]:.2f} | {row["bias_mean"]:+.2f} | '
              f'{row["correlation"]:.2f} | {min(biases):+.2f}, {max(biases):+.2f} | '
              f'{row["in_episode_residual_mean"]:+.2f}, '
              f'{row["in_episode_residual_abs_mean"]:.2f} |', flush=True)
    if args.json:
        atomic_write_text(args.json, json.dumps(rows, indent=1) + '\n')
    return 0


if __name__ == '__main__':
    sys.exit(main())
