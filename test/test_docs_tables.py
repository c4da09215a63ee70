"""Every generated table in the docs is what tools/results_tables.py prints from the results."""
import json
import math
import pathlib
import re
import shutil
from types import ModuleType
from typing import Callable

import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
DOCS = [REPO / 'README.md', REPO / 'CONTRIBUTING.md', REPO / 'bench' / 'README.md',
        *sorted((REPO / 'docs').glob('*.md'))]
FENCE = re.compile(r'^```.*?^```', re.S | re.M)
WITH_RESULTS = [REPO / 'README.md', REPO / 'docs' / 'results.md']
"""Pages that show results: each has generated tables, each named by its command."""
ALL_GENERATED = REPO / 'docs' / 'results.md'
"""The page whose every table is generated (the README keeps a hand-made map of the code)."""


@pytest.fixture
def tables(load_tool: Callable[[str], ModuleType],
           monkeypatch: pytest.MonkeyPatch) -> ModuleType:
    monkeypatch.chdir(REPO)  # the tables name run folders relative to the repository root
    return load_tool('results_tables')


@pytest.mark.parametrize('doc', [d for d in DOCS if d.exists()],
                         ids=[str(d.relative_to(REPO)) for d in DOCS if d.exists()])
def test_marked_tables_are_what_the_tool_prints(tables: ModuleType, doc: pathlib.Path) -> None:
    text = doc.read_text()
    stale = [name for name, start, end in tables.marked_tables(text)
             if text[start:end] != tables.render(name)]
    assert not stale, (f'{doc.relative_to(REPO)}: regenerate {", ".join(stale)} with '
                       f'.venv/bin/python tools/results_tables.py --write '
                       f'{doc.relative_to(REPO)}')


@pytest.mark.parametrize('doc', WITH_RESULTS, ids=[d.name for d in WITH_RESULTS])
def test_each_generated_table_has_its_command_named_above_it(tables: ModuleType,
                                                             doc: pathlib.Path) -> None:
    text = doc.read_text()
    spans = list(tables.marked_tables(text))
    assert spans, f'{doc.name} has no generated table'
    previous_end = 0
    for name, start, end in spans:
        assert f'{tables.COMMAND} {name}' in text[previous_end:start], (
            f'{doc.name}: no `{tables.COMMAND} {name}` above table {name}')
        previous_end = end


def test_every_table_of_the_results_page_is_generated(tables: ModuleType) -> None:
    text = ALL_GENERATED.read_text()
    for _, start, end in reversed(list(tables.marked_tables(text))):
        text = text[:start] + text[end:]
    loose = [line for line in FENCE.sub('', text).splitlines() if line.startswith('|')]
    assert not loose, f'results.md: a table outside the generated ones: {loose[0]}'


def test_a_paper_budget_run_joins_the_tables_when_its_evaluation_appears(
        tables: ModuleType, tmp_path: pathlib.Path) -> None:
    shutil.copy(REPO / 'results' / 'paper.json', tmp_path)
    for algo, replay in tables.CONFIGURATIONS:
        run = f'egg-{algo}-{replay}-s0'
        (tmp_path / run).mkdir()
        shutil.copy(REPO / 'results' / run / 'eval.json', tmp_path / run)
    results = tables.Results(tmp_path)
    assert 'DDPG+HER, ours, paper budget' not in tables.render('table1-egg', results)
    assert 'egg DDPG+HER' not in tables.render('paper-budget', results)
    # A later session's four-worker egg DDPG+HER evaluation (here: the one-worker one, moved).
    evaluation = json.loads((tmp_path / 'egg-ddpg-her-s0' / 'eval.json').read_text())
    evaluation['malfunctions']['none'].update(successes=90, sr=0.9)
    (tmp_path / 'egg-ddpg-her-paper-4w-s0').mkdir()
    (tmp_path / 'egg-ddpg-her-paper-4w-s0' / 'eval.json').write_text(json.dumps(evaluation))

    table1 = tables.render('table1-egg', results)
    row = next(line for line in table1.splitlines() if 'DDPG+HER, ours, paper budget' in line)
    assert row.split(' | ')[1] == '.90'
    glance = next(line for line in tables.render('glance', results).splitlines()
                  if line.startswith('| egg | DDPG+HER'))
    assert glance.split(' | ')[2:5] == ['.96', '.90', '.83']  # one worker, four, the paper
    comparisons = tables.render('paper-budget', results)
    assert 'egg DDPG+HER, four workers against the paper' in comparisons


def test_an_evaluation_in_the_wrong_folder_is_refused(tables: ModuleType,
                                                      tmp_path: pathlib.Path) -> None:
    (tmp_path / 'egg-magcla-sher-s0').mkdir()
    shutil.copy(REPO / 'results' / 'egg-ddpg-her-s0' / 'eval.json',
                tmp_path / 'egg-magcla-sher-s0')
    with pytest.raises(SystemExit, match='not its folder'):
        tables.Results(tmp_path).evaluation('egg', 'magcla', 'sher', tables.ONE_WORKER)


def test_write_regenerates_a_stale_table_and_check_reports_it(tables: ModuleType,
                                                              tmp_path: pathlib.Path) -> None:
    doc = tmp_path / 'page.md'
    doc.write_text('Before.\n\n`tools/results_tables.py table2-egg`\n\n'
                   '<!-- table: table2-egg -->\n| an old table |\n<!-- /table -->\n\nAfter.\n')
    assert tables.main(['--check', str(doc)]) == 1
    assert tables.main(['--write', str(doc)]) == 0
    text = doc.read_text()
    assert text.startswith('Before.\n') and text.endswith('<!-- /table -->\n\nAfter.\n')
    assert tables.render('table2-egg') in text and 'an old table' not in text
    assert tables.main(['--check', str(doc)]) == 0


def test_unknown_table_and_unclosed_marker_are_refused(tables: ModuleType) -> None:
    with pytest.raises(SystemExit, match='no table'):
        tables.render('table9')
    with pytest.raises(SystemExit, match='has no'):
        list(tables.marked_tables('<!-- table: glance -->\n| x |\n'))


def test_the_papers_transcribed_numbers_agree_with_each_other() -> None:
    # A transcription typo in results/paper.json shows as an rd that its two srs do not give.
    paper = json.loads((REPO / 'results' / 'paper.json').read_text())
    fingers = ('thumb', 'index', 'middle', 'ring', 'little')
    for task, rows in paper['table1'].items():
        for row in rows:
            where = f'{task} {row["configuration"]}'
            for name, test in row['malfunctions'].items():
                if test['rd'] is not None:  # None: the paper lists no entry (no reduction)
                    assert abs(1 - test['sr'] / row['sr'] - test['rd']) <= 0.011, (where, name)
            finger_rds = [row['malfunctions'][f]['rd'] or 0.0 for f in fingers]
            # The paper averages unrounded rds: its block MAGCLA+HER .32 is .012 off its row.
            assert abs(sum(finger_rds) / len(fingers) - row['average_rd']) <= 0.015, where
    for task, table in paper['table2'].items():
        for measure in ('generalizability', 'adaptability'):
            cells = table[measure]
            assert all(cells[i][j] == cells[j][i] for i in range(4) for j in range(4)), (
                task, measure)  # Table II is symmetric


def n1_chi_squared_p(won_a: int, of_a: int, won_b: int, of_b: int) -> float:
    """Two-tailed p of the N-1 chi-squared test of a 2x2 table, written out here."""
    a, b, c, d = won_a, of_a - won_a, won_b, of_b - won_b
    n = a + b + c + d
    chi2 = (n - 1) * (a * d - b * c) ** 2 / ((a + b) * (c + d) * (a + c) * (b + d))
    return math.erfc(math.sqrt(chi2 / 2))  # chi-squared with one degree of freedom


def fake_evaluation(healthy: int, per_finger: int) -> dict:
    """An eval.json of 100 trials per test: ``healthy`` and each finger test's successes."""
    tests = {'none': healthy, 'wrist': 5, **dict.fromkeys(
        ('thumb', 'index', 'middle', 'ring', 'little'), per_finger)}
    return {'task': 'block', 'trials': 100, 'average_rd': 1 - per_finger / healthy,
            'malfunctions': {name: {'successes': won, 'trials': 100, 'sr': won / 100}
                             for name, won in tests.items()}}


def test_the_variants_table_tests_each_arm_against_its_control_and_source(
        tables: ModuleType, tmp_path: pathlib.Path) -> None:
    for name, evaluation in (('arm.json', fake_evaluation(80, 20)),
                             ('control.json', fake_evaluation(90, 30)),
                             ('source.json', fake_evaluation(88, 30))):
        (tmp_path / name).write_text(json.dumps(evaluation))
    for name, validations in (('arm.csv', ['', '0.7']), ('control.csv', ['0.9', '']),
                              ('stopped.csv', [''])):
        rows = [f'{epoch},{value}' for epoch, value in enumerate(validations, start=1)]
        (tmp_path / name).write_text('\n'.join(['epoch,validation_success', *rows]) + '\n')
    (tmp_path / tables.FAULT_AWARE_VARIANTS).write_text(json.dumps({'variants': [
        {'label': 'v', 'training': '`--train-faults 0.5`', 'source': 'source.json',
         'faults': {'progress': 'arm.csv', 'at0': 'arm.json'},
         'control': {'progress': 'control.csv', 'at0': 'control.json'}},
        {'label': 'stopped', 'training': 'x', 'faults': {'progress': 'stopped.csv'}}]}))

    table = tables.render('fault-aware-variants', tables.Results(tmp_path)).splitlines()
    cells = table[2].strip('| ').split(' | ')
    healthy_p = n1_chi_squared_p(80, 100, 90, 100)
    pooled_p = n1_chi_squared_p(100, 500, 150, 500)
    assert 0.01 < healthy_p < 0.1 and pooled_p < 1e-3  # the worked numbers of this test
    assert cells[:5] == ['v', '`--train-faults 0.5`', '2', '.70 (e2) / .90 (e1)',
                         f'.80 / .90 ({tables.format_p(healthy_p)})']
    assert cells[5] == f'.80 / .88 ({tables.format_p(n1_chi_squared_p(80, 100, 88, 100))})'
    # Ave rd .75 against 1 - 30 / 90 = .67, tested as 75 and 67 of 100 trials.
    assert cells[6] == f'.75 / .67 ({tables.format_p(n1_chi_squared_p(75, 100, 67, 100))})'
    assert cells[7] == f'100 / 150 of 500 ({tables.format_p(pooled_p)})'
    assert cells[8:] == ['-', '-']  # no evaluation from step 30
    assert table[3].strip('| ').split(' | ')[2:] == ['1', '-'] + ['-'] * 6


def test_the_claims_table_tests_each_pair_of_paper_budget_runs(
        tables: ModuleType, tmp_path: pathlib.Path) -> None:
    shutil.copy(REPO / 'results' / 'paper.json', tmp_path)
    results = tables.Results(tmp_path)
    assert 'No claim' in tables.render('claims-paper-budget', results)
    # Two one-worker block runs stand in for paper-budget ones.
    for run in ('block-magcla-sher', 'block-ddpg-her'):
        (tmp_path / f'{run}-paper-4w-s0').mkdir()
        for name in ('eval.json', 'progress.csv'):
            shutil.copy(REPO / 'results' / f'{run}-s0' / name, tmp_path / f'{run}-paper-4w-s0')
    table = tables.render('claims-paper-budget', results)
    rows = [[cell.strip() for cell in line[1:-1].split('|')]
            for line in table.splitlines() if line.startswith('| ')][1:]
    # Only the pairs both of whose runs exist: one per claim, as a, b.
    assert [r[1] for r in rows if r[1]] == ['block: MAGCLA+SHER against DDPG+HER'] * 3
    assert [r[0][:2] for r in rows] == ['1.', '', '', '2.', '3.', '']

    def validations(run: str) -> dict[int, float]:
        text = (REPO / 'results' / f'{run}-s0' / 'progress.csv').read_text().splitlines()
        header = text[0].split(',')
        epoch, success = header.index('epoch'), header.index('validation_success')
        return {int(f[epoch]): float(f[success]) for f in (line.split(',') for line in text[1:])
                if f[success]}

    a, b = validations('block-magcla-sher'), validations('block-ddpg-her')
    assert rows[0][3] == f'{sum(a.values()) / len(a):.2f} / {sum(b.values()) / len(b):.2f}'
    ahead = sum(a[e] > b[e] for e in a)
    behind = sum(a[e] < b[e] for e in a)
    assert rows[2][3] == f'{ahead} / {behind} / {len(a) - ahead - behind}'
    assert rows[2][4] == tables.format_p(tables.sign_test_p(ahead, behind))
    evaluations = [json.loads((REPO / 'results' / f'{run}-s0' / 'eval.json').read_text())
                   for run in ('block-magcla-sher', 'block-ddpg-her')]
    (won_a, of_a), (won_b, of_b) = (
        (e['malfunctions']['none']['successes'], e['malfunctions']['none']['trials'])
        for e in evaluations)
    assert rows[3][2:4] == ['test sr', f'{won_a / of_a:.2f}'.lstrip('0') + ' / '
                            + f'{won_b / of_b:.2f}'.lstrip('0')]
    assert rows[3][4] == tables.format_p(tables.generalizability_p(won_a, of_a, won_b, of_b))
    assert rows[4][2] == 'Ave finger rd' and rows[5][2] == 'broken-finger successes'
