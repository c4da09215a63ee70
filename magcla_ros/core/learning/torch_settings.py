"""How torch computes on this machine: the update's precision, its threads, subnormal floats.

'auto' precision asks the hardware: bf16 on CPUs with AMX tiles and on GPUs that support bf16,
fp32 elsewhere. How the learner then uses bf16 (hidden layers only, fp32 master weights) is
described in :mod:`magcla_ros.core.learning.learner`.
"""
from __future__ import annotations

import contextlib
import functools
import pathlib
from typing import Iterator

import torch

from magcla_ros.core.files.config import ConfigError
from magcla_ros.core.learning.train_config import TrainConfig


@functools.lru_cache(maxsize=1)
def _cpuinfo() -> str:
    """Return ``/proc/cpuinfo`` ('' where there is none)."""
    try:
        return pathlib.Path('/proc/cpuinfo').read_text()
    except OSError:
        return ''


@functools.lru_cache(maxsize=1)
def cpu_has_amx() -> bool:
    """Whether this CPU has AMX bf16 tiles (torch's capability or ``/proc/cpuinfo`` flags)."""
    if 'AMX' in str(torch.backends.cpu.get_cpu_capability()).upper():
        return True
    return 'amx_bf16' in _cpuinfo()


def resolve_precision(precision: str, device: torch.device | str) -> torch.dtype | None:
    """Autocast dtype for ``precision`` on ``device``: bf16, or None for plain fp32.

    'auto' picks bf16 on CPUs with AMX (measured 7-10x fp32 for the batched matmuls here) and
    on GPUs that support bf16, fp32 elsewhere.
    """
    device = torch.device(device)
    if precision == 'fp32':
        return None
    if precision == 'bf16':
        return torch.bfloat16
    if precision != 'auto':
        raise ConfigError(f"precision: {precision!r} is not one of ['fp32', 'bf16', 'auto']")
    if device.type == 'cuda':
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else None
    return torch.bfloat16 if cpu_has_amx() else None


def precision_name(amp_dtype: torch.dtype | None) -> str:
    """'bf16' or 'fp32': what :func:`resolve_precision`'s result computes the updates in."""
    if amp_dtype is None:
        return 'fp32'
    return 'bf16' if amp_dtype == torch.bfloat16 else str(amp_dtype).removeprefix('torch.')


def cpu_model() -> str:
    """Return the CPU's model name with its family and model numbers (``/proc/cpuinfo``).

    A virtual machine often names its CPU only 'AMD EPYC': the numbers tell its generations
    apart (family 23 model 1 is Zen 1, whose AVX2 units are half as wide as later ones'), which
    a run's pace in sessions.csv depends on. Without ``/proc/cpuinfo``: ``platform.processor()``.
    """
    import platform

    fields: dict[str, str] = {}
    for line in _cpuinfo().splitlines():
        if not line.strip():
            break  # the first processor's block is enough
        key, _, value = line.partition(':')
        fields.setdefault(key.strip(), value.strip())
    name = fields.get('model name')
    if name is None:
        return platform.processor() or platform.machine()
    numbers = ', '.join(f'{key} {fields[key]}' for key in ('cpu family', 'model')
                        if fields.get(key))
    return f'{name} ({numbers})' if numbers else name


def configure_torch(config: TrainConfig) -> None:
    """Apply process-wide torch settings of ``config`` (intra-op threads)."""
    if config.threads is not None:
        torch.set_num_threads(config.threads)
    if config.flush_denormals and torch.get_num_threads() > 1:
        # The intra-op threads keep the floating-point mode of the thread that creates them:
        # create them now, in flush mode (they only ever run torch kernels, never MuJoCo).
        with denormals_flushed(True):
            torch.ones(1 << 20).mul_(2.0).sum()


@contextlib.contextmanager
def denormals_flushed(enabled: bool) -> Iterator[None]:
    """Treat subnormal floats as zero on this thread (x86 FTZ/DAZ) inside the block.

    Only around the learner's update: MuJoCo stepping keeps IEEE semantics (the graph, the
    evaluator and the trainer's episodes must stay bit for bit the same), and so does acting
    on one thread; on several, torch's intra-op threads flush throughout (configure_torch).
    """
    if not enabled or not torch.set_flush_denormal(True):  # False: not supported here
        yield
        return
    try:
        yield
    finally:
        torch.set_flush_denormal(False)
