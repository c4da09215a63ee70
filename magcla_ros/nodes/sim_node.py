"""sim_node: steps the MuJoCo task (HandEnv) and publishes every control step.

Per step (``tick``, see :mod:`magcla_ros.nodes.conversions`), in this order: the effective
actions of the step just executed (``/agents/effective``, then ``/agents/<finger>/effective``),
then ``/agents/observation`` (the step's state, goal and previous actions in one message: what
the agents read), ``/clock``, the state (``/hand/joint_states``, ``/object/odom``,
``/object/goal_pose``), ``/episode/status`` and ``/hand/markers``. Agents answer a state with
``/agents/<agent>/command`` stamped with its tick.

Modes (parameter ``mode``):

- ``lockstep``: a step waits for every live agent's command for that tick, at most
  ``agent_timeout`` s; an agent that misses it is a malfunction (its finger held open) and is
  marked stale (``/diagnostics``) and not waited for until a command of it arrives again.
  Bit for bit the evaluator.
- ``realtime``: steps every ``period`` s with the latest command of each agent; one older than
  ``agent_timeout`` counts as missing (finger open).

Start-up: the simulator first looks ``discovery_wait`` s for another simulator on its ROS
domain and refuses to run beside one (exit code 2; 0: do not look). Then, in both modes, the
first step waits for every agent, logging ``waiting for agents: thumb, ring`` every
``command_gate.WAITING_LOG_PERIOD_S`` s, so nodes started by hand come together in any order
and with any delay; ``startup_timeout`` > 0 bounds that wait (the launchers set it: an agent
that never came is then held open like a dead one). From the first step on the rules above apply.

These rules live in :mod:`magcla_ros.nodes.command_gate` (the agents' state, no topics);
the ``results_path`` records in :mod:`magcla_ros.nodes.run_report`.

The executed action is ``apply_faults(commands, requested | schedule(step))`` cast to float32,
exactly what :func:`magcla_ros.core.evaluation.evaluate.run_trial` executes; the fault set comes
latched from ``fault_node`` (``/faults/active``). Services: ``/sim/reset`` (Trigger: end the
episode), ``/sim/pause`` (SetBool), ``/sim/step`` (Trigger: one step while paused).

Other parameters: ``task``, ``seed`` (episode i uses ``seed + i``; default the test set's
first seed), ``episodes`` (0: run until stopped), ``agents`` (``''``: the six fingers, ``all``:
one single-policy agent), ``wait_for_faults`` (lockstep: wait for the latched fault state before
the first step), ``markers_every``, ``recorder_lag_steps`` (lockstep: once a recorder reports on
``/recorder/progress``, a step waits while the bag is more than this many steps behind, at
most ``recorder_timeout`` s, so a slow recorder slows the graph instead of losing steps; 0:
never wait), ``late_threshold`` (realtime: a step starting later than
this after its deadline is late), ``results_path`` (JSON lines: one per episode, then a
summary).
"""
from __future__ import annotations

import hashlib
import pathlib
import sys
import threading
import time
import traceback
from typing import Any, NoReturn

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Odometry
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import SetBool, Trigger
from visualization_msgs.msg import MarkerArray

from magcla_ros.core.env.fault_schedule import FaultSchedule, format_faults, scheduled_faults
from magcla_ros.core.env.hand import SINGLE_AGENT
from magcla_ros.core.env.hand_env import EPISODE_STEPS, HandEnv, is_success
from magcla_ros.core.env.observation import HandNames, split_tick, tick_of
from magcla_ros.core.evaluation.evaluate import TEST_SEED_BASE
from magcla_ros.nodes import conversions, spinning, topics
from magcla_ros.nodes.command_gate import AgentLink, CommandGate
from magcla_ros.nodes.markers import MarkerBuilder
from magcla_ros.nodes.parameter_checks import check_sim_parameters
from magcla_ros.nodes.run_report import RunReport

DEADLINE_SPIN_S = 0.002
"""Realtime: the last part of the wait for a step's deadline is spent spinning, not asleep."""


class SimNode(Node):
    """The simulator: one HandEnv, stepped in lockstep with the agents or in real time."""

    def __init__(self) -> None:
        super().__init__('sim_node')
        started = time.monotonic()  # discovery of the domain's other nodes runs from here on
        self.task = self.declare_parameter('task', 'block').value
        self.seed_base = int(self.declare_parameter('seed', TEST_SEED_BASE).value)
        self.episodes = int(self.declare_parameter('episodes', 0).value)
        self.mode = self.declare_parameter('mode', 'lockstep').value
        agents_text = self.declare_parameter('agents', '').value
        self.agent_timeout = float(self.declare_parameter('agent_timeout', 0.5).value)
        self.startup_timeout = float(self.declare_parameter('startup_timeout', 0.0).value)
        discovery_wait = float(self.declare_parameter(
            'discovery_wait', spinning.DISCOVERY_WAIT_S).value)
        self.wait_for_faults = bool(self.declare_parameter('wait_for_faults', False).value)
        self.period = float(self.declare_parameter('period', conversions.CONTROL_DT).value)
        self.late_threshold = float(self.declare_parameter('late_threshold', 0.005).value)
        self.markers_every = int(self.declare_parameter('markers_every', 1).value)
        self.recorder_lag_steps = int(self.declare_parameter('recorder_lag_steps', 50).value)
        self.recorder_timeout = float(self.declare_parameter('recorder_timeout', 2.0).value)
        results_path = self.declare_parameter('results_path', '').value
        check_sim_parameters({
            'mode': self.mode, 'period': self.period, 'agent_timeout': self.agent_timeout,
            'seed': self.seed_base, 'episodes': self.episodes,
            'startup_timeout': self.startup_timeout, 'markers_every': self.markers_every,
            'recorder_lag_steps': self.recorder_lag_steps, 'late_threshold': self.late_threshold,
            'recorder_timeout': self.recorder_timeout, 'discovery_wait': discovery_wait})

        self.env = HandEnv(self.task)
        self.partition = self.env.partition
        self.names = HandNames.from_model(self.env.model)
        self.markers = MarkerBuilder(self.env.model)
        command_partition = (self.partition.single_agent() if agents_text.strip() == SINGLE_AGENT
                             else self.partition)
        agents = ([a.strip() for a in agents_text.split(',') if a.strip()]
                  or list(command_partition.agents))
        for agent in agents:
            command_partition.check_agent(agent)
        covered = sorted(np.concatenate([command_partition.actuators_of(a) for a in agents]))
        if covered != list(range(self.partition.n_actuators)):
            raise ValueError(f'agents {agents} do not command every actuator exactly once')
        links = {a: AgentLink(a, command_partition.actuators_of(a),
                              command_partition.actuator_names_of(a)) for a in agents}
        self.results_path = pathlib.Path(results_path) if results_path else None
        # Two simulators on one domain would interleave their steps in every agent.
        spinning.refuse_if_taken(self, 'another simulator', topics.OBSERVATION, started,
                                 discovery_wait, unique_name=True)

        self.stopping = threading.Event()
        self.gate = CommandGate(links, self.mode, self.agent_timeout, self.period,
                                self.startup_timeout, self.stopping, self.get_logger())
        self.links = self.gate.links
        # Shared between the executor thread (callbacks) and the stepping thread, under the
        # gate's lock (one lock for all of the simulator's shared state).
        self.cond = self.gate.cond
        self.requested_faults: frozenset[str] = frozenset()
        self.schedule: FaultSchedule = ()
        self.fault_state_received = False
        self.paused = False
        self.step_budget = 0
        self.reset_requested = False
        self.recorder_tick: int | None = None
        self.recorder_waited = True  # False once the recorder missed recorder_timeout
        self.done = threading.Event()
        self.exit_code = 0

        self.clock_pub = self.create_publisher(Clock, topics.CLOCK, topics.CLOCK_QOS)
        self.joints_pub = self.create_publisher(JointState, topics.JOINT_STATES, topics.STEP_QOS)
        self.odom_pub = self.create_publisher(Odometry, topics.OBJECT_ODOM, topics.STEP_QOS)
        self.goal_pub = self.create_publisher(PoseStamped, topics.GOAL_POSE, topics.STEP_QOS)
        self.status_pub = self.create_publisher(DiagnosticArray, topics.EPISODE_STATUS,
                                                topics.STEP_QOS)
        self.markers_pub = self.create_publisher(MarkerArray, topics.MARKERS, topics.STEP_QOS)
        self.diagnostics_pub = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS,
                                                     topics.COMMAND_QOS)
        self.observation_pub = self.create_publisher(Float64MultiArray, topics.OBSERVATION,
                                                     topics.STEP_QOS)
        self.effective_pub = self.create_publisher(JointState, topics.EFFECTIVE,
                                                   topics.STEP_QOS)
        self.effective_pubs = {
            finger: self.create_publisher(JointState, topics.effective_topic(finger),
                                          topics.STEP_QOS)
            for finger in self.partition.agents}
        for agent in self.links:
            self.create_subscription(
                JointState, topics.command_topic(agent),
                lambda message, agent=agent: self.on_command(agent, message),
                topics.COMMAND_QOS)
        self.create_subscription(DiagnosticStatus, topics.FAULT_STATE, self.on_fault_state,
                                 topics.LATCHED_QOS)
        if self.mode == 'lockstep' and self.recorder_lag_steps > 0:
            self.create_subscription(Clock, topics.RECORDER_PROGRESS, self.on_recorder_progress,
                                     topics.CLOCK_QOS)
        self.create_service(Trigger, topics.RESET_SERVICE, self.on_reset)
        self.create_service(SetBool, topics.PAUSE_SERVICE, self.on_pause)
        self.create_service(Trigger, topics.STEP_SERVICE, self.on_step)
        self.create_timer(1.0, self.publish_diagnostics)

        self.step_thread = threading.Thread(target=self.run_loop, name='sim-steps', daemon=True)
        self.get_logger().info(
            f'task {self.task}, mode {self.mode}, agents {", ".join(self.links)}, '
            f'episodes {self.episodes or "unlimited"} from seed {self.seed_base}')

    # ------------------------------------------------------------ callbacks (executor thread)

    def on_command(self, agent: str, message: JointState) -> None:
        """Take an agent's command: validate, then hand it to the stepping thread."""
        link = self.links[agent]
        try:
            actions, tick = conversions.actions_from_message(message, link.actuator_names)
        except conversions.MessageError as error:
            link.rejected += 1
            self.get_logger().warning(f'rejected command of {agent}: {error}',
                                      throttle_duration_sec=1.0)
            return
        if self.gate.take(agent, actions, tick, time.monotonic()):
            self.publish_diagnostics()

    def on_recorder_progress(self, message: Clock) -> None:
        """Take the newest step the recorder has written; wake a step waiting for it."""
        try:
            tick = conversions.stamp_to_tick(message.clock)
        except conversions.MessageError as error:
            self.get_logger().warning(f'dropped recorder progress: {error}',
                                      throttle_duration_sec=1.0)
            return
        with self.cond:
            self.recorder_tick = tick
            if not self.recorder_waited and \
                    tick >= self.gate.current_tick - self.recorder_lag_steps:
                self.recorder_waited = True
                self.get_logger().info('the recorder caught up; waiting for it again')
            self.cond.notify_all()

    def wait_for_recorder(self, tick: int) -> None:
        """Lockstep: hold step ``tick`` while a recorder is more than recorder_lag_steps behind.

        Only once a recorder has reported (a graph without one never waits), at most
        ``recorder_timeout`` s: a recorder that stays behind longer (dead, or starved) is
        warned about and not waited for until it catches up again.
        """
        with self.cond:
            if self.recorder_tick is None or not self.recorder_waited:
                return
            deadline = time.monotonic() + self.recorder_timeout
            while tick - self.recorder_tick > self.recorder_lag_steps:
                remaining = deadline - time.monotonic()
                if self.stopping.is_set():
                    return
                if remaining <= 0:
                    self.recorder_waited = False
                    self.get_logger().warning(
                        f'the recorder is {tick - self.recorder_tick} steps behind after '
                        f'{self.recorder_timeout} s; going on without waiting for it (its bag '
                        'may miss steps)')
                    return
                self.cond.wait(remaining)

    def on_fault_state(self, message: DiagnosticStatus) -> None:
        """Take the latched fault state of fault_node: requested set and schedule."""
        try:
            requested, schedule = conversions.faults_from_state_message(message, self.partition)
        except conversions.MessageError as error:
            self.get_logger().warning(f'ignored fault state: {error}', throttle_duration_sec=1.0)
            return
        with self.cond:
            self.requested_faults, self.schedule = requested, schedule
            self.fault_state_received = True
            self.cond.notify_all()

    def on_reset(self, request: Trigger.Request, response: Trigger.Response
                 ) -> Trigger.Response:
        """End the current episode at the next step and start the next one."""
        with self.cond:
            self.reset_requested = True
            self.cond.notify_all()
        response.success, response.message = True, 'the episode ends at the next step'
        return response

    def on_pause(self, request: SetBool.Request, response: SetBool.Response
                 ) -> SetBool.Response:
        """Pause (true) or resume (false) stepping."""
        with self.cond:
            self.paused = bool(request.data)
            self.step_budget = 0
            self.cond.notify_all()
        response.success, response.message = True, 'paused' if request.data else 'running'
        return response

    def on_step(self, request: Trigger.Request, response: Trigger.Response
                ) -> Trigger.Response:
        """While paused, allow exactly one more step."""
        with self.cond:
            if not self.paused:
                response.success, response.message = False, 'not paused: call /sim/pause first'
                return response
            self.step_budget += 1
            self.cond.notify_all()
        response.success, response.message = True, 'one step'
        return response

    def publish_diagnostics(self) -> None:
        """``/diagnostics``: OK or STALE per agent."""
        tick, states = self.gate.states(time.monotonic())
        self.diagnostics_pub.publish(
            conversions.agent_diagnostics(conversions.tick_to_stamp(tick), states))

    # ------------------------------------------------------------ stepping thread

    def run_loop(self) -> None:
        """Run the episodes; sets ``done`` at the end (or on error, with exit code 1)."""
        try:
            self.run_episodes()
        except Exception:  # noqa: B902 - the thread must report, not die silently
            # A signal that shut the context down fails the step's publishing: a stop.
            if not self.stopping.is_set() and self.context.ok():
                self.get_logger().error(f'simulation stopped: {traceback.format_exc()}')
                self.exit_code = 1
        finally:
            self.done.set()

    def run_episodes(self) -> None:
        """Wait for the fault state (if asked), then run ``episodes`` episodes."""
        if self.wait_for_faults:
            with self.cond:
                while not self.fault_state_received and not self.stopping.is_set():
                    self.cond.wait(0.1)
        self.report = RunReport(self.results_path, self.late_threshold)
        episode = 0
        while not self.stopping.is_set() and (self.episodes == 0 or episode < self.episodes):
            result = self.run_episode(episode)
            if result is None:
                break
            self.report_episode(result)
            episode += 1
        if not self.stopping.is_set():
            self.report_summary()

    def run_episode(self, episode: int) -> dict[str, Any] | None:
        """One seeded episode; None if stopped midway."""
        seed = self.seed_base + episode
        obs = self.env.reset(seed)
        previous = np.zeros(self.partition.n_actuators, dtype=np.float32)
        faults_seen: set[str] = set()
        stale_seen: set[str] = set()
        executed_rows: list[np.ndarray] = []
        reset_early = False
        step = 0
        with self.cond:
            self.reset_requested = False
        # Realtime deadlines run on across episodes (the reset happens within a period), so
        # an episode boundary is a step like any other.
        while True:
            tick = tick_of(episode, step)
            faults = self.faults_at(step)
            if self.mode == 'lockstep' and self.recorder_lag_steps > 0:
                self.wait_for_recorder(tick)
            self.publish_state(tick, obs, previous, faults, seed, done=step == EPISODE_STEPS)
            if step == EPISODE_STEPS:
                break
            if not self.wait_while_paused():
                return None
            with self.cond:
                if self.reset_requested:
                    reset_early = True
                    break
            commands, missing = self.gather(tick)
            if self.stopping.is_set():
                return None
            stale_seen.update(missing)
            faults_seen.update(faults)
            executed = self.compose(commands, faults)
            obs, _, _, _, _ = self.env.step(executed)
            self.report.step_executed()
            executed_rows.append(executed)
            previous = executed
            self.publish_effective(tick, executed)
            step += 1
        success = bool(is_success(obs['achieved_goal'], obs['desired_goal']) > 0.5)
        actions = (np.stack(executed_rows) if executed_rows
                   else np.zeros((0, self.partition.n_actuators), np.float32))
        return {
            'episode': episode, 'seed': seed, 'success': success, 'steps': step,
            'faults': format_faults(faults_seen, self.partition),
            'stale_agents': sorted(stale_seen), 'reset_early': reset_early,
            'actions_sha256': hashlib.sha256(actions.tobytes()).hexdigest(),
            'final_achieved_goal': obs['achieved_goal'].tolist(),
        }

    def faults_at(self, step: int) -> frozenset[str]:
        """Return the requested and scheduled faults at ``step`` (snapshot for this step)."""
        with self.cond:
            return self.requested_faults | scheduled_faults(self.schedule, step)

    def wait_while_paused(self) -> bool:
        """Block while paused (a /sim/step lets one step through); False if stopping."""
        waited = False
        with self.cond:
            while self.paused and self.step_budget == 0 and not self.stopping.is_set():
                waited = True
                self.cond.wait(0.1)
            if self.paused and self.step_budget:
                self.step_budget -= 1
                waited = True
        if waited and self.mode == 'realtime':
            self.deadline = time.monotonic()  # step now; do not catch up the pause
        return not self.stopping.is_set()

    def gather(self, tick: int) -> tuple[dict[str, np.ndarray], list[str]]:
        """Commands for ``tick`` per agent and the agents that had none (malfunction)."""
        if self.mode == 'lockstep':
            return self.gather_lockstep(tick)
        return self.gather_realtime(tick)

    def gather_lockstep(self, tick: int) -> tuple[dict[str, np.ndarray], list[str]]:
        """Wait for every live agent's command for ``tick``, at most the timeout."""
        commands, changed = self.gate.gather_lockstep(tick)
        if changed:
            self.publish_diagnostics()
        return commands, [a for a in self.links if a not in commands]

    def gather_realtime(self, tick: int) -> tuple[dict[str, np.ndarray], list[str]]:
        """Sleep until the step's deadline, then take each agent's latest command."""
        if self.gate.first_step:
            self.gate.wait_for_first_commands()
            self.deadline = time.monotonic()
        ready = time.monotonic()  # this step's work (publishing, the last step) is done
        self.sleep_until(self.deadline)
        start = time.monotonic()
        self.report.realtime_step(start, self.deadline, ready)
        # Absolute deadlines: a late step does not shift the ones after it.
        self.deadline = max(self.deadline + self.period, start - self.period)
        commands, late, changed = self.gate.select_realtime(tick, start)
        if late:
            self.report.late_command(start)
        if changed:
            self.publish_diagnostics()
        return commands, [a for a in self.links if a not in commands]

    def sleep_until(self, deadline: float) -> None:
        """Sleep to just before ``deadline``, then spin to it (sleeps wake up late under load)."""
        delay = deadline - time.monotonic() - DEADLINE_SPIN_S
        if delay > 0 and self.stopping.wait(delay):
            return
        while time.monotonic() < deadline and not self.stopping.is_set():
            time.sleep(0)  # let the other threads (the executor's callbacks) run

    def compose(self, commands: dict[str, np.ndarray], faults: frozenset[str]) -> np.ndarray:
        """Compose the executed action: commands, missing agents and faults open, float32."""
        actions = np.array(self.partition.open_action, dtype=np.float64)
        for agent, values in commands.items():
            actions[self.links[agent].actuators] = values
        missing = [a for a in self.links if a not in commands]
        if missing:
            mask = np.zeros(self.partition.n_actuators, dtype=bool)
            for agent in missing:
                mask[self.links[agent].actuators] = True
            actions[mask] = self.partition.open_action[mask]
        # float32 as in the evaluator and the replay buffer: the bits the hand executes.
        return self.partition.apply_faults(actions, faults).astype(np.float32)

    def publish_state(self, tick: int, obs: dict[str, np.ndarray], previous: np.ndarray,
                      faults: frozenset[str], seed: int, done: bool) -> None:
        """Observation, clock, state, status and markers of ``tick`` (then commands are awaited).

        ``/agents/observation`` goes first: it is all the agents wait for; the other topics
        are for people, the recorder and agents run with ``inputs:=topics``.
        """
        # Before publishing: an agent's answer may arrive before this function returns.
        stale = self.gate.open_step(tick, done)
        self.observation_pub.publish(conversions.observation_message(
            tick, obs['observation'], obs['desired_goal'], previous,
            [agent in faults for agent in self.partition.agents]))
        joints, odom, goal = conversions.state_messages(
            obs['observation'], obs['desired_goal'], tick, self.names.joints)
        episode, step = split_tick(tick)
        success = bool(is_success(obs['achieved_goal'], obs['desired_goal']) > 0.5)
        status = conversions.episode_status_message(tick, {
            'seed': seed, 'success': success, 'done': done, 'mode': self.mode,
            'faults': format_faults(faults, self.partition),
            'stale_agents': ','.join(stale) or 'none',
        }, DiagnosticStatus.WARN if faults or stale else DiagnosticStatus.OK)
        self.clock_pub.publish(conversions.clock_message(tick))
        self.joints_pub.publish(joints)
        self.odom_pub.publish(odom)
        self.goal_pub.publish(goal)
        self.status_pub.publish(status)
        if self.markers_every > 0 and step % self.markers_every == 0:
            self.markers_pub.publish(self.markers.update(
                self.env.data, obs['achieved_goal'], obs['desired_goal'], tick))

    def publish_effective(self, tick: int, executed: np.ndarray) -> None:
        """Publish what the hand executed at ``tick`` (after timeouts and faults).

        First all actuators in one message (what the agents read), then each finger's part.
        """
        self.effective_pub.publish(conversions.action_message(
            self.partition.actuator_names, executed, tick))
        for finger, publisher in self.effective_pubs.items():
            indices = self.partition.actuators_of(finger)
            publisher.publish(conversions.action_message(
                self.partition.actuator_names_of(finger), executed[indices], tick))

    def report_episode(self, result: dict[str, Any]) -> None:
        """Log one episode (the launcher shows these lines) and append it to results_path."""
        total = f'/{self.episodes}' if self.episodes else ''
        stale = ','.join(result['stale_agents']) or 'none'
        self.get_logger().info(
            f'episode {result["episode"] + 1}{total} seed {result["seed"]}: '
            f'{"success" if result["success"] else "failure"}, faults {result["faults"]}, '
            f'stale agents {stale}, steps {result["steps"]}')
        self.report.episode(result)

    def report_summary(self) -> None:
        """Log and store the run's summary: success rate, speed, realtime jitter."""
        summary = self.report.summary(self.mode, self.gate.counts())
        self.get_logger().info(
            f'summary: {summary["successes"]}/{summary["episodes"]} episodes succeeded, '
            f'{summary["steps"]} steps in {summary["wall_s"]:.1f} s '
            f'({summary["steps_per_s"]:.0f} steps/s after the first)')


def main(args: list[str] | None = None) -> NoReturn:
    """Run the simulator (:func:`run`), then end the process (``spinning.exit_after``)."""
    spinning.exit_after(lambda: run(args))


def run(args: list[str] | None = None) -> int:
    """Run the simulator until its episodes are done or SIGINT/SIGTERM; the exit code."""
    spinning.init_rclpy(args, 'sim_node')
    node = None
    try:
        node = SimNode()
        executor = spinning.events_executor(node)
        node.step_thread.start()
        while rclpy.ok() and not node.done.is_set():
            spinning.spin_slice(executor, node, 0.1)
        return node.exit_code
    except (KeyboardInterrupt, ExternalShutdownException):
        return 0
    except (ValueError, ParameterException, spinning.DomainTaken) as error:
        if not rclpy.ok():  # a stop signal while SimNode was being built (spinning.run_node)
            return 0
        # A bad parameter (or a busy domain): say which in one line, no traceback.
        print(f'sim_node: {error}', file=sys.stderr)
        return 2
    except Exception:  # noqa: B902 - rclpy's RCLError once a stop signal shut the context
        if rclpy.ok():
            raise
        return 0
    finally:
        if node is not None:
            node.stopping.set()
            with node.cond:
                node.cond.notify_all()
            if node.step_thread.is_alive():
                node.step_thread.join(timeout=2.0)
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main()
