"""Which command of each agent a simulator step executes, and which agents are held open.

The simulator's rules for its agents, without the node around them (sim_node owns the topics,
the env and the stepping thread; this owns the agents' state, shared by the executor thread
that takes commands and the stepping thread that waits for them, under one condition):

- ``lockstep``: a step waits for every live agent's command for that tick, at most
  ``agent_timeout`` s; an agent that misses it is marked stale (its finger held open) and is
  not waited for until a command of it arrives again.
- ``realtime``: a step takes each agent's latest command; one older than ``agent_timeout``
  counts as missing, and a command answering a state more than ``agent_timeout`` older, from a
  future step, or older than the latest one is rejected.
- The first step, in both modes, waits for every agent (at most ``startup_timeout`` if > 0),
  saying who is missing every ``WAITING_LOG_PERIOD_S`` s.

A rejected command is counted and warned about (throttled), never executed.
"""
from __future__ import annotations

import dataclasses
import math
import threading
import time
from typing import Any, Callable, Mapping

import numpy as np

from magcla_ros.core.env.observation import split_tick
from magcla_ros.nodes.parameter_checks import MODES

WAITING_LOG_PERIOD_S = 5.0
"""How often the first step says which agents it is still waiting for."""
THROTTLE_S = 1.0
"""Rejected-command warnings: at most one per this many seconds and reason (call site)."""


@dataclasses.dataclass
class AgentLink:
    """What the simulator knows of one agent: its actuators and whether it answers."""

    name: str
    actuators: np.ndarray
    actuator_names: tuple[str, ...]
    alive: bool = True
    """True while the simulator waits for (or uses) its commands."""
    joined: bool = False
    reason: str = 'waiting for its first command'
    last_seen: float = 0.0
    timeouts: int = 0
    rejected: int = 0


@dataclasses.dataclass
class Command:
    """A valid command: actions of the agent's actuators, the tick it answers, when it came."""

    actions: np.ndarray
    tick: int
    received: float


class CommandGate:
    """The agents' commands for the simulator's steps (thread-safe under :attr:`cond`).

    Args:
        links: one :class:`AgentLink` per agent, by name.
        mode: ``'lockstep'`` or ``'realtime'``.
        agent_timeout: the lockstep wait per step / the realtime command age (s).
        period: the realtime step period (s): with ``agent_timeout`` it bounds how old a
            state an accepted command may answer.
        startup_timeout: the first step waits at most this long for every agent (0: forever).
        stopping: set when the node stops; every wait returns soon after.
        logger: ``info``/``warning(text, throttle_duration_sec=...)`` (an rclpy logger).
    """

    def __init__(self, links: Mapping[str, AgentLink], mode: str, agent_timeout: float,
                 period: float, startup_timeout: float, stopping: threading.Event,
                 logger: Any) -> None:
        if mode not in MODES:
            raise ValueError(f'mode must be one of {MODES}, got {mode!r}')
        self.links = dict(links)
        self.mode = mode
        self.agent_timeout = agent_timeout
        self.startup_timeout = startup_timeout
        # Realtime: a command answering a state more than agent_timeout older is not taken.
        self.max_lag_steps = max(1, int(np.ceil(agent_timeout / period)))
        self.stopping = stopping
        self.logger = logger
        self.cond = threading.Condition()
        """The one lock of the simulator's shared state (sim_node's pause, faults... too)."""
        self.waiting_tick: int | None = None
        """Lockstep: the tick whose commands are awaited (None between steps)."""
        self.current_tick = 0
        self.pending: dict[str, np.ndarray] = {}
        """Lockstep: the commands for ``waiting_tick`` so far."""
        self.latest: dict[str, Command] = {}
        """Realtime: each agent's newest accepted command."""
        self.first_step = True

    # ------------------------------------------------------------ executor thread

    def take(self, agent: str, actions: np.ndarray, tick: int, now: float) -> bool:
        """Take a valid command of ``agent`` answering ``tick``; True if the agent (re)joined.

        A (re)joined agent is waited for again from the next step on; a command that does not
        fit the step (lockstep: not the one executing; realtime: future, too old, reordered)
        is counted in ``rejected`` and warned about.
        """
        link = self.links[agent]
        with self.cond:
            link.last_seen = now
            rejoined = not link.alive
            changed = rejoined or not link.joined
            if changed:
                link.alive, link.joined, link.reason = True, True, 'ok'
                if rejoined:
                    self.logger.info(f'agent {agent} is back')
            if self.mode == 'lockstep':
                if tick == self.waiting_tick:
                    self.pending[agent] = actions
                    # Wake the stepping thread once per step, when nobody is missing.
                    if all(a in self.pending for a, other in self.links.items()
                           if other.alive):
                        self.cond.notify_all()
                elif not rejoined:
                    episode, step = split_tick(tick)
                    link.rejected += 1
                    self.logger.warning(
                        f'rejected command of {agent} for episode {episode} step {step}: '
                        f'not the step being executed', throttle_duration_sec=THROTTLE_S)
            elif tick > self.current_tick:
                link.rejected += 1
                self.logger.warning(f'rejected command of {agent} from a future step',
                                    throttle_duration_sec=THROTTLE_S)
            elif (tick < self.current_tick - self.max_lag_steps
                  or (agent in self.latest and tick < self.latest[agent].tick)):
                # An answer to an old state (a restarted agent answering the history it was
                # handed, or a reordered one) must not become the latest command.
                link.rejected += 1
                self.logger.warning(f'rejected command of {agent} from an old step',
                                    throttle_duration_sec=THROTTLE_S)
            else:
                self.latest[agent] = Command(actions, tick, now)
        return changed

    # ------------------------------------------------------------ stepping thread

    def open_step(self, tick: int, done: bool) -> list[str]:
        """Await commands for ``tick`` from now on (none if ``done``); the stale agents.

        Called before the step's state is published: an answer may come before the
        publishing returns.
        """
        with self.cond:
            self.waiting_tick = None if done else tick
            self.pending = {}
            self.current_tick = tick
            return sorted(a for a, link in self.links.items() if not link.alive)

    def gather_lockstep(self, tick: int) -> tuple[dict[str, np.ndarray], bool]:
        """Wait for every live agent's command for ``tick``, at most the timeout.

        Returns the commands and whether an agent was marked stale.
        """
        timeout, deadline = self.agent_timeout, time.monotonic() + self.agent_timeout
        changed = False
        with self.cond:
            if self.first_step:
                self.first_step = False
                self.wait_for_first_step(lambda: [a for a, link in self.links.items()
                                                  if link.alive and a not in self.pending])
                # Whoever is still missing had its startup_timeout: held open from now on.
                timeout, deadline = self.startup_timeout, time.monotonic()
            while not self.stopping.is_set():
                waiting = [a for a, link in self.links.items()
                           if link.alive and a not in self.pending]
                remaining = deadline - time.monotonic()
                if not waiting:
                    break
                if remaining <= 0:
                    for agent in waiting:
                        self.mark_stale(agent, tick, timeout)
                    changed = True
                    break
                self.cond.wait(remaining)
            commands = dict(self.pending)
            self.waiting_tick = None
        return commands, changed

    def select_realtime(self, tick: int, start: float
                        ) -> tuple[dict[str, np.ndarray], bool, bool]:
        """Each agent's latest command at ``start`` of step ``tick``, if fresh enough.

        Returns the commands, whether the step executes an answer to an older state (or an
        agent was marked stale), and whether an agent was marked stale.
        """
        commands: dict[str, np.ndarray] = {}
        late = changed = False
        with self.cond:
            self.current_tick = tick
            for agent, link in self.links.items():
                command = self.latest.get(agent)
                if command is not None and start - command.received <= self.agent_timeout:
                    commands[agent] = command.actions
                    # The answer to this step's state had not come by its deadline: the step
                    # executes the agent's answer to an older state.
                    late = late or command.tick < tick
                elif link.alive:
                    self.mark_stale(agent, tick, self.agent_timeout)
                    changed = True
        return commands, late or changed, changed

    def wait_for_first_step(self, missing: Callable[[], list[str]]) -> None:
        """(Lock held.) Wait until nobody is ``missing()``, at most ``startup_timeout`` if > 0.

        Says who is missing at once and every ``WAITING_LOG_PERIOD_S`` s after.
        """
        now = time.monotonic()
        deadline = now + self.startup_timeout if self.startup_timeout > 0 else math.inf
        next_log = now
        while not self.stopping.is_set():
            waiting = missing()
            now = time.monotonic()
            if not waiting or now >= deadline:
                return
            if now >= next_log:
                self.logger.info(f'waiting for agents: {", ".join(waiting)}')
                next_log = now + WAITING_LOG_PERIOD_S
            # Short waits: in realtime a command does not notify.
            self.cond.wait(min(deadline - now, next_log - now, 0.05))

    def wait_for_first_commands(self) -> None:
        """Realtime start: wait (see wait_for_first_step) until every agent has answered."""
        with self.cond:
            self.first_step = False
            self.wait_for_first_step(lambda: [a for a in self.links if a not in self.latest])
            # The first to answer waited for the last one to start: an answer to the state
            # being executed is fresh however long ago it came (the age is for dead agents).
            now = time.monotonic()
            for agent, command in self.latest.items():
                if command.tick == self.current_tick:
                    self.latest[agent] = dataclasses.replace(command, received=now)

    def mark_stale(self, agent: str, tick: int, timeout: float) -> None:
        """(Lock held.) The agent missed ``tick``: hold its finger open, stop waiting for it."""
        link = self.links[agent]
        episode, step = split_tick(tick)
        link.alive = False
        link.timeouts += 1
        link.reason = f'stale: no command for episode {episode} step {step} within {timeout} s'
        self.logger.warning(f'agent {agent} {link.reason}; its finger is held open')

    # ------------------------------------------------------------ reports

    def states(self, now: float) -> tuple[int, dict[str, tuple[bool, str]]]:
        """Return the current tick and, per agent, (OK, text) for ``/diagnostics``."""
        with self.cond:
            states = {}
            for agent, link in self.links.items():
                text = link.reason
                if link.alive and link.joined:
                    text = f'ok, last command {now - link.last_seen:.2f} s ago'
                states[agent] = (link.alive and link.joined, text)
            return self.current_tick, states

    def counts(self) -> dict[str, dict[str, int]]:
        """Per agent: steps it timed out (``timeouts``), commands rejected (``rejected``)."""
        with self.cond:
            return {'timeouts': {a: link.timeouts for a, link in self.links.items()},
                    'rejected_commands': {a: link.rejected for a, link in self.links.items()}}
