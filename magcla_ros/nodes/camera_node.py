"""camera_node: a picture of the hand on ``/hand/image`` (sensor_msgs/CompressedImage).

Subscribes to the simulator's per-step state (``/hand/joint_states``, ``/object/odom``,
``/object/goal_pose``) and ``/episode/status``, and every ``1 / rate`` s draws the newest step
for which all four arrived (:class:`magcla_ros.core.render.scene.HandScene`, the camera of
``config/render.yaml``, the caption of ``magcla render``), encodes it as JPEG (or PNG) and
publishes it stamped with that step's time. A step is drawn at most once: a paused or finished
simulator gives no new pictures. The recorder records the topic like any other, so a bag holds
a video stream; Foxglove shows it in an Image panel. ``magcla launch --camera`` starts it.

It stays off the step path: its subscriptions are best effort (the simulator's reliable
writers wait for no acknowledgement from it) and raw (each step's messages are only kept as
bytes, the newest few per topic; decoded when a frame is drawn), Mesa draws on
``render_threads`` threads (``LP_NUM_THREADS``) and, once started, the process lowers its own
CPU priority by ``niceness``: where the step path keeps the cores busy (lockstep), the camera
publishes fewer pictures instead of slowing it. A message that does not decode is skipped
with a throttled warning.

Parameters: ``task`` (``block``), ``rate`` (Hz, 5.0), ``width``/``height`` (320),
``format`` (``jpeg`` | ``png``), ``jpeg_quality`` (80), ``caption`` (true), ``niceness`` (10),
``render_threads`` (1). Without offscreen OpenGL it exits with code 2 and one line naming the
packages to install.
"""
from __future__ import annotations

import io
import os
import sys
import time
from typing import Any

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from magcla_ros.core.env.hand import NO_FAULT, partition_from_model
from magcla_ros.core.env.observation import HandNames, split_tick
from magcla_ros.nodes import conversions, spinning, topics

KEPT_STEPS = 8
"""Newest steps kept per topic: enough that the four topics of one step are all there."""
STATE_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=KEPT_STEPS,
                       reliability=ReliabilityPolicy.BEST_EFFORT,
                       durability=DurabilityPolicy.VOLATILE)
"""Best effort: the simulator's reliable writers then keep no acknowledgements or resends for
the camera (a picture may miss a step; the next one is as good)."""
FORMATS = ('jpeg', 'png')
FRAME_ID = 'hand_camera'


class CameraNode(Node):
    """Draws the newest complete step at a fixed rate and publishes it compressed."""

    def __init__(self) -> None:
        super().__init__('camera_node')
        task = self.declare_parameter('task', 'block').value
        rate = float(self.declare_parameter('rate', 5.0).value)
        width = int(self.declare_parameter('width', 320).value)
        height = int(self.declare_parameter('height', 320).value)
        self.format = str(self.declare_parameter('format', 'jpeg').value).lower()
        self.jpeg_quality = int(self.declare_parameter('jpeg_quality', 80).value)
        self.caption = bool(self.declare_parameter('caption', True).value)
        niceness = int(self.declare_parameter('niceness', 10).value)
        threads = int(self.declare_parameter('render_threads', 1).value)
        if not 0 < rate <= 100:
            raise ValueError(f'rate must lie in (0, 100] Hz, got {rate}')
        if self.format not in FORMATS:
            raise ValueError(f'format must be one of {", ".join(FORMATS)}, got {self.format!r}')
        if not 1 <= self.jpeg_quality <= 95:
            raise ValueError(f'jpeg_quality must lie in 1..95, got {self.jpeg_quality}')
        if niceness < 0 or threads < 1:
            raise ValueError(f'niceness must be >= 0 and render_threads >= 1, got {niceness} '
                             f'and {threads}')
        # Before the GL context exists: Mesa's llvmpipe reads it when it starts its threads.
        os.environ.setdefault('LP_NUM_THREADS', str(threads))
        from magcla_ros.core.render.scene import HandScene
        from magcla_ros.core.render.settings import load_render_config

        self.scene = HandScene(task, width, height, load_render_config())
        self.joint_names = HandNames.from_model(self.scene.model).joints
        self.agents = partition_from_model(self.scene.model).agents
        self.kept: dict[str, dict[int, bytes]] = {}
        for topic, message_type in self._inputs().items():
            self.kept[topic] = {}
            self.create_subscription(message_type, topic,
                                     lambda data, topic=topic: self.keep(topic, data),
                                     STATE_QOS, raw=True)
        from sensor_msgs.msg import CompressedImage

        self.image_type = CompressedImage
        self.publisher = self.create_publisher(CompressedImage, topics.IMAGE, topics.IMAGE_QOS)
        self.drawn_tick: int | None = None
        self.published = 0
        self.busy_s = 0.0
        self.create_timer(1.0 / rate, self.draw)
        # Only now: the start-up (imports, OpenGL) at a low priority could take a minute on
        # busy cores, and no step waits for it.
        if niceness:
            os.nice(niceness)
        self.get_logger().info(
            f'camera: {width}x{height} {self.format} at {rate:g} Hz on {topics.IMAGE} '
            f'(OpenGL {self.scene.backend}, {os.environ["LP_NUM_THREADS"]} render thread(s), '
            f'niceness +{niceness})')

    @staticmethod
    def _inputs() -> dict[str, Any]:
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseStamped
        from nav_msgs.msg import Odometry
        from sensor_msgs.msg import JointState

        return {topics.JOINT_STATES: JointState, topics.OBJECT_ODOM: Odometry,
                topics.GOAL_POSE: PoseStamped, topics.EPISODE_STATUS: DiagnosticArray}

    def keep(self, topic: str, data: bytes) -> None:
        """Keep the bytes of a state message under its step (the newest ``KEPT_STEPS``)."""
        from magcla_ros.nodes.recorder_node import header_stamp

        stamp = header_stamp(bytes(data))
        if stamp is None:
            return
        kept = self.kept[topic]
        kept[conversions.stamp_to_tick(stamp)] = bytes(data)
        while len(kept) > KEPT_STEPS:
            del kept[min(kept)]

    def newest_complete_tick(self) -> int | None:
        """Return the newest step every input topic has, or None."""
        common = set.intersection(*(set(kept) for kept in self.kept.values()))
        return max(common) if common else None

    def draw(self) -> None:
        """Draw the newest complete step (once) and publish it."""
        tick = self.newest_complete_tick()
        if tick is None or tick == self.drawn_tick:
            return
        self.drawn_tick = tick
        started = time.monotonic()
        try:
            image = self.picture(tick)
        except ValueError as error:  # MessageError included: a state that does not decode
            self.get_logger().warning(f'step not drawn: {error}', throttle_duration_sec=5.0)
            return
        message = self.image_type()
        message.header.stamp = conversions.tick_to_stamp(tick)
        message.header.frame_id = FRAME_ID
        message.format = self.format
        message.data = image
        try:
            self.publisher.publish(message)
        except Exception:  # noqa: B902 - rclpy's RCLError: SIGINT shut the context meanwhile
            if self.context.ok():
                raise
            return
        self.published += 1
        self.busy_s += time.monotonic() - started

    def picture(self, tick: int) -> bytes:
        """Decode the step's messages, draw it, return the encoded image."""
        from PIL import Image
        from rclpy.serialization import deserialize_message

        from magcla_ros.bag.episodes import checked_status
        from magcla_ros.core.render.compose import draw_caption
        from magcla_ros.core.render.episodes import disabled_fingers, step_info
        from magcla_ros.core.render.scene import OBJECT_POSE

        classes = self._inputs()
        messages = {}
        for topic, cls in classes.items():
            try:
                messages[topic] = deserialize_message(self.kept[topic][tick], cls)
            except Exception as error:  # noqa: B902 - rmw errors have no common class
                raise ValueError(f'{topic} does not decode: {error}') from None
        observation, goal, _ = conversions.observation_from_messages(
            messages[topics.JOINT_STATES], messages[topics.OBJECT_ODOM],
            messages[topics.GOAL_POSE], self.joint_names, tick)
        frame = self.scene.frame_of_observation(observation, goal)
        if self.caption:
            status = checked_status(messages[topics.EPISODE_STATUS])
            episode, step = split_tick(tick)
            info = step_info(step, observation[OBJECT_POSE], goal,
                             bool(status.get('success', False)),
                             disabled_fingers(str(status.get('faults', NO_FAULT)), self.agents))
            frame = draw_caption(frame, f'episode {episode}, seed {status.get("seed")}', info)
        buffer = io.BytesIO()
        image = Image.fromarray(frame)
        if self.format == 'jpeg':
            image.save(buffer, format='JPEG', quality=self.jpeg_quality)
        else:
            image.save(buffer, format='PNG')
        return buffer.getvalue()

    def destroy_node(self) -> None:
        """Say how much was drawn and at what cost, free the GL context."""
        each = 1e3 * self.busy_s / self.published if self.published else 0.0
        # print: the node's logger may already be gone with the context (SIGINT).
        print(f'camera_node: published {self.published} images, {each:.1f} ms each to draw '
              'and encode', flush=True)
        self.scene.close()
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    """Run the camera until SIGINT/SIGTERM; 2 for a bad parameter or no OpenGL."""
    from magcla_ros.core.render.opengl import RenderUnavailable

    return spinning.run_node('camera_node', CameraNode, (ValueError, RenderUnavailable), args)


if __name__ == '__main__':
    sys.exit(main())
