"""Warm starts on the hand, the evaluator's test-set records and ``magcla loop --init-run``.

The source of every test is one tiny online run (smoke preset) on the block task. The loop test
runs the real graph (``magcla collect``, once a round) on its own ROS_DOMAIN_ID.
"""
from __future__ import annotations

import csv
import hashlib
import json
import pathlib
import shutil
import subprocess
import sys
import time

import numpy as np
from domains import new_domain
import pytest

from magcla_ros.core.files.checkpoint import CheckpointError
from magcla_ros.core.files.run_files import CHECKPOINT_FILE
from magcla_ros.core.learning.train_config import load_train_config
from magcla_ros.core.training.loop import train


def smoke(**overrides: object):
    return load_train_config('smoke', {'task': 'block', 'validation_trials': 1, **overrides})


@pytest.fixture(scope='module')
def block_source(tmp_path_factory: pytest.TempPathFactory) -> pathlib.Path:
    """A finished one-epoch online run on block (16 x 16 networks, 200 env steps)."""
    run_dir = tmp_path_factory.mktemp('source') / 'run'
    train(smoke(), run_dir, progress_bar=False, env_threads=1)
    return run_dir


def sha256(path: pathlib.Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_a_source_of_another_task_with_the_same_shapes_is_refused(
        block_source: pathlib.Path, tmp_path: pathlib.Path) -> None:
    # egg has block's observation, goal and action sizes: only run.json tells them apart.
    with pytest.raises(CheckpointError, match="task='block'"):
        train(smoke(task='egg'), tmp_path / 'egg', init_from=block_source, progress_bar=False,
              env_threads=1)
    assert not (tmp_path / 'egg').exists()


def test_an_exported_checkpoint_acts_as_its_learner_and_the_test_set_records_final_goals(
        block_source: pathlib.Path, tmp_path: pathlib.Path) -> None:
    from magcla_ros.core.env.hand_env import HandEnv, is_success
    from magcla_ros.core.evaluation.evaluate import evaluate_model, run_test_set, test_seeds
    from magcla_ros.core.learning.policy import load_policy
    from magcla_ros.core.training.warm_start import (export_checkpoint_policy,
                                                     learner_from_checkpoint)

    model = export_checkpoint_policy(block_source, tmp_path / 'model')
    learner = learner_from_checkpoint(block_source)
    policy = load_policy(model, expect={'task': 'block', 'algo': 'magcla'})
    rng = np.random.default_rng(0)
    obs, goal = rng.normal(size=(61,)).astype(np.float32), rng.normal(size=(7,)).astype(np.float32)
    prev = rng.uniform(-1, 1, size=(20,)).astype(np.float32)
    np.testing.assert_allclose(policy(obs, goal, prev),
                               learner.act(obs[None], goal[None], prev[None], explore=False)[0],
                               atol=1e-6)
    training = policy.manifest['training']
    assert training['epochs'] == 1 and training['updates'] == 4 == learner.n_updates
    assert training['exported_from_checkpoint']['sha256'] == sha256(block_source / CHECKPOINT_FILE)

    trials = run_test_set(model, 3)
    assert [t.seed for t in trials] == test_seeds(3)
    table = evaluate_model(model, trials=3, malfunctions='none')
    assert [int(t.success) for t in trials] == table['malfunctions']['none']['per_trial']
    env = HandEnv('block')
    for trial in trials:
        assert bool(is_success(trial.final_achieved_goal, trial.final_desired_goal)) \
            == trial.success
        np.testing.assert_array_equal(trial.final_desired_goal,
                                      env.reset(trial.seed)['desired_goal'])


def read_rows(path: pathlib.Path) -> list[dict[str, str]]:
    with open(path, newline='') as stream:
        return list(csv.DictReader(stream))


@pytest.mark.slow
def test_a_loop_from_an_init_run_killed_and_resumed_goes_round_after_round_testing_each_policy(
        block_source: pathlib.Path, tmp_path: pathlib.Path, capsys) -> None:
    """One round, then extended to two and killed once round 1's bag is on record, resumed.

    The resumed loop does not collect round 1 again, leaves a stray bag out, and ends as a loop
    run through: each round started from the last one's checkpoint and tested (one loop for
    both, each round a graph started and a training run).
    """
    from magcla_ros.cli import main
    from magcla_ros.core.learning.policy import load_policy

    domain = new_domain()
    work = tmp_path / 'loop'
    source_sha = sha256(block_source / CHECKPOINT_FILE)
    anew = ['--work-dir', str(work), '--domain-id', str(domain), '--quiet']
    # Four epochs a round: round 1 trains long enough to be killed before its export.
    assert main(['loop', '--init-run', str(block_source), '--rounds', '1', '--episodes', '1',
                 '--noise', '0.2', '--test-trials', '1', '--validation-trials', '1',
                 '--epochs', '4', '--agent-timeout', '5', *anew]) == 0
    assert 'init: ' in capsys.readouterr().out
    # Extended to two rounds, then killed once round 1's collection is on record.
    extended = subprocess.Popen(
        [sys.executable, '-m', 'magcla_ros.cli', 'loop', '--resume', '--rounds', '2', *anew],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 240
    while '1' not in json.loads((work / 'loop.json').read_text())['collected']:
        assert extended.poll() is None and time.monotonic() < deadline, extended.stdout.read()
        time.sleep(0.05)
    extended.kill()
    extended.wait()
    assert not (work / 'models' / 'round1').exists()  # killed before round 1 was exported
    bags = sorted((work / 'bags').glob('*.mcap'))
    assert len(bags) == 2
    # What a collection killed midway leaves: a bag no finished collection wrote.
    shutil.copy(bags[0], work / 'bags' / 'magcla_block_killed.mcap')
    capsys.readouterr()

    assert main(['loop', '--resume', '--noise', '0.5', *anew]) == 2
    assert 'keeps the settings' in capsys.readouterr().err
    assert main(['loop', '--init-run', str(block_source), *anew]) == 2  # no --resume
    assert '--resume' in capsys.readouterr().err
    assert main(['loop', '--resume', '--rounds', '2', *anew]) == 0
    out = capsys.readouterr().out
    assert 'magcla_block_killed.mcap' in out and 'round 1: collected before' in out
    assert 'round 1: test success' in out
    rows = read_rows(work / 'loop.csv')
    assert [r['round'] for r in rows] == ['init', '0', '1']
    for row in rows:
        assert 0.0 <= float(row['test_success']) <= 1.0
        # The task's distance, 2 acos(w) of the difference quaternion, as the reference's: up
        # to 360 degrees (q and -q are not folded into one; a single trial reached 189.5).
        assert 0.0 <= float(row['test_mean_final_rotation_error_deg']) <= 360.0
    assert [r['bag_episodes'] for r in rows] == ['0', '1', '2']  # the stray bag left out
    assert sorted((work / 'bags').glob('*.mcap')) == bags
    assert (work / 'bags' / 'incomplete' / 'magcla_block_killed.mcap').is_file()
    snapshot = work / 'runs' / 'init' / CHECKPOINT_FILE
    round0 = work / 'runs' / 'round0' / CHECKPOINT_FILE
    assert [r['started_from'] for r in rows] == [
        str((block_source / CHECKPOINT_FILE).resolve()), str(snapshot), str(round0)]
    assert rows[2]['model'] == str(work / 'models' / 'round1')

    # The init row is the source's own policy: models/init acts as its checkpoint.
    init_policy = load_policy(work / 'models' / 'init')
    source_policy = load_policy(_export(block_source, tmp_path / 'source-model'))
    obs, goal, prev = np.ones(61, np.float32), np.zeros(7, np.float32), np.zeros(20, np.float32)
    assert np.array_equal(init_policy(obs, goal, prev), source_policy(obs, goal, prev))

    # Round 0 started from the (copied) source, round 1 from round 0's final checkpoint.
    init0 = json.loads((work / 'runs' / 'round0' / 'run.json').read_text())['init']
    assert init0['path'] == str(snapshot.resolve()) and init0['sha256'] == source_sha
    assert init0['copied_from'] == str((block_source / CHECKPOINT_FILE).resolve())
    assert init0['epoch'] == 1 and init0['updates'] == 4
    run1 = json.loads((work / 'runs' / 'round1' / 'run.json').read_text())
    assert run1['init']['path'] == str(round0.resolve())
    assert run1['init']['sha256'] == sha256(round0) and run1['init']['epoch'] == 4
    assert run1['init']['init'] == init0 and run1['seed'] == 1
    # Round 0's bag entered the normalizers in round 0; round 1 added only its own.
    assert len(run1['normalized_sources']) == 2 == len(run1['recorded']['sources'])
    manifest1 = load_policy(work / 'models' / 'round1').manifest
    assert manifest1['training']['init']['sha256'] == sha256(round0)


def _export(run_dir: pathlib.Path, model: pathlib.Path) -> pathlib.Path:
    from magcla_ros.core.training.warm_start import export_checkpoint_policy

    return export_checkpoint_policy(run_dir, model)
