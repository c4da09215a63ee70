"""Plots and a text summary of a recorded bag, in the spirit of the paper's Fig. 7.

Per episode one PNG: the object position x, y, z (goal dashed), its rotation about the world Z
axis (yaw of the recorded quaternion, unwrapped; goal dashed) with the steps where the goal was
reached marked, the yaw speed (finite difference of the unwrapped yaw over the 0.04 s step),
and one panel per agent with its commands (``/agents/<agent>/command``: what the actor asked
for) and, dashed, what the hand executed (``/agents/<finger>/effective``), and last which
agents' links touch the object in each recorded state (the contacts MuJoCo finds there,
``PosedHand``). Faults (from ``/episode/status``) shade every
panel. ``<bag>_report.md`` summarizes the bag and every episode.
Only whole episodes are plotted; skipped ones are listed with their reason.
"""
from __future__ import annotations

import os
import pathlib
from typing import Sequence, TYPE_CHECKING

import numpy as np

from magcla_ros.bag.episodes import read_bag, STATE_STEPS
from magcla_ros.bag.records import BagReport, EpisodeRecord
from magcla_ros.core.env.hand import NO_FAULT
from magcla_ros.core.env.tasks import CONTROL_DT
from magcla_ros.core.evaluation.motion import contact_panel, yaw_degrees, yaw_speed

if TYPE_CHECKING:
    from magcla_ros.core.env.posed_hand import PosedHand

FAULT_COLOR = '#d62728'
SUCCESS_COLOR = '#2ca02c'


def rotation_error_degrees(achieved: np.ndarray, desired: np.ndarray) -> float:
    """Angle (degrees) between the achieved and desired orientation (the task's distance)."""
    from magcla_ros.core.env.hand_env import goal_distance

    return float(np.degrees(goal_distance(achieved, desired)))


def fault_text(record: EpisodeRecord) -> str:
    """``'thumb at steps 30-100'`` (``'none'`` without faults)."""
    runs = record.fault_intervals()
    if not runs:
        return NO_FAULT
    return '; '.join(f'{faults} at steps {first}-{last}' if first != last
                     else f'{faults} at step {first}' for first, last, faults in runs)


def stale_text(record: EpisodeRecord) -> str:
    """Agents held open for not answering in time, with their first step; ``'none'``."""
    first: dict[str, int] = {}
    for step, agents in sorted(record.stale_agents.items()):
        for agent in agents.split(','):
            if agent and agent != NO_FAULT:
                first.setdefault(agent, step)
    return ', '.join(f'{a} from step {s}' for a, s in first.items()) or NO_FAULT


def plot_episode(record: EpisodeRecord, path: pathlib.Path, partition: object,
                 hand: PosedHand | None = None) -> pathlib.Path:
    """Write one episode's figure to ``path`` (PNG); with ``hand``, who touches the object."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    if record.obs is None or record.goal is None or record.actions is None:
        raise ValueError(f'{record.label} is not a whole episode: {record.skipped}')
    time_s = np.arange(STATE_STEPS) * CONTROL_DT
    # Partition order (wrist, thumb, ...), then any other commanding agent ('all').
    agents = [a for a in partition.agents if a in record.commands or not record.commands]
    agents += [a for a in record.commands if a not in agents]
    rows = 3 + len(agents) + (hand is not None)
    figure, axes = plt.subplots(rows, 1, figsize=(9, 2.0 * rows), sharex=True)
    position = record.obs[:, 54:57]
    for k, (axis_name, color) in enumerate(zip('xyz', ('C0', 'C1', 'C2'))):
        axes[0].plot(time_s, position[:, k], color=color, label=axis_name)
        axes[0].axhline(record.goal[k], color=color, linestyle='--', linewidth=0.8)
    axes[0].set_ylabel('object position (m)')
    axes[0].legend(loc='upper right', ncol=3, fontsize=8)
    yaw = yaw_degrees(record.obs[:, 57:61])
    goal_yaw = yaw_degrees(record.goal[None, 3:7])[0]
    # Show the goal's yaw on the same branch as the object's final yaw.
    goal_yaw += 360.0 * round((yaw[-1] - goal_yaw) / 360.0)
    axes[1].plot(time_s, yaw, color='C4', label='object')
    axes[1].axhline(goal_yaw, color='C4', linestyle='--', linewidth=0.8, label='goal')
    reached = [s for s, ok in record.successes.items() if ok and s < STATE_STEPS]
    if reached:
        axes[1].plot(time_s[reached], yaw[reached], 'o', color=SUCCESS_COLOR, markersize=3,
                     label='goal reached')
    axes[1].set_ylabel('rotation about Z (deg)')
    axes[1].legend(loc='upper right', ncol=3, fontsize=8)
    axes[2].plot(time_s, yaw_speed(yaw), color='C5')
    axes[2].set_ylabel('Z speed (deg/s)')
    for row, agent in enumerate(agents, start=3):
        axis = axes[row]
        if agent in record.commands:
            names, values = record.commands[agent]
            for k, name in enumerate(names):
                axis.plot(time_s[:-1], values[:, k], color=f'C{k}', linewidth=1.0, label=name)
        if agent in getattr(partition, 'agent_actuators', {}):
            executed = record.actions[:, partition.actuators_of(agent)]
            for k in range(executed.shape[1]):
                axis.plot(time_s[:-1], executed[:, k], color=f'C{k}', linewidth=0.8,
                          linestyle='--')
        axis.set_ylim(-1.1, 1.1)
        axis.set_ylabel(f'{agent}\ncommand')
        if agent in record.commands:
            axis.legend(loc='upper right', ncol=5, fontsize=6)
    if hand is not None:
        touching = []
        for observation in record.obs:
            hand.pose_observation(observation)
            touching.append(hand.object_contacts())
        contact_panel(axes[-1], time_s, touching, hand.agents, 'C0')
    for first, last, faults in record.fault_intervals():
        for axis in axes:
            axis.axvspan(first * CONTROL_DT, (last + 1) * CONTROL_DT, color=FAULT_COLOR,
                         alpha=0.12, linewidth=0)
        axes[0].text(first * CONTROL_DT, axes[0].get_ylim()[1], f' fault: {faults}',
                     color=FAULT_COLOR, fontsize=8, va='top')
    axes[-1].set_xlabel('time (s)')
    outcome = 'success' if record.success else 'failure'
    figure.suptitle(f'{pathlib.Path(record.bag).name}: {record.label}, seed {record.seed}, '
                    f'{outcome}; faults {fault_text(record)}', fontsize=9)
    figure.tight_layout()
    figure.savefig(path, dpi=80)
    plt.close(figure)
    return path


def summary_markdown(report: BagReport, images: dict[str, str]) -> str:
    """Return the bag's markdown summary (``images``: episode label -> PNG file name)."""
    lines = [f'# Bag {pathlib.Path(report.path).name}', '']
    lines += [f'- {line.strip()}' for line in report.lines()]
    lines += [f'- duration {report.duration_s:.1f} s (receive time)', '']
    if report.episodes:
        lines += ['| episode | seed | success | final rotation error (deg) | faults | '
                  'stale agents | plot |', '|---|---|---|---|---|---|---|']
        for record in report.episodes:
            if record.used:
                error = rotation_error_degrees(record.obs[-1, 54:61], record.goal)
                success = 'yes' if record.success else 'no'
                error_text = f'{error:.1f}'
            else:
                success, error_text = f'skipped: {record.skipped}', '-'
            image = images.get(record.label)
            lines.append(f'| {record.label} | {record.seed} | {success} | {error_text} | '
                         f'{fault_text(record)} | {stale_text(record)} | '
                         f'{f"[{image}]({image})" if image else "-"} |')
        used = report.used
        successes = sum(bool(r.success) for r in used)
        lines += ['', f'{successes}/{len(used)} whole episodes succeeded.']
    else:
        lines.append('No episode in this bag.')
    return '\n'.join(lines) + '\n'


class ReportError(ValueError):
    """What the report was asked for is not in the bag."""


def write_report(bag: str | os.PathLike[str], out_dir: str | os.PathLike[str],
                 episodes: Sequence[int] | None = None, task: str = 'block'
                 ) -> tuple[pathlib.Path, list[pathlib.Path]]:
    """Write ``<bag>_report.md`` and one PNG per whole episode (or the chosen ones) to ``out_dir``.

    Returns the markdown file and the images. Raises :class:`ReportError`, writing nothing, for
    an episode number the bag does not hold (a report of no plots, exit 0, before 2026-12-24).
    """
    from magcla_ros.bag.episodes import hand_names
    from magcla_ros.core.env.posed_hand import PosedHand

    partition, joints = hand_names(task)
    report = read_bag(bag, partition, joints, with_commands=True)
    missing = report.missing_episodes(episodes)
    if missing:
        raise ReportError(missing)
    hand = PosedHand(task)
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    images: dict[str, str] = {}
    written = []
    stem = pathlib.Path(bag).stem
    for record in report.used:
        if episodes is not None and record.episode not in episodes:
            continue
        name = f'{stem}_{record.label.replace(" ", "")}.png'
        written.append(plot_episode(record, out / name, partition, hand))
        images[record.label] = name
    markdown = out / f'{stem}_report.md'
    markdown.write_text(summary_markdown(report, images))
    return markdown, written


def info_text(report: BagReport) -> str:
    """Describe a bag for ``magcla bag info``: topics, counts, duration, episodes, faults."""
    lines = [f'bag       {report.path}',
             f'profile   {report.profile or "?"}; '
             f'{"finalized" if report.finalized else "NOT finalized (cut off)"}',
             f'duration  {report.duration_s:.2f} s (receive time), {report.messages} messages']
    if report.run_info:
        lines.append('run       ' + ', '.join(f'{key} {value}' for key, value
                                              in report.run_info.items() if value != ''))
    lines.append('topics:')
    width = max((len(t) for t in report.topic_counts), default=5)
    for topic, count in sorted(report.topic_counts.items()):
        note = f'  (skipped: {report.foreign_topics[topic]})' \
            if topic in report.foreign_topics else ''
        lines.append(f'  {topic.ljust(width)}  {count:>7}  {report.topic_types.get(topic, "")}'
                     f'{note}')
    used, skipped = report.used, report.skipped
    successes = sum(bool(r.success) for r in used)
    rate = f' ({100.0 * successes / len(used):.0f}%)' if used else ''
    lines.append(f'episodes  {len(used)} whole, {len(skipped)} skipped; '
                 f'{successes}/{len(used)} succeeded{rate}')
    for record in report.episodes:
        state = ('success' if record.success else 'failure') if record.used \
            else f'skipped: {record.skipped}'
        lines.append(f'  {record.label:<12} seed {record.seed}: {state}; faults '
                     f'{fault_text(record)}; stale agents {stale_text(record)}')
    for topic, count in sorted(report.rejected.items()):
        lines.append(f'rejected  {count} messages of {topic}')
    lines.extend(f'  {e}' for e in report.first_errors)
    if not report.messages:
        lines.append('no messages: an empty bag')
    return '\n'.join(lines)
