"""Exporting policies: ``magcla export`` from a checkpoint, and where an export may go.

An export replaces its folder whole. Until 2026-12-22 ``magcla train --export models`` (a
typo for ``models/NAME``) deleted every model in ``models/`` after training; these tests pin
that an export only replaces an empty folder or an earlier export.
"""
import csv
import json
import pathlib
import shutil

import pytest

from magcla_ros.cli import main as magcla
from magcla_ros.core.files.config import ConfigError
from magcla_ros.core.files.run_files import CHECKPOINT_FILE, PROGRESS_FILE
from magcla_ros.core.learning.policy import export_target_problem, MANIFEST_FILE, PolicyError
from magcla_ros.core.training.loop import train
from magcla_ros.core.training.warm_start import learner_from_checkpoint

from test_trainer import toy_config

SHIPPED = pathlib.Path(__file__).resolve().parents[1] / 'models' / 'block-ddpg-her'


def files_of(folder: pathlib.Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def test_an_export_may_replace_only_nothing_or_an_earlier_export(tmp_path: pathlib.Path) -> None:
    assert export_target_problem(tmp_path / 'new' / 'deeper') is None
    (tmp_path / 'empty').mkdir()
    assert export_target_problem(tmp_path / 'empty') is None
    model = tmp_path / 'models' / 'block-ddpg-her'
    shutil.copytree(SHIPPED, model)
    assert export_target_problem(model) is None

    # The folder of models, not a model: every model in it would go.
    problem = export_target_problem(tmp_path / 'models')
    assert 'holds no exported model (block-ddpg-her/)' in problem
    (model / 'notes.txt').write_text('mine')
    assert 'a model and other things (notes.txt)' in export_target_problem(model)
    (model / 'notes.txt').unlink()
    (model / 'all.safetensors').rename(model / 'old')  # a file the manifest does not name
    assert '(old)' in export_target_problem(model)
    (model / MANIFEST_FILE).write_text('{not json')  # a model we cannot read is not ours
    assert 'holds no exported model' in export_target_problem(model)
    (tmp_path / 'file').write_text('x')
    assert 'is a file' in export_target_problem(tmp_path / 'file')


def test_train_refuses_an_export_folder_it_would_empty_before_training(
        tmp_path: pathlib.Path) -> None:
    models = tmp_path / 'models'
    shutil.copytree(SHIPPED, models / 'block-ddpg-her')
    before = files_of(models / 'block-ddpg-her')
    with pytest.raises(ConfigError, match='cannot export there: .*holds no exported model'):
        train(toy_config(epochs=1), tmp_path / 'run', export_dir=models, progress_bar=False,
              env_threads=1)
    assert not (tmp_path / 'run').exists()  # refused before the run folder was made
    assert files_of(models / 'block-ddpg-her') == before


def test_export_policy_itself_refuses_a_folder_that_filled_up_meanwhile(
        tmp_path: pathlib.Path) -> None:
    from magcla_ros.core.training.warm_start import export_checkpoint_policy

    train(toy_config(epochs=1), tmp_path / 'run', progress_bar=False, env_threads=1)
    target = tmp_path / 'target'
    target.mkdir()
    (target / 'results.csv').write_text('1,2,3\n')
    with pytest.raises(PolicyError, match=r'cannot export: .*\(results.csv\)'):
        export_checkpoint_policy(tmp_path / 'run', target)
    assert files_of(target) == {'results.csv': b'1,2,3\n'}


VARIANTS = {'healthy': {}, 'fault-aware': {'train_faults': 0.5, 'train_fault_agents': 'all'},
            'ddpg': {'algo': 'ddpg'}}


@pytest.mark.parametrize('variant', VARIANTS.values(), ids=VARIANTS.keys())
def test_magcla_export_writes_what_the_trainer_exports_at_the_same_epoch(
        variant: dict[str, object], tmp_path: pathlib.Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    config = toy_config(epochs=2, **variant)
    result = train(config, tmp_path / 'run', export_dir=tmp_path / 'by-trainer',
                   progress_bar=False, env_threads=1)
    capsys.readouterr()
    assert magcla(['export', str(tmp_path / 'run'), str(tmp_path / 'by-export')]) == 0
    out = capsys.readouterr().out
    assert (f'at epoch 2 of 2 ({result.updates} updates; latest validation success '
            f'{result.validation_success:.2f}') in out
    assert f'magcla eval {tmp_path / "by-export"} --trials 100' in out

    by_trainer = files_of(tmp_path / 'by-trainer')
    by_export = files_of(tmp_path / 'by-export')
    assert by_trainer.keys() == by_export.keys()
    for name in by_trainer:  # the actors and normalizer bit for bit
        if name != MANIFEST_FILE:
            assert by_trainer[name] == by_export[name], name
    trainer_manifest = json.loads(by_trainer[MANIFEST_FILE])
    export_manifest = json.loads(by_export[MANIFEST_FILE])
    source = export_manifest['training'].pop('exported_from_checkpoint')
    assert source['epoch'] == 2
    assert source['path'] == str((tmp_path / 'run' / CHECKPOINT_FILE).resolve())
    assert export_manifest == trainer_manifest  # the wall time too: the last epoch's
    with open(tmp_path / 'run' / PROGRESS_FILE, newline='') as stream:
        last_row = list(csv.DictReader(stream))[-1]
    assert trainer_manifest['training']['wall_time_s'] == float(last_row['wall_time_s']) > 0
    assert ('train_faults' in export_manifest['training']) == ('train_faults' in variant)


def test_a_finished_run_resumed_exports_the_same_model_again(tmp_path: pathlib.Path) -> None:
    # tools/reproduce.py resumes a finished run whose evaluation a stopped session never wrote.
    run, model = tmp_path / 'run', tmp_path / 'model'
    train(toy_config(epochs=2), run, export_dir=model, progress_bar=False, env_threads=1)
    first = files_of(model)
    again = train(toy_config(epochs=2), run, resume=True, export_dir=model, progress_bar=False,
                  env_threads=1)
    assert again.epochs_completed == 2 and again.export_dir == model
    assert files_of(model) == first  # the manifest's wall time is still the last epoch's


def test_magcla_export_of_a_run_that_trains_on_gives_its_checkpoint_of_then(
        tmp_path: pathlib.Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A run killed (or still running) mid-schedule: the export is its latest epoch's."""
    run = tmp_path / 'run'
    train(toy_config(epochs=4), run, progress_bar=False, stop_after_epoch=3, env_threads=1)
    checkpoint_before = (run / CHECKPOINT_FILE).read_bytes()
    assert magcla(['export', str(run / CHECKPOINT_FILE), str(tmp_path / 'e3')]) == 0
    assert 'at epoch 3 of 4' in capsys.readouterr().out
    assert (run / CHECKPOINT_FILE).read_bytes() == checkpoint_before  # only read
    manifest = json.loads((tmp_path / 'e3' / MANIFEST_FILE).read_text())
    assert manifest['training']['epochs'] == 3
    assert manifest['training']['updates'] == learner_from_checkpoint(run).n_updates


def test_magcla_export_says_why_it_cannot(
        tmp_path: pathlib.Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / 'run'
    train(toy_config(epochs=1), run, progress_bar=False, stop_after_epoch=0, env_threads=1)
    assert (run / 'run.json').is_file() and not (run / CHECKPOINT_FILE).exists()
    assert magcla(['export', str(run), str(tmp_path / 'model')]) == 2
    assert 'no checkpoint yet' in capsys.readouterr().err
    assert magcla(['export', str(tmp_path / 'nowhere'), str(tmp_path / 'model')]) == 2
    assert 'not a run folder' in capsys.readouterr().err
    (run / CHECKPOINT_FILE).write_bytes(b'\x80\x04 a pickle, say')
    assert magcla(['export', str(run), str(tmp_path / 'model')]) == 2
    assert capsys.readouterr().err.startswith('magcla export: ')
    assert not (tmp_path / 'model').exists()

    train(toy_config(epochs=1), tmp_path / 'good', progress_bar=False, env_threads=1)
    assert magcla(['export', str(tmp_path / 'good'), str(tmp_path)]) == 2  # holds the runs
    assert 'holds no exported model' in capsys.readouterr().err
    assert (tmp_path / 'good' / CHECKPOINT_FILE).is_file()
