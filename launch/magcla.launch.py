"""ros2 launch magcla_ros magcla.launch.py [model:=/path/to/models/x] [episodes:=20] ...

The same graph as ``magcla launch`` on a ROS 2 Jazzy install: sim_node, one agent_node per
agent of the model (named agent_<finger>), fault_node, (record:=true) recorder_node and
(camera:=true) camera_node, with the parameters of ``share/magcla_ros/config/graph.yaml`` and
the launch arguments on top.
The simulator's exit (after ``episodes``) shuts the whole launch down. Without ``model:=`` it
runs the shipped policy (graph.yaml ``launch.model``), found as ``agent_node`` and ``magcla``
find it: from the current folder, else in the package (the checkout or
``share/magcla_ros/models``; ``magcla_ros.core.files.shipped``).
"""
import json
import os

import yaml
from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import (
    DeclareLaunchArgument, EmitEvent, LogInfo, OpaqueFunction, RegisterEventHandler)
from launch.event_handlers import OnProcessExit
from launch.events import Shutdown
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node
from magcla_ros.core.files.shipped import default_model, find_model
from magcla_ros.launcher import fifo_core_warning

PACKAGE = 'magcla_ros'
ARGUMENTS = {
    'model': ('', 'exported model folder (its manifest names the agents and task); default: '
              'the shipped policy'),
    'episodes': ('0', 'episodes to run, then shut down (0: run until stopped)'),
    'mode': ('lockstep', 'lockstep or realtime'),
    'record': ('true', 'record every topic to an MCAP bag'),
    'bag_dir': ('bags', 'folder of the bag'),
    'faults': ('none', 'fingers disabled from the start'),
    'fault_schedule': ('', "e.g. '30:thumb' (from step 30 of every episode)"),
    'noise': ('0.0', 'exploration noise of the agents'),
    'camera': ('false', 'also run camera_node: pictures of the hand on /hand/image'),
    'fifo_priority': ('', 'sim and agents under SCHED_FIFO at this priority, via chrt (needs '
                      'CAP_SYS_NICE); default graph.yaml launch.fifo_priority, 0 = off'),
}


def _section(config: dict, node: str) -> dict:
    return dict((config.get(node) or {}).get('ros__parameters') or {})


def _nodes(context, *args, **kwargs):
    value = {name: LaunchConfiguration(name).perform(context) for name in ARGUMENTS}
    model = str(find_model(value['model']) if value['model'] else default_model())
    with open(os.path.join(model, 'manifest.json')) as stream:
        manifest = json.load(stream)
    config_path = os.path.join(get_package_share_directory(PACKAGE), 'config', 'graph.yaml')
    with open(config_path) as stream:
        config = yaml.safe_load(stream)
    task, agents = manifest['task'], list(manifest['agents'])
    fifo = int(value['fifo_priority'] or _section(config, 'launch').get('fifo_priority', 0))
    # As magcla launch: the processes on a step's path (sim, agents) get the priority.
    prefix = f'chrt -f {fifo}' if fifo > 0 else None

    sim = {**_section(config, 'sim_node'), 'task': task, 'agents': ','.join(agents),
           'episodes': int(value['episodes']), 'mode': value['mode']}
    fault = {**_section(config, 'fault_node'), 'task': task, 'faults': value['faults'],
             'schedule': value['fault_schedule']}
    agent = {**_section(config, 'agent_node'), 'model': model,
             'noise': float(value['noise'])}
    recorder = {**_section(config, 'recorder_node'), 'task': task, 'agents': ','.join(agents),
                'bag_dir': value['bag_dir']}

    sim_node = Node(package=PACKAGE, executable='sim_node', name='sim_node',
                    parameters=[sim], output='screen', prefix=prefix)
    actions = [
        sim_node,
        Node(package=PACKAGE, executable='fault_node', name='fault_node',
             parameters=[fault], output='screen'),
        RegisterEventHandler(OnProcessExit(target_action=sim_node,
                                           on_exit=[EmitEvent(event=Shutdown())])),
    ]
    base_seed = int(agent.get('seed', 0))
    for index, finger in enumerate(agents):
        actions.append(Node(package=PACKAGE, executable='agent_node', name=f'agent_{finger}',
                            parameters=[{**agent, 'finger': finger, 'task': task,
                                         'seed': base_seed + index}],
                            output='screen', prefix=prefix))
    if value['camera'].lower() in ('true', '1', 'yes'):
        actions.append(Node(package=PACKAGE, executable='camera_node', name='camera_node',
                            parameters=[{**_section(config, 'camera_node'), 'task': task}],
                            output='screen'))
    if value['record'].lower() in ('true', '1', 'yes'):
        actions.append(Node(package=PACKAGE, executable='recorder_node', name='recorder_node',
                            parameters=[recorder], output='screen'))
    crowded = fifo_core_warning(['sim', *agents] if fifo > 0 else [],
                                len(os.sched_getaffinity(0)))
    if crowded:
        actions.insert(0, LogInfo(msg=crowded))
    return actions


def generate_launch_description() -> LaunchDescription:
    """Declare the arguments; the nodes are made once the model's manifest can be read."""
    return LaunchDescription([
        *[DeclareLaunchArgument(name, default_value=default, description=text)
          for name, (default, text) in ARGUMENTS.items()],
        OpaqueFunction(function=_nodes),
    ])
