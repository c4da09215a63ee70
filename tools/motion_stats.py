"""How the policies move, over many test trials: the paper's "gaiting" and "tossing" in numbers.

The paper (Sec. V.C) says its egg MAGCLA+SHER keeps the thumb and the little finger on the egg
and turns it slowly ("gaiting"), and its DDPG+HER throws the egg up with the wrist and lets it
turn free of the hand ("tossing"), which is faster but drops the egg more often. It shows one
trial (Fig. 6 and 7). This runs the first ``--trials`` trials of the fixed test set with each
exported model (healthy hand, deterministic policy) and averages what
:func:`magcla_ros.core.evaluation.motion.episode_motion` measures: success, the first step at the
goal, rotation speed about Z, the object's height range, the wrist's travel, the share of states in
which nothing of the hand touches the object, the number of agents touching it, and each agent's
share of states in contact. ``--faults thumb`` holds fingers open in every trial, as the
malfunction tests do, to see what the policy does without them.

    .venv/bin/python tools/motion_stats.py models/egg-magcla-sher models/egg-ddpg-her \\
        --trials 100 --json results/motion-egg.json --markdown results/motion-egg.md
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
import time
from typing import Any, Sequence

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from magcla_ros.core.env.posed_hand import PosedHand, UNACTUATED  # noqa: E402
from magcla_ros.core.evaluation.evaluate import TEST_SEED_BASE  # noqa: E402
from magcla_ros.core.evaluation.motion import episode_motion, summarize  # noqa: E402
from magcla_ros.core.evaluation.plots import configuration_label  # noqa: E402
from magcla_ros.core.learning.policy import read_manifest  # noqa: E402
from magcla_ros.core.render.episodes import FaultPlan, live_episodes  # noqa: E402

COLUMNS = (
    ('sr', 'success_at_end', '{:.2f}'),
    ('at the goal at some step', 'reached_goal', '{:.2f}'),
    ('first at the goal (median step)', 'median_first_success_step', '{:.0f}'),
    ('there to the end from (median step)', 'median_settled_step', '{:.0f}'),
    ('mean Z speed (deg/s)', 'mean_yaw_speed', '{:.0f}'),
    ('peak Z speed (deg/s)', 'peak_yaw_speed', '{:.0f}'),
    ('height range (mm)', 'height_range', '{:.0f}'),
    ('wrist travel (rad)', 'wrist_travel', '{:.2f}'),
    ('free of the hand', 'free', '{:.1%}'),
    ('agents touching', 'mean_touching', '{:.2f}'),
)
"""Markdown columns: header, summary key, format (height in mm)."""


def measure(model: str, trials: int, faults: str = 'none') -> dict[str, Any]:
    """Run the first ``trials`` test trials of ``model`` and summarize how it moves.

    ``faults``: fingers held open for the whole of every trial, as the malfunction tests do.
    """
    from magcla_ros.core.env.hand import partition_from_model

    manifest = read_manifest(model)
    task = manifest['task']
    hand = PosedHand(task)
    fingers = partition_from_model(hand.model).parse_faults(faults)
    plan = FaultPlan(tuple(a for a in hand.agents if a in fingers))
    seeds = [TEST_SEED_BASE + i for i in range(trials)]
    motions = [episode_motion(e, hand) for e in live_episodes(model, seeds, plan)]
    summary = summarize(motions)
    label = configuration_label(manifest['algo'], manifest['replay'])
    return {'model': model, 'task': task, 'faults': plan.label,
            'label': label if not plan.fingers else f'{label}, {plan.label}',
            'seeds': f'test set: env seed {TEST_SEED_BASE} + i for i < {trials}',
            'summary': summary,
            'per_trial': [dataclasses.asdict(m) for m in motions]}


def cell(summary: dict[str, Any], key: str, fmt: str) -> str:
    """One table cell (mean ± sd where the summary has a spread)."""
    value = summary[key]
    if value is None:
        return '-'
    if key == 'height_range':
        value, spread = value * 1000, summary[f'{key}_sd'] * 1000
    else:
        spread = summary.get(f'{key}_sd')
    text = fmt.format(value)
    return text if spread is None else f'{text} ± {fmt.format(spread)}'


def markdown(rows: Sequence[dict[str, Any]]) -> str:
    """The table: one row per model, then each agent's share of states touching the object."""
    agents = [a for a in rows[0]['summary']['contact'] if a != UNACTUATED]
    header = ['configuration', 'model', *(c[0] for c in COLUMNS),
              *(f'{a} touching' for a in agents)]
    lines = ['| ' + ' | '.join(header) + ' |', '|' + '---|' * len(header)]
    for row in rows:
        summary = row['summary']
        cells = [row['label'], f'`{row["model"]}`',
                 *(cell(summary, key, fmt) for _, key, fmt in COLUMNS),
                 *(f'{summary["contact"][a]:.0%}' for a in agents)]
        lines.append('| ' + ' | '.join(cells) + ' |')
    return '\n'.join(lines) + '\n'


def main(argv: Sequence[str] | None = None) -> int:
    """Measure every model and print (and write) the table."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('models', nargs='+', help='exported model folders')
    parser.add_argument('--trials', type=int, default=100, help='test trials (default 100)')
    parser.add_argument('--faults', default='none',
                        help='fingers held open in every trial, e.g. thumb (default: none)')
    parser.add_argument('--json', help='write every row here')
    parser.add_argument('--markdown', help='write the table here')
    args = parser.parse_args(argv)
    if args.trials < 1:
        parser.error('--trials must be at least 1')
    rows = []
    for model in args.models:
        started = time.monotonic()
        try:
            rows.append(measure(model, args.trials, args.faults))
        except ValueError as error:  # an unknown finger
            parser.error(f'--faults: {error}')
        print(f'{model}: {args.trials} trials in {time.monotonic() - started:.0f} s',
              file=sys.stderr)
    table = markdown(rows)
    print(table, end='')
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(rows, indent=1) + '\n')
    if args.markdown:
        pathlib.Path(args.markdown).write_text(table)
    return 0


if __name__ == '__main__':
    sys.exit(main())
