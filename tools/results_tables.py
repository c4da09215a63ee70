"""Print the tables of docs/results.md (and the README's glance) from the committed results.

    .venv/bin/python tools/results_tables.py table1-block      # one table, as markdown
    .venv/bin/python tools/results_tables.py --list            # every table's name
    .venv/bin/python tools/results_tables.py --write README.md docs/*.md   # regenerate in place
    .venv/bin/python tools/results_tables.py --check README.md docs/*.md   # exit 1 if stale

A doc holds a generated table between two HTML comments, ``<!-- table: NAME -->`` and
``<!-- /table -->``, with this command, ``tools/results_tables.py NAME``, named above it;
``--write`` replaces what lies between them and ``test/test_docs_tables.py`` fails when it
differs. Every table reads only committed files: ``results/<task>-<algo>-<replay>-s0/eval.json``
(the one-worker runs), ``results/<task>-<algo>-<replay>-paper-4w-s0/eval.json`` (the paper's
four-worker budget: a run's rows appear as soon as its ``eval.json`` does),
``results/paper.json`` (the paper's Table I and II), ``results/table2-<task>.json``, the runs'
``progress.csv`` and the other JSON files each table names. Paths are relative to the
repository root, where the command runs.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import re
import sys
from typing import Any, Callable, Iterator, Mapping, Sequence

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(1, str(REPO / 'tools'))

from magcla_ros.core.evaluation.evaluate import table_markdown, table_number  # noqa: E402
from magcla_ros.core.evaluation.plots import configuration_label  # noqa: E402
from magcla_ros.core.evaluation.stats import (  # noqa: E402
    adaptability_p, format_p, generalizability_p, sign_test_p, SIGNIFICANCE_LEVEL,
    table_ii_markdown)

TASKS = ('block', 'egg')
CONFIGURATIONS = (('magcla', 'sher'), ('magcla', 'her'), ('maddpg', 'sher'), ('ddpg', 'her'))
"""The paper's four configurations, in its order: (a) to (d) of Table II."""
ONE_WORKER = 'one worker'
PAPER_BUDGET = 'paper budget, four workers'
BUDGET_SUFFIX = {ONE_WORKER: '-s0', PAPER_BUDGET: '-paper-4w-s0'}
"""A run's results folder is ``<task>-<algo>-<replay>`` and this suffix."""
BEGIN = re.compile(r'^<!-- table: ([a-z0-9-]+) -->$', re.M)
END = '<!-- /table -->'
COMMAND = 'tools/results_tables.py'


class Results:
    """The committed result files under one folder (``results/``; a copy in tests)."""

    def __init__(self, folder: pathlib.Path) -> None:
        self.folder = folder

    def json(self, name: str) -> Any:
        """Read ``folder/name`` (plain JSON, nothing executed)."""
        path = self.folder / name
        try:
            return json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as error:
            raise SystemExit(f'results_tables: {path}: {error}') from error

    def run_dir(self, task: str, algo: str, replay: str, budget: str) -> pathlib.Path:
        """Return the results folder of one run."""
        return self.folder / f'{task}-{algo}-{replay}{BUDGET_SUFFIX[budget]}'

    def evaluation(self, task: str, algo: str, replay: str, budget: str
                   ) -> dict[str, Any] | None:
        """Return a run's ``eval.json``, or None while the run has none."""
        path = self.run_dir(task, algo, replay, budget) / 'eval.json'
        if not path.exists():
            return None
        result = self.json(str(path.relative_to(self.folder)))
        found = (result.get('task'), result.get('algo'), result.get('replay'))
        if found != (task, algo, replay):
            raise SystemExit(f'results_tables: {path} evaluates {found}, not its folder\'s '
                             f'{(task, algo, replay)}')
        return result

    def paper_row(self, task: str, label: str) -> dict[str, Any]:
        """Return the paper's Table I row for ``label`` in the shape of an ``eval.json``."""
        paper = self.json('paper.json')
        for row in paper['table1'][task]:
            if row['configuration'] == label:
                trials = paper['test_trials']
                malfunctions = {'none': {'sr': row['sr'], 'successes': round(row['sr'] * trials),
                                         'trials': trials}}
                malfunctions.update(row['malfunctions'])
                return {'task': task, 'label': f'{label}, paper', 'trials': trials,
                        'malfunctions': malfunctions, 'average_rd': row['average_rd']}
        raise SystemExit(f'results_tables: results/paper.json has no {task} row {label}')

    def progress_dir(self, name: str) -> str:
        """Return a run folder's path as the tables print it (relative to the working dir)."""
        return os.path.relpath(self.folder / name)


def relabel(result: Mapping[str, Any], label: str) -> dict[str, Any]:
    """Return ``result`` with another row label."""
    return {**result, 'label': label}


def our_rows(results: Results, task: str, algo: str, replay: str
             ) -> Iterator[tuple[str, dict[str, Any]]]:
    """Yield ``(budget, eval.json)`` of every budget this configuration has a result for."""
    for budget in (PAPER_BUDGET, ONE_WORKER):
        result = results.evaluation(task, algo, replay, budget)
        if result is not None:
            yield budget, result


def table1(results: Results, task: str) -> str:
    """Table I of one task: per configuration our rows (each budget run) and the paper's."""
    rows = []
    for algo, replay in CONFIGURATIONS:
        label = configuration_label(algo, replay)
        for budget, result in our_rows(results, task, algo, replay):
            rows.append(relabel(result, f'{label}, ours, {budget} (`{result["model"]}`)'))
        rows.append(results.paper_row(task, label))
    return table_markdown(rows) + sources_line(task)


def sources_line(task: str) -> str:
    """Name the files a task's Table I rows come from."""
    return (f'\nOurs: `results/{task}-<algo>-<replay>-s0/eval.json` (one worker) and '
            f'`results/{task}-<algo>-<replay>-paper-4w-s0/eval.json` (the paper\'s four-worker '
            'budget, where run); the paper\'s rows: `results/paper.json`.\n')


def glance(results: Results) -> str:
    """The README's table: sr and Ave rd of every configuration, ours beside the paper's."""
    header = ['task', 'configuration', 'sr: ours, one worker', 'ours, four workers', 'paper',
              'Ave rd: ours, one worker', 'ours, four workers', 'paper']
    lines = ['| ' + ' | '.join(header) + ' |', '|' + '---|' * len(header)]
    for task in TASKS:
        for algo, replay in CONFIGURATIONS:
            label = configuration_label(algo, replay)
            ours = [results.evaluation(task, algo, replay, budget)
                    for budget in (ONE_WORKER, PAPER_BUDGET)]
            paper = results.paper_row(task, label)
            srs = [table_number(r and r['malfunctions']['none']['sr']) for r in ours]
            rds = [table_number(r and r['average_rd']) for r in ours]
            lines.append('| ' + ' | '.join(
                [task, label, *srs, table_number(paper['malfunctions']['none']['sr']), *rds,
                 table_number(paper['average_rd'])]) + ' |')
    lines.append('')
    lines.append('sr: success on the 100 fixed test trials; Ave rd: the mean performance '
                 'reduction with one finger held open (lower is more robust). Ours: seed 0, '
                 '400 epochs, on one worker or on the paper\'s four (– : not run yet); the '
                 'paper\'s: the best of its trained policies.')
    return '\n'.join(lines) + '\n'


def table2(results: Results, task: str) -> str:
    """Table II of one task: our p (``magcla compare``'s JSON) beside the paper's, ours / paper."""
    ours = results.json(f'table2-{task}.json')[task]
    paper = results.json('paper.json')
    labels = paper['configurations']
    letters = 'abcd'
    header = [''] + [f'Gen {x}' for x in letters] + [f'Ada {x}' for x in letters]
    lines = ['| ' + ' | '.join(header) + ' |', '|' + '---|' * len(header)]
    for i, row_label in enumerate(labels):
        cells = [letters[i]]
        for measure in ('generalizability', 'adaptability'):
            p_of = {(e['a'], e['b']): e['p'] for e in ours[measure]}
            for j, column_label in enumerate(labels):
                if i == j:
                    cells.append('╲')
                    continue
                p = p_of[row_label, column_label]
                text = format_p(p)
                mine = f'**{text}**' if p < SIGNIFICANCE_LEVEL else text
                cells.append(f'{mine} / {paper["table2"][task][measure][i][j]}')
        lines.append('| ' + ' | '.join(cells) + ' |')
    lines.append('')
    lines.append(', '.join(f'({x}) {label}' for x, label in zip(letters, labels)) + '. '
                 f'Ours: `results/table2-{task}.json` (one worker); the paper\'s: '
                 '`results/paper.json`. Bold: our p < 0.05, and the paper\'s as it bolds them.')
    return '\n'.join(lines) + '\n'


def table2_paper_budget(results: Results) -> str:
    """Table II among the paper-budget runs, per task with at least two of them."""
    rows = {}
    for task in TASKS:
        found = {configuration_label(algo, replay): result
                 for algo, replay in CONFIGURATIONS
                 if (result := results.evaluation(task, algo, replay, PAPER_BUDGET))}
        if len(found) >= 2:
            rows[task] = found
    if not rows:
        return ('No task has two paper-budget runs yet: Table II at that budget appears here '
                'when a second `results/<task>-<algo>-<replay>-paper-4w-s0/eval.json` does.\n')
    return table_ii_markdown(rows)


def finger_successes(result: Mapping[str, Any]) -> tuple[int, int]:
    """Return the successes and trials of the five finger malfunction tests, pooled."""
    tests = [result['malfunctions'][m] for m in result['malfunctions']
             if m not in ('none', 'wrist')]
    return (sum(t.get('successes', round(t['sr'] * result['trials'])) for t in tests),
            sum(t.get('trials', result['trials']) for t in tests))


def comparison(pairs: Sequence[tuple[str, Mapping[str, Any], str, Mapping[str, Any]]]) -> str:
    """Pairs of results: sr, Ave rd and the pooled finger-fault successes, each with its p."""
    lines = ['| a against b | sr a / b | p | Ave rd a / b | p | finger faults: successes a / b '
             '| p |', '|---|---|---|---|---|---|---|']
    for label_a, a, label_b, b in pairs:
        base_a, base_b = a['malfunctions']['none'], b['malfunctions']['none']
        gen = generalizability_p(base_a['successes'], base_a['trials'], base_b['successes'],
                                 base_b['trials'])
        ada = adaptability_p(a['average_rd'], b['average_rd'], base_a['trials'],
                             base_b['trials'])
        (won_a, of_a), (won_b, of_b) = finger_successes(a), finger_successes(b)
        pooled = generalizability_p(won_a, of_a, won_b, of_b)
        lines.append(f'| {label_a} against {label_b} | {table_number(base_a["sr"])} / '
                     f'{table_number(base_b["sr"])} | {format_p(gen)} | '
                     f'{table_number(a["average_rd"])} / {table_number(b["average_rd"])} | '
                     f'{format_p(ada)} | {won_a} / {won_b} of {of_a} | {format_p(pooled)} |')
    lines.append('')
    lines.append('p: N-1 chi-squared, two-tailed, as in Table II (sr: the test successes; Ave rd: '
                 'as a proportion of the 100 trials; the five finger malfunction tests pooled); '
                 'the paper\'s row taken as 100 trials per test.')
    return '\n'.join(lines) + '\n'


def paper_budget(results: Results) -> str:
    """Every paper-budget run against its one-worker run and the paper's row."""
    pairs = []
    for task in TASKS:
        for algo, replay in CONFIGURATIONS:
            four = results.evaluation(task, algo, replay, PAPER_BUDGET)
            if four is None:
                continue
            label = f'{task} {configuration_label(algo, replay)}'
            one = results.evaluation(task, algo, replay, ONE_WORKER)
            if one is not None:
                pairs.append((f'{label}, four workers', four, ONE_WORKER, one))
            pairs.append((f'{label}, four workers', four, 'the paper',
                          results.paper_row(task, configuration_label(algo, replay))))
    return comparison(pairs)


def window_means(results: Results, folders: Sequence[str], window: int,
                 x_axis: str = 'epoch') -> str:
    """Mean validation success per window (``tools/validation_means.py``'s table)."""
    from validation_means import means_markdown

    return means_markdown([results.progress_dir(f) for f in folders], window, x_axis)


def q_means(results: Results, folders: Sequence[str], window: int = 100) -> str:
    """Each run's mean critic Q on its replay batches (``q_mean``) per window of epochs."""
    rows = []
    for folder in folders:
        values = [(int(r['epoch']), float(r['q_mean']))
                  for r in progress_rows(results, f'{folder}/progress.csv')]
        windows: dict[int, list[float]] = {}
        for epoch, q in values:
            windows.setdefault((epoch - 1) // window, []).append(q)
        rows.append((folder, windows))
    spans = sorted({k for _, windows in rows for k in windows})
    header = ['run', *(f'epochs {k * window + 1}-{(k + 1) * window}' for k in spans)]
    lines = ['| ' + ' | '.join(header) + ' |', '|' + '---|' * len(header)]
    for folder, windows in rows:
        cells = [f'{sum(windows[k]) / len(windows[k]):.1f}' if k in windows else '-'
                 for k in spans]
        lines.append('| ' + ' | '.join([f'`{results.progress_dir(folder)}`', *cells]) + ' |')
    lines.append('')
    lines.append('Mean of `q_mean` (the critics\' mean Q on each epoch\'s replay batches, from '
                 'progress.csv) over the epochs of each window.')
    return '\n'.join(lines) + '\n'


def fig5(results: Results, task: str) -> str:
    """Fig. 5 in numbers: the four one-worker runs' validation means per 100 epochs."""
    return window_means(results, [f'{task}-{a}-{r}-s0' for a, r in CONFIGURATIONS], 100)


def paper_budget_windows(results: Results, x_axis: str) -> str:
    """Each paper-budget run beside its one-worker run, by epoch or by environment steps."""
    folders = []
    for task in TASKS:
        for algo, replay in CONFIGURATIONS:
            if results.evaluation(task, algo, replay, PAPER_BUDGET) is not None:
                folders += [f'{task}-{algo}-{replay}-s0', f'{task}-{algo}-{replay}-paper-4w-s0']
    return window_means(results, folders, 100 if x_axis == 'epoch' else 1_000_000, x_axis)


CLAIMS = (
    ('1. SHER lets MAGCLA learn as fast as one policy', 'speed',
     ((('magcla', 'sher'), ('ddpg', 'her')), (('magcla', 'sher'), ('magcla', 'her')))),
    ('2. MAGCLA generalizes better', 'sr',
     ((('magcla', 'sher'), ('magcla', 'her')), (('magcla', 'sher'), ('maddpg', 'sher')),
      (('magcla', 'sher'), ('ddpg', 'her')))),
    ('3. MAGCLA adapts better', 'rd',
     ((('magcla', 'sher'), ('maddpg', 'sher')), (('magcla', 'sher'), ('ddpg', 'her')),
      (('magcla', 'her'), ('maddpg', 'sher')), (('magcla', 'her'), ('ddpg', 'her')))))
"""The paper's three claims: per claim its measure and the (a, b) pairs of configurations."""
SPEED_THRESHOLD = 0.5
"""Learning speed: the env steps at a run's first validation at or above this success."""


def validations(results: Results, task: str, algo: str, replay: str
                ) -> list[tuple[int, int, float]]:
    """Return a paper-budget run's ``(epoch, env steps, validation success)`` rows."""
    folder = results.run_dir(task, algo, replay, PAPER_BUDGET).name
    return [(int(r['epoch']), int(r['env_steps']), float(r['validation_success']))
            for r in progress_rows(results, f'{folder}/progress.csv') if r['validation_success']]


def speed_rows(label: str, a: list[tuple[int, int, float]], b: list[tuple[int, int, float]]
               ) -> list[str]:
    """Learning speed of two runs: mean validation, steps to the threshold, the sign test."""
    by_epoch = {epoch: success for epoch, _, success in b}
    pairs = [(success, by_epoch[epoch]) for epoch, _, success in a if epoch in by_epoch]
    ahead = sum(x > y for x, y in pairs)
    behind = sum(x < y for x, y in pairs)

    def mean(rows: list[tuple[int, int, float]]) -> str:
        return f'{sum(r[2] for r in rows) / len(rows):.2f}'

    def reached(rows: list[tuple[int, int, float]]) -> str:
        steps = next((s for _, s, success in rows if success >= SPEED_THRESHOLD), None)
        return 'never' if steps is None else f'{steps / 1e6:.2f}M'

    return [f'| | {label} | mean validation success over the run | {mean(a)} / {mean(b)} | |',
            f'| | | env steps to a validation of {SPEED_THRESHOLD:.1f} | {reached(a)} / '
            f'{reached(b)} | |',
            f'| | | validations at the same epoch: a ahead / behind / tied | {ahead} / '
            f'{behind} / {len(pairs) - ahead - behind} | {format_p(sign_test_p(ahead, behind))} '
            '|']


def claims_paper_budget(results: Results) -> str:
    """The paper's three claims tested on the paper-budget runs that exist, per task."""
    lines = ['| claim | a against b | measure | a / b | p |', '|---|---|---|---|---|']
    for task in TASKS:
        found = {(algo, replay): result for algo, replay in CONFIGURATIONS
                 if (result := results.evaluation(task, algo, replay, PAPER_BUDGET))}
        for claim, measure, pairs in CLAIMS:
            rows = []
            for a, b in pairs:
                if a not in found or b not in found:
                    continue
                label = (f'{task}: {configuration_label(*a)} against '
                         f'{configuration_label(*b)}')
                if measure == 'speed':
                    rows += speed_rows(label, validations(results, task, *a),
                                       validations(results, task, *b))
                else:
                    shown = ((('test sr', 'sr'),) if measure == 'sr' else
                             (('Ave finger rd', 'rd'), ('broken-finger successes', 'fingers')))
                    for row, (name, key) in enumerate(shown):
                        values, p = measured(found[a], found[b], key)
                        first = f'| | {label} |' if row == 0 else '| | |'
                        rows.append(f'{first} {name} | {values} | {p} |')
            if rows:
                rows[0] = f'| {claim} ' + rows[0][2:]
                lines += rows
    if len(lines) == 2:
        return ('No claim can be tested at the paper\'s budget yet: its rows appear here when '
                'two of its configurations have `results/<task>-<algo>-<replay>-paper-4w-s0/'
                'eval.json`.\n')
    lines.append('')
    lines.append('a / b: the two runs (one seed each, `--preset paper-4w`, 400 epochs). p: N-1 '
                 'chi-squared, two-tailed, on the 100 test trials (Ave rd as a proportion of '
                 'them; broken-finger successes: the five finger malfunction tests pooled); for '
                 'learning speed the two-tailed sign test over the validations (50 fixed seeds, '
                 'every 5 epochs) at the same epoch, ties left out.')
    return '\n'.join(lines) + '\n'


def table1_of(results: Results, rows: Sequence[tuple[str, str]], task: str = 'block',
              paper: str | None = None) -> str:
    """Table I of the ``(label, eval.json under results/)`` rows, and a paper row if named."""
    table = [relabel(results.json(name), label) for label, name in rows]
    if paper:
        table.append(results.paper_row(task, paper))
    return table_markdown(table)


def fault_aware_p(results: Results) -> str:
    """Fault-aware against control, per test, faults from step 0 and from step 30."""
    from compare_fault_training import comparison_markdown

    folder = 'block-magcla-sher-faultaware'
    return '\n'.join(comparison_markdown(results.json(f'{folder}/eval-faultaware-at{at}.json'),
                                         results.json(f'{folder}/eval-control-at{at}.json'),
                                         'fault-aware', 'control') for at in (0, 30))


FAULT_AWARE_VARIANTS = 'fault-aware-variants.json'
"""The fault-aware training variants of round 2: each arm's files and its control's."""


def progress_rows(results: Results, progress: str) -> list[dict[str, str]]:
    """Return the rows of a run's ``progress.csv``."""
    import csv

    with open(results.folder / progress, newline='') as stream:
        return list(csv.DictReader(stream))


def last_validation(results: Results, progress: str) -> str:
    """Return a run's last validation success and its epoch, as ``.80 (e10)``."""
    rows = [r for r in progress_rows(results, progress) if r['validation_success']]
    if not rows:
        return '-'
    return f'{table_number(float(rows[-1]["validation_success"]))} (e{rows[-1]["epoch"]})'


def against(a: Mapping[str, Any] | None, b: Mapping[str, Any] | None, measure: str) -> str:
    """One cell of the variants table: ``a / b (p)``, or ``a`` alone without ``b``.

    ``measure``: 'sr' (healthy test successes), 'rd' (Ave finger rd, tested as a proportion of
    the trials) or 'fingers' (the five finger malfunction tests' successes, pooled).
    """
    if a is None:
        return '-'
    values, p = measured(a, b, measure)
    return values if p is None else f'{values} ({p})'


def measured(a: Mapping[str, Any], b: Mapping[str, Any] | None, measure: str
             ) -> tuple[str, str | None]:
    """Return ``('a / b', p)`` of one measure of two results (``against``), or ``('a', None)``."""
    if measure == 'rd':
        if b is None:
            return table_number(a['average_rd']), None
        p = adaptability_p(a['average_rd'], b['average_rd'], a['malfunctions']['none']['trials'],
                           b['malfunctions']['none']['trials'])
        return f'{table_number(a["average_rd"])} / {table_number(b["average_rd"])}', format_p(p)
    if measure == 'sr':
        counts = [(r['malfunctions']['none']['successes'], r['malfunctions']['none']['trials'])
                  for r in (a, b) if r is not None]
        shown = [table_number(won / of) for won, of in counts]
    else:
        counts = [finger_successes(r) for r in (a, b) if r is not None]
        shown = [str(won) for won, _ in counts]
        shown[-1] += f' of {counts[-1][1]}'
    if b is None:
        return shown[0], None
    (won_a, of_a), (won_b, of_b) = counts
    return f'{shown[0]} / {shown[1]}', format_p(generalizability_p(won_a, of_a, won_b, of_b))


def fault_aware_variants(results: Results) -> str:
    """Each fault-aware variant against its healthy control (``fault-aware-variants.json``)."""
    manifest = results.json(FAULT_AWARE_VARIANTS)
    header = ('variant', 'fault training (beyond the control\'s)', 'epochs',
              'last validation a / control', 'healthy sr a / control (p)',
              'healthy sr a / source (p)', 'from step 0: Ave rd a / control (p)',
              'from step 0: broken-finger successes a / control (p)', 'from step 30: Ave rd',
              'from step 30: broken-finger successes')
    lines = ['| ' + ' | '.join(header) + ' |', '|' + '---|' * len(header)]
    for variant in manifest['variants']:
        arm, control = variant['faults'], variant.get('control') or {}
        evals = {side: {at: results.json(files[f'at{at}']) if files.get(f'at{at}') else None
                        for at in (0, 30)} for side, files in (('a', arm), ('b', control))}
        source = results.json(variant['source']) if variant.get('source') else None
        validation = last_validation(results, arm['progress'])
        if control.get('progress'):
            validation += ' / ' + last_validation(results, control['progress'])
        lines.append(' | '.join([
            f'| {variant["label"]}', variant['training'],
            progress_rows(results, arm['progress'])[-1]['epoch'], validation,
            against(evals['a'][0], evals['b'][0], 'sr'),
            against(evals['a'][0], source, 'sr') if source else '-',
            against(evals['a'][0], evals['b'][0], 'rd'),
            against(evals['a'][0], evals['b'][0], 'fingers'),
            against(evals['a'][30], evals['b'][30], 'rd'),
            against(evals['a'][30], evals['b'][30], 'fingers')]) + ' |')
    lines += ['', 'a: the variant trained with faults; control: the same training, healthy '
              '(the source\'s row: no control, no training). p: N-1 chi-squared, two-tailed '
              '(Ave rd as a proportion of the 100 trials; the five finger malfunction tests '
              'pooled, 500 trials). -: not evaluated (a variant stopped early, as its label '
              'says).']
    return '\n'.join(lines) + '\n'


def critic_bias(results: Results) -> str:
    """Each run's critics against the return its policy gets (``tools/critic_bias.py``)."""
    header = ['run', 'success at step 100, 600', 'return G', 'Q', 'Q - G', 'corr(Q, G)',
              'the agents\' Q - G', 'in-episode residual']
    lines = ['| ' + ' | '.join(header) + ' |', '|' + '---|' * len(header)]
    for row in results.json('critic-bias.json'):
        per_agent = row['bias_per_agent']
        agents = ('(one critic)' if len(per_agent) == 1
                  else f'{min(per_agent):+.1f} to {max(per_agent):+.1f}')
        lines.append('| ' + ' | '.join([
            f'{row["task"]} {row["configuration"]} (`{row["run"]}`)',
            f'{table_number(row["success_at_T"])}, {table_number(row["success_at_end"])}',
            f'{row["return_mean"]:.1f}', f'{row["q_mean"]:.1f}', f'{row["bias_mean"]:+.1f}',
            table_number(row['correlation']), agents, f'{row["in_episode_residual_mean"]:+.1f}',
        ]) + ' |')
    lines.append('')
    lines.append(f'{results.json("critic-bias.json")[0]["episodes"]} test episodes per run, '
                 'the deterministic policy of its final checkpoint; from `results/'
                 'critic-bias.json`.')
    return '\n'.join(lines) + '\n'


def motion(results: Results, *names: str) -> str:
    """How policies move: ``tools/motion_stats.py``'s table of the rows of the NAME.json files."""
    from motion_stats import markdown

    return markdown([row for name in names for row in results.json(f'{name}.json')])


def lifeboat_check(results: Results) -> str:
    """A run resumed from its lifeboat beside the same run uninterrupted (lifeboat_check.py)."""
    runs = results.json('lifeboat-check/summary.json')['runs']
    arms = {'reference': 'uninterrupted (its own checkpoint)',
            'lifeboat': 'lifeboat: networks fp16, targets and Adam rebuilt, buffer refilled',
            'lifeboat-full': 'lifeboat with targets and Adam (full), buffer refilled'}
    lines = ['| run | resumed from | test sr (100 trials) | p vs uninterrupted | validation '
             'after the lifeboat\'s epoch | critic loss, first epoch after / last |',
             '|---|---|---|---|---|---|']
    for name, run in runs.items():
        after = run['after_resume']
        validation = ' '.join(table_number(float(r['validation_success'])) for r in after
                              if r['validation_success'])
        p = '' if 'p_vs_reference' not in run else format_p(run['p_vs_reference'])
        losses = f'{float(after[0]["critic_loss"]):.3f} / {float(after[-1]["critic_loss"]):.3f}'
        lines.append(f'| {name.removesuffix("-" + run["arm"])} | {arms[run["arm"]]} | '
                     f'{table_number(run["test_successes"] / run["test_trials"])} | {p} | '
                     f'{validation} | {losses} |')
    # Every seed's lifeboat arm against its reference, pooled (the seeds that have both).
    seeds = [name.removesuffix('-lifeboat') for name, run in runs.items()
             if run['arm'] == 'lifeboat' and name.removesuffix('-lifeboat') + '-reference' in runs]
    if len(seeds) > 1:
        (won_a, of_a), (won_b, of_b) = (
            (sum(runs[f'{seed}-{arm}']['test_successes'] for seed in seeds),
             sum(runs[f'{seed}-{arm}']['test_trials'] for seed in seeds))
            for arm in ('lifeboat', 'reference'))
        lines.append(f'| {len(seeds)} seeds pooled | lifeboat against uninterrupted | '
                     f'{won_a} / {won_b} of {of_a} | '
                     f'{format_p(generalizability_p(won_a, of_a, won_b, of_b))} | | |')
    return '\n'.join(lines) + '\n'


ONE_WORKER_MAGCLA_SHER = ('MAGCLA+SHER, one worker, 400 epochs', 'block-magcla-sher-s0/eval.json')
FAULT_AWARE = 'block-magcla-sher-faultaware'
PRECAMPAIGN = 'block-magcla-sher-agent-s0-precampaign'
FOUR_WORKER_ATTEMPTS = ('block-magcla-sher-paper-4w-s0-first-attempt',
                        'block-magcla-sher-paper-4w-s0-second-attempt',
                        'block-magcla-sher-paper-4w-s0-lost-e220', 'block-magcla-sher-paper-4w-s0')

TABLES: dict[str, Callable[[Results], str]] = {
    'glance': glance,
    'table1-block': lambda r: table1(r, 'block'),
    'table1-egg': lambda r: table1(r, 'egg'),
    'table2-block': lambda r: table2(r, 'block'),
    'table2-egg': lambda r: table2(r, 'egg'),
    'table2-paper-budget': table2_paper_budget,
    'paper-budget': paper_budget,
    'claims-paper-budget': claims_paper_budget,
    'paper-budget-epochs': lambda r: paper_budget_windows(r, 'epoch'),
    'paper-budget-steps': lambda r: paper_budget_windows(r, 'env_steps'),
    'fig5-block': lambda r: fig5(r, 'block'),
    'fig5-egg': lambda r: fig5(r, 'egg'),
    'ablation': lambda r: table1_of(r, [
        ('MAGCLA+SHER, joint exploration', 'block-magcla-sher-s0/eval.json'),
        ('MAGCLA+SHER, per-agent exploration', 'block-magcla-sher-agent-s0/eval.json')]),
    'ablation-p': lambda r: comparison([
        ('joint exploration', r.json('block-magcla-sher-s0/eval.json'), 'per-agent',
         r.json('block-magcla-sher-agent-s0/eval.json'))]),
    'ablation-epochs': lambda r: window_means(
        r, ['block-magcla-sher-s0', 'block-magcla-sher-agent-s0'], 100),
    'fault-aware': lambda r: table1_of(r, [
        ('fault-aware', f'{FAULT_AWARE}/eval-faultaware-at0.json'),
        ('control', f'{FAULT_AWARE}/eval-control-at0.json'),
        ('source', 'block-magcla-sher-s0/eval.json'),
        ('fault-aware', f'{FAULT_AWARE}/eval-faultaware-at30.json'),
        ('control', f'{FAULT_AWARE}/eval-control-at30.json'),
        ('source', f'{FAULT_AWARE}/eval-source-at30.json')]),
    'fault-aware-p': fault_aware_p,
    'fault-aware-pooled': lambda r: comparison([
        (f'fault-aware, from step {at}', r.json(f'{FAULT_AWARE}/eval-faultaware-at{at}.json'),
         'control', r.json(f'{FAULT_AWARE}/eval-control-at{at}.json')) for at in (0, 30)] + [
        (f'{label}, from step 0', r.json(f'{FAULT_AWARE}/eval-{name}-at0.json'), 'the source',
         r.json('block-magcla-sher-s0/eval.json'))
        for label, name in (('fault-aware', 'faultaware'), ('control', 'control'))]),
    'fault-aware-variants': fault_aware_variants,
    'critic-bias': critic_bias,
    'lifeboat-check': lifeboat_check,
    'q-mean-block': lambda r: q_means(r, [f'block-{a}-{p}-s0' for a, p in CONFIGURATIONS]),
    'motion-egg': lambda r: motion(r, 'motion-egg'),
    'motion-egg-thumb': lambda r: motion(r, 'motion-egg-thumb'),
    'motion-egg-little': lambda r: motion(r, 'motion-egg-little'),
    'motion-fault-aware-r2': lambda r: motion(
        r, 'motion-block-4w-none', 'motion-block-4w-thumb',
        'fault-aware-r2/motion-healthy-control-b-faults-e'),
    'earlier-policies': lambda r: table1_of(r, [
        ('MAGCLA+SHER, per-agent exploration, 340 epochs', f'{PRECAMPAIGN}/eval-e340.json'),
        ('MAGCLA+SHER, per-agent exploration, 200 epochs', f'{PRECAMPAIGN}/eval.json')]),
    'interim-e211': lambda r: table1_of(r, [
        ('MAGCLA+SHER, four workers, epoch 211 of 400 (third attempt)',
         'block-magcla-sher-paper-4w-partial-e211/eval.json'), ONE_WORKER_MAGCLA_SHER],
        paper='MAGCLA+SHER'),
    'four-worker-attempts': lambda r: window_means(r, FOUR_WORKER_ATTEMPTS, 50),
}
"""Every table, by the name its doc marks it with."""


def render(name: str, results: Results | None = None) -> str:
    """Return table ``name`` as markdown, from ``results`` (default: the committed ones)."""
    if name not in TABLES:
        raise SystemExit(f'results_tables: no table {name!r}; --list names them')
    return TABLES[name](results or Results(REPO / 'results'))


def marked_tables(text: str) -> Iterator[tuple[str, int, int]]:
    """Yield ``(name, start, end)``: each marked block's name and the span of its content."""
    for begin in BEGIN.finditer(text):
        start = begin.end() + 1
        end = text.find('\n' + END, begin.end())
        if end < 0:
            raise SystemExit(f'results_tables: table {begin.group(1)!r} has no {END}')
        yield begin.group(1), start, end + 1


def regenerated(text: str, results: Results | None = None) -> str:
    """Return ``text`` with every marked table replaced by what the tool prints now."""
    pieces, last = [], 0
    for name, start, end in marked_tables(text):
        pieces += [text[last:start], render(name, results)]
        last = end
    return ''.join(pieces) + text[last:]


def main(argv: Sequence[str] | None = None) -> int:
    """Print one table, or check or rewrite the marked tables of docs."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('table', nargs='?', help='the table to print (see --list)')
    parser.add_argument('--list', action='store_true', help='name every table')
    parser.add_argument('--write', nargs='+', metavar='DOC', help='regenerate these docs\' tables')
    parser.add_argument('--check', nargs='+', metavar='DOC',
                        help='exit 1 if a marked table of these docs is not what it prints now')
    args = parser.parse_args(argv)
    os.chdir(REPO)  # tables name run folders relative to the repository root
    if args.list:
        print('\n'.join(TABLES))
        return 0
    if args.table:
        print(render(args.table), end='')
        return 0
    docs = [pathlib.Path(doc) for doc in args.write or args.check or []]
    if not docs:
        parser.error('name a table, or --list, --write DOC or --check DOC')
    stale = []
    for doc in docs:
        text = doc.read_text()
        new = regenerated(text)
        if new != text:
            stale.append(str(doc))
            if args.write:
                doc.write_text(new)
    if stale:
        print(('rewrote: ' if args.write else 'stale tables in: ') + ', '.join(stale))
    return 1 if stale and args.check else 0


if __name__ == '__main__':
    sys.exit(main())
