"""A picture of what ``config/foxglove_layout.json`` shows, drawn from a bag with our renderer.

The Foxglove app cannot run here (no display, no network), so docs/graph.md's picture is this:
the layout's panels in the layout's arrangement, each drawn from one recorded episode of a bag
the way the panel draws it. The 3D panel is :class:`~.scene.HandScene`'s frame of the step
drawn as the markers are (the same visual meshes ``/hand/markers`` carries, the object and goal
in the markers' colours, no sky; from the same camera: the layout's 3D view is set from
``render.yaml``'s); the Image panel is the captioned frame ``camera_node``
publishes; the plots are the user script's rotation error and success, and each agent's
command, over the episode up to the step.

    MUJOCO_GL=egl python -m magcla_ros.core.render.foxglove_preview BAG OUT.png [--step 60]
"""
from __future__ import annotations

import argparse
import pathlib
import sys
from typing import Sequence

import numpy as np

from magcla_ros.core.env.hand import AGENT_NAMES
from magcla_ros.core.env.hand_env import goal_distance
from magcla_ros.core.render.compose import draw_caption
from magcla_ros.core.render.scene import HandScene
from magcla_ros.core.viz.hand_meshes import GOAL_RGBA, OBJECT_RGBA


def as_markers(scene: HandScene) -> None:
    """Draw the object and goal in the markers' colours, without the sky: as Foxglove does."""
    import mujoco

    for name, rgba in (('object', OBJECT_RGBA), ('target', GOAL_RGBA)):
        geom = mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_GEOM, name)
        scene.model.geom_matid[geom] = -1
        scene.model.geom_rgba[geom] = rgba
    scene.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = False


def draw_preview(bag: pathlib.Path, out: pathlib.Path, step: int, task: str = 'block'
                 ) -> pathlib.Path:
    """Draw the layout's panels at ``step`` of the bag's first whole episode into ``out``."""
    import matplotlib

    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    from magcla_ros.bag.episodes import read_bag
    from magcla_ros.core.render.episodes import EpisodeStates

    report = read_bag(bag, with_commands=True, task=task)
    record = next((r for r in report.episodes if r.used), None)
    if record is None:
        raise ValueError(f'{bag}: no whole episode to draw')
    states = EpisodeStates.from_record(record, f'{bag.stem} {record.label}')
    if not 0 <= step < len(states):
        raise ValueError(f'--step must be 0 to {len(states) - 1}, got {step}')
    with HandScene(task, 720, 620) as view, HandScene(task, 320, 320) as camera:
        as_markers(view)
        state = (states.joint_positions[step], states.object_poses[step],
                 states.goal_poses[step])
        three_d = view.frame(*state)
        picture = draw_caption(camera.frame(*state), '', states.info(step))
    errors = goal_distance(states.object_poses, states.goal_poses)
    steps = np.arange(len(states))
    figure = plt.figure(figsize=(16, 9), dpi=100)
    grid = figure.add_gridspec(6, 6, height_ratios=[1, 1, 0.12, 1, 1, 1])
    panel = figure.add_subplot(grid[:5, :3])
    panel.imshow(three_d)
    panel.set_title('hand (3D: /hand/markers)', loc='left', fontsize=10)
    panel.axis('off')
    publish = figure.add_subplot(grid[5, :3])
    publish.axis('off')
    publish.set_title('disable fingers (live): Publish on /fault', loc='left', fontsize=10)
    publish.text(0.01, 0.5, '{"data": "thumb"}        [ publish on /fault ]',
                 family='monospace', fontsize=11, va='center')
    image = figure.add_subplot(grid[:2, 3])
    image.imshow(picture)
    image.set_title('camera (/hand/image)', loc='left', fontsize=10)
    image.axis('off')
    rotation = figure.add_subplot(grid[:2, 4:])
    rotation.plot(steps[:step + 1], errors[:step + 1], label='rotation error (rad)')
    rotation.step(steps[:step + 1], np.array(states.successes[:step + 1], dtype=float),
                  where='post', label='success')
    rotation.set_xlim(0, len(states) - 1)
    rotation.set_ylim(bottom=0)
    rotation.set_title('rotation error and success', loc='left', fontsize=10)
    rotation.legend(fontsize=8, loc='upper right')
    tabs = figure.add_subplot(grid[2, 3:])
    tabs.axis('off')
    tabs.text(0.0, 0.2, "[ agents' commands ]   faults", fontsize=10, weight='bold')
    commands_grid = grid[3:, 3:].subgridspec(2, 3)
    agents = [a for a in AGENT_NAMES if a in record.commands]  # the layout's order
    for index, agent in enumerate(agents):
        names, commands = record.commands[agent]
        axes = figure.add_subplot(commands_grid[index // 3, index % 3])
        for column, name in enumerate(names):
            axes.plot(np.arange(step + 1), commands[:step + 1, column], label=name, lw=1)
        axes.set_ylim(-1.05, 1.05)
        axes.set_xlim(0, len(states) - 1)
        axes.set_title(f'{agent} command', loc='left', fontsize=9)
        axes.tick_params(labelsize=7)
        axes.legend(fontsize=6, loc='lower left', ncol=2)
    figure.suptitle(f'config/foxglove_layout.json at step {step} of {bag.name} '
                    '(drawn by magcla_ros.core.render.foxglove_preview, not a screenshot)',
                    fontsize=10, x=0.01, ha='left')
    figure.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out)
    plt.close(figure)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """Draw the preview a command line asks for."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('bag', type=pathlib.Path)
    parser.add_argument('out', type=pathlib.Path)
    parser.add_argument('--step', type=int, default=60, help='the step shown (0-100)')
    parser.add_argument('--task', default='block')
    args = parser.parse_args(argv)
    print(f'wrote {draw_preview(args.bag, args.out, args.step, args.task)}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
