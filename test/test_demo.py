"""`magcla demo` (the README's main command) runs both phases through the real graph."""
import os
import pathlib
import subprocess
import sys

from domains import new_domain
import pytest


@pytest.mark.slow
def test_demo_runs_healthy_then_thumb_disabled_through_fault_topic(
        model: pathlib.Path, tmp_path: pathlib.Path) -> None:
    from diagnostic_msgs.msg import DiagnosticStatus
    from rclpy.serialization import deserialize_message

    from magcla_ros.bag.reader import read_messages

    def active_fault_sets(bag: pathlib.Path) -> set[str]:
        return {deserialize_message(m.data, DiagnosticStatus).message
                for m in read_messages(bag) if m.topic == '/faults/active'}

    bags = tmp_path / 'bags'
    # A domain claimed for it (domains.py): one it picked itself could be one another xdist
    # worker has just claimed (choose_domain's own pick: test_bad_input).
    env = {**os.environ, 'ROS_DOMAIN_ID': str(new_domain())}
    magcla = pathlib.Path(sys.executable).with_name('magcla')
    result = subprocess.run(
        [str(magcla), 'demo', '--model', str(model), '--episodes', '1', '--bag-dir', str(bags)],
        env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    out = result.stdout
    assert '=== healthy ===' in out and '=== thumb disabled through /fault ===' in out
    assert 'fault request sent: thumb' in out
    summary = out.split('=== magcla demo: summary')[1]
    assert 'healthy' in summary and 'success' in summary
    recorded = sorted(bags.glob('*.mcap'))
    assert len(recorded) == 2, recorded
    for bag in recorded:
        report = bags / f'{bag.stem}_report' / f'{bag.stem}_report.md'
        assert report.is_file() and str(report) in summary
        assert list(report.parent.glob('*.png')), 'the bag report has no plot'
    assert 'thumb' in (bags / f'{recorded[1].stem}_report'
                       / f'{recorded[1].stem}_report.md').read_text()
    # One short video per phase beside its bag: its first episode, drawn from the bag.
    from magcla_ros.core.render.files import read_video
    from magcla_ros.core.render.settings import load_render_config

    config = load_render_config()
    for bag in recorded:
        video = bag.with_suffix('.mp4')
        assert f'video: {video}' in summary
        size, frames = read_video(video)
        assert size == (config.width, config.height) and len(frames) == 101
    # The bags show the latched fault state of each phase.
    assert active_fault_sets(recorded[0]) == {'none'}
    assert 'thumb' in active_fault_sets(recorded[1])
