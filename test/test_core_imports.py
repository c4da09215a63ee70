"""The core is ROS-free: importing every core module loads no rclpy and no message package."""
import ast
import pathlib
import subprocess
import sys

CORE = pathlib.Path(__file__).resolve().parents[1] / 'magcla_ros' / 'core'
ROS_MODULES = ('rclpy', 'std_msgs', 'sensor_msgs', 'geometry_msgs', 'nav_msgs',
               'diagnostic_msgs', 'visualization_msgs', 'rosgraph_msgs', 'std_srvs',
               'builtin_interfaces', 'rosidl_runtime_py')


def test_core_modules_import_without_any_ros_module() -> None:
    # Every sub-package (core/env/, core/learning/, core/training/, ...), at any depth.
    modules = sorted('.'.join(('magcla_ros', 'core', *p.relative_to(CORE).with_suffix('').parts))
                     for p in CORE.rglob('*.py') if p.stem != '__init__')
    assert {'magcla_ros.core.env.hand', 'magcla_ros.core.learning.learner',
            'magcla_ros.core.training.loop', 'magcla_ros.core.evaluation.evaluate',
            'magcla_ros.core.files.checkpoint', 'magcla_ros.core.viz.foxglove_relay',
            'magcla_ros.core.render.scene'} <= set(modules)
    # A fresh interpreter, so modules other tests imported cannot hide an import.
    code = (
        'import importlib, sys\n'
        f'for name in {modules!r}:\n'
        '    importlib.import_module(name)\n'
        f'bad = sorted(m for m in sys.modules if m.split(".")[0] in {ROS_MODULES!r})\n'
        'print(",".join(bad))\n')
    result = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                            timeout=300)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == '', f'core imported ROS modules: {result.stdout}'


def test_no_core_source_mentions_rclpy() -> None:
    offenders = [p.name for p in CORE.rglob('*.py')
                 if 'import rclpy' in p.read_text() or 'from rclpy' in p.read_text()]
    assert offenders == []


def imported_modules(path: pathlib.Path) -> set[str]:
    """Every module a file imports, at any depth (function-level imports too), made absolute."""
    package = '.'.join(('magcla_ros', 'core', *path.relative_to(CORE).parent.parts))
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = package.split('.')[:len(package.split('.')) - node.level + 1] \
                if node.level else []
            module = '.'.join([*base, *([node.module] if node.module else [])])
            names.update([module, *(f'{module}.{alias.name}' for alias in node.names)])
    return names


def test_core_imports_nothing_from_the_layers_above_it() -> None:
    # The CLI, its commands, the nodes and the launcher are built on the core; the core calling
    # back up into them (even inside a function) would make it depend on what depends on it.
    above = ('magcla_ros.cli', 'magcla_ros.commands', 'magcla_ros.nodes', 'magcla_ros.launcher')
    offenders = sorted(f'{path.relative_to(CORE)}: {name}' for path in CORE.rglob('*.py')
                       for name in imported_modules(path)
                       if name in above or name.startswith(tuple(f'{a}.' for a in above)))
    assert offenders == []


def test_an_agent_node_runs_its_policy_without_torch_gymnasium_or_mujoco() -> None:
    # Six agents start with every graph, and an agent's actor runs in numpy: torch would cost
    # each of them seconds of CPU and 200 MB for nothing, gymnasium-robotics (which
    # registers all its envs on import) 0.4 s, and MuJoCo with the hand's MJCF file 0.24 s
    # (read only for inputs:=topics, the hand's joint names). A fresh interpreter builds a
    # real agent node and runs its policy once.
    from domains import new_domain

    from magcla_ros.launcher import graph_environment

    code = (
        'import sys\n'
        'import numpy as np\n'
        'import rclpy\n'
        'from magcla_ros.nodes.agent_node import AgentNode\n'
        "rclpy.init(args=['--ros-args', '-p', 'finger:=thumb', '-p', 'discovery_wait:=0.1'])\n"
        'node = AgentNode()\n'
        'policy = node.policy\n'
        'action = policy(np.zeros(policy.obs_dim), np.zeros(policy.goal_dim),\n'
        '                np.zeros(policy.n_actuators))\n'
        'assert action.shape == (policy.action_size,) and np.isfinite(action).all(), action\n'
        'node.destroy_node()\n'
        'rclpy.shutdown()\n'
        "print(sorted(m for m in ('torch', 'gymnasium', 'gymnasium_robotics', 'mujoco')\n"
        '             if m in sys.modules))\n')
    result = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                            timeout=120, env=graph_environment(new_domain()))
    assert result.returncode == 0, result.stdout + result.stderr
    assert result.stdout.splitlines()[-1:] == ['[]'], f'the agent imported {result.stdout}'
