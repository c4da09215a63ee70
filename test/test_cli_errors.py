"""The offline commands' error paths: one clear line and a non-zero exit, checked before work.

Each case here once gave a traceback, exit 0 on an error, or threw results away at the end
(found by trying every command with bad input, 2026-12-15).
"""
import json
import os
import pathlib

import pytest

from magcla_ros.cli import main as magcla
from magcla_ros.core.files.atomic_files import atomic_write_text, file_mode, output_file_problem

from test_evaluate import export_untrained, fake_result


def test_output_file_problem_names_what_cannot_be_written(tmp_path: pathlib.Path) -> None:
    assert output_file_problem(tmp_path / 'new' / 'deeper' / 'x.json') is None  # made on write
    assert 'is a folder' in output_file_problem(tmp_path)
    a_file = tmp_path / 'file'
    a_file.write_text('x')
    assert output_file_problem(a_file) is None  # replaced on write
    assert 'is not a folder' in output_file_problem(a_file / 'x.json')


def test_written_files_and_models_get_the_umask_modes(tmp_path: pathlib.Path) -> None:
    """Not mkstemp's 0600 and mkdtemp's 0700: results and models are for others to read."""
    old = os.umask(0o022)
    try:
        assert file_mode() == 0o644
        path = atomic_write_text(tmp_path / 'results.json', '{}\n')
        assert path.stat().st_mode & 0o777 == 0o644
        model = export_untrained(tmp_path / 'model', 'toy')
        assert model.stat().st_mode & 0o777 == 0o755
        assert all(f.stat().st_mode & 0o777 == 0o644 for f in model.iterdir())
        os.umask(0o077)
        assert atomic_write_text(tmp_path / 'private.json', '{}\n').stat().st_mode & 0o777 \
            == 0o600
    finally:
        os.umask(old)


def test_eval_refuses_an_unwritable_output_before_running_trials(
        tmp_path: pathlib.Path, capsys: pytest.CaptureFixture) -> None:
    model = export_untrained(tmp_path / 'model', 'toy')
    # A 100-trial evaluation would otherwise run to the end and then fail to write.
    assert magcla(['eval', str(model), '--trials', '100', '--json', str(tmp_path),
                   '--no-progress']) == 2
    captured = capsys.readouterr()
    assert f'magcla eval: --json: {tmp_path} is a folder' in captured.err
    assert captured.out == ''  # no table: no trial ran


def test_eval_refuses_every_bad_model_and_argument_before_the_first_trial(
        tmp_path: pathlib.Path, capsys: pytest.CaptureFixture,
        monkeypatch: pytest.MonkeyPatch) -> None:
    import magcla_ros.core.evaluation.evaluate as evaluate

    good = export_untrained(tmp_path / 'good', 'toy')
    damaged = export_untrained(tmp_path / 'damaged', 'toy')
    actor = next(p for p in sorted(damaged.glob('*.safetensors')) if p.stem != 'normalizer')
    actor.write_bytes(actor.read_bytes()[:-8])
    trials_run: list[object] = []
    real_run_trials = evaluate.run_trials
    monkeypatch.setattr(evaluate, 'run_trials',
                        lambda *args: trials_run.append(args) or real_run_trials(*args))

    # The damaged second model is refused before the first model's 100 trials, not after.
    assert magcla(['eval', str(good), str(damaged), '--trials', '100', '--no-progress']) == 2
    assert str(damaged) in capsys.readouterr().err
    for bad in (['--trials', '0'], ['--malfunction-at', '10000']):
        assert magcla(['eval', str(good), *bad, '--no-progress']) == 2
        assert 'must lie in' in capsys.readouterr().err
    assert trials_run == []
    # The progress bar is closed before the message, which gets a line of its own.
    assert magcla(['eval', str(good), '--malfunction', 'pinky', '--trials', '1']) == 2
    assert '\nmagcla eval: unknown finger(s) pinky' in capsys.readouterr().err
    assert trials_run == []
    assert magcla(['eval', str(good), '--trials', '2', '--no-progress']) == 0
    assert len(trials_run) == 1


def test_compare_refuses_damaged_results_naming_the_file(
        tmp_path: pathlib.Path, capsys: pytest.CaptureFixture) -> None:
    good = tmp_path / 'good.json'
    good.write_text(json.dumps(fake_result('DDPG+HER', 0.76, 0.47)))
    damages = {
        'no-label': lambda r: r.pop('label'),
        'no-malfunctions': lambda r: r.pop('malfunctions'),
        'text-successes': lambda r: r['malfunctions']['none'].update(successes='76'),
        'more-successes-than-trials': lambda r: r['malfunctions']['none'].update(successes=101),
        'text-rd': lambda r: r.update(average_rd='x'),
    }
    for name, damage in damages.items():
        result = fake_result('MAGCLA+SHER', 0.91, 0.33)
        damage(result)
        path = tmp_path / f'{name}.json'
        path.write_text(json.dumps(result))
        assert magcla(['compare', str(good), str(path)]) == 2, name
        assert f'{path}: a damaged `magcla eval --json` output' in capsys.readouterr().err
    assert magcla(['compare', str(good), '--markdown', str(tmp_path)]) == 2
    assert 'is a folder' in capsys.readouterr().err


def write_run(run_dir: pathlib.Path, progress: str) -> pathlib.Path:
    run_dir.mkdir()
    (run_dir / 'run.json').write_text(json.dumps({'algo': 'magcla', 'replay': 'sher',
                                                  'task': 'block', 'seed': 0}))
    (run_dir / 'progress.csv').write_text(progress)
    return run_dir


def test_plot_leaves_out_runs_without_validations_and_refuses_when_none_has_one(
        tmp_path: pathlib.Path, capsys: pytest.CaptureFixture,
        caplog: pytest.LogCaptureFixture) -> None:
    empty = write_run(tmp_path / 'empty', '')
    header_only = write_run(tmp_path / 'header', 'epoch,validation_success\n')
    good = write_run(tmp_path / 'good', 'epoch,validation_success\n5,0.2\n10,0.4\n')
    out = tmp_path / 'curves.png'
    assert magcla(['plot', str(empty), str(header_only), '--out', str(out)]) == 2
    assert 'no validation success recorded yet' in capsys.readouterr().err
    assert not out.exists()
    assert magcla(['plot', str(empty), str(good), '--out', str(out)]) == 0
    assert out.read_bytes().startswith(b'\x89PNG')
    assert f'{empty}: no validation success recorded yet; left out' in caplog.text
    assert magcla(['plot', str(good), '--out', str(tmp_path / 'curves.txt')]) == 2
    assert '.png, .svg, .pdf' in capsys.readouterr().err
    assert magcla(['plot', str(good), '--out', str(tmp_path / 'curves.svg')]) == 0
    assert b'<svg' in (tmp_path / 'curves.svg').read_bytes()[:1000]


@pytest.mark.parametrize('action', ['info', 'report', 'render'])
def test_bag_commands_refuse_a_file_that_is_no_mcap(
        tmp_path: pathlib.Path, capsys: pytest.CaptureFixture, action: str) -> None:
    text = tmp_path / 'notes.mcap'
    text.write_text('not a bag\n')
    empty = tmp_path / 'empty.mcap'
    empty.write_bytes(b'')
    assert magcla(['bag', action, str(text)]) == 2
    assert 'is not an MCAP file' in capsys.readouterr().err
    assert magcla(['bag', action, str(empty)]) == 2
    assert 'is empty (0 bytes)' in capsys.readouterr().err
    assert magcla(['bag', action, str(tmp_path)]) == 2
    assert f'{tmp_path} is a folder; name a bag file in it' in capsys.readouterr().err
    assert not (tmp_path / 'notes_report').exists()  # nothing written for a non-bag


def test_train_refuses_a_file_as_run_folder_and_says_when_resume_starts_anew(
        tmp_path: pathlib.Path, capsys: pytest.CaptureFixture) -> None:
    a_file = tmp_path / 'afile'
    a_file.write_text('x')
    assert magcla(['train', '--task', 'toy', '--preset', 'smoke', '--run-dir', str(a_file),
                   '--no-progress']) == 2
    assert f'--run-dir {a_file} is a file, not a folder' in capsys.readouterr().err
    assert magcla(['train', '--task', 'toy', '--preset', 'smoke', '--run-dir',
                   str(tmp_path / 'none'), '--env-threads', '0', '--no-progress']) == 2
    assert '--env-threads must be at least 1, got 0' in capsys.readouterr().err
    assert not (tmp_path / 'none').exists()
    fresh = tmp_path / 'fresh'
    assert magcla(['train', '--task', 'toy', '--preset', 'smoke', '--run-dir', str(fresh),
                   '--resume', '--no-progress']) == 0
    assert f'nothing to resume in {fresh} (no checkpoint): starting a new run' \
        in capsys.readouterr().err
    assert magcla(['train', '--task', 'toy', '--preset', 'smoke', '--run-dir', str(fresh),
                   '--resume', '--no-progress']) == 0
    err = capsys.readouterr().err
    assert 'nothing to resume' not in err
    epochs = len((fresh / 'progress.csv').read_text().splitlines()) - 1
    assert f'magcla train: resuming {fresh} from its checkpoint of epoch {epochs}' in err


def test_an_interrupted_train_says_which_checkpoint_it_keeps_and_resumes(
        tmp_path: pathlib.Path, capsys: pytest.CaptureFixture,
        monkeypatch: pytest.MonkeyPatch) -> None:
    from magcla_ros.core.training import loop as training_loop

    real_train = training_loop.train

    def ctrl_c_after_epoch(epoch: int):  # Ctrl-C while epoch + 1 is in progress
        def train(config, run_dir, **options):
            if epoch:
                real_train(config, run_dir, **{**options, 'stop_after_epoch': epoch})
            raise KeyboardInterrupt
        return train

    run_dir = tmp_path / 'run'
    args = ['train', '--task', 'toy', '--preset', 'smoke', '--epochs', '3', '--run-dir',
            str(run_dir), '--no-progress', '--threads', '1']
    monkeypatch.setattr(training_loop, 'train', ctrl_c_after_epoch(0))
    assert magcla(args) == 130
    assert f'interrupted; {run_dir} holds no checkpoint yet' in capsys.readouterr().err
    monkeypatch.setattr(training_loop, 'train', ctrl_c_after_epoch(2))
    assert magcla(args) == 130
    assert (f'interrupted; {run_dir} keeps its checkpoint of epoch 2 (the epoch in progress '
            'is lost): the same command with --resume continues from there') \
        in capsys.readouterr().err
    monkeypatch.setattr(training_loop, 'train', real_train)
    assert magcla([*args, '--resume']) == 0
    with open(run_dir / 'progress.csv') as stream:
        assert [line.split(',')[0] for line in stream][1:] == ['1', '2', '3']


def test_render_blames_the_option_not_render_yaml(
        tmp_path: pathlib.Path, capsys: pytest.CaptureFixture) -> None:
    model = export_untrained(tmp_path / 'model', 'toy')
    assert magcla(['render', str(model), '--width', '0', '--out', str(tmp_path / 'x.mp4')]) == 2
    err = capsys.readouterr().err
    assert '--width: must be' in err and 'render.yaml' not in err
    assert magcla(['render', str(model), '--out', str(tmp_path)]) == 2
    assert 'is a folder' in capsys.readouterr().err


def test_compare_graph_eval_agrees_differs_or_refuses(
        tmp_path: pathlib.Path, load_tool, capsys: pytest.CaptureFixture) -> None:
    tool = load_tool('compare_graph_eval')
    result = fake_result('MAGCLA+SHER', 0.5, 0.3)
    result['malfunctions']['none']['per_trial'] = [1, 0, 1]
    eval_json = tmp_path / 'eval.json'
    eval_json.write_text(json.dumps(result))
    graph = tmp_path / 'graph.jsonl'
    graph.write_text('{"episode": 0, "success": true}\n{"episode": 1, "success": false}\n')
    assert tool.main([str(eval_json), 'none', str(graph)]) == 0
    assert 'none: 2/2 episodes with the same outcome; graph sr 0.50, in-process sr 0.50' \
        in capsys.readouterr().out
    graph.write_text('{"episode": 1, "success": true}\n')
    assert tool.main([str(eval_json), 'none', str(graph)]) == 1
    assert '0/1 episodes' in capsys.readouterr().out
    for content, message in (('', 'holds no episode'),
                             ('{"episode": 7, "success": true}\n', 'not one of the 3')):
        graph.write_text(content)
        assert tool.main([str(eval_json), 'none', str(graph)]) == 2
        assert message in capsys.readouterr().err
    assert tool.main([str(eval_json), 'ring', str(graph)]) == 2
    assert "has no 'ring' test" in capsys.readouterr().err
    assert tool.main([str(eval_json), 'none', str(tmp_path / 'missing.jsonl')]) == 2
    assert 'No such file' in capsys.readouterr().err


def test_critic_bias_refuses_a_folder_without_checkpoint_before_measuring(
        tmp_path: pathlib.Path, load_tool, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture) -> None:
    import sys

    tool = load_tool('critic_bias')
    monkeypatch.setattr(sys, 'argv', ['critic_bias', str(tmp_path / 'missing'), '--json',
                                      str(tmp_path)])
    assert tool.main() == 2
    err = capsys.readouterr().err
    assert f'{tmp_path / "missing"}: no checkpoint.safetensors' in err
    assert f'--json: {tmp_path} is a folder' in err


@pytest.mark.parametrize('arguments, message', [
    (['--trials', '0'], 'number of trials must lie in 1..'),
    (['--tasks', 'block,foo'], "unknown task 'foo'"),
    (['--tasks', ','], '--tasks names no task')])
def test_success_floor_refuses_bad_input_before_the_first_trial(
        arguments: list[str], message: str, load_tool, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture) -> None:
    import sys

    tool = load_tool('success_floor')
    # Was: a traceback, for a bad second task after the first task's whole 2-minute floor.
    from magcla_ros.core.evaluation import evaluate

    def no_trial(*args: object) -> None:
        raise AssertionError('a trial ran before the input was checked')

    monkeypatch.setattr(evaluate, 'run_trial', no_trial)
    monkeypatch.setattr(sys, 'argv', ['success_floor', *arguments])
    assert tool.main() == 2
    captured = capsys.readouterr()
    assert f'success_floor: {message}' in captured.err and captured.out == ''


def test_loop_of_no_round_is_refused_before_its_work_dir_is_written(
        tmp_path: pathlib.Path, capsys: pytest.CaptureFixture) -> None:
    work = tmp_path / 'loop'
    with pytest.raises(SystemExit) as stop:
        magcla(['loop', '--rounds', '0', '--work-dir', str(work)])
    assert stop.value.code == 2
    assert 'argument --rounds: must be at least 1, got 0' in capsys.readouterr().err
    assert not work.exists()  # was: a loop.json of a loop that did nothing, exit 0


def test_loop_has_no_bag_dir_option_that_it_would_ignore(
        tmp_path: pathlib.Path, capsys: pytest.CaptureFixture) -> None:
    # Its bags always go to <work-dir>/bags; --bag-dir (shared with collect) was silently ignored.
    work = tmp_path / 'loop'
    with pytest.raises(SystemExit) as stop:
        magcla(['loop', '--bag-dir', str(tmp_path / 'elsewhere'), '--work-dir', str(work)])
    assert stop.value.code == 2
    assert 'unrecognized arguments: --bag-dir' in capsys.readouterr().err
    assert not work.exists()
    with pytest.raises(SystemExit):
        magcla(['collect', '--help'])
    assert '--bag-dir BAG_DIR' in capsys.readouterr().out


def test_a_terminated_train_says_which_checkpoint_it_keeps(
        tmp_path: pathlib.Path, capsys: pytest.CaptureFixture,
        monkeypatch: pytest.MonkeyPatch) -> None:
    """SIGTERM (kill, a scheduler's preemption) goes the Ctrl-C way, exit code 143."""
    import signal
    import time

    from magcla_ros.core.training import loop as training_loop

    real_train = training_loop.train

    def terminated_after_epoch_2(config, run_dir, **options):
        real_train(config, run_dir, **{**options, 'stop_after_epoch': 2})
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(10)  # the handler raises in here
        raise AssertionError('SIGTERM was not handled')

    before = signal.getsignal(signal.SIGTERM)
    run_dir = tmp_path / 'run'
    monkeypatch.setattr(training_loop, 'train', terminated_after_epoch_2)
    assert magcla(['train', '--task', 'toy', '--preset', 'smoke', '--epochs', '3',
                   '--run-dir', str(run_dir), '--no-progress', '--threads', '1']) == 143
    assert (f'terminated (SIGTERM); {run_dir} keeps its checkpoint of epoch 2'
            in capsys.readouterr().err)
    assert signal.getsignal(signal.SIGTERM) == before  # the handler goes with the training


GRAPH_COMMANDS = [
    ['fault', 'thumb', '--timeout', '0.1'], ['topic', 'list'], ['topic', 'info', '/x'],
    ['topic', 'type', '/x'], ['topic', 'find', 'std_msgs/msg/String'], ['topic', 'echo', '/x'],
    ['topic', 'hz', '/x'], ['topic', 'pub', '/x', 'std_msgs/msg/String'], ['service', 'list'],
    ['service', 'type', '/sim/step'], ['service', 'find', 'std_srvs/srv/Trigger'],
    ['service', 'call', '/sim/step', 'std_srvs/srv/Trigger'], ['node', 'list'],
    ['node', 'info', '/sim_node'], ['param', 'list', '/sim_node'],
    ['param', 'get', '/sim_node', 'episodes'], ['param', 'dump', '/sim_node'], ['bag', 'record']]
"""Every command that joins a running graph (:mod:`magcla_ros.commands.graph_client`)."""


@pytest.mark.parametrize('command', [
    *GRAPH_COMMANDS, ['bag', 'replay', 'x.mcap'], ['launch'], ['collect'], ['loop']])
@pytest.mark.parametrize('bad', ['-1', '233', 'abc'])
def test_a_domain_id_outside_ros_range_is_a_usage_error(
        command: list[str], bad: str, capsys: pytest.CaptureFixture) -> None:
    # Was: -1 a RuntimeError from rclpy, 300 Fast DDS port errors and a wait for no graph.
    with pytest.raises(SystemExit) as stop:
        magcla([*command, '--domain-id', bad])
    assert stop.value.code == 2
    assert 'argument --domain-id: ' in capsys.readouterr().err


@pytest.mark.parametrize('command, option, least', [
    (['demo'], '--episodes', 1), (['launch'], '--episodes', 0), (['collect'], '--episodes', 1),
    (['loop', '--work-dir', 'loop'], '--rounds', 1),
    (['loop', '--work-dir', 'loop'], '--test-trials', 0), (['eval', 'model'], '--workers', 1)])
def test_a_count_below_its_least_is_a_usage_error_before_anything_starts(
        command: list[str], option: str, least: int, tmp_path: pathlib.Path,
        capsys: pytest.CaptureFixture, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)  # where bags, loop folders or results would go
    for bad, why in ((str(least - 1), f'must be at least {least}, got {least - 1}'),
                     ('2.5', "'2.5' is not a whole number")):
        with pytest.raises(SystemExit) as stop:
            magcla([*command, option, bad])
        assert stop.value.code == 2
        assert f'argument {option}: {why}' in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []  # no graph started, nothing written


def test_ros_domain_id_that_is_no_id_stops_every_graph_command_before_dds(
        tmp_path: pathlib.Path, capsys: pytest.CaptureFixture,
        monkeypatch: pytest.MonkeyPatch) -> None:
    from magcla_ros.launcher import environment_domain_id, parse_domain_id

    assert [parse_domain_id(text) for text in ('0', ' 7 ', '232')] == [0, 7, 232]
    monkeypatch.delenv('ROS_DOMAIN_ID', raising=False)
    assert environment_domain_id() is None
    monkeypatch.setenv('ROS_DOMAIN_ID', '')
    assert environment_domain_id() is None
    bag = tmp_path / 'head.mcap'
    bag.write_bytes(b'\x89MCAP0\r\n')  # a bag cut off after its magic: past the bag checks

    def become(*args: object) -> None:
        raise AssertionError(f'bag record would have become {args[0]}')

    monkeypatch.setattr(os, 'execve', become)  # so a regression fails rather than replaces us
    for bad, why in (('abc', "'abc' is not a whole number"),
                     ('300', '300 is not a ROS domain id (0-232)')):
        monkeypatch.setenv('ROS_DOMAIN_ID', bad)
        for command in GRAPH_COMMANDS:
            name = ' '.join(command[:1] if command[0] == 'fault' else command[:2])
            assert magcla(command) == 2, command
            assert f"magcla {name}: ROS_DOMAIN_ID='{bad}': {why}" in capsys.readouterr().err
        assert magcla(['bag', 'replay', str(bag)]) == 2
        assert f"magcla bag replay: ROS_DOMAIN_ID='{bad}': {why}" in capsys.readouterr().err


def test_commands_that_join_a_graph_keep_discovery_local_unless_told(
        monkeypatch: pytest.MonkeyPatch) -> None:
    from magcla_ros.launcher import graph_environment, keep_discovery_local

    monkeypatch.delenv('ROS_AUTOMATIC_DISCOVERY_RANGE', raising=False)
    keep_discovery_local()
    assert os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    assert graph_environment(5)['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'SUBNET')  # a graph over machines
    keep_discovery_local()
    assert os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'SUBNET'
    assert graph_environment(5)['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'SUBNET'
