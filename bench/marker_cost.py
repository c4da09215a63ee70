"""The simulator's per-step marker work, in one process: build /hand/markers, then serialize it.

Run in a tree of the code (PYTHONPATH=<tree>): before (e4e6ed8: spheres and lines, a Python
MarkerArray refreshed and converted at publish) and after (mesh markers: the CDR patched in
place, published as bytes). Best of 5 repeats of 2,000 steps.

    PYTHONPATH=/tmp/old .venv/bin/python bench/marker_cost.py
"""
import time

from rclpy.serialization import serialize_message

from magcla_ros.core.env.hand_env import HandEnv
from magcla_ros.core.env.observation import HandNames
from magcla_ros.nodes import markers

env = HandEnv('block')
obs = env.reset(1)
after = 'data' in markers.MarkerBuilder.update.__code__.co_varnames[:2]
builder = (markers.MarkerBuilder(env.model) if after
           else markers.MarkerBuilder(HandNames.from_model(env.model)))


def step() -> bytes:
    """One step's marker work up to the bytes a publisher sends."""
    if after:
        return builder.update(env.data, obs['achieved_goal'], obs['desired_goal'], 5)
    return serialize_message(builder.update(env.data.xpos, obs['achieved_goal'],
                                            obs['desired_goal'], 5))


best = float('inf')
for _ in range(5):
    started = time.perf_counter()
    for _ in range(2000):
        data = step()
    best = min(best, (time.perf_counter() - started) / 2000)
print(f'{"after" if after else "before"} ({markers.__file__}): {1e6 * best:.0f} us per step '
      f'to build and serialize /hand/markers, {len(data)} bytes')
