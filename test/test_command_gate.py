"""The simulator's rules for its agents' commands (nodes/command_gate.py), without a graph.

The graph tests (test_graph.py, test_campaign.py) show the rules end to end with real
processes; here each rule is one deterministic case, the edge cases included: the answer that
comes for another step, the dead agent that comes back, the reordered and the future command.
"""
from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
import pytest

pytest.importorskip('rclpy')

from magcla_ros.nodes.command_gate import AgentLink, CommandGate  # noqa: E402

TIMEOUT = 0.05
PERIOD = 0.01
NO_WAIT_TIMEOUT = 30.0
"""A timeout for checks that the gate did not wait: a wait for it shows however loaded the
machine (a check against 50 ms failed whenever the test thread was descheduled that long)."""


class Log:
    """Collects what the gate says, as an rclpy logger would print it."""

    def __init__(self) -> None:
        self.lines: list[tuple[str, str]] = []

    def info(self, text: str, **_: Any) -> None:
        self.lines.append(('info', text))

    def warning(self, text: str, **_: Any) -> None:
        self.lines.append(('warning', text))

    def said(self, part: str) -> bool:
        return any(part in text for _, text in self.lines)


def make_gate(mode: str, agents: tuple[str, ...] = ('thumb', 'index'),
              startup_timeout: float = 0.0, timeout: float = TIMEOUT
              ) -> tuple[CommandGate, Log]:
    links = {a: AgentLink(a, np.array([i]), (f'J{i}',)) for i, a in enumerate(agents)}
    log = Log()
    return CommandGate(links, mode, timeout, PERIOD, startup_timeout, threading.Event(),
                       log), log


def action(value: float) -> np.ndarray:
    return np.array([value], dtype=np.float32)


def join_all(gate: CommandGate, tick: int) -> None:
    """Every agent answers ``tick`` (lockstep: the first step then passes at once)."""
    for agent in gate.links:
        gate.take(agent, action(0.0), tick, time.monotonic())


def test_lockstep_step_passes_as_soon_as_every_agent_answered() -> None:
    gate, _ = make_gate('lockstep', timeout=NO_WAIT_TIMEOUT)
    gate.open_step(7, done=False)
    assert gate.take('thumb', action(0.1), 7, time.monotonic())  # joined: True once
    assert not gate.take('thumb', action(0.2), 7, time.monotonic())
    gate.take('index', action(0.3), 7, time.monotonic())
    started = time.monotonic()
    commands, changed = gate.gather_lockstep(7)
    assert time.monotonic() - started < NO_WAIT_TIMEOUT and not changed
    assert commands['thumb'][0] == np.float32(0.2) and commands['index'][0] == np.float32(0.3)
    assert gate.waiting_tick is None


def test_lockstep_missing_agent_is_marked_stale_once_then_rejoins() -> None:
    gate, log = make_gate('lockstep')
    gate.open_step(1, done=False)
    join_all(gate, 1)
    gate.gather_lockstep(1)
    gate.open_step(2, done=False)
    gate.take('index', action(0.5), 2, time.monotonic())
    commands, changed = gate.gather_lockstep(2)
    assert changed and list(commands) == ['index']
    thumb = gate.links['thumb']
    assert not thumb.alive and thumb.timeouts == 1
    assert thumb.reason == f'stale: no command for episode 0 step 2 within {TIMEOUT} s'
    assert log.said('agent thumb stale')
    # Not waited for any more: the next step passes with the live agent alone (a wait for it
    # would now take NO_WAIT_TIMEOUT).
    gate.agent_timeout = NO_WAIT_TIMEOUT
    gate.open_step(3, done=False)
    gate.take('index', action(0.5), 3, time.monotonic())
    started = time.monotonic()
    commands, changed = gate.gather_lockstep(3)
    assert time.monotonic() - started < NO_WAIT_TIMEOUT and not changed and thumb.timeouts == 1
    # A command again (even one answering an old step) brings it back, not rejected.
    assert gate.take('thumb', action(0.1), 2, time.monotonic())
    assert thumb.alive and thumb.rejected == 0 and log.said('agent thumb is back')
    tick, states = gate.states(time.monotonic())
    assert tick == 3 and states['thumb'][0] and states['thumb'][1].startswith('ok, last')


def test_lockstep_answer_for_another_step_is_rejected_not_executed() -> None:
    gate, log = make_gate('lockstep')
    gate.open_step(101, done=False)  # episode 1 step 0
    join_all(gate, 101)
    gate.gather_lockstep(101)
    gate.open_step(102, done=False)
    gate.take('thumb', action(0.9), 101, time.monotonic())  # the step before
    gate.take('index', action(0.0), 102, time.monotonic())
    commands, _ = gate.gather_lockstep(102)
    assert 'thumb' not in commands and gate.links['thumb'].rejected == 1
    assert log.said('rejected command of thumb for episode 1 step 0: not the step being')
    assert gate.counts()['rejected_commands'] == {'thumb': 1, 'index': 0}
    assert gate.counts()['timeouts'] == {'thumb': 1, 'index': 0}


def test_first_step_waits_for_every_agent_then_at_most_the_startup_timeout() -> None:
    gate, log = make_gate('lockstep', startup_timeout=0.2)
    gate.open_step(0, done=False)
    gate.take('index', action(0.0), 0, time.monotonic())
    started = time.monotonic()
    commands, changed = gate.gather_lockstep(0)
    waited = time.monotonic() - started
    assert 0.2 <= waited < 2.0, waited
    assert changed and list(commands) == ['index'] and log.said('waiting for agents: thumb')
    assert gate.links['thumb'].reason.endswith('within 0.2 s')


def test_realtime_takes_the_latest_fresh_command_and_rejects_the_rest() -> None:
    gate, log = make_gate('realtime')
    gate.open_step(10, done=False)
    join_all(gate, 10)
    gate.wait_for_first_commands()
    assert not gate.first_step
    gate.open_step(11, done=False)
    gate.take('thumb', action(0.4), 11, time.monotonic())
    gate.take('thumb', action(0.8), 12, time.monotonic())  # a future step
    gate.take('thumb', action(0.7), 10, time.monotonic())  # older than its latest
    commands, late, changed = gate.select_realtime(11, time.monotonic())
    assert commands['thumb'][0] == np.float32(0.4) and gate.links['thumb'].rejected == 2
    assert log.said('from a future step') and log.said('from an old step')
    # The index still answers step 10 at step 11: executed, but counted as late.
    assert commands['index'][0] == np.float32(0.0) and late and not changed


def test_realtime_answer_older_than_the_timeout_is_refused_and_stale_agent_held_open() -> None:
    gate, _ = make_gate('realtime')
    lag = gate.max_lag_steps
    assert lag == int(np.ceil(TIMEOUT / PERIOD))
    gate.open_step(100, done=False)
    join_all(gate, 100)
    gate.wait_for_first_commands()
    gate.open_step(100 + lag + 1, done=False)
    gate.take('index', action(0.2), 100 + lag + 1, time.monotonic())
    gate.take('thumb', action(0.3), 100, time.monotonic())  # answers a state too old
    assert gate.links['thumb'].rejected == 1
    commands, late, changed = gate.select_realtime(100 + lag + 1,
                                                   time.monotonic() + 2 * TIMEOUT)
    # Both commands are now older than the timeout at the step's start: both held open.
    assert commands == {} and late and changed
    assert not gate.links['thumb'].alive and not gate.links['index'].alive


def test_unknown_mode_is_refused() -> None:
    with pytest.raises(ValueError, match='mode must be one of'):
        make_gate('fast')
