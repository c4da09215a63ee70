"""Plot a realtime run of bench_graph.py: the machine's stalls and the late steps and commands.

    .venv/bin/python bench/plot_realtime.py \
        results/bench-2026-12-13b/graph_realtime_fifo50_diag.txt --out docs/img/realtime_stalls.png

Reads the JSON report that bench_graph.py prints after its summary lines (the probe's stalls
while stepping, ``late_step_times``, ``late_command_times``), one panel per realtime run in it.
"""
from __future__ import annotations

import argparse
import json
import pathlib


def read_report(path: pathlib.Path) -> dict:
    """Return the JSON report at the end of a bench_graph.py output file."""
    text = path.read_text()
    start = text.find('\n{')
    if start < 0:
        raise SystemExit(f'{path}: no JSON report in it (is it bench_graph.py output?)')
    return json.loads(text[start + 1:])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('report', type=pathlib.Path, help='bench_graph.py output file')
    parser.add_argument('--out', type=pathlib.Path, required=True, help='PNG to write')
    args = parser.parse_args()
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    runs = {name: summary for name, summary in read_report(args.report).items()
            if name.startswith('realtime') and 'attribution' in summary}
    if not runs:
        raise SystemExit(f'{args.report}: no realtime run with the stall probe beside it')
    figure, axes = plt.subplots(len(runs), 1, figsize=(10, 3.2 * len(runs)), squeeze=False)
    for axis, (name, summary) in zip(axes[:, 0], runs.items()):
        first = summary['stepping_window'][0]
        stalls = summary['attribution']['machine_stall_list']
        axis.vlines([s - first for s, _ in stalls], 0, [1e3 * (e - s) for s, e in stalls],
                    color='0.55', linewidth=1, label='machine stall (probe), length')
        late = summary['late_step_times']
        axis.plot([t - first for t, *_ in late], [1e3 * d for _, d, *_ in late], 'v',
                  color='tab:red', label='late step, how late')
        commands = summary['late_command_times']
        axis.plot([t - first for t in commands], [2.0] * len(commands), '|', color='tab:orange',
                  markersize=14, markeredgewidth=2, label='step with a late command')
        axis.axhline(summary['late_threshold_ms'], color='tab:red', linewidth=0.6,
                     linestyle=':')
        axis.set_ylabel('ms')
        axis.set_title(f'{name}: {summary["steps"]} steps, {summary["late_steps"]} late steps, '
                       f'{summary["late_commands"]} late commands, '
                       f'{summary["attribution"]["machine_stalls"]} machine stalls > '
                       f'{summary["late_threshold_ms"]:.0f} ms', fontsize=10)
        axis.legend(loc='upper right', fontsize=8)
    axes[-1, 0].set_xlabel('seconds since the first step')
    figure.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(args.out, dpi=110)
    print(f'wrote {args.out}')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
