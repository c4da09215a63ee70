"""CPU time and memory an agent node costs to start: built as ``agent_node`` builds it.

Every graph starts six agents at once on the machine's cores, so what one agent costs to come
up is paid six times per launch. Each sample is a fresh interpreter that builds a real
``AgentNode`` (the shipped model unless ``--model``) and runs its actor once; its user + system
CPU seconds and peak RSS come from ``wait4``. ``--compare MODULE ...`` adds, round-robin with
the plain samples, agents that import each module first: what an agent paid while it still
imported torch (the policy loader pulled it in through the checkpoint module) and
gymnasium_robotics (for the path of the hand's MJCF file), both until 2026-12-24.

    .venv/bin/python bench/bench_agent_start.py --samples 5 --compare torch gymnasium_robotics
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys

from magcla_ros.launcher import free_domain_id, graph_environment

BUILD = (
    'import numpy as np\n'
    'import rclpy\n'
    'from magcla_ros.nodes.agent_node import AgentNode\n'
    'rclpy.init(args=["--ros-args", "-p", "finger:={finger}", "-p", "discovery_wait:=0.0"'
    '{model}])\n'
    'node = AgentNode()\n'
    'policy = node.policy\n'
    'policy(np.zeros(policy.obs_dim), np.zeros(policy.goal_dim), np.zeros(policy.n_actuators))\n'
    'node.destroy_node()\n'
    'rclpy.shutdown()\n')


def sample(code: str, env: dict[str, str]) -> tuple[float, float]:
    """Run ``code`` in a fresh interpreter; its CPU seconds and peak RSS in MB."""
    process = subprocess.Popen([sys.executable, '-c', code], env=env,
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(process.pid, 0)
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f'a sample failed:\n{process.stderr.read().decode()}')
    return usage.ru_utime + usage.ru_stime, usage.ru_maxrss / 1024


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--samples', type=int, default=5)
    parser.add_argument('--finger', default='thumb')
    parser.add_argument('--model', default='', help='a model folder (default: the shipped one)')
    parser.add_argument('--compare', nargs='+', default=[], metavar='MODULE',
                        help='also time agents that import MODULE first, round-robin')
    args = parser.parse_args()
    model = f', "-p", "model:={args.model}"' if args.model else ''
    variants = {'agent': BUILD.format(finger=args.finger, model=model)}
    for module in args.compare:
        variants[f'agent + import {module}'] = f'import {module}\n' + variants['agent']
    env = graph_environment(free_domain_id(start=60))
    results: dict[str, list[tuple[float, float]]] = {name: [] for name in variants}
    for _ in range(args.samples):
        for name, code in variants.items():
            results[name].append(sample(code, env))
    width = max(len(name) for name in variants) + 2
    plain = statistics.median(c for c, _ in results['agent'])
    print(f'{"variant":<{width}} {"CPU s (median)":>15} {"min":>6} {"max":>6} '
          f'{"peak RSS MB":>12} {"CPU / agent":>12}')
    for name, runs in results.items():
        cpu = [c for c, _ in runs]
        print(f'{name:<{width}} {statistics.median(cpu):>15.2f} {min(cpu):>6.2f} '
              f'{max(cpu):>6.2f} {statistics.median(r for _, r in runs):>12.0f} '
              f'{statistics.median(cpu) / plain:>12.2f}')


if __name__ == '__main__':
    main()
