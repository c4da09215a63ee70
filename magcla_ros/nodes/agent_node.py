"""agent_node: one finger's actor (one process per agent), answering every simulator step.

``agent_node --ros-args -p finger:=thumb`` loads only the thumb's actor (``load_agent_policy``)
of the shipped default policy (``config/graph.yaml`` ``launch.model``, found in the checkout or
in ``share/magcla_ros/models`` of an install: :mod:`magcla_ros.core.files.shipped`); ``-p model:=``
names another exported model. For each step it takes the state, the goal and, for MAGCLA, the
effective actions of itself and its neighbours at the previous step (zeros at step 0), runs
the actor and publishes ``/agents/<finger>/command``: its actuators' normalized actions,
stamped with the step it answers. ``finger:=all`` runs a single-policy model (DDPG) in one node.

Where the inputs come from (parameter ``inputs``):

- ``observation`` (default): ``/agents/observation``, one ``std_msgs/Float64MultiArray`` per
  step with all of them. One message instead of four: on this rmw every received message costs
  an agent more CPU than its actor (docs/graph.md).
- ``topics``: the human-readable topics, for a state that comes from elsewhere (a real hand's
  driver): ``/hand/joint_states``, ``/object/odom``, ``/object/goal_pose`` and, for MAGCLA,
  ``/agents/effective`` (all actuators in one message).

Both give the same actions bit for bit (the same float64 values travel either way). A model
trained with ``fault_input`` also reads which agents the simulator holds open at each step,
which only ``/agents/observation`` carries (its ``disabled`` segment): such a model runs with
``inputs:=observation`` only.

Parameters: ``finger`` (required), ``model`` (default: the shipped policy), ``task`` (refuse a
model of another task; empty: no check; ``magcla launch`` sets it), ``inputs``, ``noise`` (std
of Gaussian exploration noise added to the actions, clipped to [-1, 1]; 0 for evaluation),
``seed`` (of that noise), ``discovery_wait`` (s: at start-up, look this long for another agent
of the same finger on the domain and refuse to run beside it; 0: do not look).

A message that fails validation is dropped with a throttled warning (if the step's real one
never comes, the simulator holds the finger open). A simulator that restarts (its ticks go
back) is followed: buffers are reset.
"""
from __future__ import annotations

import collections
import time
from typing import NoReturn

import numpy as np
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rclpy.qos import QoSProfile
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from magcla_ros.core.env.hand import partition_from_model
from magcla_ros.core.env.observation import HandNames, split_tick
from magcla_ros.core.env.tasks import EPISODE_STEPS, get_task, load_hand_model
from magcla_ros.nodes import conversions, spinning, topics
from magcla_ros.nodes.parameter_checks import check_agent_parameters

BUFFERED_TICKS = 64
"""Steps of partial input kept; older ones are dropped (a step that never completed)."""
RESTART_TICKS = 3
"""A state this many ticks older than the newest seen means the simulator restarted."""
STATE_PARTS = ('joints', 'odom', 'goal')
INPUTS = ('observation', 'topics')


def _subscription_qos(profile: QoSProfile, depth: int = 10) -> QoSProfile:
    """Copy the publisher's profile with a short reader history (late joiners need the latest)."""
    return QoSProfile(history=profile.history, depth=depth, reliability=profile.reliability,
                      durability=profile.durability)


class AgentNode(Node):
    """One agent: its actor, its inputs, its command publisher."""

    def __init__(self) -> None:
        super().__init__('agent_node')
        started = time.monotonic()  # discovery of the domain's other nodes runs from here on
        self.finger = self.declare_parameter('finger', '').value
        model_name = self.declare_parameter('model', '').value
        noise = float(self.declare_parameter('noise', 0.0).value)
        seed = int(self.declare_parameter('seed', 0).value)
        inputs = self.declare_parameter('inputs', 'observation').value
        expected_task = self.declare_parameter('task', '').value
        discovery_wait = float(self.declare_parameter(
            'discovery_wait', spinning.DISCOVERY_WAIT_S).value)
        if not self.finger:
            raise ValueError('parameter finger is required, e.g. --ros-args -p finger:=thumb '
                             '(wrist, thumb, index, middle, ring or little; all for a '
                             'single-policy model)')
        if inputs not in INPUTS:
            raise ValueError(f'inputs must be one of {INPUTS}, got {inputs!r}')
        check_agent_parameters({'noise': noise, 'discovery_wait': discovery_wait})
        # Imported here, not at the top: the model loads while the discovery runs.
        from magcla_ros.core.files.shipped import default_model, find_model
        from magcla_ros.core.learning.policy import load_agent_policy

        model_dir = (find_model(model_name) if model_name
                     else default_model(expected_task or None)).resolve()
        # A model of another task of the same hand would run (same shapes) and fail silently.
        self.policy = load_agent_policy(model_dir, self.finger,
                                        expect={'task': expected_task} if expected_task else None)
        if self.policy.fault_input and inputs != 'observation':
            # Its actor reads which agents are held open at each step: only the simulator's
            # observation says so, for the very step it executes (the evaluator's semantics).
            raise ValueError(f'{model_dir} is a fault_input model (its actors read the fault '
                             'set of each step, which only /agents/observation carries): '
                             'run it with inputs:=observation')
        # Two agents of one finger would both answer every step: refuse to be the second.
        spinning.refuse_if_taken(self, f'another agent for {self.finger}',
                                 topics.command_topic(self.finger), started, discovery_wait)
        self.noise = noise
        self.rng = np.random.default_rng(seed)
        self.n_actuators = self.policy.n_actuators
        task = get_task(self.policy.manifest['task'])  # one of the hand's (not the toy task)
        if inputs == 'topics':
            # Only the human-readable topics need the hand's own names: its MJCF file, through
            # MuJoCo (importing and loading it cost an agent 0.24 s of CPU, a third of its
            # start-up, six times a graph).
            hand_model = load_hand_model(task)
            self.joint_names = HandNames.from_model(hand_model).joints
            self.actuator_names = partition_from_model(hand_model).actuator_names
        layout_agents = self.policy.manifest['layout']['agents']
        observed = set(self.policy.observed_actuators.tolist())
        # Whose effective actions the actor reads: the fingers owning an observed actuator (in
        # the model's layout: the hand's partition it was trained and exported with).
        self.observed_fingers = tuple(
            f for f in self.policy.manifest['agents']
            if observed & set(layout_agents[f]['actuators']))
        self.states: collections.OrderedDict[int, dict[str, np.ndarray]] = \
            collections.OrderedDict()
        self.effective: collections.OrderedDict[int, np.ndarray] = collections.OrderedDict()
        self.newest_tick = -1

        state_qos = _subscription_qos(topics.STEP_QOS)
        if inputs == 'observation':
            self.create_subscription(Float64MultiArray, topics.OBSERVATION,
                                     self.on_observation, state_qos)
        else:
            self.create_subscription(JointState, topics.JOINT_STATES,
                                     lambda m: self.on_state('joints', m), state_qos)
            self.create_subscription(Odometry, topics.OBJECT_ODOM,
                                     lambda m: self.on_state('odom', m), state_qos)
            self.create_subscription(PoseStamped, topics.GOAL_POSE,
                                     lambda m: self.on_state('goal', m), state_qos)
        if inputs == 'topics' and self.observed_fingers:
            # One combined message per step instead of one per observed finger: every
            # received message costs the agent more than the actor itself (docs/graph.md).
            self.create_subscription(JointState, topics.EFFECTIVE, self.on_effective,
                                     state_qos)
        self.command_pub = self.create_publisher(
            JointState, topics.command_topic(self.finger), topics.COMMAND_QOS)
        self.get_logger().info(
            f'{self.finger}: {self.policy.manifest["algo"]} actor of {model_dir}'
            f'{"" if model_name else " (the shipped default)"} '
            f'({len(self.policy.actuators)} actuators; previous actions of '
            f'{", ".join(self.observed_fingers) or "nobody"}; inputs {inputs}; noise {noise})')

    def on_observation(self, message: Float64MultiArray) -> None:
        """Take a step's inputs (state, goal, previous actions, fault set) and answer it."""
        fault_agents = self.policy.fault_agents
        try:
            obs, goal, previous, tick, disabled = conversions.observation_from_array_message(
                message, self.n_actuators,
                n_agents=len(fault_agents) if self.policy.fault_input else None)
            if self.policy.fault_input and disabled is None:
                raise conversions.MessageError(
                    'no disabled segment: this model reads which agents are held open')
        except conversions.MessageError as error:
            self.get_logger().warning(f'dropped observation: {error}',
                                      throttle_duration_sec=1.0)
            return
        self._follow_restart(tick)
        _, step = split_tick(tick)
        if step >= EPISODE_STEPS:  # the terminal state of an episode: nothing to answer
            return
        # float32 as the effective actions are (exact: they were widened from float32).
        self.act(tick, obs, goal, previous.astype(np.float32),
                 disabled if self.policy.fault_input else None)

    def _follow_restart(self, tick: int) -> None:
        if tick < self.newest_tick - RESTART_TICKS:
            self.get_logger().info('the simulator restarted (its time went back); following')
            self.states.clear()
            self.effective.clear()
            self.newest_tick = tick
        self.newest_tick = max(self.newest_tick, tick)

    def on_state(self, part: str, message: JointState | Odometry | PoseStamped) -> None:
        """Take one of the three state messages of a step: check it now, use it when all are in."""
        try:
            tick = conversions.stamp_to_tick(message.header.stamp)
            if part == 'joints':
                values = conversions.joints_from_message(message, self.joint_names)
            elif part == 'odom':
                values = conversions.object_from_message(message)
            else:
                values = conversions.goal_from_message(message)
        except conversions.MessageError as error:
            self.get_logger().warning(f'dropped {part} message: {error}',
                                      throttle_duration_sec=1.0)
            return
        self._follow_restart(tick)
        self._bounded_entry(self.states, tick, {})[part] = values
        self.try_act(tick)

    def on_effective(self, message: JointState) -> None:
        """Take the executed action of a step (all actuators: ours and our neighbours')."""
        try:
            actions, tick = conversions.actions_from_message(
                message, self.actuator_names)
        except conversions.MessageError as error:
            self.get_logger().warning(f'dropped effective action: {error}',
                                      throttle_duration_sec=1.0)
            return
        self.effective[tick] = actions
        while len(self.effective) > BUFFERED_TICKS:
            self.effective.popitem(last=False)
        self.try_act(tick + 1)

    @staticmethod
    def _bounded_entry(buffer: collections.OrderedDict, tick: int, empty: dict) -> dict:
        if tick not in buffer:
            buffer[tick] = empty
            while len(buffer) > BUFFERED_TICKS:
                buffer.popitem(last=False)
        return buffer[tick]

    def try_act(self, tick: int) -> None:
        """Answer ``tick`` if its state and the previous step's actions are all here."""
        parts = self.states.get(tick)
        if parts is None or any(p not in parts for p in STATE_PARTS):
            return
        _, step = split_tick(tick)
        if step >= EPISODE_STEPS:  # the terminal state of an episode: nothing to answer
            del self.states[tick]
            return
        previous = np.zeros(self.n_actuators, dtype=np.float32)
        if step > 0 and self.observed_fingers:
            executed = self.effective.get(tick - 1)
            if executed is None:
                return  # wait for the previous step's actions
            # The actor reads only its observed actuators; the rest is as the evaluator's.
            previous[:] = executed
        del self.states[tick]
        self.effective.pop(tick - 1, None)
        self.act(tick, np.concatenate([parts['joints'], parts['odom']]), parts['goal'], previous)

    def act(self, tick: int, obs: np.ndarray, goal: np.ndarray, previous: np.ndarray,
            disabled: np.ndarray | None = None) -> None:
        """Run the actor (plus exploration noise) and publish the command for ``tick``.

        ``disabled``: the step's mask over ``policy.fault_agents`` (a ``fault_input`` model).
        """
        actions = self.policy(obs, goal, previous, disabled)
        if self.noise > 0:
            actions = np.clip(actions + self.rng.normal(0.0, self.noise, actions.shape),
                              -1.0, 1.0).astype(np.float32)
        self.command_pub.publish(
            conversions.action_message(self.policy.actuator_names, actions, tick))


def main(args: list[str] | None = None) -> NoReturn:
    """Run one agent until SIGINT/SIGTERM, then end the process (``spinning.exit_after``)."""
    # ValueError covers PolicyError (a bad model).
    spinning.exit_after(lambda: spinning.run_node('agent_node', AgentNode, (ValueError,), args))


if __name__ == '__main__':
    main()
