"""Training gives the results recorded in test/fixtures, bit for bit; old run folders resume.

``test/fixtures/trainer_equivalence.json`` holds digests of everything small runs write
(progress.csv without its wall times, checkpoint and replay-chunk tensors and metadata,
TensorBoard scalars, run.json, the export, the counters of ``TrainResult``), recorded with
the trainer as it was before it became the ``magcla_ros.core.training`` package. A change
that moves code around must keep them; one that changes results on purpose records them again
(``python test/test_trainer_equivalence.py --record``) and says why in its commit.

``test/fixtures/trainer_resume/`` holds run folders written by that trainer, killed after a
checkpoint; resuming them must continue exactly as that trainer continued them (the
experiments' long runs are resumed by newer code). ``toy-legacy`` is a run.json from before the
``random_scope`` field existed (the key removed; such runs explored per agent).

Floating-point results are only reproducible on the same numerical stack (torch, numpy and
MuJoCo versions, CPU kernels: capability, vendor, AMX), recorded as ``platform``. Other
stacks the project runs on (the campaign moved to AMD AVX2 machines on 2026-12-22, to a Zen 5
on 2026-12-24) have their digests in ``test/fixtures/trainer_equivalence_elsewhere.json``,
recorded there with the trainer of that day (``python test/test_trainer_equivalence.py
--record-here``): they guard every later change on those machines, from the same committed
resume folders. On a stack with no digests the comparisons with them are skipped (the test
says so). Resuming is checked bit for bit on every stack against a run on the same machine: a
folder written here the way the committed one was, killed and resumed the same way, must end
as the same run never stopped.
"""
from __future__ import annotations

import csv
import hashlib
import json
import pathlib
import platform
import shutil
import sys
from typing import Any, Callable

import numpy as np
import pytest
import torch

from magcla_ros.core.files import checkpoint
from magcla_ros.core.files.checkpoint import CheckpointError
from magcla_ros.core.files.run_files import CHECKPOINT_FILE
from magcla_ros.core.learning.train_config import LEGACY_DEFAULTS, load_train_config
from magcla_ros.core.training.collection import collect_episodes
from magcla_ros.core.training.loop import train
from magcla_ros.core.training.recorded import RecordedEpisodes
from magcla_ros.core.training.run_folder import RESUMABLE_CHANGES

FIXTURES = pathlib.Path(__file__).resolve().parent / 'fixtures'
DIGESTS = FIXTURES / 'trainer_equivalence.json'
ELSEWHERE = FIXTURES / 'trainer_equivalence_elsewhere.json'
RESUME_FOLDERS = FIXTURES / 'trainer_resume'
# As test_trainer.TOY: wraps the replay ring (10 episodes, 6 stored per epoch).
TOY = {'task': 'toy', 'epochs': 4, 'cycles_per_epoch': 3, 'batches_per_cycle': 3,
       'episodes_per_cycle': 2, 'validate_every': 2, 'validation_trials': 4,
       'checkpoint_every': 1, 'buffer_transitions': 200, 'threads': 1}
HAND = {'task': 'block', 'epochs': 2}
# Scalars that measure this machine, not the run.
VOLATILE_SCALARS = ('charts/wall_time_s', 'charts/peak_rss_mb', 'charts/env_steps_per_s',
                    'charts/updates_per_s')


def toy_config(**overrides: Any) -> Any:
    return load_train_config('smoke', {**TOY, **overrides})


def hand_config(**overrides: Any) -> Any:
    return load_train_config('smoke', {**HAND, **overrides})


def cpu_vendor() -> str:
    """``vendor_id`` of ``/proc/cpuinfo`` (GenuineIntel, AuthenticAMD), '' where there is none."""
    try:
        lines = pathlib.Path('/proc/cpuinfo').read_text().splitlines()
    except OSError:
        return ''
    return next((line.split(':', 1)[1].strip() for line in lines
                 if line.startswith('vendor_id')), '')


def numerical_platform() -> dict[str, str]:
    """What bit-exact floating-point results depend on.

    torch's capability alone does not tell the stacks apart: the AMX machine (Intel, where
    'auto' precision is bf16) and a Zen 5 EPYC (AMD, fp32) both report AVX512, and the Zen 5
    failed the AMX machine's digests (2026-12-24). The vendor picks oneDNN's and MKL's kernels.
    """
    import mujoco

    from magcla_ros.core.learning.torch_settings import cpu_has_amx

    return {'torch': torch.__version__, 'numpy': np.__version__, 'mujoco': mujoco.__version__,
            'cpu': torch.backends.cpu.get_cpu_capability(), 'machine': platform.machine(),
            'python': platform.python_version(), 'vendor': cpu_vendor(),
            'amx': 'yes' if cpu_has_amx() else 'no'}


# ------------------------------------------------------------------------------- digests

def sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def json_sha(value: Any) -> str:
    return sha(json.dumps(value, sort_keys=True).encode())


def tensors_sha(tensors: dict[str, torch.Tensor]) -> str:
    """One digest of every tensor's name, dtype, shape and bytes."""
    digest = hashlib.sha256()
    for name in sorted(tensors):
        tensor = tensors[name].detach().cpu().contiguous()
        digest.update(f'{name}|{tensor.dtype}|{tuple(tensor.shape)}|'.encode())
        digest.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def safetensors_digest(path: pathlib.Path, drop: tuple[str, ...] = ()) -> dict[str, str]:
    tensors, meta = checkpoint.load_tensors(path)
    if isinstance(meta, dict):
        meta = {k: v for k, v in meta.items() if k not in drop}
    return {'tensors': tensors_sha(tensors), 'metadata': json_sha(meta)}


def without_paths(manifest: dict[str, Any]) -> dict[str, Any]:
    """``manifest`` without what depends on where and how fast the run ran (layout: hashed)."""
    manifest = json.loads(json.dumps(manifest))
    manifest.pop('run_dir', None)
    for block in (manifest, manifest.get('training') or {}):
        if isinstance(block.get('init'), dict):
            # The source checkpoint's bytes hold its wall time.
            for key in ('path', 'sha256', 'bytes'):
                block['init'].pop(key, None)
    (manifest.get('training') or {}).pop('wall_time_s', None)
    if 'layout' in manifest:  # the bulk of the file, and the same in every scenario
        manifest['layout'] = json_sha(manifest['layout'])
    return manifest


def tensorboard_digest(folder: pathlib.Path) -> dict[str, str]:
    """Every event of every events file, in an order that file names (times, pids) don't set."""
    from tensorboard.backend.event_processing.event_file_loader import LegacyEventFileLoader

    events: dict[str, list[Any]] = {}
    for path in folder.glob('events.out.tfevents.*'):
        for event in LegacyEventFileLoader(str(path)).Load():
            kind = event.WhichOneof('what')
            if kind == 'summary':
                for value in event.summary.value:
                    # Values where they are the run's, steps only where they measure the machine.
                    events.setdefault(value.tag, []).append(
                        event.step if value.tag in VOLATILE_SCALARS
                        else [event.step, value.simple_value])
            elif kind != 'file_version':
                events.setdefault(kind, []).append([event.step, str(getattr(event, kind))])
    return {tag: json_sha(sorted(items)) for tag, items in sorted(events.items())}


def run_digest(run_dir: pathlib.Path, export_dir: pathlib.Path | None = None,
               result: Any = None) -> dict[str, Any]:
    """Digests of everything a run wrote (and returned) that must not change."""
    with open(run_dir / 'progress.csv', newline='') as stream:
        rows = list(csv.DictReader(stream))
    for row in rows:
        assert float(row.pop('wall_time_s')) >= 0
    out: dict[str, Any] = {
        'run.json': without_paths(json.loads((run_dir / 'run.json').read_text())),
        'progress.csv': json_sha(rows),
        'epochs_in_csv': [int(row['epoch']) for row in rows],
        'checkpoint': safetensors_digest(run_dir / CHECKPOINT_FILE, drop=('wall_time_s',)),
        'tensorboard': tensorboard_digest(run_dir / 'tb'),
    }
    for chunk in sorted((run_dir / 'replay').glob('rank*/*.safetensors')):
        out[str(chunk.relative_to(run_dir))] = safetensors_digest(chunk)
    if export_dir is not None:
        for item in sorted(export_dir.iterdir()):
            if item.name == 'manifest.json':
                out['export/manifest.json'] = without_paths(json.loads(item.read_text()))
            else:
                out[f'export/{item.name}'] = sha(item.read_bytes())
    if result is not None:
        out['result'] = {
            'epochs_completed': result.epochs_completed, 'episodes': result.episodes,
            'env_steps': result.env_steps, 'updates': result.updates,
            'validation_success': result.validation_success,
            'steps_collected': result.steps_collected, 'updates_done': result.updates_done,
            'sections': sorted(result.timings), 'exported': result.export_dir is not None,
        }
    return out


# ----------------------------------------------------------------------------- scenarios

def toy_recorded(seed: int, n: int, name: str) -> RecordedEpisodes:
    """``n`` toy episodes of a random learner, as if read from a bag file ``name``."""
    from magcla_ros.core.env.toy_task import BatchedToyEnv
    from magcla_ros.core.learning.layout import ObservationLayout
    from magcla_ros.core.learning.learner import MultiAgentDDPG

    env = BatchedToyEnv(n)
    layout = ObservationLayout(env.partition, 'magcla', env.obs_dim, env.goal_dim)
    learner = MultiAgentDDPG(layout, toy_config(seed=seed))
    episodes, _ = collect_episodes(env, learner, range(seed, seed + n), 20, True,
                                   np.random.default_rng(seed))
    return RecordedEpisodes(episodes, [{'path': f'/bags/{name}.mcap', 'bytes': 1000 + n,
                                        'sha256': name * 64, 'episodes': n}])


def killed_and_resumed(tmp: pathlib.Path, config: Any, kill_after: int,
                       **options: Any) -> dict[str, Any]:
    """Train ``config`` killed after ``kill_after``, then resumed to the end and exported."""
    run_dir, model = tmp / 'run', tmp / 'model'
    options.setdefault('progress_bar', False)
    first = train(config, run_dir, stop_after_epoch=kill_after, **options)
    killed = run_digest(run_dir, result=first)
    final = train(config, run_dir, resume=True, export_dir=model, **options)
    return {'killed': killed, 'final': run_digest(run_dir, model, final)}


def toy_collect(tmp: pathlib.Path) -> dict[str, Any]:
    # The progress bar on: it only draws, and must keep drawing.
    return killed_and_resumed(tmp, toy_config(), 2, progress_bar=True)


def toy_overlap(tmp: pathlib.Path) -> dict[str, Any]:
    config = toy_config(epochs=2, algo='maddpg', replay='her', overlap_collection=True)
    return killed_and_resumed(tmp, config, 1)


def toy_offline(tmp: pathlib.Path) -> dict[str, Any]:
    return killed_and_resumed(tmp, toy_config(epochs=2, algo='ddpg'), 1, collect=False,
                              recorded=toy_recorded(100, 5, 'a'))


def toy_online_recorded(tmp: pathlib.Path) -> dict[str, Any]:
    return killed_and_resumed(tmp, toy_config(epochs=2, replay='her', random_scope='agent'),
                              1, recorded=toy_recorded(200, 3, 'b'))


def toy_warm_start(tmp: pathlib.Path) -> dict[str, Any]:
    source = tmp / 'source'
    train(toy_config(epochs=2), source, progress_bar=False)
    return killed_and_resumed(tmp, toy_config(seed=3, epochs=3), 1, init_from=source,
                              recorded=toy_recorded(300, 2, 'c'))


def write_hand_smoke_folder(run_dir: pathlib.Path) -> Any:
    """The hand (smoke preset) killed after epoch 1: the fixture folder ``hand-smoke``."""
    return train(hand_config(), run_dir, progress_bar=False, stop_after_epoch=1, env_threads=1)


def hand_first_epoch(tmp: pathlib.Path) -> dict[str, Any]:
    run_dir = tmp / 'run'
    return {'killed': run_digest(run_dir, result=write_hand_smoke_folder(run_dir))}


SCENARIOS: dict[str, Callable[[pathlib.Path], dict[str, Any]]] = {
    'toy-collect': toy_collect, 'toy-overlap': toy_overlap, 'toy-offline': toy_offline,
    'toy-online-recorded': toy_online_recorded, 'toy-warm-start': toy_warm_start,
    'hand-smoke': hand_first_epoch,
}


def resume_hand_folder(run_dir: pathlib.Path, model: pathlib.Path) -> dict[str, Any]:
    """Resume ``hand-smoke`` the way the campaign does: ``magcla train --resume``."""
    from magcla_ros.cli import main

    assert main(['train', '--task', 'block', '--preset', 'smoke', '--epochs', '2',
                 '--run-dir', str(run_dir), '--resume', '--export', str(model),
                 '--no-progress', '--threads', '1', '--env-threads', '1']) == 0
    return run_digest(run_dir, model)


def resume_toy_legacy_folder(run_dir: pathlib.Path, model: pathlib.Path) -> dict[str, Any]:
    # A run.json without random_scope was explored per agent: resuming it as joint is refused.
    with pytest.raises(CheckpointError, match='random_scope'):
        train(toy_config(), run_dir, resume=True, progress_bar=False)
    result = train(toy_config(random_scope='agent'), run_dir, resume=True, export_dir=model,
                   progress_bar=False)
    return run_digest(run_dir, model, result)


RESUMES: dict[str, Callable[[pathlib.Path, pathlib.Path], dict[str, Any]]] = {
    'hand-smoke': resume_hand_folder, 'toy-legacy': resume_toy_legacy_folder,
}


# --------------------------------------------------------------------------------- tests

def recorded() -> dict[str, Any]:
    """The reference recording: the trainer before the package, and its resume folders."""
    return json.loads(DIGESTS.read_text())


def recorded_elsewhere() -> list[dict[str, Any]]:
    """Recordings on other numerical stacks (``platform``, ``scenarios``, ``resumed``)."""
    return json.loads(ELSEWHERE.read_text()) if ELSEWHERE.exists() else []


def digests_recorded_here() -> dict[str, Any] | None:
    """The recording made on this machine's numerical stack, None if there is none."""
    here = numerical_platform()
    return next((fixture for fixture in [recorded(), *recorded_elsewhere()]
                 if fixture['platform'] == here), None)


def digests_here_or_skip() -> dict[str, Any]:
    """The recording made on this machine's numerical stack; skip the test if there is none."""
    fixture = digests_recorded_here()
    if fixture is None:
        platforms = [fixture['platform'] for fixture in [recorded(), *recorded_elsewhere()]]
        pytest.skip(f'digests were recorded on {platforms}, this is {numerical_platform()}: '
                    'bit-exact floats are only defined on the same numerical stack '
                    '(--record-here adds this one)')
    return fixture


def differences(expected: Any, actual: Any, where: str = '') -> list[str]:
    """Where ``actual`` differs from ``expected``.

    A key the recording did not have is no difference if it is a config field added since,
    at the value that reproduces the behaviour from before it (``LEGACY_DEFAULTS``), or a
    machine setting a run may change on resume (``RESUMABLE_CHANGES``: how to compute, such
    as ``flush_denormals``): the digests of what was computed must still match.
    """
    if isinstance(expected, dict) and isinstance(actual, dict):
        added_as_before = {key for key in set(actual) - set(expected)
                           if (key in LEGACY_DEFAULTS and actual[key] == LEGACY_DEFAULTS[key])
                           or key in RESUMABLE_CHANGES}
        return [d for key in sorted((set(expected) | set(actual)) - added_as_before)
                for d in differences(expected.get(key), actual.get(key), f'{where}/{key}')]
    return [] if expected == actual else [f'{where}: {expected!r} != {actual!r}']


@pytest.mark.parametrize('name', sorted(SCENARIOS))
def test_training_gives_the_recorded_results(name: str, tmp_path: pathlib.Path) -> None:
    expected = digests_here_or_skip()['scenarios'][name]
    assert differences(expected, SCENARIOS[name](tmp_path)) == []


@pytest.mark.parametrize('name', sorted(RESUMES))
def test_a_run_folder_written_before_resumes_as_it_did_then(
        name: str, tmp_path: pathlib.Path) -> None:
    fixture = recorded()
    run_dir = tmp_path / 'run'
    shutil.copytree(RESUME_FOLDERS / name, run_dir)
    assert differences(fixture['folders'][name], run_digest(run_dir)) == []  # as committed
    digest = RESUMES[name](run_dir, tmp_path / 'model')
    expected = fixture['resumed'][name]
    # These hold on any machine: the run went on from its checkpoint to the end.
    assert digest['epochs_in_csv'] == expected['epochs_in_csv']
    assert {k for k in digest if k.startswith('replay/')} == \
        {k for k in expected if k.startswith('replay/')}
    # Bit for bit as recorded where this stack was recorded; on every stack, resuming is checked
    # against a run on this machine (test_a_run_killed_here_resumes_as_if_never_stopped).
    here = digests_recorded_here()
    if here is not None:
        assert differences(here['resumed'][name], digest) == []


def write_toy_legacy_folder(run_dir: pathlib.Path) -> None:
    """A toy run killed after epoch 2 whose run.json predates ``random_scope`` (per agent)."""
    train(toy_config(random_scope='agent'), run_dir, progress_bar=False, stop_after_epoch=2)
    run = json.loads((run_dir / 'run.json').read_text())
    del run['config']['random_scope']
    (run_dir / 'run.json').write_text(json.dumps(run, indent=2, sort_keys=True) + '\n')


def write_hand_smoke_folder_here(run_dir: pathlib.Path) -> None:
    """``hand-smoke`` as ``magcla train --preset smoke`` writes it (the resume names it too)."""
    train(hand_config(), run_dir, progress_bar=False, stop_after_epoch=1, env_threads=1,
          preset='smoke')


def hand_never_stopped(run_dir: pathlib.Path, model: pathlib.Path) -> dict[str, Any]:
    # As the resume (resume_hand_folder) digests: without the TrainResult.
    train(hand_config(), run_dir, export_dir=model, progress_bar=False, env_threads=1,
          preset='smoke')
    return run_digest(run_dir, model)


def toy_legacy_never_stopped(run_dir: pathlib.Path, model: pathlib.Path) -> dict[str, Any]:
    return run_digest(run_dir, model, train(toy_config(random_scope='agent'), run_dir,
                                            export_dir=model, progress_bar=False))


KILLED_HERE: dict[str, tuple[Callable[[pathlib.Path], Any],
                             Callable[[pathlib.Path, pathlib.Path], dict[str, Any]]]] = {
    'hand-smoke': (write_hand_smoke_folder_here, hand_never_stopped),
    'toy-legacy': (write_toy_legacy_folder, toy_legacy_never_stopped),
}
"""Each committed folder's recipe, on this machine: (write it, the same run never stopped)."""


def without_the_stop(digest: dict[str, Any]) -> dict[str, Any]:
    """``digest`` less what a resume writes of itself.

    Its restart in the TensorBoard log, and the steps and updates of the resuming process alone.
    """
    digest = json.loads(json.dumps(digest))
    digest['tensorboard'].pop('session_log', None)
    for key in ('steps_collected', 'updates_done'):
        digest.get('result', {}).pop(key, None)
    return digest


@pytest.mark.parametrize('name', sorted(RESUMES))
def test_a_run_killed_here_resumes_as_if_never_stopped(name: str,
                                                       tmp_path: pathlib.Path) -> None:
    """A folder made on this machine as the committed one was, resumed as that one is.

    Whatever the numerical stack: the resumed run is bit for bit the run never stopped
    (checkpoint, replay chunks, progress.csv, TensorBoard scalars, export, run.json).
    """
    write, never_stopped = KILLED_HERE[name]
    killed = tmp_path / 'run'
    write(killed)
    resumed = RESUMES[name](killed, tmp_path / 'model')
    straight = never_stopped(tmp_path / 'straight', tmp_path / 'straight-model')
    # The resumed folder's run.json is the killed one's: the legacy folder lacks random_scope,
    # taken at its value of then (LEGACY_DEFAULTS).
    assert differences(without_the_stop(resumed), without_the_stop(straight)) == []
    assert resumed['epochs_in_csv'] == straight['epochs_in_csv'] != []


# ------------------------------------------------------------------------------- record

def run_scenarios(scratch: pathlib.Path) -> dict[str, Any]:
    import magcla_ros

    print(f'recording with {magcla_ros.__file__}')
    out: dict[str, Any] = {}
    for name, scenario in SCENARIOS.items():
        out[name] = scenario(scratch / name)
        print(f'{name}: done')
    return out


def resume_folders(scratch: pathlib.Path) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, resume in RESUMES.items():
        copy = scratch / f'resume-{name}'
        shutil.copytree(RESUME_FOLDERS / name, copy)
        out[name] = resume(copy, scratch / f'resume-{name}-model')
        print(f'resumed {name}: done')
    return out


def record(scratch: pathlib.Path) -> None:
    """Run every scenario with the trainer as it is, write the digests and resume folders.

    Results that change on purpose change on every stack: the other stacks' digests are
    dropped, to be recorded again there with ``--record-here``.
    """
    out: dict[str, Any] = {'platform': numerical_platform(), 'folders': {},
                           'scenarios': run_scenarios(scratch)}
    # The resume folders: the hand killed after epoch 1 (its scenario's folder), and a toy run
    # of before random_scope existed, killed after epoch 2.
    shutil.rmtree(RESUME_FOLDERS, ignore_errors=True)
    RESUME_FOLDERS.mkdir(parents=True)
    shutil.copytree(scratch / 'hand-smoke' / 'run', RESUME_FOLDERS / 'hand-smoke')
    write_toy_legacy_folder(RESUME_FOLDERS / 'toy-legacy')
    for name in RESUMES:
        out['folders'][name] = run_digest(RESUME_FOLDERS / name)
    out['resumed'] = resume_folders(scratch)
    DIGESTS.write_text(json.dumps(out, indent=1, sort_keys=True) + '\n')
    if ELSEWHERE.exists():
        ELSEWHERE.unlink()
        print(f'removed {ELSEWHERE}: record the other stacks again there with --record-here')


def record_here(scratch: pathlib.Path) -> None:
    """Add (or replace) this stack's digests of the scenarios and of the committed folders."""
    here = numerical_platform()
    if recorded()['platform'] == here:
        sys.exit(f'{DIGESTS} was recorded on this stack: there is nothing to add')
    entry = {'platform': here, 'scenarios': run_scenarios(scratch),
             'resumed': resume_folders(scratch)}
    others = [fixture for fixture in recorded_elsewhere() if fixture['platform'] != here]
    ELSEWHERE.write_text(json.dumps([*others, entry], indent=1, sort_keys=True) + '\n')


if __name__ == '__main__':
    import tempfile

    modes = {'--record': record, '--record-here': record_here}
    if len(sys.argv) != 2 or sys.argv[1] not in modes:
        sys.exit(f'usage: {sys.argv[0]} --record        (writes {DIGESTS} and {RESUME_FOLDERS})\n'
                 f'       {sys.argv[0]} --record-here   (adds this stack to {ELSEWHERE})')
    with tempfile.TemporaryDirectory() as folder:
        modes[sys.argv[1]](pathlib.Path(folder))
