"""Pictures of the hand with real pixels: frames, the bag and live paths, videos, no OpenGL.

Frames are rendered by MuJoCo on this machine's offscreen OpenGL (Mesa's EGL), small (64 px)
to stay fast. MuJoCo's segmentation pass says which geom each pixel shows, so "the object is
in the frame" is checked against the renderer's own geometry, not a hand-picked pixel.
"""
from __future__ import annotations

import pathlib
import subprocess
import sys

import numpy as np
import pytest

from magcla_ros.cli import main

SIZE = 64


@pytest.fixture(scope='module')
def scene():
    from magcla_ros.core.render.scene import HandScene

    with HandScene('block', SIZE, SIZE) as opened:
        yield opened


def segmentation(scene) -> np.ndarray:
    """Geom id per pixel (-1: background) of the scene's current state."""
    renderer = scene.renderer
    renderer.enable_segmentation_rendering()
    try:
        renderer.update_scene(scene.data, scene.camera)
        return renderer.render()[..., 0]
    finally:
        renderer.disable_segmentation_rendering()


def geom_ids(scene, prefix: str) -> list[int]:
    import mujoco

    names = [mujoco.mj_id2name(scene.model, mujoco.mjtObj.mjOBJ_GEOM, g) or ''
             for g in range(scene.model.ngeom)]
    return [g for g, name in enumerate(names) if name.startswith(prefix)]


def reset_state(seed: int) -> tuple[np.ndarray, np.ndarray]:
    from magcla_ros.core.env.hand_env import HandEnv

    obs = HandEnv('block').reset(seed)
    return obs['observation'], obs['desired_goal']


def test_reset_frame_shows_the_hand_the_object_and_the_goal(scene) -> None:
    observation, goal = reset_state(7)
    frame = scene.frame_of_observation(observation, goal)
    assert frame.shape == (SIZE, SIZE, 3) and frame.dtype == np.uint8
    ids = segmentation(scene)
    background = ids == -1
    sky = np.median(frame[background], axis=0)
    for what, prefix, least in (('object', 'object', 20), ('goal', 'target', 20),
                                ('hand', 'robot0:', 300)):
        shown = np.isin(ids, geom_ids(scene, prefix))
        assert shown.sum() >= least, f'the {what} covers {shown.sum()} pixels'
        # Where it projects, the picture is not the background.
        differs = np.abs(frame[shown].astype(int) - sky).sum(axis=1) > 30
        assert differs.mean() > 0.9, f'{what}: {differs.mean():.2f} of its pixels differ'
    assert background.sum() > SIZE * SIZE // 4  # and there is background around them


def test_the_same_state_draws_the_same_frame_and_a_rotated_object_another(scene) -> None:
    from gymnasium_robotics.utils import rotations

    observation, goal = reset_state(8)
    first = scene.frame_of_observation(observation, goal)
    again = scene.frame_of_observation(observation, goal)
    assert np.array_equal(first, again)
    turned = observation.copy()
    quarter = np.array([np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)])  # 90 deg about z
    turned[-4:] = rotations.quat_mul(observation[-4:], quarter)
    rotated = scene.frame_of_observation(turned, goal)
    object_pixels = np.isin(segmentation(scene), geom_ids(scene, 'object'))
    changed = np.abs(rotated.astype(int) - first.astype(int)).sum(axis=2) > 30
    assert changed.sum() >= 10
    # What changed is the object (its faces, letters), not the hand or the goal.
    assert (changed & object_pixels).sum() >= 0.8 * changed.sum()


def test_bad_states_are_refused(scene) -> None:
    observation, goal = reset_state(9)
    with pytest.raises(ValueError, match='joint positions: expected 24'):
        scene.frame(observation[:23], observation[-7:], goal)
    with pytest.raises(ValueError, match='goal pose: NaN'):
        scene.frame(observation[:24], observation[-7:], np.full(7, np.nan))


def test_bag_and_live_paths_draw_the_same_frames(scene, model, tmp_path) -> None:
    """A bag written as sim_node publishes, drawn from its messages, against the live env."""
    from magcla_ros.commands.render import render_bag
    from magcla_ros.core.env.hand_env import HandEnv
    from magcla_ros.core.env.observation import HandNames
    from magcla_ros.core.evaluation.evaluate import run_trial, success_function
    from magcla_ros.core.learning.policy import load_policy
    from magcla_ros.core.render.episodes import episode_frames, FaultPlan, live_episodes
    from magcla_ros.core.render.settings import load_render_config
    from test_bag_episodes import Rollout, write_bag

    seed, plan = 2 ** 31 + 3, FaultPlan(('thumb',), 40)
    (live,) = live_episodes(model, [seed], plan)
    # The same episode, as the graph would record it.
    env, policy = HandEnv('block'), load_policy(model)
    states: list[tuple[np.ndarray, np.ndarray, frozenset[str]]] = []
    trial = run_trial(policy, env, seed, plan.timeline(), 100, success_function('block'),
                      record=True,
                      observe=lambda step, obs, faults: states.append(
                          (obs['observation'], obs['achieved_goal'], faults)))
    rollout = Rollout(seed, np.stack([s[0] for s in states]), np.stack([s[1] for s in states]),
                      trial.final_desired_goal, trial.executed_actions,
                      [s[2] for s in states])
    bag = tmp_path / 'episode.mcap'
    write_bag(bag, [rollout], HandNames.from_model(env.model).joints).close()

    config = load_render_config({'width': SIZE, 'height': SIZE})
    # (A one-keyframe strip: the frames are compared below, drawn from the states it read.)
    path, what, (recorded,) = render_bag(bag, None, tmp_path / 'bag.png', config, keyframes=1)
    assert path.is_file() and '1 row of up to 1 keyframes' in what
    from_bag = episode_frames(scene, recorded)
    from_env = episode_frames(scene, live)
    assert len(from_bag) == len(from_env) == 101
    worst = max(int(np.abs(a.astype(int) - b.astype(int)).max())
                for a, b in zip(from_bag, from_env))
    assert worst <= 2, f'largest pixel difference {worst}'
    # The frames are of a moving hand, and the captions agree step for step.
    assert not np.array_equal(from_env[0], from_env[-1])
    assert [recorded.info(i) for i in range(101)] == [live.info(i) for i in range(101)]
    assert recorded.info(40).faults == ('thumb',) and recorded.info(39).faults == ()


@pytest.mark.slow  # end to end: three renders through the command, 404 frames
def test_render_writes_videos_of_the_right_length_and_size(model, tmp_path, capsys) -> None:
    from magcla_ros.core.render.files import read_video

    out = tmp_path / 'two.mp4'
    assert main(['render', str(model), '--episodes', '2', '--width', str(SIZE), '--height',
                 '48', '--out', str(out)]) == 0
    size, frames = read_video(out)
    assert size == (SIZE, 48) and len(frames) == 202
    assert all(f.shape == (48, SIZE, 3) for f in frames)
    assert frames[0].std() > 10  # a picture, not a blank
    text = capsys.readouterr().out
    assert 'seed 2147483648, healthy' in text and 'seed 2147483649, healthy' in text
    assert f'202 frames of {SIZE}x48 at 25 frames/s (8.1 s)' in text

    gif = tmp_path / 'side.gif'
    assert main(['render', str(model), '--faults', 'thumb', '--fault-step', '50',
                 '--side-by-side', '--width', str(SIZE), '--height', str(SIZE),
                 '--out', str(gif)]) == 0
    size, frames = read_video(gif)
    assert size == (2 * SIZE, SIZE) and len(frames) == 101
    # The two halves start from the same state and part after the thumb fails.
    first, last = frames[0], frames[-1]
    assert np.abs(first[:, :SIZE].astype(int) - first[:, SIZE:].astype(int)).mean() < 12
    assert np.abs(last[:, :SIZE].astype(int) - last[:, SIZE:].astype(int)).mean() > 0.5

    png = tmp_path / 'keys.png'
    assert main(['render', str(model), '--faults', 'thumb', '--side-by-side', '--keyframes',
                 '4', '--width', str(SIZE), '--height', str(SIZE), '--out', str(png)]) == 0
    from PIL import Image

    with Image.open(png) as strip:
        width, height = strip.size
    assert width > 4 * SIZE and 2 * SIZE < height < 4 * SIZE  # 4 keyframes, 2 rows


@pytest.mark.parametrize('arguments, message', [
    (['--out', 'x.avi'], '--out must end in .mp4, .gif or .png'),
    (['--keyframes', '3', '--out', 'x.mp4'], 'keyframes are written as .png'),
    (['--side-by-side', '--out', 'x.mp4'], '--side-by-side needs --faults'),
    (['--faults', 'pinky', '--out', 'x.mp4'], 'unknown finger(s) pinky'),
    (['--fault-step', '100', '--faults', 'thumb', '--out', 'x.mp4'], '--fault-step must lie'),
    (['--task', 'egg', '--out', 'x.mp4'], 'was trained on block'),
    (['--width', '63', '--out', 'x.mp4'], 'width: must be an even number'),
])
def test_bad_render_options_are_refused(model, tmp_path, capsys, arguments: list[str],
                                        message: str) -> None:
    arguments = [str(tmp_path / a) if a.startswith('x.') else a for a in arguments]
    assert main(['render', str(model), *arguments]) == 2
    assert message in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_without_opengl_render_commands_stop_with_one_message(model, tmp_path, capsys,
                                                              monkeypatch) -> None:
    import ctypes.util

    monkeypatch.delenv('MUJOCO_GL', raising=False)
    monkeypatch.setattr(ctypes.util, 'find_library', lambda name: None)
    assert main(['render', str(model), '--out', str(tmp_path / 'x.mp4')]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and 'cannot draw the hand' in err
    assert 'libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri' in err and 'libosmesa6' in err
    assert not (tmp_path / 'x.mp4').exists()


def test_nothing_but_rendering_loads_opengl_or_the_renderer() -> None:
    """The CLI, every other command, the core and the graph's nodes run without OpenGL."""
    package = pathlib.Path(__file__).resolve().parents[1] / 'magcla_ros'
    # Every module of these folders, their sub-packages too (core/env/, core/training/, ...).
    modules = sorted(
        '.'.join(('magcla_ros', *p.relative_to(package).with_suffix('').parts))
        for folder in ('core', 'commands', 'nodes', 'bag')
        for p in (package / folder).rglob('*.py') if p.stem != '__init__')
    assert {'magcla_ros.core.env.hand_env', 'magcla_ros.core.training.loop',
            'magcla_ros.core.render.scene'} <= set(modules)
    modules = [m for m in modules if not m.startswith('magcla_ros.core.render.')
               and m != 'magcla_ros.nodes.camera_node']
    code = (
        'import importlib, sys\n'
        f'for name in {modules!r}:\n'
        '    importlib.import_module(name)\n'
        'from magcla_ros.cli import build_parser\n'
        'build_parser()\n'
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('OpenGL', 'imageio_ffmpeg')"
        " or m in ('magcla_ros.core.render', 'mujoco.egl', 'mujoco.osmesa'))\n"
        "print(','.join(bad))\n")
    env = {k: v for k, v in __import__('os').environ.items() if k != 'MUJOCO_GL'}
    result = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                            timeout=300, env=env)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == '', f'loaded without drawing: {result.stdout}'
