"""Compare a graph run's episodes (``magcla launch --results``) with ``magcla eval``'s trials.

    .venv/bin/python tools/compare_graph_eval.py results/run/eval.json none \\
        results/run/graph_healthy.jsonl

Prints how many of the graph's episodes had the same outcome as the in-process trial of the
same test seed, and both success rates.
"""
from __future__ import annotations

import json
import sys


def main(eval_path: str, malfunction: str, graph_path: str) -> int:
    """Print the agreement; exit status 1 if any episode differs."""
    per_trial = json.loads(open(eval_path).read())['malfunctions'][malfunction]['per_trial']
    episodes = [json.loads(line) for line in open(graph_path) if '"episode"' in line]
    same = sum(int(e['success']) == per_trial[e['episode']] for e in episodes)
    graph_sr = sum(int(e['success']) for e in episodes) / len(episodes)
    eval_sr = sum(per_trial[:len(episodes)]) / len(episodes)
    print(f'{malfunction}: {same}/{len(episodes)} episodes with the same outcome; '
          f'graph sr {graph_sr:.2f}, in-process sr {eval_sr:.2f} over the same seeds')
    return 0 if same == len(episodes) else 1


if __name__ == '__main__':
    sys.exit(main(*sys.argv[1:4]))
