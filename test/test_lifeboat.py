"""Lifeboats: a run goes on from its compact state where its run folder is gone."""
import csv
import json
import pathlib
import shutil

import pytest
import torch

from magcla_ros.cli import main as cli_main
from magcla_ros.core.files import checkpoint
from magcla_ros.core.files.checkpoint import CheckpointError
from magcla_ros.core.learning.train_config import load_train_config
from magcla_ros.core.training.lifeboat import (lifeboat_epoch, lifeboat_first_progress_row,
                                               read_lifeboat, write_lifeboat)
from magcla_ros.core.training.loop import train
from magcla_ros.core.training.run_folder import SESSION_FIELDS
from test_trainer import read_csv

TOY = {'task': 'toy', 'epochs': 4, 'cycles_per_epoch': 3, 'batches_per_cycle': 3,
       'episodes_per_cycle': 2, 'validate_every': 2, 'validation_trials': 4,
       'checkpoint_every': 1, 'buffer_transitions': 200, 'threads': 1, 'precision': 'fp32',
       'lifeboat_every': 2, 'lifeboat_refill_epochs': 2, 'lifeboat_adam_warmup': 5}


def toy_config(**overrides: object):
    return load_train_config('smoke', {**TOY, **overrides})


def checkpoint_learner(run_dir: pathlib.Path) -> dict[str, torch.Tensor]:
    tensors, _ = checkpoint.load_tensors(run_dir / 'checkpoint.safetensors')
    return {k.removeprefix('learner.'): v for k, v in tensors.items()}


@pytest.fixture(scope='module')
def lost_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    """A run stopped after epoch 2 with its lifeboat, its folder then lost (kept aside)."""
    root = tmp_path_factory.mktemp('lifeboat')
    run_dir, boat = root / 'run', root / 'boat.safetensors'
    train(toy_config(), run_dir, progress_bar=False, stop_after_epoch=2, lifeboat=boat)
    kept = root / 'lost-folder'
    shutil.copytree(run_dir, kept)
    shutil.rmtree(run_dir)
    return {'root': root, 'run_dir': run_dir, 'boat': boat, 'lost': kept}


def test_a_lifeboat_keeps_the_networks_in_half_precision_and_nothing_of_the_optimizers(
        lost_run: dict) -> None:
    boat = read_lifeboat(lost_run['boat'])
    assert boat.epoch == 2 and boat.contents == 'weights'
    stored = checkpoint_learner(lost_run['lost'])
    networks = [k for k in stored if k.split('.')[0] in ('actor', 'critic')]
    assert networks and all(boat.tensors[k].dtype == torch.float16 for k in networks)
    assert not [k for k in boat.tensors
                if k.startswith(('target_', 'actor_optim', 'critic_optim'))]
    for name in ('obs_norm.sum', 'obs_norm.sumsq', 'goal_norm.count', 'meta.n_updates'):
        assert torch.equal(boat.tensors[name], stored[name])   # exact, float64 sums included
    assert lifeboat_epoch(lost_run['boat']) == 2
    # The progress rows it carries are the run's, up to its epoch.
    rows = boat.text('progress.csv').splitlines()
    assert [row.split(',')[0] for row in rows[1:]] == ['1', '2']
    assert lifeboat_first_progress_row(lost_run['boat']) == rows[1].encode()


def test_a_run_goes_on_from_its_lifeboat_with_the_networks_rounded_and_a_refilled_buffer(
        lost_run: dict, tmp_path: pathlib.Path) -> None:
    run_dir = tmp_path / 'run'
    boat = tmp_path / 'boat.safetensors'
    shutil.copy(lost_run['boat'], boat)
    # Stopped right after the set-up: the learner as the lifeboat resume leaves it.
    result = train(toy_config(), run_dir, resume=True, progress_bar=False, stop_after_epoch=2,
                   lifeboat=boat)
    learner, stored = result.learner.state_dict(), checkpoint_learner(lost_run['lost'])
    for name in stored:
        if name.split('.')[0] in ('actor', 'critic'):
            rounded = stored[name].to(torch.float16).to(torch.float32)
            assert torch.equal(learner[name], rounded), name
            # Targets restart equal to the networks (polyak 0.95: they catch up in a cycle).
            assert torch.equal(learner[f'target_{name}'], rounded), name
        elif name.startswith(('obs_norm', 'goal_norm', 'meta.n_updates')):
            assert torch.equal(learner[name], stored[name]), name
    # Adam's moments came from the warm-up updates at learning rate 0, not from the lost run.
    steps = {v.item() for k, v in learner.items() if k.endswith('.step')}
    assert steps == {TOY['lifeboat_adam_warmup']}
    assert result.updates == int(stored['meta.n_updates'][0])
    sessions = read_csv(run_dir / 'sessions.csv')
    refilled = (TOY['lifeboat_refill_epochs'] * TOY['cycles_per_epoch']
                * TOY['episodes_per_cycle'])
    assert sessions[-1]['restored_from'] == (
        f'lifeboat boat.safetensors (epoch 2, weights; {refilled} episodes refilled, Adam '
        f'warmed by {TOY["lifeboat_adam_warmup"]} updates)')
    assert [row['restored_from'] for row in sessions[:-1]] == ['new']
    # The run's history is the lost folder's; training then goes on to the end.
    assert read_csv(run_dir / 'progress.csv') == read_csv(lost_run['lost'] / 'progress.csv')
    # No checkpoint was written after the set-up, so the next start boards again; once an
    # epoch is checkpointed, the run folder is what a resume goes on from.
    train(toy_config(), run_dir, resume=True, progress_bar=False, stop_after_epoch=3,
          lifeboat=boat)
    assert read_csv(run_dir / 'sessions.csv')[-1]['restored_from'].startswith('lifeboat')
    final = train(toy_config(), run_dir, resume=True, progress_bar=False, lifeboat=boat)
    assert final.epochs_completed == 4
    assert [row['epoch'] for row in read_csv(run_dir / 'progress.csv')] == ['1', '2', '3', '4']
    assert read_csv(run_dir / 'sessions.csv')[-1]['restored_from'] == 'checkpoint'
    assert lifeboat_epoch(boat) == 4   # written at the end


def test_a_full_lifeboat_restores_targets_and_adam_without_a_warm_up(
        lost_run: dict, tmp_path: pathlib.Path) -> None:
    run_dir, boat = tmp_path / 'lost', tmp_path / 'full.safetensors'
    shutil.copytree(lost_run['lost'], run_dir)
    write_lifeboat(run_dir, boat, contents='full')
    stored = checkpoint_learner(run_dir)
    shutil.rmtree(run_dir)
    result = train(toy_config(), run_dir, resume=True, progress_bar=False, stop_after_epoch=2,
                   lifeboat=boat)
    learner = result.learner.state_dict()
    for name in stored:
        if name.startswith(('target_', 'actor_optim', 'critic_optim')):
            assert torch.equal(learner[name], stored[name]), name
    assert 'Adam warmed by 0 updates' in read_csv(run_dir / 'sessions.csv')[-1]['restored_from']


def test_a_checkpoint_in_the_run_folder_wins_over_the_lifeboat(lost_run: dict,
                                                               tmp_path: pathlib.Path) -> None:
    run_dir = tmp_path / 'run'
    shutil.copytree(lost_run['lost'], run_dir)
    boat = tmp_path / 'boat.safetensors'
    shutil.copy(lost_run['boat'], boat)
    train(toy_config(), run_dir, resume=True, progress_bar=False, stop_after_epoch=3,
          lifeboat=boat)
    assert read_csv(run_dir / 'sessions.csv')[-1]['restored_from'] == 'checkpoint'
    # Stopped before lifeboat_every came round: the stop leaves the newer state anyway.
    assert lifeboat_epoch(boat) == 3


def test_a_lifeboat_of_another_configuration_or_not_a_lifeboat_is_refused(
        lost_run: dict, tmp_path: pathlib.Path) -> None:
    boat = tmp_path / 'boat.safetensors'
    shutil.copy(lost_run['boat'], boat)
    with pytest.raises(CheckpointError, match='cannot resume with actor_lr=0.002'):
        train(toy_config(actor_lr=0.002), tmp_path / 'run', resume=True, progress_bar=False,
              lifeboat=boat)
    assert not (tmp_path / 'run' / 'run.json').exists()   # refused before anything was written
    with pytest.raises(CheckpointError, match='not a magcla-lifeboat/1 file'):
        read_lifeboat(lost_run['lost'] / 'checkpoint.safetensors')
    truncated = tmp_path / 'truncated.safetensors'
    truncated.write_bytes(boat.read_bytes()[:-100])
    with pytest.raises(CheckpointError):
        read_lifeboat(truncated)


def test_magcla_train_says_it_resumes_from_the_lifeboat_and_refuses_another_file(
        lost_run: dict, tmp_path: pathlib.Path, capsys: pytest.CaptureFixture) -> None:
    common = ['train', '--task', 'toy', '--preset', 'smoke', '--epochs', '1', '--no-progress',
              '--run-dir', str(tmp_path / 'run'), '--resume']
    assert cli_main([*common, '--lifeboat', str(lost_run['lost'] / 'run.json')]) == 2
    assert 'is not a lifeboat file' in capsys.readouterr().err
    boat = tmp_path / 'boat.safetensors'
    train(load_train_config('smoke', {'task': 'toy', 'epochs': 1}), tmp_path / 'first',
          progress_bar=False, lifeboat=boat)
    assert cli_main([*common, '--epochs', '2', '--lifeboat', str(boat)]) == 0
    err = capsys.readouterr().err
    assert f'resuming from the lifeboat {boat} (epoch 1), refilling the replay buffer' in err


def test_sessions_csv_written_before_restored_from_existed_gains_the_column(
        tmp_path: pathlib.Path) -> None:
    run_dir = tmp_path / 'run'
    train(toy_config(epochs=1), run_dir, progress_bar=False)
    rows = read_csv(run_dir / 'sessions.csv')
    old_fields = [f for f in SESSION_FIELDS if f != 'restored_from']
    with open(run_dir / 'sessions.csv', 'w', newline='') as stream:
        writer = csv.DictWriter(stream, fieldnames=old_fields, lineterminator='\n')
        writer.writeheader()
        writer.writerow({k: rows[0][k] for k in old_fields})
    train(toy_config(epochs=2), run_dir, resume=True, progress_bar=False)
    upgraded = read_csv(run_dir / 'sessions.csv')
    assert tuple(upgraded[0]) == SESSION_FIELDS
    assert [row['restored_from'] for row in upgraded] == ['', 'checkpoint']
    assert upgraded[0]['started_utc'] == rows[0]['started_utc']


def test_reproduce_keeps_the_partial_folder_of_the_attempt_its_lifeboat_continues(
        load_tool, lost_run: dict, tmp_path: pathlib.Path) -> None:
    tool = load_tool('reproduce')
    partial = tmp_path / 'results' / 'r-s0-partial'
    assert tool.mirror_logs(lost_run['lost'], partial)
    gone = tmp_path / 'runs' / 'r-s0'
    assert tool.set_aside_lost_partial(gone, partial, lost_run['boat']) is None
    assert partial.exists()
    # Without the lifeboat the same folder is an attempt that was lost.
    moved = tool.set_aside_lost_partial(gone, partial)
    assert moved is not None and moved.name == 'r-s0-lost-e2'


@pytest.mark.slow
def test_the_lifeboat_check_tool_trains_every_arm_once_and_tests_each(
        load_tool, tmp_path: pathlib.Path) -> None:
    tool = load_tool('lifeboat_check')
    args = ['--task', 'toy', '--algo', 'magcla', '--replay', 'sher', '--preset', 'smoke',
            '--seeds', '0', '--full-seeds', '0', '--epochs', '3', '--at', '2',
            '--out', str(tmp_path)]
    assert tool.main(args) == 0
    summary = json.loads((tmp_path / 'summary.json').read_text())
    runs = summary['runs']
    assert sorted(runs) == [f'toy-magcla-sher-s0-{arm}' for arm in
                            ('lifeboat', 'lifeboat-full', 'reference')]
    for arm in ('lifeboat', 'lifeboat-full'):
        run = runs[f'toy-magcla-sher-s0-{arm}']
        assert run['test_trials'] == 100 and 0.0 <= run['p_vs_reference'] <= 1.0
        assert [row['epoch'] for row in run['after_resume']] == ['3']
        sessions = read_csv(tmp_path / f'toy-magcla-sher-s0-{arm}.sessions.csv')
        assert sessions[-1]['restored_from'].startswith('lifeboat')
    assert (tmp_path / 'lifeboat-check.png').stat().st_size > 0
    # A second invocation keeps what the first measured and trains nothing again.
    assert tool.main(args) == 0
    again = json.loads((tmp_path / 'summary.json').read_text())
    assert again['runs'] == runs and len(again['commands']) == 2


def test_an_anchored_run_anchors_to_its_source_and_keeps_the_anchor_on_resume_and_lifeboat(
        tmp_path: pathlib.Path) -> None:
    from magcla_ros.core.files.config import ConfigError

    source = tmp_path / 'source'
    train(toy_config(epochs=2), source, progress_bar=False)
    with pytest.raises(ConfigError, match='--init-from'):
        train(toy_config(anchor_l2=1.0), tmp_path / 'alone', progress_bar=False)
    straight, stopped = tmp_path / 'straight', tmp_path / 'stopped'
    anchored = {'anchor_l2': 1.0, 'seed': 3}
    train(toy_config(**anchored), straight, init_from=source, progress_bar=False)
    boat = tmp_path / 'boat.safetensors'
    train(toy_config(**anchored), stopped, init_from=source, progress_bar=False,
          stop_after_epoch=2, lifeboat=boat)
    # The anchor is the source's actors, in the run's checkpoint and (rounded) in its lifeboat.
    source_state, end = checkpoint_learner(source), checkpoint_learner(straight)
    actor_layers = [k for k in source_state if k.startswith('actor.')]
    for name in actor_layers:
        assert torch.equal(end[f'anchor_{name}'], source_state[name])
        assert not torch.equal(end[name], source_state[name])      # the actors learned
        assert read_lifeboat(boat).tensors[f'anchor_{name}'].dtype == torch.float16
    # Resumed from its checkpoint, the run is the uninterrupted one, bit for bit.
    train(toy_config(**anchored), stopped, resume=True, progress_bar=False)
    resumed = checkpoint_learner(stopped)
    assert all(torch.equal(resumed[k], end[k]) for k in end)
    # Its folder lost, the lifeboat brings the anchor back (as float16 rounds it).
    shutil.rmtree(stopped)
    boarded = train(toy_config(**anchored), stopped, resume=True, progress_bar=False,
                    lifeboat=boat, stop_after_epoch=2).learner.state_dict()
    for name in actor_layers:
        torch.testing.assert_close(boarded[f'anchor_{name}'],
                                   source_state[name].half().float(), rtol=0, atol=0)
    # A warm start from an anchored run anchors to that run's actors, not to its anchor.
    learner = train(toy_config(**anchored), tmp_path / 'again', init_from=straight,
                    progress_bar=False, stop_after_epoch=0).learner
    again = learner.state_dict()
    for name in actor_layers:
        assert torch.equal(again[f'anchor_{name}'], end[name])
