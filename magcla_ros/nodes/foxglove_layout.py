"""The Foxglove layout of the graph, built with ``foxglove.layouts``: config/foxglove_layout.json.

One layout serves a live graph (``magcla launch --foxglove``) and a bag alike: both carry the
same topics. Left, the 3D panel draws ``/hand/markers`` (the hand's meshes, the object, the
goal) seen as ``config/render.yaml``'s camera sees it, and the Publish panel disables a finger
through ``/fault`` (live only); right, ``camera_node``'s ``/hand/image``, the rotation error and
success plot, and tabs with the agents' commands (one plot per agent, one line per actuator)
and the faults (the set each step executed, from ``/episode/status``, and ``fault_node``'s
latched ``/faults/active``).

The rotation error is no field of any message: a user script saved in the layout
(:data:`ROTATION_SCRIPT`) computes it from ``/object/odom`` and ``/object/goal_pose`` as the
simulator does (``2 acos(w(q_object q_goal*))``,
:func:`magcla_ros.core.env.hand_env.goal_distance`) and pairs it with the step's success from
``/episode/status``.

``python -m magcla_ros.nodes.foxglove_layout`` writes the file again; a test keeps the
committed file equal to what :func:`build_layout` builds.
"""
from __future__ import annotations

import json
import math
import pathlib
import sys
from typing import Sequence

import foxglove.layouts as fl

from magcla_ros.core.env.hand import AGENT_NAMES, partition_from_model
from magcla_ros.core.env.tasks import load_hand_model
from magcla_ros.core.files.config import config_dir, load_yaml
from magcla_ros.nodes import topics

LAYOUT_FILE = 'foxglove_layout.json'
LAYOUT_PATH = config_dir() / LAYOUT_FILE
"""The shipped layout: in the checkout's config/, installed to share/magcla_ros/config/."""
ROTATION_TOPIC = '/foxglove_script/rotation'
"""The user script's output (visible only inside Foxglove)."""
ROTATION_SCRIPT = f'''\
// The rotation error (rad) between the object and the goal, as the simulator computes it
// (2 acos(w(q_object q_goal*)), magcla_ros/core/env/hand_env.py goal_distance), with the step's
// success from {topics.EPISODE_STATUS}. The simulator publishes a step's odometry and goal
// before its status, so each status message closes one step.
import {{ Input }} from "./types";

type Output = {{ rotation_error: number; success: number; step: number }};
type Quaternion = {{ x: number; y: number; z: number; w: number }};

export const inputs = ["{topics.OBJECT_ODOM}", "{topics.GOAL_POSE}", "{topics.EPISODE_STATUS}"];
export const output = "{ROTATION_TOPIC}";

let objectRotation: Quaternion | undefined;
let goalRotation: Quaternion | undefined;

type Event =
  | Input<"{topics.OBJECT_ODOM}">
  | Input<"{topics.GOAL_POSE}">
  | Input<"{topics.EPISODE_STATUS}">;

export default function script(event: Event): Output | undefined {{
  if (event.topic === "{topics.OBJECT_ODOM}") {{
    objectRotation = event.message.pose.pose.orientation;
    return undefined;
  }}
  if (event.topic === "{topics.GOAL_POSE}") {{
    goalRotation = event.message.pose.orientation;
    return undefined;
  }}
  const values = event.message.status[0]?.values ?? [];
  const value = (key: string) => values.find((entry) => entry.key === key)?.value;
  const q = objectRotation;
  const g = goalRotation;
  if (q === undefined || g === undefined) {{
    return undefined;
  }}
  const w = q.w * g.w + q.x * g.x + q.y * g.y + q.z * g.z;
  return {{
    rotation_error: 2 * Math.acos(Math.min(1, Math.max(-1, w))),
    success: value("success") === "true" ? 1 : 0,
    step: Number(value("step") ?? 0),
  }};
}}
'''
STATUS_VALUE = topics.EPISODE_STATUS + '.status[0].values[:]{{key=="{key}"}}.value'
"""A key-value of ``/episode/status`` as a Foxglove message path."""


def camera_state() -> fl.ThreeDeeCameraState:
    """Return the 3D panel's view: meant as ``render.yaml``'s camera (look-at, distance, angles).

    MuJoCo's camera sits ``-elevation`` degrees above the look-at point, at azimuth
    ``azimuth + 180`` from +x; Foxglove's orbit camera at ``phi`` degrees from straight above
    and azimuth ``-90 - thetaOffset`` (its spherical coordinates, turned z up): hence
    ``phi = 90 + elevation`` and ``thetaOffset = 90 - azimuth``.
    """
    camera = load_yaml('render.yaml')['camera']
    return fl.ThreeDeeCameraState(
        target=tuple(float(v) for v in camera['lookat']), distance=float(camera['distance']),
        phi=90.0 + float(camera['elevation']), theta_offset=90.0 - float(camera['azimuth']),
        perspective=True, fovy=45.0)


def command_plots(agents: Sequence[str], actuators: Sequence[Sequence[str]]) -> fl.Content:
    """Return one plot per agent of its command, one series per actuator, in two rows of three."""
    plots = [fl.PlotPanel(title=f'{agent} command', config=fl.PlotConfig(
        paths=[fl.PlotSeries(value=f'{topics.command_topic(agent)}.position[{index}]',
                             label=name) for index, name in enumerate(names)],
        min_y_value=-1.0, max_y_value=1.0, show_legend=True))
        for agent, names in zip(agents, actuators)]
    columns = math.ceil(len(plots) / 2)
    rows = [plots[:columns], plots[columns:]]
    return fl.SplitContainer(direction='column', items=[
        fl.SplitItem(content=fl.SplitContainer(direction='row', items=[
            fl.SplitItem(content=plot) for plot in row])) for row in rows if row])


def faults_panels() -> fl.Content:
    """Return the fault views: the set each step executed over time, and the latched state."""
    executed = fl.StateTransitionsPanel(title='disabled fingers per step', config=(
        fl.StateTransitionsConfig(paths=[fl.StateTransitionsSeries(
            value=STATUS_VALUE.format(key='faults'), label='executed')])))
    latched = fl.RawMessagesPanel(title='fault_node state', config=fl.RawMessagesConfig(
        topic_path=topics.FAULT_STATE, default_expanded=True))
    return fl.SplitContainer(direction='column', items=[
        fl.SplitItem(content=executed), fl.SplitItem(content=latched)])


def build_layout() -> fl.Layout:
    """Build the layout for the six-finger hand (its agents and actuators from the model)."""
    partition = partition_from_model(load_hand_model('block'))
    agents = [a for a in AGENT_NAMES if a in partition.agents]
    three_d = fl.ThreeDeePanel(title='hand', config=fl.ThreeDeeConfig(
        follow_tf='world', camera_state=camera_state(),
        # STL files carry no up axis; ours are MuJoCo's (z up), drawn as they are, as in RViz.
        scene=fl.BaseRendererSceneSettings(mesh_up_axis='z_up'),
        topics={topics.MARKERS: fl.BaseRendererRosMarkerTopicSettings(visible=True)}))
    publish = fl.PublishPanel(title='disable fingers (live)', config=fl.PublishConfig(
        topic_name=topics.FAULT_INPUT, datatype='std_msgs/msg/String',
        value=json.dumps({'data': 'thumb'}), button_text='publish on /fault'))
    image = fl.ImagePanel(title='camera', config=fl.ImageConfig(
        image_mode=fl.ImageModeConfig(image_topic=topics.IMAGE)))
    rotation = fl.PlotPanel(title='rotation error and success', config=fl.PlotConfig(
        paths=[fl.PlotSeries(value=f'{ROTATION_TOPIC}.rotation_error',
                             label='rotation error (rad)'),
               fl.PlotSeries(value=f'{ROTATION_TOPIC}.success', label='success',
                             line_interpolation='step')],
        min_y_value=0.0, show_legend=True))
    tabs = fl.TabContainer(tabs=[
        fl.TabItem(title='agents\' commands', content=command_plots(
            agents, [partition.actuator_names_of(a) for a in agents])),
        fl.TabItem(title='faults', content=faults_panels())])
    left = fl.SplitContainer(direction='column', items=[
        fl.SplitItem(proportion=5, content=three_d), fl.SplitItem(proportion=1, content=publish)])
    right = fl.SplitContainer(direction='column', items=[
        fl.SplitItem(content=fl.SplitContainer(direction='row', items=[
            fl.SplitItem(content=image), fl.SplitItem(content=rotation)])),
        fl.SplitItem(proportion=2, content=tabs)])
    return fl.Layout(
        content=fl.SplitContainer(direction='row', items=[
            fl.SplitItem(proportion=1, content=left), fl.SplitItem(proportion=1, content=right)]),
        user_scripts={'rotation': fl.UserScript(name='rotation error',
                                                source_code=ROTATION_SCRIPT)})


def layout_json() -> str:
    """Return the layout as the committed file holds it (indented, for readable diffs)."""
    return json.dumps(json.loads(build_layout().to_json()), indent=2) + '\n'


def main(argv: Sequence[str] | None = None) -> int:
    """Write the layout to ``config/foxglove_layout.json`` (or the path given)."""
    args = list(sys.argv[1:] if argv is None else argv)
    path = pathlib.Path(args[0]) if args else LAYOUT_PATH
    path.write_text(layout_json())
    print(f'wrote {path}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
