"""How the object and the hand move through an episode: the paper's Fig. 7, in numbers too.

The paper (Sec. V.C, Fig. 6 and 7) tells its egg policies apart by how they move: MAGCLA+SHER
"gaits" (the thumb and the little finger keep contact and turn the egg at a steady, slower
speed), DDPG+HER "tosses" (a quick wrist movement throws the egg up, it turns free of the hand
and the fingers catch it). :func:`episode_motion` measures what those words claim, from one
episode: how fast and how far the object turns about Z, how much it rises and falls, how far
the wrist travels, which agents' links touch the object in how many states, and in how many
nothing does. :func:`plot_trajectories` draws the paper's Fig. 7 for several runs at once
(object x, y, z, rotation about Z and its speed), with a panel per run of who touches it.

Everything comes from an episode's states (joint positions, object pose, goal: what the graph
publishes each step and bags hold), so a live run and its bag read the same. No OpenGL.
"""
from __future__ import annotations

import dataclasses
import os
import pathlib
from typing import Iterable, Mapping, Protocol, Sequence, TYPE_CHECKING

import numpy as np

from magcla_ros.core.env.tasks import CONTROL_DT

if TYPE_CHECKING:  # the hand loads MuJoCo; yaw_degrees serves the bag report without it
    from magcla_ros.core.env.posed_hand import PosedHand

WRIST_JOINTS = ('robot0:WRJ1', 'robot0:WRJ0')


class EpisodeLike(Protocol):
    """An episode's states (``magcla_ros.core.render.episodes.EpisodeStates`` is one)."""

    joint_positions: np.ndarray
    object_poses: np.ndarray
    goal_poses: np.ndarray
    successes: list[bool]


def yaw_degrees(quaternions: np.ndarray) -> np.ndarray:
    """Rotation about the world Z axis (degrees, unwrapped) of (n, 4) w, x, y, z quaternions."""
    quaternions = np.asarray(quaternions, dtype=np.float64)
    w, x, y, z = (quaternions[:, i] for i in range(4))
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return np.degrees(np.unwrap(yaw))


def yaw_speed(yaw: np.ndarray) -> np.ndarray:
    """Degrees per second about Z of an unwrapped yaw sampled every control step."""
    return np.gradient(yaw, CONTROL_DT) if len(yaw) > 1 else np.zeros(len(yaw))


@dataclasses.dataclass(frozen=True)
class EpisodeMotion:
    """How one episode moved.

    Attributes:
        states: states of the episode (steps + 1).
        first_success_step: the first state at the goal (None: never).
        settled_step: the first state from which every later one is at the goal (None: the
            last is not): when the task was done.
        success_at_end: whether the last state is at the goal (the evaluator's success).
        turned_deg: the path of the object's rotation about Z, sum of its |change| per step.
        mean_yaw_speed: mean |speed| about Z, degrees per second.
        peak_yaw_speed: largest |speed| about Z, degrees per second.
        height_range: highest minus lowest object height (m): a toss throws it up.
        wrist_travel: sum of the wrist joints' |change| per step (rad).
        contact: agent (and ``'arm'``) -> share of the states in which its links touch the
            object.
        free: share of the states in which no part of the hand touches the object.
        mean_touching: mean number of agents touching the object per state.
    """

    states: int
    first_success_step: int | None
    settled_step: int | None
    success_at_end: bool
    turned_deg: float
    mean_yaw_speed: float
    peak_yaw_speed: float
    height_range: float
    wrist_travel: float
    contact: Mapping[str, float]
    free: float
    mean_touching: float


def contacts_per_state(episode: EpisodeLike, hand: PosedHand) -> list[frozenset[str]]:
    """Return the agents touching the object in each state of ``episode``."""
    touching = []
    for joints, pose in zip(episode.joint_positions, episode.object_poses):
        hand.pose(joints, pose)
        touching.append(hand.object_contacts())
    return touching


def episode_motion(episode: EpisodeLike, hand: PosedHand) -> EpisodeMotion:
    """Measure one episode (``hand``: the episode's task, see :class:`PosedHand`)."""
    from magcla_ros.core.env.posed_hand import UNACTUATED

    yaw = yaw_degrees(episode.object_poses[:, 3:7])
    speed = np.abs(yaw_speed(yaw))
    wrist = [hand.joint_names.index(name) for name in WRIST_JOINTS]
    touching = contacts_per_state(episode, hand)
    n = len(touching)
    contact = {a: sum(a in t for t in touching) / n for a in hand.agents}
    successes = [bool(s) for s in episode.successes]
    settled = None
    if successes[-1]:  # walk back over the run of successes that ends the episode
        settled = n - 1
        while settled > 0 and successes[settled - 1]:
            settled -= 1
    heights = episode.object_poses[:, 2]
    return EpisodeMotion(
        states=n,
        first_success_step=successes.index(True) if any(successes) else None,
        settled_step=settled,
        success_at_end=successes[-1],
        turned_deg=float(np.abs(np.diff(yaw)).sum()),
        mean_yaw_speed=float(speed.mean()),
        peak_yaw_speed=float(speed.max()),
        height_range=float(heights.max() - heights.min()),
        wrist_travel=float(np.abs(np.diff(episode.joint_positions[:, wrist], axis=0)).sum()),
        contact=contact,
        free=sum(not t for t in touching) / n,
        mean_touching=float(np.mean([len(t - {UNACTUATED}) for t in touching])),
    )


def summarize(motions: Sequence[EpisodeMotion]) -> dict[str, float | int | None | dict]:
    """Means (and ``<name>_sd``) over episodes; step medians over the episodes that have one."""
    if not motions:
        raise ValueError('no episodes to summarize')
    reached = [m.first_success_step for m in motions if m.first_success_step is not None]
    settled = [m.settled_step for m in motions if m.settled_step is not None]
    scalar = ('turned_deg', 'mean_yaw_speed', 'peak_yaw_speed', 'height_range', 'wrist_travel',
              'free', 'mean_touching')
    summary: dict[str, float | int | None | dict] = {
        'episodes': len(motions),
        'success_at_end': float(np.mean([m.success_at_end for m in motions])),
        'reached_goal': len(reached) / len(motions),
        'median_first_success_step': float(np.median(reached)) if reached else None,
        'median_settled_step': float(np.median(settled)) if settled else None,
    }
    for name in scalar:
        values = [getattr(m, name) for m in motions]
        summary[name], summary[f'{name}_sd'] = float(np.mean(values)), float(np.std(values))
    summary['contact'] = {a: float(np.mean([m.contact[a] for m in motions]))
                          for a in motions[0].contact}
    return summary


def motion_line(motion: EpisodeMotion) -> str:
    """One line about an episode's motion, for the terminal."""
    first = 'never' if motion.first_success_step is None else f'step {motion.first_success_step}'
    if motion.settled_step is not None:
        first += f', there from step {motion.settled_step} on'
    touching = ', '.join(f'{a} {share:.0%}' for a, share in motion.contact.items() if share)
    return (f'at the goal first {first}; turned {motion.turned_deg:.0f} deg (mean '
            f'{motion.mean_yaw_speed:.0f} deg/s, peak {motion.peak_yaw_speed:.0f}); height range '
            f'{motion.height_range * 1000:.0f} mm; wrist travel {motion.wrist_travel:.2f} rad; '
            f'free of the hand {motion.free:.0%}; touching: {touching or "nothing"}')


def plot_trajectories(episodes: Sequence[EpisodeLike], labels: Sequence[str],
                      path: str | os.PathLike[str], hand: PosedHand,
                      title: str = '') -> pathlib.Path:
    """Write the paper's Fig. 7 for several runs (one colour each) to ``path`` (PNG).

    Panels: object x, y, z; rotation about Z (goal dashed); its speed; then one panel per run
    with a bar for each agent in the states its links touch the object.
    """
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    if len(episodes) != len(labels) or not episodes:
        raise ValueError('plot_trajectories needs one label per episode, and an episode')
    agents = hand.agents
    rows = 5 + len(episodes)
    figure, axes = plt.subplots(rows, 1, figsize=(9, 1.7 * rows), sharex=True,
                                gridspec_kw={'height_ratios': [1] * 5 + [0.9] * len(episodes)})
    for k, (episode, label) in enumerate(zip(episodes, labels)):
        color = f'C{k}'
        time_s = np.arange(len(episode.object_poses)) * CONTROL_DT
        for axis_index in range(3):
            axes[axis_index].plot(time_s, episode.object_poses[:, axis_index], color=color,
                                  label=label)
        yaw = yaw_degrees(episode.object_poses[:, 3:7])
        goal_yaw = yaw_degrees(episode.goal_poses[-1:, 3:7])[0]
        # The goal on the same branch as the object's final yaw.
        goal_yaw += 360.0 * round((yaw[-1] - goal_yaw) / 360.0)
        axes[3].plot(time_s, yaw, color=color, label=label)
        axes[3].axhline(goal_yaw, color=color, linestyle='--', linewidth=0.8)
        reached = [i for i, ok in enumerate(episode.successes) if ok]
        if reached:
            axes[3].plot(time_s[reached], yaw[reached], 'o', color=color, markersize=2.5)
        axes[4].plot(time_s, yaw_speed(yaw), color=color, label=label)
        contact_panel(axes[5 + k], time_s, contacts_per_state(episode, hand), agents, color,
                      label)
    for axis, name in zip(axes, ('object x (m)', 'object y (m)', 'object z (m)',
                                 'rotation about Z\n(deg; goal dashed,\ndots at the goal)',
                                 'Z speed (deg/s)')):
        axis.set_ylabel(name, fontsize=8)
    axes[0].legend(loc='upper right', fontsize=7, ncol=len(episodes))
    axes[-1].set_xlabel('time (s)')
    if title:
        figure.suptitle(title, fontsize=9)
    figure.tight_layout()
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=90)
    plt.close(figure)
    return path


def contact_panel(axis: object, time_s: np.ndarray, touching: Iterable[frozenset[str]],
                  agents: Sequence[str], color: str, label: str = '') -> None:
    """Draw one bar per agent over the states in which its links touch the object."""
    touching = list(touching)
    # Each state's bar reaches halfway to its neighbours, clipped to the time axis. (Not
    # fill_between(where=..., step='mid'): it drew a run half a step short at both ends and a
    # single touching state with no width at all.)
    edges = np.concatenate([time_s[:1], (time_s[1:] + time_s[:-1]) / 2, time_s[-1:]])
    for row, agent in enumerate(agents):
        on = np.array([agent in t for t in touching] + [False])
        starts = np.flatnonzero(on & ~np.roll(on, 1))
        ends = np.flatnonzero(on & ~np.roll(on, -1))  # the last touching state of each run
        axis.broken_barh([(edges[a], edges[b + 1] - edges[a]) for a, b in zip(starts, ends)],
                         (row - 0.35, 0.7), color=color, linewidth=0)
    axis.set_yticks(range(len(agents)), agents, fontsize=6)
    axis.set_ylim(-0.6, len(agents) - 0.4)
    axis.invert_yaxis()
    axis.set_ylabel('touching', fontsize=8)
    if label:
        axis.set_title(label, fontsize=7, loc='left', color=color, pad=2)
