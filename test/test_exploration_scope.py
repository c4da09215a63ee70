"""random_scope: joint exploration is the default; runs from before the key resume as agent."""
import argparse
import json
import pathlib

import pytest

from magcla_ros.commands.train import resume_overrides
from magcla_ros.core.files.checkpoint import CheckpointError
from magcla_ros.core.files.config import ConfigError
from magcla_ros.core.learning.train_config import TrainConfig, load_train_config
from magcla_ros.core.training.loop import train

TOY = {'task': 'toy', 'epochs': 1, 'cycles_per_epoch': 2, 'batches_per_cycle': 2,
       'episodes_per_cycle': 2, 'validate_every': 1, 'validation_trials': 2,
       'buffer_transitions': 200, 'threads': 1}


def toy_config(**overrides: object) -> TrainConfig:
    return load_train_config('smoke', {**TOY, **overrides})


def cli_args(run_dir: pathlib.Path, resume: bool, **flags: object) -> argparse.Namespace:
    values = {'run_dir': str(run_dir), 'resume': resume, 'set': []}
    values.update(flags)
    return argparse.Namespace(**values)


def forget_random_scope(run_dir: pathlib.Path) -> None:
    """Make run.json look as it did before random_scope existed."""
    run_file = run_dir / 'run.json'
    manifest = json.loads(run_file.read_text())
    del manifest['config']['random_scope']
    run_file.write_text(json.dumps(manifest))


def test_joint_is_the_shipped_default_and_a_bad_scope_is_refused() -> None:
    assert load_train_config('paper').random_scope == 'joint'
    with pytest.raises(ConfigError, match='random_scope'):
        TrainConfig(random_scope='finger').validate()


def test_a_run_json_without_the_key_resumes_as_agent_and_refuses_joint(
        tmp_path: pathlib.Path) -> None:
    run_dir = tmp_path / 'old'
    train(toy_config(random_scope='agent'), run_dir, progress_bar=False)
    forget_random_scope(run_dir)
    with pytest.raises(CheckpointError, match="random_scope='agent'"):
        train(toy_config(epochs=2), run_dir, resume=True, progress_bar=False)
    # The CLI keeps the run's own (legacy) scope on --resume unless told otherwise.
    overrides = resume_overrides(cli_args(run_dir, resume=True))
    assert overrides['random_scope'] == 'agent'
    result = train(toy_config(epochs=2, **overrides), run_dir, resume=True, progress_bar=False)
    assert result.epochs_completed == 2
    # An explicit flag wins over the run's scope (and the trainer then refuses the change).
    assert resume_overrides(cli_args(run_dir, True, random_scope='joint'))['random_scope'] == \
        'joint'
    # A new run takes the config's default.
    assert 'random_scope' not in resume_overrides(cli_args(tmp_path / 'new', resume=False))


def test_the_scope_changes_what_is_explored(tmp_path: pathlib.Path) -> None:
    joint = train(toy_config(random_scope='joint'), tmp_path / 'joint', progress_bar=False)
    agent = train(toy_config(random_scope='agent'), tmp_path / 'agent', progress_bar=False)
    assert json.loads((tmp_path / 'joint' / 'run.json').read_text())['config'][
        'random_scope'] == 'joint'
    assert joint.epochs_completed == agent.epochs_completed == 1
    rows = [(tmp_path / name / 'progress.csv').read_text().splitlines()[1].split(',')
            for name in ('joint', 'agent')]
    # Same seed, different exploration draws: the losses of the first epoch differ.
    assert rows[0][7:] != rows[1][7:]
