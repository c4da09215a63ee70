"""tools/reproduce.py: the campaign's run list, names and folders (no training here)."""
import pathlib

import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]


def test_campaign_order_names_and_folders(load_tool) -> None:
    tool = load_tool('reproduce')
    runs = tool.selected_runs(None, [0])
    names = [run.name for run in runs]
    assert names[:8] == [f'{task}-{config}' for task in ('block', 'egg') for config in (
        'magcla-sher', 'ddpg-her', 'magcla-her', 'maddpg-sher')]
    assert names[8:] == ['block-magcla-sher-agent', 'block-magcla-sher-paper-4w',
                         'block-ddpg-her-paper-4w', 'block-maddpg-sher-paper-4w',
                         'egg-magcla-sher-paper-4w', 'egg-ddpg-her-paper-4w',
                         'block-magcla-her-paper-4w']
    assert all(run.preset == 'paper-4w' for run in runs[9:])
    assert runs[10].lifeboat == (REPO / 'results' / 'lifeboats'
                                 / 'block-ddpg-her-paper-4w-s0.safetensors')
    four_workers = runs[9]
    assert (four_workers.preset, four_workers.random_scope) == ('paper-4w', None)
    assert four_workers.run_id == 'block-magcla-sher-paper-4w-s0'
    assert four_workers.model == REPO / 'models' / 'block-magcla-sher-paper-4w'
    assert four_workers.results == REPO / 'results' / 'block-magcla-sher-paper-4w-s0'
    assert runs[0].preset is None and runs[0].model == REPO / 'models' / 'block-magcla-sher'
    seeded = tool.selected_runs(['egg-ddpg-her'], [0, 1])
    assert [run.run_id for run in seeded] == ['egg-ddpg-her-s0', 'egg-ddpg-her-s1']
    assert seeded[1].model == REPO / 'models' / 'egg-ddpg-her-s1'


def test_unknown_run_is_refused_with_the_known_names(load_tool) -> None:
    tool = load_tool('reproduce')
    with pytest.raises(SystemExit, match=r"unknown run\(s\) \['egg-magcla-shr'\].*egg-ddpg-her"):
        tool.selected_runs(['egg-magcla-shr'], [0])


HEADER = b'epoch,episodes,wall_time_s,validation_success\n'


def write_run(folder: pathlib.Path, rows: list[bytes], tail: bytes = b'') -> None:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / 'progress.csv').write_bytes(HEADER + b''.join(rows) + tail)
    (folder / 'run.json').write_text('{"task": "block"}\n')


def test_the_mirror_copies_whole_rows_and_only_what_changed(load_tool,
                                                            tmp_path: pathlib.Path) -> None:
    tool = load_tool('reproduce')
    run_dir, partial = tmp_path / 'runs' / 'r-s0', tmp_path / 'results' / 'r-s0-partial'
    write_run(run_dir, [b'1,200,116.912,\n'], tail=b'2,400,23')  # row 2 half appended
    assert tool.mirror_logs(run_dir, partial) == ['progress.csv', 'run.json']
    assert (partial / 'progress.csv').read_bytes() == HEADER + b'1,200,116.912,\n'
    assert tool.mirror_logs(run_dir, partial) == []  # nothing changed: nothing written
    write_run(run_dir, [b'1,200,116.912,\n', b'2,400,233.1,0.04\n'])
    (run_dir / 'sessions.csv').write_bytes(b'started_utc\n2026-12-22 08:43:04\n')
    assert tool.mirror_logs(run_dir, partial) == ['progress.csv', 'sessions.csv']
    assert (partial / 'progress.csv').read_bytes().endswith(b'2,400,233.1,0.04\n')
    assert sorted(p.name for p in partial.iterdir()) == ['progress.csv', 'run.json',
                                                         'sessions.csv']  # no temporaries


def test_a_partial_folder_of_a_lost_attempt_is_kept_under_its_last_epoch(
        load_tool, tmp_path: pathlib.Path) -> None:
    tool = load_tool('reproduce')
    run_dir, partial = tmp_path / 'runs' / 'r-s0', tmp_path / 'results' / 'r-s0-partial'
    write_run(partial, [b'1,200,101.204,\n', b'2,400,207.5,\n', b'81,16200,9444.03,\n'])
    # This attempt's own mirror, one epoch behind its run folder: not set aside.
    write_run(run_dir, [b'1,200,101.204,\n', b'2,400,207.5,\n', b'81,16200,9444.03,\n',
                        b'82,16400,9560.1,\n'])
    assert tool.set_aside_lost_partial(run_dir, partial) is None and partial.is_dir()

    # A new machine: the run folder starts over; the old mirror is renamed, not overwritten.
    write_run(run_dir, [b'1,200,116.912,\n'])
    moved = tool.set_aside_lost_partial(run_dir, partial)
    assert moved == tmp_path / 'results' / 'r-s0-lost-e81' and not partial.exists()
    assert (moved / 'progress.csv').read_bytes().endswith(b'81,16200,9444.03,\n')
    with tool.LogMirror(run_dir, partial, every_s=3600):
        pass  # the copy on leaving is the last epoch's
    assert (partial / 'progress.csv').read_bytes() == HEADER + b'1,200,116.912,\n'
    # And again, on yet another machine: a second lost attempt at the same epoch.
    write_run(partial, [b'1,200,99.0,\n', b'81,16200,9000.0,\n'])
    assert tool.set_aside_lost_partial(run_dir, partial).name == 'r-s0-lost-e81-2'
    assert tool.set_aside_lost_partial(run_dir, partial) is None  # nothing left to set aside


def test_the_mirror_follows_a_run_while_it_trains(load_tool, tmp_path: pathlib.Path) -> None:
    import time

    tool = load_tool('reproduce')
    run_dir, partial = tmp_path / 'runs' / 'r-s0', tmp_path / 'results' / 'r-s0-partial'
    write_run(run_dir, [b'1,200,116.912,\n'])
    with tool.LogMirror(run_dir, partial, every_s=0.05):
        write_run(run_dir, [b'1,200,116.912,\n', b'2,400,233.1,0.04\n'])
        mirrored = partial / 'progress.csv'
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not (
                mirrored.exists() and mirrored.read_bytes().endswith(b'2,400,233.1,0.04\n')):
            time.sleep(0.05)
        assert mirrored.read_bytes().endswith(b'2,400,233.1,0.04\n')  # within the block


@pytest.mark.parametrize('returncode, stopped', [
    (143, True), (130, True), (-15, True), (-2, True),  # magcla train's stop; a bare signal
    (1, False), (2, False), (-9, False), (137, False)])  # an error; SIGKILL (OOM killer)
def test_a_signal_stop_is_told_apart_from_a_failure(load_tool, returncode: int,
                                                    stopped: bool) -> None:
    assert load_tool('reproduce').stopped_by_signal(returncode) is stopped


@pytest.mark.parametrize('returncode, exit_code, runs_started', [(143, 143, 1), (1, 1, 2)])
def test_a_stopped_run_stops_the_campaign_and_a_failed_one_does_not(
        load_tool, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
        returncode: int, exit_code: int, runs_started: int) -> None:
    tool = load_tool('reproduce')
    started = []

    def do_run(run, *args) -> None:
        started.append(run.run_id)
        raise tool.subprocess.CalledProcessError(returncode, ['magcla', 'train'])

    monkeypatch.setattr(tool, 'do_run', do_run)
    # Seeds no model in models/ was exported for, so both runs are still to do.
    monkeypatch.setattr(tool.sys, 'argv', ['reproduce.py', '--only', 'egg-ddpg-her',
                                           '--seeds', '97', '98'])
    assert tool.main() == exit_code
    assert started == ['egg-ddpg-her-s97', 'egg-ddpg-her-s98'][:runs_started]
    out = capsys.readouterr().out
    if exit_code == 143:
        assert 'egg-ddpg-her-s97: stopped at its last checkpoint' in out
        assert 'failed' not in out
    else:
        assert 'reproduce: failed: egg-ddpg-her-s97, egg-ddpg-her-s98' in out
