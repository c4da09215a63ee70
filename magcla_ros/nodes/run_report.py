"""What a simulator run did: one record per episode, then a summary (JSON lines).

sim_node's ``results_path`` gets one JSON object per episode (seed, success, steps, faults,
stale agents, the SHA-256 of the executed actions, the final achieved goal) and, at the end of
the run, ``{"summary": ...}``: success rate, steps per second (timed from the first executed
step: start-up waits are not stepping), the agents' timeouts and rejected commands and, in
realtime, the period percentiles and the late steps and commands with their monotonic times
(to set beside the machine's own stalls, bench/stall_probe.py, same clock).
"""
from __future__ import annotations

import json
import pathlib
import time
from typing import Any, Mapping

import numpy as np

MAX_TIMES = 1000
"""At most this many late step / late command times are kept in a summary."""


class RunReport:
    """Counts a run's episodes and steps and writes them to ``results_path`` (if set).

    Args:
        results_path: the JSON-lines file to append to (None: nothing written).
        late_threshold: realtime: a step starting later than this after its deadline is late.
    """

    def __init__(self, results_path: pathlib.Path | None, late_threshold: float) -> None:
        self.results_path = results_path
        self.late_threshold = late_threshold
        self.results: list[dict[str, Any]] = []
        self.step_starts: list[float] = []
        self.late_steps = 0
        self.late_step_times: list[tuple[float, float, float]] = []
        """(start, how late, when the step was ready to wait, relative to its deadline)."""
        self.late_commands = 0
        """Steps executing an agent's answer to an older state (or none)."""
        self.late_command_times: list[float] = []
        self.started = time.monotonic()
        self.timing_start: float | None = None
        self.timed_steps = 0

    def step_executed(self) -> None:
        """Count an executed step (the first one starts the clock of ``steps_per_s``)."""
        if self.timing_start is None:
            self.timing_start = time.monotonic()
        else:
            self.timed_steps += 1

    def realtime_step(self, start: float, deadline: float, ready: float) -> None:
        """Realtime: a step started at ``start`` for ``deadline``, ready to wait at ``ready``.

        Ready after the deadline: the simulator's own work overran; before: it woke late.
        """
        if start - deadline > self.late_threshold:
            self.late_steps += 1
            self.late_step_times.append((start, start - deadline, ready - deadline))
        self.step_starts.append(start)

    def late_command(self, start: float) -> None:
        """Realtime: the step started at ``start`` executed an old answer (or none)."""
        self.late_commands += 1
        self.late_command_times.append(start)

    def episode(self, result: dict[str, Any]) -> None:
        """Keep and write one episode's record."""
        self.results.append(result)
        self.append(result)

    def summary(self, mode: str, agent_counts: Mapping[str, Any]) -> dict[str, Any]:
        """Write and return the summary of the run (``agent_counts``: CommandGate.counts())."""
        now = time.monotonic()
        wall = now - self.started
        stepping = now - self.timing_start if self.timing_start is not None else 0.0
        steps = sum(r['steps'] for r in self.results)
        successes = sum(r['success'] for r in self.results)
        summary: dict[str, Any] = {
            'episodes': len(self.results), 'successes': successes,
            'success_rate': successes / len(self.results) if self.results else 0.0,
            'steps': steps, 'wall_s': wall,
            'steps_per_s': self.timed_steps / stepping if stepping > 0 else 0.0,
            'mode': mode, **agent_counts,
        }
        if mode == 'realtime' and len(self.step_starts) > 1:
            periods = np.diff(np.asarray(self.step_starts)) * 1e3
            summary.update(period_ms_p50=float(np.percentile(periods, 50)),
                           period_ms_p99=float(np.percentile(periods, 99)),
                           period_ms_max=float(periods.max()), late_steps=self.late_steps,
                           late_threshold_ms=self.late_threshold * 1e3,
                           late_commands=self.late_commands,
                           stepping_window=[self.step_starts[0], self.step_starts[-1]],
                           late_step_times=self.late_step_times[:MAX_TIMES],
                           late_command_times=self.late_command_times[:MAX_TIMES])
        self.append({'summary': summary})
        return summary

    def append(self, record: dict[str, Any]) -> None:
        """Append one JSON line to ``results_path`` (if set)."""
        if self.results_path is None:
            return
        self.results_path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.results_path, 'a') as stream:
            stream.write(json.dumps(record) + '\n')
