"""The training workers (torch.distributed) and the pinning of CPU threads.

Several workers (``torchrun --nproc_per_node N -m magcla_ros.commands.train ...``, or
``magcla train`` under torchrun) each collect their own episodes with their own seeds and keep
their own replay buffer, as baselines' MPI workers; gradients are averaged and normalizer sums
added with ``torch.distributed.all_reduce`` (gloo on CPU, nccl on CUDA), so every worker holds
the same parameters. Rank 0 logs, checkpoints and exports.
"""
from __future__ import annotations

import contextlib
import dataclasses
import os
import pathlib
from typing import Callable, Iterator, Sequence

import torch

from magcla_ros.core.learning.torch_settings import configure_torch
from magcla_ros.core.learning.train_config import TrainConfig

AllReduce = Callable[[torch.Tensor], None]


@dataclasses.dataclass
class Workers:
    """This process's place among the training workers."""

    rank: int = 0
    world_size: int = 1
    device: torch.device = dataclasses.field(default_factory=lambda: torch.device('cpu'))

    @property
    def distributed(self) -> bool:
        """Whether there is more than one worker."""
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """Rank 0 logs, checkpoints and exports."""
        return self.rank == 0

    def all_reduce(self, tensor: torch.Tensor) -> None:
        """Sum ``tensor`` in place over all workers (the learner's hook; it divides itself)."""
        if not self.distributed:
            return
        import torch.distributed as dist

        if tensor.device == self.device:
            dist.all_reduce(tensor)
            return
        # nccl only reduces device tensors: round-trip through the device.
        on_device = tensor.to(self.device)
        dist.all_reduce(on_device)
        tensor.copy_(on_device.to(tensor.device))

    def sum(self, values: Sequence[float]) -> list[float]:
        """Sum a few numbers over all workers (float64)."""
        tensor = torch.tensor(list(values), dtype=torch.float64)
        self.all_reduce(tensor)
        return tensor.tolist()

    def barrier(self) -> None:
        """Wait for every worker."""
        if self.distributed:
            import torch.distributed as dist

            dist.barrier()

    def broadcast_state(self, state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Rank 0's tensors, on every worker."""
        if not self.distributed:
            return state
        import torch.distributed as dist

        out = {}
        for name in sorted(state):
            tensor = state[name].to(self.device).contiguous()
            dist.broadcast(tensor, 0)
            out[name] = tensor.cpu()
        return out


def init_workers(device: str) -> Workers:
    """Join the torchrun process group if ``WORLD_SIZE`` > 1 (gloo on CPU, nccl on CUDA)."""
    world_size = int(os.environ.get('WORLD_SIZE', '1'))
    torch_device = torch.device(device)
    if world_size <= 1:
        return Workers(0, 1, torch_device)
    import torch.distributed as dist

    if torch_device.type == 'cuda':
        local_rank = int(os.environ.get('LOCAL_RANK', '0'))
        torch_device = torch.device('cuda', local_rank)
        torch.cuda.set_device(torch_device)
    if not dist.is_initialized():
        dist.init_process_group('nccl' if torch_device.type == 'cuda' else 'gloo')
    return Workers(dist.get_rank(), dist.get_world_size(), torch_device)


def start_workers(config: TrainConfig) -> Workers:
    """Join the workers, then fix the CPU threads as ``config`` says (same for every run)."""
    workers = init_workers(config.device)
    fix_cpu_thread_count()
    configure_torch(config)
    return workers


def fix_cpu_thread_count() -> None:
    """Keep MKL from choosing its thread count per call (``MKL_DYNAMIC``), for repeatability.

    With dynamic threading on (MKL's default) a busy machine makes MKL split a matmul over
    fewer threads, which changes the summation order, so two runs with the same seed drift
    apart in the last bits (observed on the 2-core machine while others were busy). The
    environment variable only works before MKL starts, so it is also switched off through
    MKL's C API in the MKL that torch links.
    """
    os.environ.setdefault('MKL_DYNAMIC', 'FALSE')  # for child processes
    try:
        import ctypes

        library = pathlib.Path(torch.__file__).parent / 'lib' / 'libtorch_cpu.so'
        if torch.backends.mkl.is_available() and library.exists():
            ctypes.CDLL(str(library)).MKL_Set_Dynamic(ctypes.c_int(0))
    except (OSError, AttributeError):
        pass  # another build of torch: nothing to switch off, or nothing we can reach


@contextlib.contextmanager
def single_torch_thread() -> Iterator[None]:
    """Run torch on one intra-op thread inside the block (restored afterwards).

    Acting on a handful of envs gains nothing from threads, and torch's OpenMP threads spin
    against the env stepping threads for the same cores: on the 2-core machine one act()
    took 45 ms with 2 threads and 1 ms with 1.
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)
