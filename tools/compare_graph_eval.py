"""Compare a graph run's episodes (``magcla launch --results``) with ``magcla eval``'s trials.

    .venv/bin/python tools/compare_graph_eval.py results/block-magcla-sher-s0/eval.json none \\
        results/block-magcla-sher-s0/graph_healthy.jsonl

Prints how many of the graph's episodes had the same outcome as the in-process trial of the
same test seed, and both success rates.
"""
from __future__ import annotations

import argparse
import json
import sys
from typing import Sequence


def agreement(per_trial: Sequence[int], episodes: Sequence[dict]) -> tuple[int, float, float]:
    """Return (episodes with the trial's outcome, graph sr, in-process sr over those seeds)."""
    if not episodes:
        raise ValueError('the graph file holds no episode')
    for episode in episodes:
        if not isinstance(episode, dict) or 'success' not in episode:
            raise ValueError(f'not a graph episode record: {str(episode)[:80]}')
        index = episode.get('episode')
        if not isinstance(index, int) or not 0 <= index < len(per_trial):
            raise ValueError(f'graph episode {index!r} is not one of the {len(per_trial)} '
                             'evaluated trials')
    same = sum(int(e['success']) == per_trial[e['episode']] for e in episodes)
    graph_sr = sum(int(e['success']) for e in episodes) / len(episodes)
    eval_sr = sum(per_trial[e['episode']] for e in episodes) / len(episodes)
    return same, graph_sr, eval_sr


def main(argv: Sequence[str] | None = None) -> int:
    """Print the agreement; exit status 1 if any episode differs, 2 on unreadable input."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('eval_json', help='`magcla eval --json` output')
    parser.add_argument('malfunction', help="which of its tests: 'none', 'thumb', ...")
    parser.add_argument('graph_jsonl', help='`magcla launch --results` output')
    args = parser.parse_args(argv)
    try:
        with open(args.eval_json) as stream:
            malfunctions = json.load(stream)['malfunctions']
        if args.malfunction not in malfunctions:
            raise ValueError(f'{args.eval_json} has no {args.malfunction!r} test; it has '
                             + ', '.join(malfunctions))
        per_trial = malfunctions[args.malfunction]['per_trial']
        with open(args.graph_jsonl) as stream:
            episodes = [json.loads(line) for line in stream if '"episode"' in line]
        same, graph_sr, eval_sr = agreement(per_trial, episodes)
    except KeyError as error:
        print(f'compare_graph_eval: a field is missing: {error}', file=sys.stderr)
        return 2
    except (OSError, ValueError, TypeError) as error:
        print(f'compare_graph_eval: {error}', file=sys.stderr)
        return 2
    print(f'{args.malfunction}: {same}/{len(episodes)} episodes with the same outcome; '
          f'graph sr {graph_sr:.2f}, in-process sr {eval_sr:.2f} over the same seeds')
    return 0 if same == len(episodes) else 1


if __name__ == '__main__':
    sys.exit(main())
