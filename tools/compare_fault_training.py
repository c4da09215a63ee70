"""Compare two ``magcla eval --malfunction all`` results condition by condition (issue 18).

    .venv/bin/python tools/compare_fault_training.py \\
        results/block-magcla-sher-faultaware/eval-faultaware-at0.json \\
        results/block-magcla-sher-faultaware/eval-control-at0.json [LABEL_A LABEL_B]

The optional labels name the two columns (default ``a`` and ``b``). Prints a Markdown table:
for the healthy test and each malfunction, both success rates and the N-1 chi-squared p of their
difference (the paper's test, :mod:`magcla_ros.core.evaluation.stats`), then both average finger rd
and the p of that difference (the paper's adaptability test). Both files must be evaluations of the
same test seeds with the malfunctions starting at the same step.
"""
from __future__ import annotations

import json
import pathlib
import sys
from typing import Any

REPO = pathlib.Path(__file__).resolve().parents[1]


def load(path: str) -> dict[str, Any]:
    """Read one evaluation JSON (plain JSON, nothing executed)."""
    return json.loads(pathlib.Path(path).read_text())


def comparison_markdown(a: dict[str, Any], b: dict[str, Any], label_a: str,
                        label_b: str) -> str:
    """Return the table comparing evaluation ``a`` with evaluation ``b``."""
    from magcla_ros.core.evaluation.stats import adaptability_p, format_p, generalizability_p

    for key in ('seeds', 'malfunction_at', 'task'):
        if a.get(key) != b.get(key):
            raise SystemExit(f'the two evaluations differ in {key}: {a.get(key)!r} against '
                             f'{b.get(key)!r}; compare like with like')
    start = a.get('malfunction_at', 0)
    lines = [f'Malfunctions from step {start}; p: N-1 chi-squared, two-tailed.', '',
             f'| test | {label_a} sr | {label_b} sr | p |', '|---|---|---|---|']
    for name, result_a in a['malfunctions'].items():
        result_b = b['malfunctions'][name]
        p = generalizability_p(result_a['successes'], result_a['trials'],
                               result_b['successes'], result_b['trials'])
        test = 'healthy' if name == 'none' else f'No {name.capitalize()}'
        lines.append(f'| {test} | {result_a["sr"]:.2f} | {result_b["sr"]:.2f} | {format_p(p)} |')
    trials = a['malfunctions']['none']['trials']
    p = adaptability_p(a['average_rd'], b['average_rd'], trials,
                       b['malfunctions']['none']['trials'])
    lines.append(f'| Ave rd (fingers) | {a["average_rd"]:.2f} | {b["average_rd"]:.2f} | '
                 f'{format_p(p)} |')
    return '\n'.join(lines) + '\n'


def main(argv: list[str]) -> int:
    """Print the comparison of the two files named in ``argv``."""
    if argv[:1] in (['-h'], ['--help']):
        print(__doc__)
        return 0
    if len(argv) not in (2, 4):
        print(__doc__, file=sys.stderr)
        return 2
    labels = argv[2:4] if len(argv) == 4 else ['a', 'b']
    sys.path.insert(0, str(REPO))
    print(comparison_markdown(load(argv[0]), load(argv[1]), *labels), end='')
    return 0


if __name__ == '__main__':
    sys.exit(main(sys.argv[1:]))
