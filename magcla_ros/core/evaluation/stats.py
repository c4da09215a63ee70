"""Significance tests between configurations: the N-1 chi-squared test of Table II.

The paper compares configurations with the N-1 chi-squared two-tailed test (Campbell 2007,
"Chi-squared and Fisher-Irwin tests of two-by-two tables with small sample recommendations").
For a 2x2 table ``[[a, b], [c, d]]`` with ``N = a + b + c + d``::

    chi2 = (a d - b c)^2 N / (m1 m2 n1 n2)      (Pearson, no continuity correction)
    chi2_{N-1} = chi2 (N - 1) / N               (Campbell's N-1 correction)
    p = P(X > chi2_{N-1}), X ~ chi2(1 dof) = erfc(sqrt(chi2_{N-1} / 2))

where ``m1, m2`` are the row sums and ``n1, n2`` the column sums. No scipy: one degree of
freedom only needs ``math.erfc``.

What is tested (both exactly as reproduces the paper's Table II from its Table I):

- **Generalizability**: successes out of trials on the fault-free test set; rows are the two
  configurations, columns (successes, failures).
- **Adaptability**: the average performance reduction ``Ave rd`` over the five finger
  malfunction tests, treated as a proportion of the test set's ``n`` trials: the table is
  ``[[round(rd_a n), n - round(rd_a n)], [round(rd_b n), n - round(rd_b n)]]``. ``rd`` is
  clipped into [0, 1] first (a fault can raise the success rate; a proportion cannot be
  negative). With n = 100 this reproduces the paper's adaptability p-values (for example
  block MAGCLA+SHER .33 vs MADDPG+SHER .48 gives p = 3e-2).
"""
from __future__ import annotations

import math
from typing import Any, Mapping, Sequence


def n_minus_1_chi_squared(table: Sequence[Sequence[float]]) -> tuple[float, float]:
    """Return ``(chi2_{N-1}, two-tailed p)`` of a 2x2 contingency table.

    A table with an empty row or column carries no evidence of a difference: the statistic is
    0 and p is 1 (the formula would divide by zero).
    """
    if len(table) != 2 or any(len(row) != 2 for row in table):
        raise ValueError(f'expected a 2x2 table, got {table!r}')
    (a, b), (c, d) = ((float(x) for x in row) for row in table)
    if min(a, b, c, d) < 0:
        raise ValueError(f'counts must be non-negative, got {table!r}')
    total = a + b + c + d
    row_sums = (a + b, c + d)
    column_sums = (a + c, b + d)
    denominator = row_sums[0] * row_sums[1] * column_sums[0] * column_sums[1]
    if total <= 1 or denominator == 0:
        return 0.0, 1.0
    chi2 = (a * d - b * c) ** 2 * (total - 1) / denominator
    return chi2, chi_squared_1dof_p(chi2)


def chi_squared_1dof_p(statistic: float) -> float:
    """Upper-tail probability of the chi-squared distribution with one degree of freedom."""
    if statistic < 0:
        raise ValueError(f'a chi-squared statistic is non-negative, got {statistic}')
    return math.erfc(math.sqrt(statistic / 2.0))


def success_table(successes_a: int, trials_a: int, successes_b: int, trials_b: int
                  ) -> list[list[int]]:
    """Return the 2x2 table (successes, failures) of two configurations."""
    for successes, trials in ((successes_a, trials_a), (successes_b, trials_b)):
        if not 0 <= successes <= trials:
            raise ValueError(f'successes {successes} not within 0..{trials} trials')
    return [[successes_a, trials_a - successes_a], [successes_b, trials_b - successes_b]]


def proportion_table(proportion_a: float, proportion_b: float, trials_a: int,
                     trials_b: int | None = None) -> list[list[int]]:
    """Return the 2x2 table of two proportions as counts out of ``trials_a``, ``trials_b``.

    Proportions are clipped into [0, 1] and rounded to whole counts; ``trials_b`` defaults to
    ``trials_a``.
    """
    rows = []
    for proportion, trials in ((proportion_a, trials_a), (proportion_b, trials_b or trials_a)):
        count = int(round(min(max(proportion, 0.0), 1.0) * trials))
        rows.append([count, trials - count])
    return rows


def generalizability_p(successes_a: int, trials_a: int, successes_b: int, trials_b: int
                       ) -> float:
    """Two-tailed p-value of the difference in test-set success rate."""
    return n_minus_1_chi_squared(success_table(successes_a, trials_a, successes_b, trials_b))[1]


def adaptability_p(average_rd_a: float, average_rd_b: float, trials_a: int,
                   trials_b: int | None = None) -> float:
    """Two-tailed p-value of the difference in average performance reduction (see module)."""
    return n_minus_1_chi_squared(
        proportion_table(average_rd_a, average_rd_b, trials_a, trials_b))[1]


def sign_test_p(wins: int, losses: int) -> float:
    """Two-tailed exact sign test: p of ``wins`` against ``losses`` if both were equally likely.

    For paired measurements (two runs' validations at the same epochs), ties left out: under
    the null each pair favours either side with probability 1/2, so the count of one side is
    Binomial(n, 1/2), and p doubles the smaller tail (at most 1). No pairs: p is 1.
    """
    if wins < 0 or losses < 0:
        raise ValueError(f'counts must be non-negative, got {wins} and {losses}')
    n = wins + losses
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, k) for k in range(min(wins, losses) + 1)) / 2 ** n
    return min(1.0, 2.0 * tail)


def format_p(p: float) -> str:
    """Format a p-value like Table II: one significant digit and a short exponent, ``6e-2``."""
    mantissa, exponent = f'{p:.0e}'.split('e')
    return f'{mantissa}e{int(exponent):+d}'


# ---------------------------------------------------------------------- Table II from results

SIGNIFICANCE_LEVEL = 0.05


GROUPINGS = ('configuration', 'seed', 'model')
"""How ``select_configurations`` makes rows: per configuration, per seed or per model."""


def select_configurations(results: Sequence[Mapping[str, Any]], by: str = 'configuration'
                          ) -> dict[str, dict[str, Mapping[str, Any]]]:
    """Group evaluation results by task, then by row label.

    ``by='configuration'``: several results of one configuration (seeds) are reduced to the one
    with the highest test success rate, as the paper reports "the highest success rate among
    the trained policies". ``'seed'`` keeps each seed, labelled with it. ``'model'`` keeps each
    result, labelled with its model path: variants of one configuration, such as an ablation's
    runs, are rows of their own; two results of one model path raise ValueError (one model
    evaluated twice, which of the two counts would be a guess).
    """
    if by not in GROUPINGS:
        raise ValueError(f'by must be one of {GROUPINGS}, got {by!r}')
    chosen: dict[str, dict[str, Mapping[str, Any]]] = {}
    for result in results:
        label = result['label']
        if by == 'seed':
            label += f' (seed {result.get("seed")})'
        elif by == 'model':
            label += f' ({result.get("model", "")})'
        by_label = chosen.setdefault(result['task'], {})
        current = by_label.get(label)
        if current is not None and by == 'model':
            raise ValueError(f'two results of the model {result.get("model", "")!r}: '
                             'compare each model once')
        if current is None or _sr(result) > _sr(current):
            by_label[label] = result
    return chosen


def _sr(result: Mapping[str, Any]) -> float:
    return float(result['malfunctions']['none']['sr'])


def pairwise_p_values(configurations: Mapping[str, Mapping[str, Any]]
                      ) -> dict[str, dict[tuple[str, str], float | None]]:
    """Return ``{'generalizability': {(a, b): p}, 'adaptability': {(a, b): p or None}}``.

    Generalizability tests test-set success counts; adaptability tests the average finger rd
    as a proportion of each configuration's trials (see the module docstring). A pair where a
    configuration has no average rd (a success rate of 0) gets None.
    """
    labels = list(configurations)
    general: dict[tuple[str, str], float | None] = {}
    adapt: dict[tuple[str, str], float | None] = {}
    for a in labels:
        for b in labels:
            if a == b:
                continue
            ra, rb = configurations[a], configurations[b]
            base_a, base_b = ra['malfunctions']['none'], rb['malfunctions']['none']
            general[a, b] = generalizability_p(base_a['successes'], base_a['trials'],
                                               base_b['successes'], base_b['trials'])
            rd_a, rd_b = ra.get('average_rd'), rb.get('average_rd')
            adapt[a, b] = (None if rd_a is None or rd_b is None
                           else adaptability_p(rd_a, rd_b, base_a['trials'], base_b['trials']))
    return {'generalizability': general, 'adaptability': adapt}


def table_ii_markdown(rows: Mapping[str, Mapping[str, Mapping[str, Any]]],
                      by: str = 'configuration') -> str:
    """Table II: two-tailed p-values between the rows ``select_configurations(..., by)`` chose.

    Significant ones (p < 0.05) in bold.
    """
    lines = []
    for task, configurations in rows.items():
        labels = list(configurations)
        letters = [chr(ord('a') + i) if i < 26 else f'c{i}' for i in range(len(labels))]
        p_values = pairwise_p_values(configurations)
        lines.append(f'**{task}**')
        lines.append('')
        header = [''] + [f'Gen {x}' for x in letters] + [f'Ada {x}' for x in letters]
        lines.append('| ' + ' | '.join(header) + ' |')
        lines.append('|' + '---|' * len(header))
        for row_label, row_letter in zip(labels, letters):
            cells = [row_letter]
            for kind in ('generalizability', 'adaptability'):
                for column_label in labels:
                    if column_label == row_label:
                        cells.append('╲')
                        continue
                    p = p_values[kind][row_label, column_label]
                    if p is None:
                        cells.append('–')
                    else:
                        text = format_p(p)
                        cells.append(f'**{text}**' if p < SIGNIFICANCE_LEVEL else text)
            lines.append('| ' + ' | '.join(cells) + ' |')
        lines.append('')
        for letter, label in zip(letters, labels):
            result = configurations[label]
            rd = result.get('average_rd')
            model = '' if by == 'model' else f' ({result.get("model", "")})'  # in the label
            lines.append(f'- ({letter}) {label}: sr {_sr(result):.2f}, Ave rd '
                         f'{"–" if rd is None else f"{rd:.2f}"}{model}')
        lines.append('')
    lines.append('N-1 chi-squared, two-tailed, 1 dof. Gen: test-set successes vs failures. '
                 'Ada: average finger rd as a proportion of the trials. '
                 f'Bold: p < {SIGNIFICANCE_LEVEL}.')
    return '\n'.join(lines) + '\n'
