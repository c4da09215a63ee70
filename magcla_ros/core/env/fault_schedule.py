"""Fault schedules: which fingers are disabled from which episode step on (``30:thumb``).

The text form is what ``magcla launch --fault-schedule``, ``fault_node``'s ``schedule``
parameter and the latched ``/faults/active`` state carry; the tuple form is what the simulator
applies per step. Pure functions, no ROS: the graph and the command line share them.
"""
from __future__ import annotations

from typing import Iterable

from magcla_ros.core.env.hand import HandPartition, NO_FAULT
from magcla_ros.core.env.tasks import EPISODE_STEPS

FaultSchedule = tuple[tuple[int, frozenset[str]], ...]
"""(episode step, fault set) entries sorted by step: from that step on, that set is disabled."""


def parse_fault_schedule(entries: Iterable[str], partition: HandPartition) -> FaultSchedule:
    """Parse ``['30:thumb', '60:none']`` (or one string ``'30:thumb;60:none'``).

    Each entry ``STEP:FAULTS`` disables ``FAULTS`` (a finger, a comma list, or ``none``) from
    episode step ``STEP`` on, in every episode; before the first entry nothing is scheduled.
    Raises ``ValueError`` naming the bad entry.
    """
    if isinstance(entries, str):
        entries = entries.split(';')
    schedule: dict[int, frozenset[str]] = {}
    for entry in entries:
        entry = entry.strip()
        if not entry:
            continue
        step_text, sep, spec = entry.partition(':')
        try:
            step = int(step_text)
        except ValueError:
            step = -1
        if not sep or not 0 <= step <= EPISODE_STEPS:
            raise ValueError(
                f'fault schedule entry {entry!r}: expected STEP:FAULTS with STEP in '
                f'0..{EPISODE_STEPS}, e.g. 30:thumb or 60:none')
        schedule[step] = partition.parse_faults(spec)
    return tuple(sorted(schedule.items()))


def format_fault_schedule(schedule: FaultSchedule) -> str:
    """``'30:thumb;60:none'``: the inverse of :func:`parse_fault_schedule`."""
    return ';'.join(f'{step}:{format_faults(faults)}' for step, faults in schedule)


def format_faults(faults: Iterable[str], partition: HandPartition | None = None) -> str:
    """``'thumb,index'`` in partition order (alphabetical without one) or ``'none'``."""
    faults = set(faults)
    if not faults:
        return NO_FAULT
    order = list(partition.agents) if partition is not None else sorted(faults)
    return ','.join(a for a in order if a in faults)


def scheduled_faults(schedule: FaultSchedule, step: int) -> frozenset[str]:
    """Return the fault set the schedule asks for at episode step ``step``."""
    active: frozenset[str] = frozenset()
    for start, faults in schedule:
        if start > step:
            break
        active = faults
    return active
