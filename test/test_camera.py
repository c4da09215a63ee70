"""camera_node in a real graph: decodable pictures on /hand/image, recorded, and the bag's video.

The graph (simulator, six agents, fault node, recorder, camera) runs as processes on its own
ROS_DOMAIN_ID, started by ``magcla launch``'s code (test_graph's ``Graph``), with a freshly
exported untrained model. The bag it records is drawn with ``magcla bag render``'s code and
compared with the evaluator's episode of the same seed drawn live: the graph is bit-exact with
the evaluator, so the frames must agree.
"""
from __future__ import annotations

import io
import pathlib
import subprocess

import numpy as np
from domains import new_domain
import pytest

from magcla_ros.commands.launch import GraphOptions
from test_graph import Graph, Listener

pytestmark = pytest.mark.slow
SIZE = 64


def test_camera_node_publishes_decodable_pictures_that_the_bag_keeps(
        model: pathlib.Path, tmp_path: pathlib.Path) -> None:
    from PIL import Image
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import CompressedImage

    from magcla_ros.bag.reader import read_messages
    from magcla_ros.commands.render import render_bag
    from magcla_ros.core.evaluation.evaluate import TEST_SEED_BASE
    from magcla_ros.core.render.episodes import episode_frames, FaultPlan, live_episodes
    from magcla_ros.core.render.scene import HandScene
    from magcla_ros.core.render.settings import load_render_config
    from magcla_ros.nodes import conversions, topics

    bags = tmp_path / 'bags'
    running = Graph(GraphOptions(model=str(model), episodes=0, record=True, bag_dir=str(bags),
                                 agent_timeout=5.0, camera=True,
                                 # Full priority: on a busy machine a low one would
                                 # leave it few pictures to check (bench_graph measures it).
                                 camera_overrides={'rate': 20.0, 'width': SIZE,
                                                   'height': SIZE, 'niceness': 0}), tmp_path)
    running.launcher.start()
    listener = Listener(running.domain)
    try:
        listener.listen(CompressedImage, topics.IMAGE, topics.IMAGE_QOS)
        running.wait_until(lambda: len(running.episodes()) >= 2
                           and len(listener.got(topics.IMAGE)) >= 5, 180,
                           'two episodes and five pictures')
        pictures = listener.got(topics.IMAGE)
    finally:
        listener.close()
        running.launcher.stop()
    assert running.launcher.exit_codes['camera'] == 0, running.text()
    assert 'camera: 64x64 jpeg at 20 Hz on /hand/image' in running.text()
    assert 'published' in running.text()  # it stopped cleanly and said so
    ticks = [conversions.stamp_to_tick(p.header.stamp) for p in pictures]
    assert ticks == sorted(set(ticks))  # each step drawn at most once, in order
    for picture in pictures:
        assert picture.format == 'jpeg' and picture.header.frame_id == 'hand_camera'
        with Image.open(io.BytesIO(bytes(picture.data))) as image:
            assert image.format == 'JPEG' and image.size == (SIZE, SIZE)
            assert np.asarray(image.convert('RGB')).std() > 10

    # The recorder kept the stream; the bag's states draw the evaluator's episode.
    (bag,) = bags.glob('*.mcap')
    recorded = [m for m in read_messages(bag) if m.topic == topics.IMAGE]
    assert recorded and all(m.type_name == 'sensor_msgs/msg/CompressedImage' for m in recorded)
    first = deserialize_message(recorded[0].data, CompressedImage)
    assert bytes(first.data)[:2] == b'\xff\xd8'  # a JPEG
    config = load_render_config({'width': SIZE, 'height': SIZE})
    _, _, (from_bag, *_) = render_bag(bag, [0], tmp_path / 'episode0.mp4', config)
    (live,) = live_episodes(model, [TEST_SEED_BASE], FaultPlan())
    with HandScene('block', SIZE, SIZE) as scene:
        worst = max(int(np.abs(a.astype(int) - b.astype(int)).max()) for a, b in zip(
            episode_frames(scene, from_bag), episode_frames(scene, live)))
    assert worst <= 2, f'largest pixel difference {worst}'
    assert (tmp_path / 'episode0.mp4').stat().st_size > 1000


def test_camera_node_refuses_bad_parameters_with_one_line() -> None:
    import sys

    from magcla_ros.launcher import graph_environment, node_command

    domain = new_domain()
    for parameters, message in (({'format': 'bmp'}, 'format must be one of jpeg, png'),
                                ({'rate': 0.0}, 'rate must lie in (0, 100]'),
                                ({'width': 63}, 'width: must be an even number')):
        result = subprocess.run(node_command('camera_node', parameters),
                                env=graph_environment(domain), capture_output=True, text=True,
                                timeout=120)
        assert result.returncode == 2, result.stderr
        assert message in result.stderr and 'Traceback' not in result.stderr, sys.executable
