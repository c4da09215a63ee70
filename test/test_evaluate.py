"""The evaluator (test set, malfunction override, Table I) and the eval/compare/plot commands."""
import json
import pathlib

import numpy as np
import pytest

from magcla_ros.cli import main as magcla
from magcla_ros.core.env.hand_env import HandEnv, is_success
from magcla_ros.core.env.toy_task import BatchedToyEnv
from magcla_ros.core.evaluation import evaluate
from magcla_ros.core.learning.layout import ObservationLayout
from magcla_ros.core.learning.learner import MultiAgentDDPG
from magcla_ros.core.learning.policy import export_policy, load_policy
from magcla_ros.core.learning.train_config import load_train_config


def export_untrained(directory: pathlib.Path, task: str, algo: str = 'magcla',
                     replay: str = 'sher', seed: int = 0, fault_input: bool = False
                     ) -> pathlib.Path:
    env = BatchedToyEnv(1) if task == 'toy' else HandEnv(task)
    config = load_train_config('smoke', {'algo': algo, 'seed': seed,
                                         'fault_input': fault_input})
    learner = MultiAgentDDPG(ObservationLayout(env.partition, algo, env.obs_dim, env.goal_dim,
                                               fault_input=fault_input), config)
    return export_policy(learner, directory, {'task': task, 'replay': replay, 'seed': seed})


def test_seed_sets_are_fixed_and_disjoint() -> None:
    test, validation = evaluate.test_seeds(100), evaluate.validation_seeds(50)
    assert test == evaluate.test_seeds(100) and test[0] == 2 ** 31 and len(set(test)) == 100
    training = [s for epoch in range(3) for cycle in range(3)
                for s in evaluate.training_seeds(7, 0, epoch, cycle, 4)]
    assert max(training) < evaluate.TRAINING_SEED_SPACE <= min(validation)
    assert max(validation) < evaluate.TEST_SEED_BASE <= min(test)
    assert evaluate.training_seeds(7, 0, 1, 2, 4) == evaluate.training_seeds(7, 0, 1, 2, 4)
    assert evaluate.training_seeds(7, 1, 1, 2, 4) != evaluate.training_seeds(7, 0, 1, 2, 4)


def test_fault_override_is_executed_and_fed_back_as_previous_action(
        tmp_path: pathlib.Path) -> None:
    policy = load_policy(export_untrained(tmp_path / 'model', 'block'))
    env = HandEnv('block')
    seen_previous = []

    def recording_policy(obs: np.ndarray, goal: np.ndarray, prev: np.ndarray) -> np.ndarray:
        seen_previous.append(np.array(prev))
        return policy(obs, goal, prev)

    trial = evaluate.run_trial(recording_policy, env, evaluate.test_seeds(1)[0], ['thumb'],
                               steps=6, is_success=is_success, record=True)
    thumb = env.partition.actuators_of('thumb')
    others = np.setdiff1d(np.arange(20), thumb)
    executed, asked = trial.executed_actions, trial.policy_actions
    assert executed.shape == (6, 20)
    # The disabled finger executes the open pose, whatever its actor asks for...
    assert np.array_equal(executed[:, thumb],
                          np.tile(env.partition.open_action[thumb], (6, 1)).astype(np.float32))
    assert not np.allclose(asked[:, thumb], executed[:, thumb])
    assert np.array_equal(executed[:, others], asked[:, others])
    # ... and what it executed is what every actor sees as the previous action.
    assert np.array_equal(seen_previous[0], np.zeros(20))
    for t in range(1, 6):
        assert np.array_equal(seen_previous[t], executed[t - 1])


def test_a_fault_input_model_is_told_the_disabled_agent_each_step(
        tmp_path: pathlib.Path) -> None:
    policy = load_policy(export_untrained(tmp_path / 'model', 'toy', fault_input=True))
    assert policy.fault_agents == ('a', 'b', 'c')
    env = evaluate.make_single_env('toy')
    states: list[dict[str, np.ndarray]] = []
    trial = evaluate.run_trial(policy, env, evaluate.test_seeds(1)[0],
                               evaluate.faults_from({'b'}, 7), 20,
                               evaluate.success_function('toy'), record=True,
                               observe=lambda step, obs, faults: states.append(dict(obs)))
    previous = np.vstack([np.zeros((1, 6), np.float32), trial.executed_actions[:-1]])
    for t in range(20):
        obs, goal = states[t]['observation'], states[t]['desired_goal']
        mask = np.array([0.0, float(t >= 7), 0.0], dtype=np.float32)   # b from step 7 on
        told = policy(obs, goal, previous[t], mask)
        assert np.array_equal(trial.policy_actions[t], told), t
        if t >= 7:        # the mask is what changed the actions
            assert not np.allclose(told, policy(obs, goal, previous[t]))


def test_trials_are_reproducible_and_seeded(tmp_path: pathlib.Path) -> None:
    policy = load_policy(export_untrained(tmp_path / 'model', 'toy'))
    env = evaluate.make_single_env('toy')
    success = evaluate.success_function('toy')
    runs = [evaluate.run_trial(policy, env, seed, [], 20, success, record=True)
            for seed in (5, 5, 6)]
    assert np.array_equal(runs[0].executed_actions, runs[1].executed_actions)
    assert not np.array_equal(runs[0].executed_actions, runs[2].executed_actions)


def test_summary_rates_reductions_and_finger_average() -> None:
    outcomes = {'none': [True] * 8 + [False] * 2, 'wrist': [False] * 10,
                'thumb': [True] * 4 + [False] * 6, 'ring': [True] * 9 + [False]}
    summary = evaluate.summarize(outcomes)
    table = summary['malfunctions']
    assert table['none']['sr'] == 0.8 and table['none']['successes'] == 8
    assert table['thumb']['rd'] == pytest.approx(0.5)
    assert table['ring']['rd'] == pytest.approx(1 - 0.9 / 0.8)   # negative: not reduced
    assert table['wrist']['rd'] == pytest.approx(1.0)
    # Wrist left out; the ring's negative rd counts as 0.
    assert summary['average_rd_over'] == ['thumb', 'ring']
    assert summary['average_rd'] == pytest.approx((0.5 + 0.0) / 2)
    zero = evaluate.summarize({'none': [False] * 3, 'thumb': [False] * 3})
    assert zero['malfunctions']['thumb']['rd'] is None and zero['average_rd'] is None


def test_malfunction_specs() -> None:
    partition = HandEnv('block').partition
    assert evaluate.parse_malfunctions('all', partition) == ['none', *partition.agents]
    assert evaluate.parse_malfunctions('none', partition) == ['none']
    chosen = evaluate.parse_malfunctions('little, thumb', partition)
    assert chosen == ['none', 'thumb', 'little']
    with pytest.raises(ValueError, match='pinky'):
        evaluate.parse_malfunctions('pinky', partition)


def test_evaluate_toy_model_independent_of_workers(tmp_path: pathlib.Path) -> None:
    model = export_untrained(tmp_path / 'model', 'toy')
    serial = evaluate.evaluate_model(model, trials=6, malfunctions='all', workers=1)
    parallel = evaluate.evaluate_model(model, trials=6, malfunctions='all', workers=2)
    assert serial == parallel
    assert list(serial['malfunctions']) == ['none', 'a', 'b', 'c']
    assert serial['label'] == 'MAGCLA+SHER' and serial['trials'] == 6
    assert all(len(m['per_trial']) == 6 for m in serial['malfunctions'].values())


def test_evaluate_hand_model_few_trials(tmp_path: pathlib.Path) -> None:
    model = export_untrained(tmp_path / 'model', 'block', algo='ddpg', replay='her')
    result = evaluate.evaluate_model(model, trials=2, malfunctions='thumb')
    assert result['label'] == 'DDPG+HER' and result['task'] == 'block'
    assert list(result['malfunctions']) == ['none', 'thumb']
    markdown = evaluate.table_markdown([result])
    assert '| DDPG+HER |' in markdown and 'No Thumb sr' in markdown


def fake_result(label: str, sr: float, average_rd: float | None, task: str = 'block',
                seed: int = 0) -> dict:
    algo, replay = label.lower().split('+')
    successes = round(sr * 100)
    none = {'successes': successes, 'trials': 100, 'sr': successes / 100, 'per_trial': []}
    return {'format': evaluate.EVAL_FORMAT, 'task': task, 'label': label, 'algo': algo,
            'replay': replay, 'seed': seed, 'trials': 100, 'model': f'models/{label}',
            'malfunctions': {'none': none, 'thumb': {'successes': 1, 'trials': 100, 'sr': 0.01,
                                                     'rd': 0.9, 'per_trial': []}},
            'average_rd': average_rd}


def test_table_i_layout_and_bold_best() -> None:
    markdown = evaluate.table_markdown([fake_result('MAGCLA+SHER', 0.91, 0.33),
                                        fake_result('DDPG+HER', 0.76, 0.47)])
    lines = markdown.splitlines()
    assert lines[0] == '|  | sr | No Thumb sr | No Thumb rd | Ave rd |'
    assert '| MAGCLA+SHER | **.91** | .01 | .90 | **.33** |' in lines
    assert '| DDPG+HER | .76 | .01 | .90 | .47 |' in lines


def test_table_numbers_are_written_as_the_paper_writes_them() -> None:
    assert [evaluate.table_number(v) for v in (0.834, 0.006, -0.05, 1.0, 0.0)] == \
        ['.83', '.01', '-.05', '1.00', '.00']
    assert evaluate.table_number(None) == '–'
    assert evaluate.table_number(0.9, bold=True) == '**.90**'


def test_compare_prints_table_ii(tmp_path: pathlib.Path, capsys: pytest.CaptureFixture) -> None:
    files = []
    for i, result in enumerate([fake_result('MAGCLA+SHER', 0.91, 0.33),
                                fake_result('MAGCLA+SHER', 0.85, 0.30, seed=1),
                                fake_result('MADDPG+SHER', 0.21, 0.48),
                                fake_result('DDPG+HER', 0.76, 0.47)]):
        files.append(tmp_path / f'{i}.json')
        files[-1].write_text(json.dumps(result))
    out_json = tmp_path / 'p.json'
    assert magcla(['compare', *map(str, files), '--json', str(out_json)]) == 0
    table = capsys.readouterr().out
    # The best seed of MAGCLA+SHER (sr .91) counts; a = MAGCLA+SHER, b = MADDPG, c = DDPG.
    assert '| a | ╲ | **' in table
    row_a = next(line for line in table.splitlines() if line.startswith('| a |'))
    cells = [c.strip() for c in row_a.strip('|').split('|')]
    assert cells[3] == '**4e-3**'   # Gen a vs DDPG+HER (.91 vs .76), as in the paper
    assert cells[5] == '**3e-2**'   # Ada a vs MADDPG+SHER (.33 vs .48)
    assert cells[6] == '**4e-2**'   # Ada a vs DDPG+HER (.33 vs .47)
    p_values = json.loads(out_json.read_text())['block']['generalizability']
    assert len(p_values) == 6


def test_compare_per_model_keeps_variants_of_one_configuration(
        tmp_path: pathlib.Path, capsys: pytest.CaptureFixture) -> None:
    """An ablation: two MAGCLA+SHER models of seed 0 are two rows; one model twice is refused."""
    joint = fake_result('MAGCLA+SHER', 0.91, 0.33)
    agent = dict(fake_result('MAGCLA+SHER', 0.76, 0.47), model='models/block-magcla-sher-agent')
    files = [tmp_path / 'joint.json', tmp_path / 'agent.json']
    for path, result in zip(files, (joint, agent)):
        path.write_text(json.dumps(result))
    out_json = tmp_path / 'p.json'
    # Grouped by configuration (the default) the two are one row: nothing to compare, and
    # the message says how to compare them.
    assert magcla(['compare', *map(str, files)]) == 2
    captured = capsys.readouterr()
    assert captured.out == ''
    assert 'nothing to compare on block: one row only' in captured.err
    assert '--per-model compares them' in captured.err
    # One result alone: no hint about configurations, the same refusal.
    assert magcla(['compare', str(files[0])]) == 2
    err = capsys.readouterr().err
    assert 'nothing to compare on block' in err and '--per-model' not in err
    # A task with one row beside a task with two: the table, and a word about the lone one.
    egg = tmp_path / 'egg.json'
    egg.write_text(json.dumps(fake_result('DDPG+HER', 0.95, 0.5, task='egg')))
    assert magcla(['compare', *map(str, files), str(egg), '--per-model']) == 0
    captured = capsys.readouterr()
    assert '**block**' in captured.out and 'nothing to compare on egg' in captured.err
    assert magcla(['compare', *map(str, files), '--per-model', '--json', str(out_json)]) == 0
    table = capsys.readouterr().out
    assert '(a) MAGCLA+SHER (models/MAGCLA+SHER): sr 0.91' in table
    assert '(b) MAGCLA+SHER (models/block-magcla-sher-agent): sr 0.76' in table
    row_a = next(line for line in table.splitlines() if line.startswith('| a |'))
    assert [c.strip() for c in row_a.strip('|').split('|')][2] == '**4e-3**'  # .91 vs .76
    assert len(json.loads(out_json.read_text())['block']['generalizability']) == 2
    # The same model twice: which evaluation counts would be a guess.
    assert magcla(['compare', str(files[0]), str(files[0]), '--per-model']) == 2
    assert 'two results of the model' in capsys.readouterr().err
    with pytest.raises(SystemExit):  # the groupings exclude each other (argparse: exit 2)
        magcla(['compare', str(files[0]), '--per-model', '--per-seed'])


def test_eval_and_plot_commands(tmp_path: pathlib.Path, capsys: pytest.CaptureFixture) -> None:
    model = export_untrained(tmp_path / 'model', 'toy')
    out_json, out_md = tmp_path / 'eval.json', tmp_path / 'table.md'
    assert magcla(['eval', str(model), '--trials', '3', '--malfunction', 'b', '--json',
                   str(out_json), '--markdown', str(out_md), '--no-progress']) == 0
    result = json.loads(out_json.read_text())
    assert list(result['malfunctions']) == ['none', 'b']
    assert out_md.read_text() in capsys.readouterr().out
    # With its progress bar (the default): the same table, and the bar counted every trial.
    assert magcla(['eval', str(model), '--trials', '3', '--malfunction', 'b']) == 0
    captured = capsys.readouterr()
    assert out_md.read_text() in captured.out and '6trial' in captured.err.replace(' ', '')

    runs = []
    for label, seed, values in (('magcla+sher', 0, [0.1, 0.5]), ('magcla+sher', 1, [0.2, 0.7]),
                                ('ddpg+her', 0, [0.3, 0.6])):
        algo, replay = label.split('+')
        run_dir = tmp_path / f'{algo}-{replay}-{seed}'
        run_dir.mkdir()
        (run_dir / 'run.json').write_text(json.dumps(
            {'task': 'toy', 'algo': algo, 'replay': replay, 'seed': seed,
             'config': {'precision': 'fp32' if seed else 'bf16'}}))
        (run_dir / 'progress.csv').write_text(
            'epoch,validation_success\n1,\n2,%s\n3,\n4,%s\n' % tuple(values))
        runs.append(str(run_dir))
    png = tmp_path / 'curves.png'
    assert magcla(['plot', *runs, '--out', str(png)]) == 0
    assert png.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'

    from magcla_ros.core.evaluation.plots import group_curves, mean_and_spread, read_run
    groups = group_curves(read_run(r) for r in runs)
    epochs, mean, low, high = mean_and_spread(groups['toy']['MAGCLA+SHER'])
    assert epochs.tolist() == [2, 4]
    np.testing.assert_allclose(mean, [0.15, 0.6])
    np.testing.assert_allclose(low, [0.1, 0.5])
    np.testing.assert_allclose(high, [0.2, 0.7])
    # Split by a config field: the two MAGCLA+SHER seeds differ in precision.
    split = group_curves(read_run(r, ['precision']) for r in runs)['toy']
    assert sorted(split) == ['DDPG+HER precision=bf16', 'MAGCLA+SHER precision=bf16',
                             'MAGCLA+SHER precision=fp32']
    assert magcla(['plot', *runs, '--out', str(png), '--label-with', 'precision']) == 0
    assert magcla(['plot', *runs, '--out', str(png), '--label-with', 'nonsense']) == 2
    assert 'no config field' in capsys.readouterr().err


def test_plot_against_env_steps_and_refuse_to_average_different_schedules(
        tmp_path: pathlib.Path, capsys: pytest.CaptureFixture) -> None:
    from magcla_ros.core.evaluation.plots import mean_and_spread, read_run

    def run_folder(name: str, seed: int, workers: int, values: list[float]) -> str:
        run_dir = tmp_path / name
        run_dir.mkdir()
        (run_dir / 'run.json').write_text(json.dumps(
            {'task': 'block', 'algo': 'magcla', 'replay': 'sher', 'seed': seed,
             'config': {'emulated_workers': workers}}))
        steps = 2500 * workers  # an epoch's environment steps grow with the workers
        (run_dir / 'progress.csv').write_text('epoch,env_steps,validation_success\n' + ''.join(
            f'{e},{e * steps},{v}\n' for e, v in enumerate(values, start=1)))
        return str(run_dir)

    one_a = run_folder('one-a', 0, 1, [0.1, 0.3])
    one_b = run_folder('one-b', 1, 1, [0.3, 0.5])
    four = run_folder('four', 0, 4, [0.4, 0.8])
    x, mean, _, _ = mean_and_spread([read_run(one_a), read_run(one_b)], 'env_steps')
    assert x.tolist() == [2500, 5000]
    np.testing.assert_allclose(mean, [0.2, 0.4])
    x, _, _, _ = mean_and_spread([read_run(four)], 'env_steps')
    assert x.tolist() == [10000, 20000]
    # One and four workers are not two seeds of one curve, on either axis.
    for axis in ('epoch', 'env_steps'):
        with pytest.raises(ValueError, match='--label-with'):
            mean_and_spread([read_run(one_b), read_run(four)], axis)
    png = tmp_path / 'curves.png'
    assert magcla(['plot', one_b, four, '--out', str(png)]) == 2
    assert 'emulated_workers' in capsys.readouterr().err
    assert magcla(['plot', one_a, one_b, four, '--out', str(png), '--x', 'env_steps',
                   '--label-with', 'emulated_workers']) == 0
    assert png.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    with pytest.raises(ValueError, match='x axis'):
        mean_and_spread([read_run(one_a)], 'updates')


def test_plot_draws_runs_of_one_seed_apart_and_says_what_a_mean_leaves_out(
        tmp_path: pathlib.Path, caplog: pytest.LogCaptureFixture) -> None:
    from magcla_ros.core.evaluation.plots import group_curves, mean_and_spread, read_run

    def run_folder(path: pathlib.Path, seed: int, values: list[float]) -> pathlib.Path:
        path.mkdir(parents=True)
        (path / 'run.json').write_text(json.dumps(
            {'task': 'block', 'algo': 'magcla', 'replay': 'sher', 'seed': seed, 'config': {}}))
        (path / 'progress.csv').write_text('epoch,env_steps,validation_success\n' + ''.join(
            f'{e},{e * 100},{v}\n' for e, v in enumerate(values, start=1)))
        return path

    first = run_folder(tmp_path / 'first-attempt', 0, [0.1, 0.3, 0.5, 0.7])
    restart = run_folder(tmp_path / 'restart', 0, [0.2, 0.2])
    other_seed = run_folder(tmp_path / 'seed1', 1, [0.3, 0.4, 0.5])
    # A restart of seed 0 beside its first attempt: two curves, each whole, not a mean.
    with caplog.at_level('WARNING', logger='magcla_ros.core.evaluation.plots'):
        groups = group_curves(read_run(r) for r in (first, restart))['block']
    assert {label: [run.run_dir for run in runs] for label, runs in groups.items()} == {
        'MAGCLA+SHER (first-attempt)': [first], 'MAGCLA+SHER (restart)': [restart]}
    assert 'share a seed' in caplog.text
    x, mean, _, _ = mean_and_spread(groups['MAGCLA+SHER (first-attempt)'])
    assert x.tolist() == [1, 2, 3, 4] and mean.tolist() == [0.1, 0.3, 0.5, 0.7]
    # The same folder name in two places: labelled with the whole path.
    copy = run_folder(tmp_path / 'elsewhere' / 'restart', 0, [0.2, 0.2])
    labels = list(group_curves(read_run(r) for r in (restart, copy))['block'])
    assert labels == [f'MAGCLA+SHER ({restart})', f'MAGCLA+SHER ({copy})']
    # Two seeds of different lengths are one mean, over the epochs both have, said aloud.
    caplog.clear()
    with caplog.at_level('WARNING', logger='magcla_ros.core.evaluation.plots'):
        seeds = group_curves(read_run(r) for r in (first, other_seed))['block']
        x, mean, _, _ = mean_and_spread(seeds['MAGCLA+SHER'])
    assert x.tolist() == [1, 2, 3]
    np.testing.assert_allclose(mean, [0.2, 0.35, 0.5])
    assert f'{first}: 1 of its validations (epochs 4-4) are not drawn' in caplog.text
    assert 'share a seed' not in caplog.text


def test_a_long_legend_goes_under_the_axes_where_it_hides_no_curve(
        tmp_path: pathlib.Path) -> None:
    import struct

    from magcla_ros.core.evaluation.plots import legend_placement, plot_learning_curves

    fig5 = ['MAGCLA+SHER (n=1)', 'MAGCLA+HER (n=1)', 'MADDPG+SHER (n=1)', 'DDPG+HER (n=1)']
    assert legend_placement(fig5)['loc'] == 'lower right'
    assert legend_placement([*fig5, 'MAGCLA+SHER (restart) (n=1)'])['loc'] == 'upper center'
    assert legend_placement(['MAGCLA+SHER (block-magcla-sher-paper-4w-s0-lost-e220) (n=1)'])[
        'bbox_to_anchor'][1] < 0  # below the axes' bottom edge

    def png_height(path: pathlib.Path) -> int:
        return struct.unpack('>I', path.read_bytes()[20:24])[0]  # the IHDR chunk

    def run_folder(name: str) -> pathlib.Path:
        run = tmp_path / name
        run.mkdir()
        (run / 'run.json').write_text(json.dumps(
            {'task': 'block', 'algo': 'magcla', 'replay': 'sher', 'seed': 0, 'config': {}}))
        (run / 'progress.csv').write_text('epoch,env_steps,validation_success\n1,100,0.1\n')
        return run

    runs = [run_folder(f'attempt-{k}') for k in range(6)]  # one seed: labelled by folder
    one = plot_learning_curves(runs[:1], tmp_path / 'one.png')
    assert png_height(one) == 480  # a legend inside: the figure's own 4.0 in at 120 dpi
    five = png_height(plot_learning_curves(runs[:5], tmp_path / 'five.png'))
    six = png_height(plot_learning_curves(runs, tmp_path / 'six.png'))
    # Under the axes, with room of its own: each entry adds a line to the image.
    assert 480 < five < six


def test_env_step_ticks_read_as_thousands_and_millions() -> None:
    from magcla_ros.core.evaluation.plots import steps_label

    assert [steps_label(v) for v in (0, 250, 500_000, 1_000_000, 2_500_000, 7e6)] == [
        '0', '250', '500k', '1M', '2.5M', '7M']
