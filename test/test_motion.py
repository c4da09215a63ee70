"""How episodes move (the paper's Fig. 7 and its words in numbers), without any OpenGL.

The hand put in a published state must be the simulator's state (same contacts), the links
must belong to the agents that move them, and the measures must read synthetic episodes whose
answers are known by construction.
"""
from __future__ import annotations

import dataclasses
import pathlib

import numpy as np
import pytest

from magcla_ros.cli import main
from magcla_ros.core.env.posed_hand import PosedHand
from magcla_ros.core.env.tasks import CONTROL_DT
from magcla_ros.core.evaluation.motion import (
    contact_panel, episode_motion, plot_trajectories, summarize, yaw_degrees, yaw_speed)


@pytest.fixture(scope='module')
def hand() -> PosedHand:
    return PosedHand('block')


@dataclasses.dataclass
class Episode:
    """The fields of ``EpisodeStates`` that the measures read."""

    joint_positions: np.ndarray
    object_poses: np.ndarray
    goal_poses: np.ndarray
    successes: list[bool]


def about_z(degrees: np.ndarray) -> np.ndarray:
    """(n, 4) w, x, y, z quaternions of rotations about Z."""
    half = np.radians(np.asarray(degrees, dtype=np.float64)) / 2
    return np.stack([np.cos(half), np.zeros_like(half), np.zeros_like(half), np.sin(half)], 1)


def test_yaw_is_unwrapped_across_half_a_turn() -> None:
    angles = np.arange(0.0, 400.0, 10.0)
    assert np.allclose(yaw_degrees(about_z(angles)), angles)
    assert np.allclose(yaw_degrees(about_z(-angles)), -angles)
    assert np.allclose(yaw_speed(yaw_degrees(about_z(angles))), 10.0 / CONTROL_DT)


def test_the_contact_panel_fills_each_agents_row_where_it_touches() -> None:
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    time_s = np.arange(6.0)
    touching = [frozenset(), frozenset({'thumb'}), frozenset({'thumb', 'wrist'}),
                frozenset({'thumb'}), frozenset(), frozenset({'wrist'})]
    figure, axis = plt.subplots()
    try:
        contact_panel(axis, time_s, touching, ('wrist', 'thumb', 'index'), 'C0')
        spans = []
        for collection in axis.collections:  # one fill per agent, in row order
            vertices = [path.vertices for path in collection.get_paths() if len(path.vertices)]
            spans.append(sorted((float(v[:, 0].min()), float(v[:, 0].max()))
                                for v in vertices))
        rows = [[(float(v.get_paths()[0].vertices[:, 1].min()) if v.get_paths() else None)]
                for v in axis.collections]
    finally:
        plt.close(figure)
    # step='mid': a state's bar reaches halfway to its neighbours (clipped at the ends).
    assert spans == [[(1.5, 2.5), (4.5, 5.0)], [(0.5, 3.5)], []]
    assert rows[0][0] == pytest.approx(-0.35) and rows[1][0] == pytest.approx(0.65)


def test_every_link_belongs_to_the_agent_that_moves_it(hand: PosedHand) -> None:
    import mujoco

    named = {mujoco.mj_id2name(hand.model, mujoco.mjtObj.mjOBJ_BODY, b): a
             for b, a in hand.body_agents.items()}
    # The coupled distal joints (tendons) still belong to their finger.
    assert {named[f'robot0:{f}distal'] for f in ('ff', 'mf', 'rf', 'lf', 'th')} == {
        'index', 'middle', 'ring', 'little', 'thumb'}
    assert named['robot0:lfmetacarpal'] == 'little' and named['robot0:thbase'] == 'thumb'
    assert named['robot0:palm'] == 'wrist' and named['robot0:forearm'] == 'arm'
    assert set(named.values()) == set(hand.agents)
    assert hand.agents == ('wrist', 'thumb', 'index', 'middle', 'ring', 'little', 'arm')


def test_a_published_state_has_the_simulators_contacts(hand: PosedHand) -> None:
    """Contacts from (joints, object pose) alone equal those of the simulator's full state."""
    import mujoco

    from magcla_ros.core.evaluation.evaluate import make_single_env

    env = make_single_env('block')
    obs = env.reset(seed=11)
    rng = np.random.default_rng(0)
    seen = set()
    for step in range(40):
        full = mujoco.MjData(env.model)
        full.qpos[:], full.qvel[:] = env.data.qpos, 0.0
        mujoco.mj_forward(env.model, full)
        expected = sorted((int(c.geom1), int(c.geom2)) for c in full.contact[:full.ncon])
        observation = obs['observation']
        hand.pose(observation[:24], observation[54:61], obs['desired_goal'])
        got = sorted((int(c.geom1), int(c.geom2)) for c in hand.data.contact[:hand.data.ncon])
        assert got == expected, f'step {step}'
        seen |= hand.object_contacts()
        obs, *_ = env.step(rng.uniform(-1, 1, env.action_dim))
    assert 'wrist' in seen and len(seen) >= 3  # the block lies on the palm, fingers meet it
    lifted = observation[54:61].copy()
    lifted[2] += 0.5
    hand.pose(observation[:24], lifted)
    assert hand.object_contacts() == frozenset()


def synthetic_episode(hand: PosedHand, degrees_per_step: float,
                      successes: list[bool]) -> Episode:
    """The object turning at a fixed speed about Z, 1 m above the hand (touching nothing)."""
    n = len(successes)
    poses = np.zeros((n, 7))
    poses[:, :3] = [1.0, 0.87, 1.2]
    poses[:, 2] += np.linspace(0.0, 0.03, n)
    poses[:, 3:] = about_z(np.arange(n) * degrees_per_step)
    joints = np.zeros((n, 24))
    wrist = hand.joint_names.index('robot0:WRJ0')
    joints[:, wrist] = 0.1 * (np.arange(n) % 2)  # 0.1 rad back and forth every step
    return Episode(joints, poses, np.repeat(poses[-1:], n, 0), successes)


def test_a_known_episode_measures_what_it_was_built_with(hand: PosedHand) -> None:
    episode = synthetic_episode(hand, 4.0, [False, False, True, False, True, True])
    motion = episode_motion(episode, hand)
    assert motion.states == 6 and motion.success_at_end
    assert motion.first_success_step == 2 and motion.settled_step == 4
    assert motion.turned_deg == pytest.approx(20.0)
    assert motion.mean_yaw_speed == pytest.approx(100.0)
    assert motion.peak_yaw_speed == pytest.approx(100.0)
    assert motion.height_range == pytest.approx(0.03)
    assert motion.wrist_travel == pytest.approx(0.5)
    assert motion.free == 1.0 and motion.mean_touching == 0.0
    assert set(motion.contact.values()) == {0.0}
    never = episode_motion(synthetic_episode(hand, 1.0, [False, True, False]), hand)
    assert never.first_success_step == 1 and never.settled_step is None
    assert not never.success_at_end
    always = episode_motion(synthetic_episode(hand, 1.0, [True, True]), hand)
    assert always.settled_step == 0


def test_summaries_take_medians_of_the_episodes_that_have_a_step(hand: PosedHand) -> None:
    motions = [episode_motion(synthetic_episode(hand, speed, successes), hand)
               for speed, successes in ((2.0, [False, True, True]), (6.0, [False] * 3),
                                        (4.0, [False, False, True]))]
    summary = summarize(motions)
    assert summary['episodes'] == 3 and summary['success_at_end'] == pytest.approx(2 / 3)
    assert summary['reached_goal'] == pytest.approx(2 / 3)
    assert summary['median_first_success_step'] == 1.5
    assert summary['median_settled_step'] == 1.5
    assert summary['mean_yaw_speed'] == pytest.approx(100.0)
    assert summary['mean_yaw_speed_sd'] == pytest.approx(np.std([50.0, 150.0, 100.0]))
    assert summary['contact']['thumb'] == 0.0
    with pytest.raises(ValueError, match='no episodes'):
        summarize([])


def test_the_figure_is_written_and_needs_a_label_per_run(
        hand: PosedHand, tmp_path: pathlib.Path) -> None:
    episodes = [synthetic_episode(hand, 3.0, [False, True] * 5),
                synthetic_episode(hand, -5.0, [False] * 10)]
    path = plot_trajectories(episodes, ['slow', 'fast'], tmp_path / 'fig' / 'seven.png', hand)
    from PIL import Image

    with Image.open(path) as image:
        width, height = image.size
    assert width > 500 and height > width  # seven panels stacked
    with pytest.raises(ValueError, match='one label per episode'):
        plot_trajectories(episodes, ['only one'], tmp_path / 'x.png', hand)


def test_render_plot_needs_no_opengl(model: pathlib.Path, tmp_path: pathlib.Path, capsys,
                                     monkeypatch) -> None:
    import ctypes.util

    monkeypatch.delenv('MUJOCO_GL', raising=False)
    monkeypatch.setattr(ctypes.util, 'find_library', lambda name: None)
    out = tmp_path / 'seven.png'
    assert main(['render', str(model), '--faults', 'thumb', '--side-by-side', '--plot',
                 '--out', str(out)]) == 0
    text = capsys.readouterr().out
    assert out.stat().st_size > 10_000
    assert 'seed 2147483648, healthy' in text and 'seed 2147483648, thumb disabled' in text
    assert text.count('wrist travel') == 2 and 'wrote' in text


@pytest.mark.parametrize('arguments, message', [
    (['--plot', '--keyframes', '3', '--out', 'x.png'], '--plot and --keyframes'),
    (['--plot', '--out', 'x.mp4'], '--plot writes a .png'),
])
def test_bad_plot_options_are_refused(model: pathlib.Path, tmp_path: pathlib.Path, capsys,
                                      arguments: list[str], message: str) -> None:
    arguments = [str(tmp_path / a) if a.startswith('x.') else a for a in arguments]
    assert main(['render', str(model), *arguments]) == 2
    assert message in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_motion_stats_tool_tabulates_the_test_trials(model: pathlib.Path, load_tool,
                                                     tmp_path: pathlib.Path, capsys) -> None:
    import json

    tool = load_tool('motion_stats')
    assert tool.main([str(model), '--trials', '2', '--json', str(tmp_path / 'm.json'),
                      '--markdown', str(tmp_path / 'm.md')]) == 0
    rows = json.loads((tmp_path / 'm.json').read_text())
    assert len(rows) == 1 and rows[0]['summary']['episodes'] == 2
    trials = rows[0]['per_trial']
    assert len(trials) == 2 and rows[0]['label'] == 'MAGCLA+SHER'
    assert rows[0]['summary']['wrist_travel'] == pytest.approx(
        np.mean([t['wrist_travel'] for t in trials]))
    table = (tmp_path / 'm.md').read_text()
    assert table == capsys.readouterr().out
    assert table.count('\n') == 3 and 'thumb touching' in table


def test_motion_stats_tool_holds_fingers_open_and_refuses_unknown_ones(
        model: pathlib.Path, load_tool, capsys) -> None:
    tool = load_tool('motion_stats')
    assert tool.main([str(model), '--trials', '1', '--faults', 'thumb,little']) == 0
    assert '| MAGCLA+SHER, thumb, little disabled |' in capsys.readouterr().out
    with pytest.raises(SystemExit) as stopped:
        tool.main([str(model), '--trials', '1', '--faults', 'pinky'])
    assert stopped.value.code == 2 and 'unknown finger(s) pinky' in capsys.readouterr().err
