"""Bar chart of test success per malfunction test for several evaluations (issue 18).

    .venv/bin/python tools/plot_fault_training.py --out docs/img/fault-aware-success.png \\
        fault-aware=results/block-magcla-sher-faultaware/eval-faultaware-at0.json \\
        control=results/block-magcla-sher-faultaware/eval-control-at0.json \\
        fault-aware=results/block-magcla-sher-faultaware/eval-faultaware-at30.json \\
        control=results/block-magcla-sher-faultaware/eval-control-at30.json

Each ``LABEL=eval.json`` is one ``magcla eval --malfunction all`` result; one panel per
``malfunction_at`` (the step the finger breaks at), one bar colour per label, one group per
test (healthy, then each agent disabled), with the 95 % Wilson interval of each success rate.

    .venv/bin/python tools/plot_fault_training.py --variants results/fault-aware-variants.json \
        --out docs/img/fault-aware-variants.png

draws instead where each evaluated policy of the variants file lands: healthy success against
the mean success with a finger broken (the five finger tests pooled), one panel per start step,
each variant's fault-aware arm joined to its control by an arrow, and the goal (healthy >= .85,
Ave rd <= .25, drawn as mean broken-finger success >= .75 x healthy) shaded.
"""
from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys
from typing import Any

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from magcla_ros.core.env.hand import NO_FAULT  # noqa: E402
from magcla_ros.core.evaluation.evaluate import TABLE_ORDER  # noqa: E402

TESTS = (NO_FAULT, *TABLE_ORDER)  # Table I's order: healthy, then each agent disabled


def wilson_interval(successes: int, trials: int, z: float = 1.96) -> tuple[float, float]:
    """Return the Wilson score interval of a success rate (sound at 0 and at 1 too)."""
    if trials <= 0:
        raise ValueError('an interval needs at least one trial')
    rate = successes / trials
    denominator = 1.0 + z * z / trials
    centre = (rate + z * z / (2 * trials)) / denominator
    half = z * math.sqrt(rate * (1 - rate) / trials + z * z / (4 * trials * trials)) / denominator
    return max(0.0, centre - half), min(1.0, centre + half)


def parse_entries(entries: list[str]) -> list[tuple[str, dict[str, Any]]]:
    """Read the ``LABEL=path`` arguments (plain JSON, nothing executed)."""
    parsed = []
    for entry in entries:
        label, separator, path = entry.partition('=')
        if not separator or not label or not path:
            raise SystemExit(f'expected LABEL=eval.json, got {entry!r}')
        result = json.loads(pathlib.Path(path).read_text())
        missing = [test for test in TESTS if test not in result.get('malfunctions', {})]
        if missing:
            raise SystemExit(f'{path}: no result for {", ".join(missing)}; evaluate with '
                             '--malfunction all')
        parsed.append((label, result))
    return parsed


GOAL_HEALTHY = 0.85
GOAL_AVERAGE_RD = 0.25


def pooled_finger_success(result: dict[str, Any]) -> float:
    """Return the success rate of the five finger malfunction tests, pooled."""
    tests = [result['malfunctions'][test] for test in TABLE_ORDER if test != 'wrist']
    return sum(t['successes'] for t in tests) / sum(t['trials'] for t in tests)


def draw_variants(manifest_path: pathlib.Path, out: str) -> None:
    """Healthy against broken-finger success of every evaluated policy in the variants file."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    folder = manifest_path.parent
    variants = json.loads(manifest_path.read_text())['variants']
    figure, axes = plt.subplots(1, 2, figsize=(15, 5), sharey=True)
    for axis, start in zip(axes, (0, 30)):
        goal_floor = [(1 - GOAL_AVERAGE_RD) * GOAL_HEALTHY, 1 - GOAL_AVERAGE_RD]
        axis.fill_between([GOAL_HEALTHY, 1.0], goal_floor, [1.0, 1.0], color='tab:green',
                          alpha=0.12, label='goal')
        for index, variant in enumerate(variants):
            points = {}
            for side in ('faults', 'control'):
                path = (variant.get(side) or {}).get(f'at{start}')
                if path:
                    result = json.loads((folder / path).read_text())
                    points[side] = (result['malfunctions'][NO_FAULT]['sr'],
                                    pooled_finger_success(result))
            if not points:
                continue
            # tab20: one colour each for up to twenty variants (C0-C9 repeat after ten).
            colour = plt.get_cmap('tab20')(index % 20)
            source = variant['training'] == 'none'
            if 'faults' in points:
                axis.plot(*points['faults'], marker='*' if source else 'o', ms=12 if source else 8,
                          color=colour, ls='', label=variant['label'])
            if 'control' in points:
                axis.plot(*points['control'], marker='o', ms=8, mfc='none', color=colour, ls='')
                axis.annotate('', xy=points['faults'], xytext=points['control'],
                              arrowprops={'arrowstyle': '->', 'color': colour})
        axis.set_title('finger broken from the first step' if start == 0
                       else f'finger broken at step {start}')
        axis.set_xlabel('healthy test success (100 trials)')
        axis.set_xlim(0.4, 1.0)
        axis.set_ylim(0.0, 1.0)
        axis.grid(alpha=0.3)
    axes[0].set_ylabel('success with a finger broken (five tests pooled, 500 trials)')
    # Beside the plots: with a dozen variants a legend inside would hide their points.
    axes[1].legend(fontsize=8, loc='upper left', bbox_to_anchor=(1.02, 1.0),
                   title='filled: with faults; hollow: its control\n(arrow: control to faults)',
                   title_fontsize=7)
    figure.tight_layout()
    figure.savefig(out, dpi=100)


def main() -> int:
    """Draw the chart."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('entries', nargs='*', metavar='LABEL=eval.json')
    parser.add_argument('--variants', metavar='FILE', type=pathlib.Path,
                        help='results/fault-aware-variants.json: draw the variants instead')
    parser.add_argument('--out', default='fault-training.png', help='PNG to write')
    args = parser.parse_args()
    if args.variants:
        draw_variants(args.variants, args.out)
        print(f'wrote {args.out}')
        return 0
    if not args.entries:
        parser.error('name LABEL=eval.json entries, or --variants FILE')
    evaluations = parse_entries(args.entries)

    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    starts = sorted({result.get('malfunction_at', 0) for _, result in evaluations})
    labels = list(dict.fromkeys(label for label, _ in evaluations))
    figure, axes = plt.subplots(1, len(starts), figsize=(6.5 * len(starts), 3.8), sharey=True,
                                squeeze=False)
    width = 0.8 / len(labels)
    for axis, start in zip(axes[0], starts):
        for index, label in enumerate(labels):
            for name, result in evaluations:
                if name != label or result.get('malfunction_at', 0) != start:
                    continue
                rates, low, high = [], [], []
                for test in TESTS:
                    cell = result['malfunctions'][test]
                    lower, upper = wilson_interval(cell['successes'], cell['trials'])
                    rates.append(cell['sr'])
                    low.append(cell['sr'] - lower)
                    high.append(upper - cell['sr'])
                offset = (index - (len(labels) - 1) / 2) * width
                positions = [x + offset for x in range(len(TESTS))]
                axis.bar(positions, rates, width, yerr=[low, high], capsize=2,
                         label=f'{label} (Ave rd {result["average_rd"]:.2f})')
        axis.set_xticks(range(len(TESTS)),
                        ['healthy'] + [f'No {test.capitalize()}' for test in TESTS[1:]],
                        rotation=30)
        axis.set_title('finger broken from the first step' if start == 0
                       else f'finger broken at step {start}')
        axis.set_ylim(0, 1)
        axis.grid(axis='y', alpha=0.3)
        axis.legend(fontsize=8)
    axes[0][0].set_ylabel('test success (100 trials, 95 % CI)')
    figure.tight_layout()
    figure.savefig(args.out, dpi=100)
    print(f'wrote {args.out}')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
