"""``magcla runs``: a run folder's epoch, validation, pace and time left, from its text files."""
import json
import os
import pathlib

import pytest

from magcla_ros.cli import main as magcla
from magcla_ros.core.evaluation.run_status import find_runs, read_status, status_table


def run_folder(path: pathlib.Path, epochs: int, walls: list[float],
               validations: dict[int, float], workers: int = 1,
               sessions: list[str] = ()) -> pathlib.Path:
    path.mkdir(parents=True)
    (path / 'run.json').write_text(json.dumps(
        {'task': 'block', 'algo': 'magcla', 'replay': 'sher', 'seed': 3,
         'config': {'epochs': epochs, 'emulated_workers': workers}}))
    rows = ''.join(f'{e},{wall},{validations.get(e, "")}\n'
                   for e, wall in enumerate(walls, start=1))
    (path / 'progress.csv').write_text('epoch,wall_time_s,validation_success\n' + rows)
    if sessions:
        (path / 'sessions.csv').write_text('started_utc,from_epoch,precision\n' + ''.join(
            f'2026-12-22 0{i}:00:00,{i},{precision}\n' for i, precision in enumerate(sessions)))
    return path


def test_pace_is_the_median_of_the_latest_epochs_and_sets_the_time_left(
        tmp_path: pathlib.Path) -> None:
    # 30 epochs of 100 s, but epoch 28 was paused for 900 s: the median does not move.
    walls = [100.0 * e for e in range(1, 28)] + [3600.0, 3700.0, 3800.0]
    run = run_folder(tmp_path / 'four', 400, walls, {5: 0.1, 10: 0.4, 25: 0.4, 30: 0.3},
                     workers=4, sessions=['bf16', 'fp32'])
    os.utime(run / 'progress.csv', (1000.0, 1000.0))
    status = read_status(run, now=1000.0 + 300)
    assert status.label == 'MAGCLA+SHER block s3 4w'
    assert (status.epochs_done, status.epochs_total, status.finished) == (30, 400, False)
    assert status.last_validation == (30, 0.3)
    assert status.best_validation == (10, 0.4)  # the first of equal bests
    assert status.seconds_per_epoch == 100.0
    assert status.hours_left == pytest.approx(370 * 100 / 3600)
    assert (status.sessions, status.precision) == (2, 'fp32')
    assert status.updated_s_ago == 300
    line = status_table([status]).splitlines()[1]
    for cell in (str(run), '30/400', '0.30 (epoch 30), 0.40 (epoch 10)', '100.0', '10.3 h',
                 '2 (fp32)', '5 min ago'):
        assert cell in line


def test_a_finished_run_and_a_run_without_epochs_yet(tmp_path: pathlib.Path) -> None:
    done = read_status(run_folder(tmp_path / 'done', 2, [50.0, 110.0], {2: 0.9}))
    assert done.finished and done.hours_left == 0.0 and done.seconds_per_epoch == 60.0
    assert done.label == 'MAGCLA+SHER block s3' and done.sessions == 0
    fresh = read_status(run_folder(tmp_path / 'fresh', 400, [], {}))
    assert fresh.epochs_done == 0 and fresh.hours_left is None and fresh.last_validation is None
    one = read_status(run_folder(tmp_path / 'one', 400, [80.0], {}))
    assert one.seconds_per_epoch == 80.0
    table = status_table([done, fresh, one]).splitlines()
    assert len(table) == 4 and 'done' in table[1] and '0/400' in table[2]


def test_magcla_runs_lists_the_folders_under_runs_or_refuses_with_one_line(
        tmp_path: pathlib.Path, capsys: pytest.CaptureFixture,
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    assert magcla(['runs']) == 2
    assert 'no run folders under runs/' in capsys.readouterr().err
    b = run_folder(tmp_path / 'runs' / 'b', 400, [10.0, 20.0], {})
    a = run_folder(tmp_path / 'runs' / 'a', 400, [10.0], {})
    (tmp_path / 'runs' / 'not-a-run').mkdir()
    assert find_runs(tmp_path / 'runs') == [a, b]
    assert magcla(['runs']) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in lines] == ['run', 'runs/a', 'runs/b']
    assert magcla(['runs', str(tmp_path / 'runs' / 'not-a-run')]) == 2
    assert 'not-a-run: not a training run folder' in capsys.readouterr().err


def test_a_damaged_progress_file_is_named(tmp_path: pathlib.Path) -> None:
    run = run_folder(tmp_path / 'cut', 400, [10.0, 20.0], {})
    with open(run / 'progress.csv', 'a') as stream:
        stream.write('bits,of,garbage\n')
    with pytest.raises(ValueError, match="progress.csv: a row that is not a training epoch's"):
        read_status(run)
    # A last row cut short (its wall time '3' of '30.0'): no negative pace from it.
    (run / 'progress.csv').write_text('epoch,wall_time_s,validation_success\n'
                                      '1,10.0\n2,20.0\n3,3')
    status = read_status(run)
    assert status.epochs_done == 3 and status.seconds_per_epoch == 10.0
