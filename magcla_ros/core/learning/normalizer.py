"""Running mean / std normalizers of observations and goals, as OpenAI baselines' HER.

Raw values are clipped to ``+-clip_obs`` (200), the statistics are running sums
(``sum``, ``sumsq``, ``count``) over everything seen so far, ``std = sqrt(max(eps**2, var))``
with ``eps = 0.01``, and normalized values are clipped to ``+-clip_range`` (5). In distributed
training the new sums of every worker are added up with an ``all_reduce`` hook before they
enter the totals, so all workers hold identical statistics.
"""
from __future__ import annotations

from typing import Callable

import numpy as np
import torch

AllReduce = Callable[[torch.Tensor], None]
"""Sums a tensor in place across workers (for example ``torch.distributed.all_reduce``)."""


class Normalizer:
    """Running mean / std of a ``size``-vector, kept as float64 sums on ``device``.

    Attributes:
        mean, std: (size,) float32 tensors used by :meth:`normalize`.
        sum, sumsq, count: float64 running totals.
    """

    def __init__(self, size: int, eps: float = 0.01, clip_range: float = 5.0,
                 clip_obs: float = 200.0, device: torch.device | str = 'cpu'):
        self.size = size
        self.eps = eps
        self.clip_range = clip_range
        self.clip_obs = clip_obs
        self.device = torch.device(device)
        self.sum = torch.zeros(size, dtype=torch.float64, device=self.device)
        self.sumsq = torch.zeros(size, dtype=torch.float64, device=self.device)
        self.count = torch.zeros(1, dtype=torch.float64, device=self.device)
        self.mean = torch.zeros(size, dtype=torch.float32, device=self.device)
        self.std = torch.ones(size, dtype=torch.float32, device=self.device)

    def update(self, values: np.ndarray | torch.Tensor,
               all_reduce: AllReduce | None = None) -> None:
        """Add ``values`` (..., size) to the statistics (summed over workers if given a hook)."""
        x = torch.as_tensor(values, device=self.device).reshape(-1, self.size).double()
        x = x.clamp(-self.clip_obs, self.clip_obs)
        # One tensor for all three sums, so one all_reduce call per update.
        local = torch.cat([x.sum(0), x.pow(2).sum(0),
                           torch.tensor([x.shape[0]], dtype=torch.float64, device=self.device)])
        if all_reduce is not None:
            all_reduce(local)
        self.sum += local[:self.size]
        self.sumsq += local[self.size:2 * self.size]
        self.count += local[2 * self.size:]
        self.recompute_stats()

    def recompute_stats(self) -> None:
        """Recompute ``mean`` and ``std`` from the running sums."""
        count = self.count.clamp(min=1.0)
        mean = self.sum / count
        var = self.sumsq / count - mean.pow(2)
        self.mean = mean.float()
        self.std = var.clamp(min=self.eps ** 2).sqrt().float()

    def normalize(self, values: torch.Tensor) -> torch.Tensor:
        """Return ``clip((clip(values, +-clip_obs) - mean) / std, +-clip_range)`` (float32)."""
        values = values.float().clamp(-self.clip_obs, self.clip_obs)
        return ((values - self.mean) / self.std).clamp(-self.clip_range, self.clip_range)

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Return the running sums (mean and std follow from them)."""
        return {'sum': self.sum.clone(), 'sumsq': self.sumsq.clone(), 'count': self.count.clone()}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Restore the running sums and recompute mean and std."""
        for key in ('sum', 'sumsq', 'count'):
            value = state[key].to(device=self.device, dtype=torch.float64)
            if value.shape != getattr(self, key).shape:
                raise ValueError(f'normalizer {key}: expected shape '
                                 f'{tuple(getattr(self, key).shape)}, got {tuple(value.shape)}')
            setattr(self, key, value.clone())
        self.recompute_stats()
