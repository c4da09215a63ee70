"""Two local workers (gloo) on the toy task: identical parameters, different episodes."""
import csv
import os
import pathlib
import socket
import subprocess
import sys

import pytest
import torch
import torch.multiprocessing as mp

from magcla_ros.core.files import checkpoint

TOY = {'task': 'toy', 'epochs': 2, 'cycles_per_epoch': 2, 'batches_per_cycle': 3,
       'episodes_per_cycle': 2, 'validate_every': 1, 'validation_trials': 3,
       'checkpoint_every': 1, 'threads': 1}


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(('127.0.0.1', 0))
        return sock.getsockname()[1]


def worker(rank: int, world_size: int, port: int, out: str) -> None:
    os.environ.update(MASTER_ADDR='127.0.0.1', MASTER_PORT=str(port),
                      WORLD_SIZE=str(world_size), RANK=str(rank), LOCAL_RANK=str(rank))
    import torch.distributed as dist

    from magcla_ros.core.learning.train_config import load_train_config
    from magcla_ros.core.training.loop import train

    try:
        result = train(load_train_config('smoke', TOY), pathlib.Path(out) / 'run',
                       progress_bar=False)
        checkpoint.save_tensors(pathlib.Path(out) / f'rank{rank}.safetensors',
                                result.learner.state_dict(),
                                {'updates': result.updates, 'env_steps': result.env_steps,
                                 'validation_success': result.validation_success})
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()


@pytest.mark.slow  # two training processes
def test_two_workers_keep_identical_parameters(tmp_path: pathlib.Path) -> None:
    mp.spawn(worker, args=(2, free_port(), str(tmp_path)), nprocs=2, join=True)
    (a, meta_a), (b, meta_b) = (checkpoint.load_tensors(tmp_path / f'rank{r}.safetensors')
                                for r in (0, 1))
    assert sorted(a) == sorted(b)
    for name in a:
        assert torch.equal(a[name], b[name]), name
    assert meta_a == meta_b
    assert meta_a['updates'] == 2 * 2 * 3
    assert meta_a['env_steps'] == 2 * 2 * 2 * 20 * 2   # epochs x cycles x episodes x T x workers

    # Training really happened, on different episodes per worker.
    assert a['actor_optim.0.step'].item() == 12
    chunks = [checkpoint.load_tensors(tmp_path / 'run' / 'replay' / f'rank{r}' /
                                      '000001.safetensors')[0] for r in (0, 1)]
    assert not torch.equal(chunks[0]['episodes.obs'], chunks[1]['episodes.obs'])

    # Rank 0 alone logs and checkpoints.
    with open(tmp_path / 'run' / 'progress.csv', newline='') as stream:
        rows = list(csv.DictReader(stream))
    assert [int(r['env_steps']) for r in rows] == [160, 320]
    ckpt = checkpoint.load_tensors(tmp_path / 'run' / 'checkpoint.safetensors')[0]
    assert torch.equal(ckpt['learner.actor.0.weight'], a['actor.0.weight'])


@pytest.mark.slow  # torchrun and two training processes
def test_torchrun_runs_the_trainer_module(tmp_path: pathlib.Path) -> None:
    command = [sys.executable, '-m', 'torch.distributed.run', '--nproc_per_node', '2',
               '--master_port', str(free_port()), '-m', 'magcla_ros.commands.train',
               '--task', 'toy', '--preset', 'smoke', '--threads', '1', '--no-progress',
               '--run-dir', str(tmp_path / 'run'), '--export', str(tmp_path / 'model')]
    result = subprocess.run(command, capture_output=True, text=True, timeout=240,
                            env={**os.environ, 'OMP_NUM_THREADS': '1'})
    assert result.returncode == 0, result.stdout + result.stderr
    manifest = (tmp_path / 'model' / 'manifest.json').read_text()
    assert '"workers": 2' in manifest
    assert (tmp_path / 'run' / 'replay' / 'rank1' / '000001.safetensors').exists()
