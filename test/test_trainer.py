"""The training loop on the toy task: files it writes, checkpoints, exact resume."""
import csv
import math
import pathlib
import shutil

import pytest
import torch

from magcla_ros.core.files import atomic_files, checkpoint
from magcla_ros.core.files.checkpoint import CheckpointError
from magcla_ros.core.files.run_files import CHECKPOINT_FILE
from magcla_ros.core.learning.policy import load_policy
from magcla_ros.core.learning.torch_settings import cpu_has_amx
from magcla_ros.core.learning.train_config import load_train_config
from magcla_ros.core.training.loop import train
from magcla_ros.core.training.run_folder import CSV_FIELDS, SESSION_FIELDS

# Small enough for seconds, big enough to wrap the replay ring (capacity 10 episodes, 6 stored
# per epoch), so resuming must rebuild a ring that has overwritten its oldest episodes.
TOY = {'task': 'toy', 'epochs': 4, 'cycles_per_epoch': 3, 'batches_per_cycle': 3,
       'episodes_per_cycle': 2, 'validate_every': 2, 'validation_trials': 4,
       'checkpoint_every': 1, 'buffer_transitions': 200, 'threads': 1}


def toy_config(**overrides: object):
    return load_train_config('smoke', {**TOY, **overrides})


def read_csv(path: pathlib.Path) -> list[dict[str, str]]:
    with open(path, newline='') as stream:
        return list(csv.DictReader(stream))


def learner_tensors(run_dir: pathlib.Path) -> dict[str, torch.Tensor]:
    tensors, _ = checkpoint.load_tensors(run_dir / CHECKPOINT_FILE)
    return tensors


def assert_same_run(straight: pathlib.Path, resumed: pathlib.Path, epochs: int) -> None:
    """Both folders hold the same learner bit for bit and the same CSV rows but wall time."""
    a, b = learner_tensors(straight), learner_tensors(resumed)
    assert sorted(a) == sorted(b)
    for name in a:
        assert torch.equal(a[name], b[name]), name
    rows_a, rows_b = read_csv(straight / 'progress.csv'), read_csv(resumed / 'progress.csv')
    assert len(rows_a) == len(rows_b) == epochs
    for row_a, row_b in zip(rows_a, rows_b):
        row_a.pop('wall_time_s'), row_b.pop('wall_time_s')
        assert row_a == row_b


def test_smoke_run_writes_csv_tensorboard_checkpoint_and_export(tmp_path: pathlib.Path) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run_dir, model_dir = tmp_path / 'run', tmp_path / 'model'
    result = train(toy_config(algo='magcla', replay='her'), run_dir, export_dir=model_dir,
                   progress_bar=False)
    rows = read_csv(run_dir / 'progress.csv')
    assert [int(r['epoch']) for r in rows] == [1, 2, 3, 4]
    assert tuple(rows[0]) == CSV_FIELDS
    assert [int(r['env_steps']) for r in rows] == [120, 240, 360, 480]  # 3 x 2 x 20 per epoch
    assert [int(r['updates']) for r in rows] == [9, 18, 27, 36]
    assert [r['validation_success'] != '' for r in rows] == [False, True, False, True]
    assert all(math.isfinite(float(r['critic_loss'])) and float(r['critic_loss']) > 0
               for r in rows)  # a squared TD error: finite and, on random data, not zero

    events = EventAccumulator(str(run_dir / 'tb'))
    events.Reload()
    tags = set(events.Tags()['scalars'])
    assert {'charts/train_success', 'losses/critic', 'losses/actor',
            'eval/validation_success'} <= tags
    assert [e.step for e in events.Scalars('eval/validation_success')] == [2, 4]

    assert (run_dir / CHECKPOINT_FILE).exists()
    assert (run_dir / 'run.json').exists()
    assert result.epochs_completed == 4 and result.updates == 36 and result.env_steps == 480
    policy = load_policy(model_dir, expect={'task': 'toy', 'agents': ['a', 'b', 'c']})
    manifest = policy.manifest
    assert manifest['replay'] == 'her' and manifest['algo'] == 'magcla'
    assert manifest['training']['updates'] == 36 and manifest['training']['env_steps'] == 480
    assert manifest['validation_success'] == pytest.approx(
        float(rows[-1]['validation_success']))


def test_resume_after_a_kill_reaches_the_same_result(tmp_path: pathlib.Path) -> None:
    straight, resumed = tmp_path / 'straight', tmp_path / 'resumed'
    train(toy_config(), straight, progress_bar=False)

    # 'Killed' after epoch 2, then once more in epoch 3 after its replay chunk, CSV row and
    # events were written but before its checkpoint was: epoch 2's is the last whole one.
    train(toy_config(), resumed, progress_bar=False, stop_after_epoch=2)
    later = tmp_path / 'later'
    shutil.copytree(resumed, later)
    train(toy_config(), later, resume=True, progress_bar=False, stop_after_epoch=3)
    chunk3 = pathlib.Path('replay', 'rank0', '000003.safetensors')
    shutil.copy(later / chunk3, resumed / chunk3)
    shutil.copy(later / 'progress.csv', resumed / 'progress.csv')
    (resumed / '.tmp-checkpoint.safetensors.half').write_bytes(b'half a checkpoint')
    assert len(read_csv(resumed / 'progress.csv')) == 3

    result = train(toy_config(), resumed, resume=True, progress_bar=False)
    assert result.epochs_completed == 4

    assert_same_run(straight, resumed, epochs=4)


def test_sessions_csv_records_how_each_start_and_resume_computed(tmp_path: pathlib.Path) -> None:
    # A long run may be resumed on another machine, where precision 'auto' resolves otherwise.
    run_dir = tmp_path / 'run'
    train(toy_config(precision='fp32'), run_dir, progress_bar=False, stop_after_epoch=0)
    # Killed before its first checkpoint: the run starts over, and so does its record.
    train(toy_config(precision='fp32'), run_dir, resume=True, progress_bar=False,
          stop_after_epoch=1)
    result = train(toy_config(precision='fp32'), run_dir, resume=True, progress_bar=False)
    rows = read_csv(run_dir / 'sessions.csv')
    assert tuple(rows[0]) == SESSION_FIELDS
    assert [row['from_epoch'] for row in rows] == ['0', '1']
    assert [row['precision'] for row in rows] == ['fp32', 'fp32']
    assert rows[1]['torch_threads'] == '1' and rows[1]['torch'] == torch.__version__
    assert rows[1] == {key: str(value) for key, value in result.session.items()}
    assert all(row['cpu'] and row['started_utc'] for row in rows)

    auto = train(toy_config(epochs=1, precision='auto'), tmp_path / 'auto', progress_bar=False)
    assert auto.session['precision'] == ('bf16' if cpu_has_amx() else 'fp32')


def test_different_seeds_give_different_parameters(tmp_path: pathlib.Path) -> None:
    train(toy_config(epochs=1), tmp_path / 's0', progress_bar=False)
    train(toy_config(epochs=1, seed=1), tmp_path / 's1', progress_bar=False)
    a, b = learner_tensors(tmp_path / 's0'), learner_tensors(tmp_path / 's1')
    assert not torch.equal(a['learner.actor.0.weight'], b['learner.actor.0.weight'])


def test_a_run_folder_is_not_overwritten_and_resume_refuses_a_changed_config(
        tmp_path: pathlib.Path) -> None:
    run_dir = tmp_path / 'run'
    train(toy_config(epochs=1), run_dir, progress_bar=False)
    with pytest.raises(CheckpointError, match='--resume'):
        train(toy_config(epochs=1), run_dir, progress_bar=False)
    with pytest.raises(CheckpointError, match='batch_size'):
        train(toy_config(epochs=2, batch_size=8), run_dir, resume=True, progress_bar=False)
    # More epochs is a legitimate change: the run continues.
    assert train(toy_config(epochs=2), run_dir, resume=True,
                 progress_bar=False).epochs_completed == 2


def test_a_truncated_checkpoint_is_refused(tmp_path: pathlib.Path) -> None:
    run_dir = tmp_path / 'run'
    train(toy_config(epochs=1), run_dir, progress_bar=False)
    data = (run_dir / CHECKPOINT_FILE).read_bytes()
    (run_dir / CHECKPOINT_FILE).write_bytes(data[:len(data) // 2])
    with pytest.raises(CheckpointError):
        train(toy_config(epochs=2), run_dir, resume=True, progress_bar=False)


def test_atomic_write_leaves_the_old_file_when_writing_fails(
        tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch) -> None:
    target = tmp_path / 'state.json'
    atomic_files.atomic_write_text(target, 'old')

    def failing_fsync(fd: int) -> None:
        raise OSError('disk full')

    monkeypatch.setattr(atomic_files.os, 'fsync', failing_fsync)
    with pytest.raises(OSError, match='disk full'):
        atomic_files.atomic_write_text(target, 'new')
    assert target.read_text() == 'old'
    assert [p.name for p in tmp_path.iterdir()] == ['state.json']


def test_state_round_trip_keeps_types(tmp_path: pathlib.Path) -> None:
    import numpy as np

    model = torch.nn.Linear(3, 2)
    optimizer = torch.optim.Adam(model.parameters())
    model(torch.randn(4, 3)).sum().backward()
    optimizer.step()
    rng = np.random.default_rng(5)
    state = {'optim': optimizer.state_dict(), 'rng': checkpoint.generator_state(rng),
             'array': np.arange(4, dtype=np.int64), 'pair': (1, 'x'), 'none': None}
    checkpoint.save_state(tmp_path / 's.safetensors', state)
    loaded = checkpoint.load_state(tmp_path / 's.safetensors')
    assert set(loaded['optim']['state']) == {0, 1}
    assert loaded['pair'] == (1, 'x') and loaded['none'] is None
    assert np.array_equal(loaded['array'], state['array'])
    other = np.random.default_rng(0)
    checkpoint.set_generator_state(other, loaded['rng'])
    assert other.random() == rng.random()
    restored = torch.optim.Adam(model.parameters())
    restored.load_state_dict(loaded['optim'])
    assert torch.equal(restored.state_dict()['state'][0]['exp_avg'],
                       optimizer.state_dict()['state'][0]['exp_avg'])


def test_overlapped_collection_is_reproducible_and_collects_on_the_collector_thread(
        tmp_path: pathlib.Path) -> None:
    first = train(toy_config(epochs=2, overlap_collection=True), tmp_path / 'a',
                  progress_bar=False)
    again = train(toy_config(epochs=2, overlap_collection=True), tmp_path / 'b',
                  progress_bar=False)
    in_line = train(toy_config(epochs=2, overlap_collection=False), tmp_path / 'c',
                    progress_bar=False)
    a, b, c = (learner_tensors(tmp_path / name) for name in 'abc')
    assert all(torch.equal(a[name], b[name]) for name in a)
    # The overlapped cycles collected with a policy one cycle older: other episodes, other nets.
    assert not all(torch.equal(a[name], c[name]) for name in a)
    # Per epoch the first cycle collects in line, the other two on the collector thread.
    assert first.timings['collector: env step'] > 0 and first.timings['env step'] > 0
    assert 'collector: env step' not in in_line.timings
    assert first.steps_collected == in_line.steps_collected == 2 * 3 * 2 * 20
    assert again.epochs_completed == 2


def test_an_acting_snapshot_keeps_acting_as_the_learner_did() -> None:
    import numpy as np

    from magcla_ros.core.env.toy_task import BatchedToyEnv, compute_reward
    from magcla_ros.core.learning.layout import ObservationLayout
    from magcla_ros.core.learning.learner import MultiAgentDDPG
    from magcla_ros.core.learning.replay import EpisodeReplayBuffer, HindsightSampler
    from magcla_ros.core.training.collection import collect_episodes

    env = BatchedToyEnv(4)
    config = toy_config()
    layout = ObservationLayout(env.partition, 'magcla', env.obs_dim, env.goal_dim)
    learner = MultiAgentDDPG(layout, config)
    rng = np.random.default_rng(0)
    episodes, _ = collect_episodes(env, learner, range(4), 20, True, rng)
    buffer = EpisodeReplayBuffer(1000, 20, env.obs_dim, env.goal_dim, env.action_dim)
    buffer.store(episodes)
    learner.update_normalizers(episodes)
    obs, goal = episodes.obs[:, 3], episodes.desired_goal[:, 3]
    prev = episodes.actions[:, 2]
    before = learner.act(obs, goal, prev, explore=False)
    snapshot = learner.acting_snapshot()
    assert np.array_equal(snapshot.act(obs, goal, prev, explore=False), before)
    sampler = HindsightSampler(compute_reward, 4, True, layout.n_agents)
    for _ in range(5):
        learner.update(sampler.sample(buffer, 16, rng))
    learner.update_normalizers(episodes)
    assert not np.array_equal(learner.act(obs, goal, prev, explore=False), before)
    assert np.array_equal(snapshot.act(obs, goal, prev, explore=False), before)
    with pytest.raises(AttributeError):
        snapshot.update(sampler.sample(buffer, 16, rng))


# --------------------------------------------------------------------------------- warm start

def toy_recorded(seed: int, n: int, name: str):
    """``n`` toy episodes of a random learner, as if read from a bag file ``name``."""
    import numpy as np

    from magcla_ros.core.env.toy_task import BatchedToyEnv
    from magcla_ros.core.learning.layout import ObservationLayout
    from magcla_ros.core.learning.learner import MultiAgentDDPG
    from magcla_ros.core.training.collection import collect_episodes
    from magcla_ros.core.training.recorded import RecordedEpisodes

    env = BatchedToyEnv(n)
    layout = ObservationLayout(env.partition, 'magcla', env.obs_dim, env.goal_dim)
    learner = MultiAgentDDPG(layout, toy_config(seed=seed))
    episodes, _ = collect_episodes(env, learner, range(seed, seed + n), 20, True,
                                   np.random.default_rng(seed))
    source = {'path': f'/bags/{name}.mcap', 'bytes': 1000 + n, 'sha256': name * 64,
              'episodes': n}
    return RecordedEpisodes(episodes, [source])


def joined(*parts):
    import numpy as np

    from magcla_ros.core.learning.replay import EpisodeBatch
    from magcla_ros.core.training.recorded import RecordedEpisodes

    batch = EpisodeBatch(*(np.concatenate([getattr(p.episodes, f) for p in parts])
                           for f in ('obs', 'achieved_goal', 'desired_goal', 'actions')))
    return RecordedEpisodes(batch, [s for p in parts for s in p.sources])


def test_a_warm_start_begins_with_the_source_learner_bit_for_bit(tmp_path: pathlib.Path) -> None:
    import hashlib
    import json

    source = tmp_path / 'source'
    train(toy_config(epochs=2), source, progress_bar=False)
    saved = {k[len('learner.'):]: v for k, v in learner_tensors(source).items()}
    assert int(saved['meta.n_updates'][0]) == 18
    # Adam moments and steps, targets and the normalizers' sums are all in the state.
    assert {'actor_optim.0.exp_avg', 'critic_optim.0.exp_avg_sq', 'actor_optim.0.step',
            'target_critic.0.weight', 'obs_norm.sum', 'goal_norm.count'} <= set(saved)
    assert float(saved['obs_norm.count'][0]) > 0

    start = train(toy_config(seed=7), tmp_path / 'warm0', init_from=source,
                  progress_bar=False, stop_after_epoch=0).learner.state_dict()
    assert sorted(start) == sorted(saved)
    for name in saved:
        if name == 'meta.n_updates':
            assert int(start[name][0]) == 0  # the new run counts its own updates
        else:
            assert torch.equal(start[name], saved[name]), name
    # A fresh run with the same seed starts elsewhere: the equality above is the warm start's.
    fresh = train(toy_config(seed=7), tmp_path / 'fresh0', progress_bar=False,
                  stop_after_epoch=0).learner.state_dict()
    assert not torch.equal(fresh['actor.0.weight'], saved['actor.0.weight'])

    # Trained on: its own counters from 0, the source recorded in run.json and the manifest.
    warm, model = tmp_path / 'warm', tmp_path / 'model'
    train(toy_config(seed=7), warm, init_from=source, export_dir=model, progress_bar=False)
    rows = read_csv(warm / 'progress.csv')
    assert [int(r['epoch']) for r in rows] == [1, 2, 3, 4]
    assert [int(r['updates']) for r in rows] == [9, 18, 27, 36]
    assert [int(r['env_steps']) for r in rows] == [120, 240, 360, 480]
    init = json.loads((warm / 'run.json').read_text())['init']
    data = (source / CHECKPOINT_FILE).read_bytes()
    assert init['path'] == str((source / CHECKPOINT_FILE).resolve())
    assert init['sha256'] == hashlib.sha256(data).hexdigest() and init['bytes'] == len(data)
    assert init['epoch'] == 2 and init['updates'] == 18 and init['init'] is None
    assert load_policy(model).manifest['training']['init'] == init
    assert json.loads((warm / 'run.json').read_text())['seed'] == 7


def test_a_fault_input_run_warm_started_from_one_without_acts_as_its_source(
        tmp_path: pathlib.Path) -> None:
    import dataclasses

    import numpy as np

    from magcla_ros.core.training.warm_start import learner_from_checkpoint

    source = tmp_path / 'source'
    train(toy_config(epochs=2), source, progress_bar=False)
    saved = {k[len('learner.'):]: v for k, v in learner_tensors(source).items()}
    config = toy_config(seed=7, fault_input=True, train_faults=0.5)
    warm = train(config, tmp_path / 'warm', init_from=source, progress_bar=False,
                 stop_after_epoch=0).learner
    start = warm.state_dict()
    assert sorted(start) == sorted(saved)
    # Three zero rows (agents a, b, c) at the end of the actors' first layer and its moments.
    padded = ('actor.0.weight', 'target_actor.0.weight', 'actor_optim.0.exp_avg',
              'actor_optim.0.exp_avg_sq')
    for name in padded:
        assert start[name].shape[1] == saved[name].shape[1] + 3, name
        assert torch.equal(start[name][:, :-3], saved[name]), name
        assert torch.count_nonzero(start[name][:, -3:]) == 0, name
    for name in set(saved) - set(padded) - {'meta.dims', 'meta.n_updates'}:
        assert torch.equal(start[name], saved[name]), name
    # So it acts as the source does, healthy or told of any fault, and so do its targets.
    before = learner_from_checkpoint(source)
    rng = np.random.default_rng(3)
    obs, goal = rng.normal(size=(32, 4)), rng.normal(size=(32, 2))
    previous = rng.uniform(-1, 1, (32, 6))
    expected = before.act(obs, goal, previous, False)
    obs_goal = before._obs_goal(before._tensor(obs), before._tensor(goal))[None]
    expected_target = before.target_actor(before._actor_input(obs_goal,
                                                              before._tensor(previous)[None]))
    for mask in ([0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]):
        masks = np.tile(np.array(mask, dtype=bool), (32, 1))
        np.testing.assert_allclose(warm.act(obs, goal, previous, False, disabled=masks),
                                   expected, rtol=0, atol=1e-6)
        target = warm.target_actor(warm._actor_input(
            obs_goal, warm._tensor(previous)[None], warm._tensor(masks.astype(np.float32))[None]))
        torch.testing.assert_close(target, expected_target, rtol=0, atol=1e-6)
    # The mask columns start at zero but are trained: after an epoch they have moved.
    trained = train(dataclasses.replace(config, epochs=1), tmp_path / 'trained',
                    init_from=source, progress_bar=False).learner
    assert torch.count_nonzero(trained.actor.layer_tensors()[0][0][:, -3:]) > 0
    # The other way round would drop what the source's actors learned from the mask.
    with pytest.raises(CheckpointError, match='trained with fault_input'):
        train(toy_config(), tmp_path / 'back', init_from=tmp_path / 'trained',
              progress_bar=False)


def test_warm_start_on_recorded_episodes_normalizes_only_files_the_source_did_not_see(
        tmp_path: pathlib.Path) -> None:
    import json

    first, second = toy_recorded(100, 3, 'a'), toy_recorded(200, 2, 'b')
    source = tmp_path / 'source'
    train(toy_config(epochs=1), source, recorded=first, collect=False, progress_bar=False)
    saved = learner_tensors(source)
    count = float(saved['learner.obs_norm.count'][0])
    assert count == 3 * 20  # one hindsight sample per recorded transition

    same = train(toy_config(seed=3), tmp_path / 'same', init_from=source, recorded=first,
                 collect=False, progress_bar=False, stop_after_epoch=0).learner
    for key in ('sum', 'sumsq', 'count'):
        assert torch.equal(getattr(same.obs_norm, key), saved[f'learner.obs_norm.{key}'])
        assert torch.equal(getattr(same.goal_norm, key), saved[f'learner.goal_norm.{key}'])

    more = train(toy_config(seed=3), tmp_path / 'more', init_from=source,
                 recorded=joined(first, second), collect=False, progress_bar=False,
                 stop_after_epoch=0).learner
    assert float(more.obs_norm.count[0]) == count + 2 * 20
    assert not torch.equal(more.obs_norm.sum, saved['learner.obs_norm.sum'])
    run = json.loads((tmp_path / 'more' / 'run.json').read_text())
    assert run['normalized_sources'] == ['a' * 64, 'b' * 64]
    assert run['recorded']['episodes'] == 5


def test_a_source_of_another_algorithm_size_or_layout_is_refused(tmp_path: pathlib.Path) -> None:
    import json
    import pickle

    source = tmp_path / 'source'
    train(toy_config(epochs=1), source, progress_bar=False)
    for change, key in (({'algo': 'maddpg'}, 'algo'), ({'hidden_sizes': (32, 32)}, 'hidden'),
                        ({'norm_clip': 4.0}, 'norm_clip')):
        run_dir = tmp_path / f'bad-{key}'
        with pytest.raises(CheckpointError, match=key):
            train(toy_config(**change), run_dir, init_from=source, progress_bar=False)
        assert not (run_dir / 'run.json').exists()

    def edited(name: str, edit) -> pathlib.Path:
        copy = tmp_path / name
        shutil.copytree(source, copy)
        run = json.loads((copy / 'run.json').read_text())
        edit(run)
        (copy / 'run.json').write_text(json.dumps(run))
        return copy

    # A source whose agents observed other neighbours (config/hand.yaml changed since).
    def other_neighbours(run: dict) -> None:
        run['layout']['agents']['a']['observed_actuators'] = [0]

    with pytest.raises(CheckpointError, match='observation layout'):
        train(toy_config(), tmp_path / 'w1', init_from=edited('layout', other_neighbours),
              progress_bar=False)

    # Older runs have no layout in run.json: accepted, and the tensor shapes are still checked
    # (here a run.json that claims the new run's widths over 16 x 16 tensors).
    def older(run: dict) -> None:
        del run['layout']

    train(toy_config(epochs=1), tmp_path / 'w2', init_from=edited('older', older),
          progress_bar=False)

    def lying(run: dict) -> None:
        del run['layout']
        run['config']['hidden_sizes'] = [32, 32]

    with pytest.raises(CheckpointError, match='dims'):
        train(toy_config(hidden_sizes=(32, 32)), tmp_path / 'w3',
              init_from=edited('lying', lying), progress_bar=False)

    # Not a checkpoint: a pickle is refused without being unpickled.
    marker = tmp_path / 'unpickled'

    class Payload:
        def __reduce__(self):
            return (pathlib.Path.touch, (marker,))

    trap = tmp_path / 'trap'
    trap.mkdir()
    shutil.copy(source / 'run.json', trap / 'run.json')
    (trap / CHECKPOINT_FILE).write_bytes(pickle.dumps(Payload()))
    with pytest.raises(CheckpointError, match='not a'):
        train(toy_config(), tmp_path / 'w4', init_from=trap, progress_bar=False)
    assert not marker.exists()
    with pytest.raises(CheckpointError, match='run.json'):
        lonely = tmp_path / 'lonely'
        lonely.mkdir()
        shutil.copy(source / CHECKPOINT_FILE, lonely / CHECKPOINT_FILE)
        train(toy_config(), tmp_path / 'w5', init_from=lonely, progress_bar=False)
    with pytest.raises(CheckpointError, match='cannot read'):
        train(toy_config(), tmp_path / 'w6', init_from=tmp_path / 'missing',
              progress_bar=False)


def test_a_warm_started_run_killed_midway_resumes_exactly(tmp_path: pathlib.Path) -> None:
    import json

    source = tmp_path / 'source'
    train(toy_config(epochs=2), source, progress_bar=False)
    straight, resumed = tmp_path / 'straight', tmp_path / 'resumed'
    train(toy_config(seed=3), straight, init_from=source, progress_bar=False)

    # Killed before its first checkpoint: resumed without naming the source, it starts over
    # from the one in run.json.
    train(toy_config(seed=3), resumed, init_from=source, progress_bar=False, stop_after_epoch=0)
    assert not (resumed / CHECKPOINT_FILE).exists()
    train(toy_config(seed=3), resumed, resume=True, progress_bar=False, stop_after_epoch=2)
    # Killed after epoch 2; meanwhile the source trains on and rewrites its checkpoint: the
    # resumed run must not read it again.
    train(toy_config(epochs=3), source, resume=True, progress_bar=False)
    with pytest.raises(CheckpointError, match='started from'):
        train(toy_config(seed=3), resumed, resume=True, init_from=straight, progress_bar=False)
    result = train(toy_config(seed=3), resumed, resume=True, init_from=source,
                   progress_bar=False)
    assert result.epochs_completed == 4

    assert_same_run(straight, resumed, epochs=4)
    init_a = json.loads((straight / 'run.json').read_text())['init']
    assert json.loads((resumed / 'run.json').read_text())['init'] == init_a


def test_a_warm_start_refills_replay_before_its_first_update_and_resumes_exactly(
        tmp_path: pathlib.Path) -> None:
    source = tmp_path / 'source'
    train(toy_config(epochs=2), source, progress_bar=False)
    refill = {'init_refill_epochs': 2, 'buffer_transitions': 2000}  # 100 toy episodes: no wrap
    straight, resumed, plain = tmp_path / 'straight', tmp_path / 'resumed', tmp_path / 'plain'
    train(toy_config(seed=3, **refill), straight, init_from=source, progress_bar=False)
    train(toy_config(seed=3, **refill), resumed, init_from=source, progress_bar=False,
          stop_after_epoch=1)
    train(toy_config(seed=3, buffer_transitions=2000), plain, init_from=source,
          progress_bar=False, stop_after_epoch=1)

    def first_chunk(run_dir: pathlib.Path) -> dict:
        chunk = sorted((run_dir / 'replay' / 'rank0').glob('*.safetensors'))[0]
        return checkpoint.load_tensors(chunk)[1]

    per_epoch = TOY['cycles_per_epoch'] * TOY['episodes_per_cycle']
    # The refill is in the first checkpoint's replay chunk, ahead of epoch 1's own episodes, so
    # a resume restores it; the run's counters count training episodes only.
    chunk = first_chunk(resumed)
    assert (chunk['first_episode'], chunk['end_episode']) == (0, 3 * per_epoch)
    assert (first_chunk(plain)['first_episode'], first_chunk(plain)['end_episode']) == (
        0, per_epoch)
    assert int(read_csv(resumed / 'progress.csv')[0]['episodes']) == per_epoch
    plain_learner, refilled_learner = learner_tensors(plain), learner_tensors(resumed)
    weight = 'learner.critic.0.weight'
    assert not torch.equal(plain_learner[weight], refilled_learner[weight])
    with pytest.raises(Exception, match='init_refill_epochs'):
        load_train_config('smoke', {**TOY, 'init_refill_epochs': -1})

    train(toy_config(seed=3, **refill), resumed, resume=True, progress_bar=False)
    assert_same_run(straight, resumed, epochs=4)


def test_magcla_train_init_from_warm_starts_and_refuses_a_mismatch(
        tmp_path: pathlib.Path, capsys: pytest.CaptureFixture[str]) -> None:
    import json

    from magcla_ros.cli import main

    common = ['--task', 'toy', '--preset', 'smoke', '--epochs', '1', '--no-progress',
              '--threads', '1']
    source = tmp_path / 'source'
    assert main(['train', *common, '--run-dir', str(source)]) == 0
    assert main(['train', *common, '--seed', '2', '--run-dir', str(tmp_path / 'warm'),
                 '--init-from', str(source / CHECKPOINT_FILE)]) == 0
    init = json.loads((tmp_path / 'warm' / 'run.json').read_text())['init']
    assert init['path'] == str((source / CHECKPOINT_FILE).resolve()) and init['epoch'] == 1
    capsys.readouterr()
    assert main(['train', *common, '--algo', 'ddpg', '--run-dir', str(tmp_path / 'bad'),
                 '--init-from', str(source)]) == 2
    assert "algo='magcla'" in capsys.readouterr().err


def warm_worker(rank: int, port: int, out: str) -> None:
    """One of two gloo workers warm-starting from ``out``/source on recorded episodes."""
    import os

    import torch.distributed as dist

    os.environ.update(MASTER_ADDR='127.0.0.1', MASTER_PORT=str(port), WORLD_SIZE='2',
                      RANK=str(rank), LOCAL_RANK=str(rank))
    try:
        # 3 episodes the source normalized, 1 new one: rank 0's share holds none of the new.
        recorded = joined(toy_recorded(100, 3, 'a'), toy_recorded(200, 1, 'b'))
        result = train(toy_config(seed=4), pathlib.Path(out) / 'warm', progress_bar=False,
                       recorded=recorded, collect=False, init_from=pathlib.Path(out) / 'source',
                       stop_after_epoch=0)
        checkpoint.save_tensors(pathlib.Path(out) / f'rank{rank}.safetensors',
                                result.learner.state_dict())
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()


@pytest.mark.slow  # two training processes
def test_two_workers_warm_start_alike_and_normalize_each_new_episode_once(
        tmp_path: pathlib.Path) -> None:
    import torch.multiprocessing as mp

    from test_distributed import free_port

    train(toy_config(epochs=1), tmp_path / 'source', recorded=toy_recorded(100, 3, 'a'),
          collect=False, progress_bar=False)
    saved = learner_tensors(tmp_path / 'source')
    mp.spawn(warm_worker, args=(free_port(), str(tmp_path)), nprocs=2, join=True)
    a, b = (checkpoint.load_tensors(tmp_path / f'rank{r}.safetensors')[0] for r in (0, 1))
    assert sorted(a) == sorted(b)
    for name in a:
        assert torch.equal(a[name], b[name]), name
    assert float(a['obs_norm.count'][0]) == float(saved['learner.obs_norm.count'][0]) + 20
    assert torch.equal(a['critic_optim.1.exp_avg'], saved['learner.critic_optim.1.exp_avg'])


SUBNORMAL = 1e-39  # below float32's smallest normal (1.18e-38)


def subnormals_kept() -> bool:
    """Whether float32 arithmetic on this thread keeps a subnormal (IEEE) or flushes it."""
    return torch.tensor([SUBNORMAL]).mul(1.0).item() != 0.0


def test_denormals_are_flushed_inside_the_block_only() -> None:
    from magcla_ros.core.learning.torch_settings import denormals_flushed

    assert subnormals_kept()
    with denormals_flushed(False):
        assert subnormals_kept()
    with denormals_flushed(True):
        if subnormals_kept():
            pytest.skip('this CPU cannot flush subnormals (torch.set_flush_denormal)')
    assert subnormals_kept()
    with pytest.raises(RuntimeError), denormals_flushed(True):
        raise RuntimeError('an update that fails')
    assert subnormals_kept()  # restored on the way out, whatever happened


@pytest.mark.parametrize('flush', [True, False])
def test_only_the_update_flushes_denormals_never_acting_or_stepping(
        tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch, flush: bool) -> None:
    from magcla_ros.core.env import toy_task
    from magcla_ros.core.learning.learner import MultiAgentDDPG

    seen: dict[str, set[bool]] = {'update': set(), 'update_targets': set(), 'act': set(),
                                  'step': set()}

    def probing(owner: type, name: str, key: str) -> None:
        original = getattr(owner, name)

        def probe(*args: object, **kwargs: object) -> object:
            seen[key].add(subnormals_kept())
            return original(*args, **kwargs)
        monkeypatch.setattr(owner, name, probe)

    probing(MultiAgentDDPG, 'update', 'update')
    probing(MultiAgentDDPG, 'update_targets', 'update_targets')
    probing(MultiAgentDDPG, 'act', 'act')
    probing(toy_task.BatchedToyEnv, 'step', 'step')
    train(toy_config(epochs=1, flush_denormals=flush), tmp_path / 'run', progress_bar=False)
    assert seen == {'update': {not flush}, 'update_targets': {not flush}, 'act': {True},
                    'step': {True}}
    assert subnormals_kept()
