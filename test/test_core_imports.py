"""The core is ROS-free: importing every core module loads no rclpy and no message package."""
import pathlib
import subprocess
import sys

CORE = pathlib.Path(__file__).resolve().parents[1] / 'magcla_ros' / 'core'
ROS_MODULES = ('rclpy', 'std_msgs', 'sensor_msgs', 'geometry_msgs', 'nav_msgs',
               'diagnostic_msgs', 'visualization_msgs', 'rosgraph_msgs', 'std_srvs',
               'builtin_interfaces', 'rosidl_runtime_py')


def test_core_modules_import_without_any_ros_module() -> None:
    # Subpackages too (core/training/).
    modules = sorted('.'.join(('magcla_ros', 'core', *p.relative_to(CORE).with_suffix('').parts))
                     for p in CORE.rglob('*.py') if p.stem != '__init__')
    assert {'magcla_ros.core.hand', 'magcla_ros.core.training.loop'} <= set(modules)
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
