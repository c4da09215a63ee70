"""The package builds with colcon as on a ROS 2 Jazzy install, and `ros2 run` would find it."""
import os
import pathlib
import shutil
import signal
import subprocess
import sys

from domains import new_domain
import pytest

REPO = pathlib.Path(__file__).resolve().parents[1]
NODE_EXECUTABLES = ('sim_node', 'agent_node', 'fault_node', 'recorder_node', 'camera_node',
                    'foxglove_node', 'magcla')


@pytest.mark.slow
def test_colcon_build_installs_node_executables_and_ament_index(tmp_path: pathlib.Path) -> None:
    colcon = pathlib.Path(sys.executable).with_name('colcon')
    if not colcon.exists():
        colcon = pathlib.Path(shutil.which('colcon') or 'colcon')
    # Build from a copy so the test never writes build/ or install/ into the checkout. Not
    # results/: the package installs nothing from it, and a campaign running beside the test
    # renames files in results/<run>-partial/ every minute, which a copy can trip over.
    source = tmp_path / 'src' / 'magcla_ros'
    shutil.copytree(REPO, source, ignore=shutil.ignore_patterns(
        '.venv', '.git', 'build', 'install', 'log', 'bags', 'runs', 'results', '__pycache__',
        '*.egg-info'))
    result = subprocess.run(
        [str(colcon), 'build', '--base-paths', str(tmp_path / 'src'),
         '--build-base', str(tmp_path / 'build'), '--install-base', str(tmp_path / 'install')],
        cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    prefix = tmp_path / 'install' / 'magcla_ros'
    for name in NODE_EXECUTABLES:
        executable = prefix / 'lib' / 'magcla_ros' / name
        assert executable.is_file() and os.access(executable, os.X_OK), executable
    assert (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages'
            / 'magcla_ros').is_file()
    assert (prefix / 'share' / 'magcla_ros' / 'package.xml').is_file()
    assert (prefix / 'share' / 'magcla_ros' / 'config' / 'hand.yaml').is_file()
    # /hand/markers' meshes, where package://magcla_ros/meshes/hand/... resolves (RViz).
    assert (prefix / 'share' / 'magcla_ros' / 'meshes' / 'hand' / 'palm.stl').is_file()

    # What `ros2 run magcla_ros magcla --help` does after sourcing the workspace: find the
    # package prefix through the ament index, then run lib/<package>/<executable>.
    script = (
        f'. {tmp_path}/install/setup.sh && {sys.executable} -c "'
        'from ament_index_python.packages import get_package_prefix; '
        "print(get_package_prefix('magcla_ros'))\" > prefix.txt && "
        '"$(cat prefix.txt)/lib/magcla_ros/magcla" --help')
    env = {k: v for k, v in os.environ.items() if k not in ('PYTHONPATH', 'MAGCLA_CONFIG_DIR')}
    env['AMENT_PREFIX_PATH'] = str(pathlib.Path(sys.prefix))
    run = subprocess.run(['bash', '-c', script], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stdout + run.stderr
    assert pathlib.Path((tmp_path / 'prefix.txt').read_text().strip()) == prefix
    assert 'usage: magcla' in run.stdout

    # The shipped policy is installed, and an agent started from the install space with only
    # its finger (the design's command) loads it from there.
    shipped = prefix / 'share' / 'magcla_ros' / 'models' / 'block-magcla-sher-paper-4w'
    assert (shipped / 'manifest.json').is_file() and (shipped / 'thumb.safetensors').is_file()

    env.update(ROS_DOMAIN_ID=str(new_domain()), PYTHONUNBUFFERED='1',
               ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    agent = subprocess.Popen(
        ['bash', '-c', f'. {tmp_path}/install/setup.sh && exec '
                       f'{prefix}/lib/magcla_ros/agent_node --ros-args -p finger:=thumb'],
        cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    try:
        for line in agent.stdout:  # until it runs (or exits)
            lines.append(line)
            if 'actor of' in line:
                break
        agent.send_signal(signal.SIGINT)
        lines += agent.communicate(timeout=60)[0].splitlines(keepends=True)
    finally:
        if agent.poll() is None:
            agent.kill()
            agent.wait()
    # The messages are whole strings: pytest would cut a list's repr to a line.
    output = ''.join(lines)
    assert f'thumb: magcla actor of {shipped} (the shipped default)' in output, output
    assert agent.returncode == 0, output


def test_package_xml_declares_ament_python_and_message_dependencies() -> None:
    text = (REPO / 'package.xml').read_text()
    assert '<package format="3">' in text
    assert '<build_type>ament_python</build_type>' in text
    for dependency in ('rclpy', 'std_msgs', 'sensor_msgs', 'geometry_msgs', 'nav_msgs',
                       'diagnostic_msgs', 'visualization_msgs', 'std_srvs', 'rosgraph_msgs'):
        assert f'<exec_depend>{dependency}</exec_depend>' in text, dependency
    setup_cfg = (REPO / 'setup.cfg').read_text()
    assert 'install_scripts=$base/lib/magcla_ros' in setup_cfg
    assert (REPO / 'resource' / 'magcla_ros').is_file()


def test_models_are_found_from_any_folder_and_a_missing_one_names_where_it_looked(
        tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from magcla_ros.core.files.shipped import default_model, find_model
    from magcla_ros.core.learning.policy import PolicyError

    monkeypatch.chdir(tmp_path)  # no models/ here: found in the checkout
    assert find_model('models/block-magcla-sher') == REPO / 'models' / 'block-magcla-sher'
    shipped = REPO / 'models' / 'block-magcla-sher-paper-4w'
    assert default_model() == default_model('block') == shipped
    with pytest.raises(PolicyError) as missing:
        find_model('models/nope')
    for looked_in in (tmp_path / 'models' / 'nope', REPO / 'models' / 'nope'):
        assert str(looked_in) in str(missing.value)
    monkeypatch.chdir(REPO)  # the working folder is the checkout: named once
    with pytest.raises(PolicyError) as missing:
        find_model('models/nope')
    assert str(missing.value).count(str(REPO / 'models' / 'nope')) == 1
    with pytest.raises(PolicyError, match='no shipped policy for task egg'):
        default_model('egg')
