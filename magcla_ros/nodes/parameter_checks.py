"""The ranges of the simulator's and the agents' numeric parameters, without rclpy.

One set of rules for two callers: each node checks the values it declared (a node started by
hand with ``-p seed:=-1`` exits 2 with one line), and ``magcla launch`` checks the values it
is about to pass, before any process starts. Without the launcher's check, a bad ``--seed``,
``--episodes``, ``--noise`` or ``--agent-timeout`` started the whole graph: the node it
reached exited 2 and the others (the simulator waiting for six agents, or the agents for a
simulator) waited on, a graph with nothing to step.
"""
from __future__ import annotations

from typing import Any, Mapping

MODES = ('lockstep', 'realtime')
"""sim_node's ``mode``: wait for every agent each step, or step on a clock."""


def check_sim_parameters(parameters: Mapping[str, Any]) -> None:
    """Raise ValueError naming the first sim_node parameter out of its range.

    Only the keys present are checked (a launcher's partial set; the node passes all of its).
    """
    mode = parameters.get('mode')
    if mode is not None and mode not in MODES:
        raise ValueError(f'mode must be one of {MODES}, got {mode!r}')
    for key in ('period', 'agent_timeout'):
        if key in parameters and not float(parameters[key]) > 0:
            raise ValueError(f'{key} must be positive, got {parameters[key]}')
    for key in ('seed', 'episodes', 'markers_every', 'recorder_lag_steps'):
        if key in parameters and int(parameters[key]) < 0:
            raise ValueError(f'{key} must not be negative, got {parameters[key]}')
    for key in ('late_threshold', 'recorder_timeout', 'discovery_wait'):
        if key in parameters and not float(parameters[key]) >= 0:
            raise ValueError(f'{key} must not be negative, got {parameters[key]}')
    if 'startup_timeout' in parameters and float(parameters['startup_timeout']) < 0:
        raise ValueError(f'startup_timeout must be 0 (wait for every agent) or positive, '
                         f'got {parameters["startup_timeout"]}')


def check_agent_parameters(parameters: Mapping[str, Any]) -> None:
    """Raise ValueError naming the first agent_node parameter out of its range (keys present)."""
    for key in ('noise', 'discovery_wait'):
        if key in parameters and not float(parameters[key]) >= 0:
            raise ValueError(f'{key} must not be negative, got {parameters[key]}')
