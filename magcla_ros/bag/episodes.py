"""Turn recorded bags into training episodes: align each step's messages by tick, check them.

A bag of the graph (``docs/graph.md``) holds, for every tick ``episode * 101 + step``, the
state (``/hand/joint_states``, ``/object/odom``, ``/object/goal_pose``), the episode status
and, for steps 0..99, what the hand executed per finger (``/agents/<finger>/effective``). From
these this module rebuilds, per episode, exactly what the in-process trainer stores
(:class:`~magcla_ros.core.learning.replay.EpisodeBatch`):

- ``obs`` (101, 61): joint positions and velocities, object velocity and pose, by
  :mod:`magcla_ros.nodes.conversions` (the simulator's own mapping; quaternion w, x, y, z);
- ``achieved_goal`` (101, 7): the object pose, ``obs[:, 54:61]``;
- ``desired_goal`` (100, 7): the goal pose of steps 0..99 (it must not change in an episode);
- ``actions`` (100, 20): the *effective* actions (after timeouts and faults) in model order;
- ``disabled`` (100, 6): which fingers were disabled (``/fault``, a fault schedule or the
  launch's faults) at each step, from the ``faults`` of ``/episode/status``: their actors'
  outputs were not executed, so fault-aware training gives them no gradient there. A bag
  without any fault gives no mask at all (None), as before masks existed. The executed
  actions of a disabled finger must be the open pose, or the episode is skipped. Agents held
  open for not answering in time (``stale_agents``) are not in the mask: the status says which
  are stale before a step's commands are gathered, not whose command that step executed.

Reading never executes anything from the file: messages are decoded with
``rclpy.serialization.deserialize_message`` into a fixed set of message classes chosen by topic
(a type name in the bag never selects code), and only the topics above are decoded. Everything
else is a *foreign* topic (counted, skipped) or a graph topic the episodes do not need.

Nothing is dropped silently: an episode with a missing step, a message that fails validation,
a changing goal or a conflicting duplicate is skipped whole, and the report says which episode
and why; a file cut off by a killed recorder is read up to its last complete chunk. The
simulator restarting inside one bag (ticks going back) starts a new *segment*, so its episodes
never mix with the earlier run's.
"""
from __future__ import annotations

import dataclasses
import hashlib
import os
import pathlib
import re
from typing import Any, Iterable, Sequence

import numpy as np

from magcla_ros.bag import reader
from magcla_ros.bag.records import BagReport, EpisodeRecord, EpisodesReport
from magcla_ros.core.env.hand import AGENT_NAMES, HandPartition, NO_FAULT
from magcla_ros.core.learning.replay import EpisodeBatch

STATE_STEPS = 101
"""States per episode: steps 0..100 (the last is the terminal state)."""
ACTION_STEPS = STATE_STEPS - 1
COMMAND_TOPIC = re.compile(r'^/agents/([A-Za-z0-9_]+)/command$')
STATUS_TYPES: dict[str, type] = {
    'seed': int, 'success': bool, 'done': bool, 'faults': str, 'stale_agents': str}
"""The ``/episode/status`` values the episodes use, and the JSON type sim_node writes."""


def file_fingerprint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Return ``{'path', 'bytes', 'sha256'}`` of a file (what run.json records per bag)."""
    path = pathlib.Path(path)
    digest = hashlib.sha256()
    with open(path, 'rb') as stream:
        for block in iter(lambda: stream.read(1 << 20), b''):
            digest.update(block)
    return {'path': str(path.resolve()), 'bytes': path.stat().st_size,
            'sha256': digest.hexdigest()}


def _ranges(values: Iterable[int]) -> str:
    """``'3-7, 9'`` for [3, 4, 5, 6, 7, 9]."""
    out: list[str] = []
    items = sorted(set(values))
    start = previous = None
    for value in items + [None]:
        if value is not None and previous is not None and value == previous + 1:
            previous = value
            continue
        if start is not None:
            out.append(str(start) if start == previous else f'{start}-{previous}')
        start = previous = value
    return ', '.join(out)


# ------------------------------------------------------------------------------ per step

@dataclasses.dataclass
class _Step:
    """Everything decoded for one tick of one segment."""

    joints: np.ndarray | None = None       # obs[0:48]
    object_state: np.ndarray | None = None  # obs[48:61]
    goal: np.ndarray | None = None
    status: dict[str, Any] | None = None
    effective: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    commands: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    problems: list[str] = dataclasses.field(default_factory=list)


# ------------------------------------------------------------------------------ decoding

class _Decoder:
    """Decodes the graph's topics with fixed message classes (never one named by the bag)."""

    def __init__(self, partition: HandPartition, joint_names: Sequence[str],
                 with_commands: bool) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseStamped
        from nav_msgs.msg import Odometry
        from sensor_msgs.msg import JointState

        from magcla_ros.nodes import topics

        self.partition = partition
        self.joint_names = tuple(joint_names)
        self.with_commands = with_commands
        self.classes = {
            topics.JOINT_STATES: JointState, topics.OBJECT_ODOM: Odometry,
            topics.GOAL_POSE: PoseStamped, topics.EPISODE_STATUS: DiagnosticArray,
        }
        self.effective = {topics.effective_topic(f): f for f in AGENT_NAMES}
        for topic in self.effective:
            self.classes[topic] = JointState
        # Every topic the graph publishes, with its type: anything else is foreign.
        self.graph_types = {topic: type_name for topic, (type_name, _) in
                            topics.graph_topics(AGENT_NAMES, AGENT_NAMES).items()}
        self.joint_state_class = JointState

    def expected_type(self, topic: str) -> str | None:
        """Type name the graph publishes on ``topic`` (None: not a graph topic)."""
        if COMMAND_TOPIC.match(topic):
            return 'sensor_msgs/msg/JointState'
        return self.graph_types.get(topic)

    def wanted(self, topic: str) -> bool:
        """Whether this topic's messages are decoded."""
        return topic in self.classes or (self.with_commands and
                                         COMMAND_TOPIC.match(topic) is not None)

    def decode(self, topic: str, data: bytes) -> tuple[int, str, Any]:
        """Return ``(tick, field, value)`` of one message; raises ValueError if bad."""
        from rclpy.serialization import deserialize_message

        from magcla_ros.nodes import conversions, topics

        command = COMMAND_TOPIC.match(topic)
        cls = self.joint_state_class if command else self.classes[topic]
        try:
            message = deserialize_message(data, cls)
        except Exception as error:  # noqa: B902 - rmw errors have no common class
            raise ValueError(f'cannot decode as {cls.__name__}: {error}') from None
        if topic == topics.EPISODE_STATUS:
            tick = conversions.stamp_to_tick(message.header.stamp)
            return tick, 'status', checked_status(message)
        tick = conversions.stamp_to_tick(message.header.stamp)
        if topic == topics.JOINT_STATES:
            return tick, 'joints', conversions.joints_from_message(message, self.joint_names)
        if topic == topics.OBJECT_ODOM:
            return tick, 'object_state', conversions.object_from_message(message)
        if topic == topics.GOAL_POSE:
            return tick, 'goal', conversions.goal_from_message(message)
        if topic in self.effective:
            finger = self.effective[topic]
            actions, _ = conversions.actions_from_message(
                message, self.partition.actuator_names_of(finger))
            return tick, 'effective', (finger, actions)
        agent = command.group(1)
        return tick, 'command', (agent, tuple(message.name),
                                 np.array(message.position, dtype=np.float64))


def checked_status(message: Any) -> dict[str, Any]:
    """Key-values of an ``/episode/status`` message; ``ValueError`` unless typed as sim writes.

    A bag is input from outside: a seed that is a list or a string must be a rejected
    message, not a crash of the reader further on.
    """
    from magcla_ros.nodes import conversions

    values = conversions.episode_status_values(message)
    for key, kind in STATUS_TYPES.items():
        value = values.get(key)
        if key in values and (not isinstance(value, kind)
                              or (kind is int and isinstance(value, bool))):
            raise ValueError(f'episode status: {key} {str(value)[:40]!r} is not a '
                             f'{kind.__name__}')
    return values


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray):
        return bool(np.array_equal(a, b))
    if isinstance(a, tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


def _store(step: _Step, field: str, value: Any, topic: str) -> None:
    """Put a decoded value into its step; a different duplicate marks the step broken."""
    if field in ('effective', 'command'):
        key = value[0]
        target = step.effective if field == 'effective' else step.commands
        payload = value[1] if field == 'effective' else value[1:]
        if key in target and not _same(target[key], payload):
            step.problems.append(f'two different messages on {topic}')
        target[key] = payload
        return
    old = getattr(step, field)
    if old is not None and not _same(old, value):
        step.problems.append(f'two different messages on {topic}')
    setattr(step, field, value)


# ------------------------------------------------------------------------------ one bag

def read_bag(path: str | os.PathLike[str], partition: HandPartition | None = None,
             joint_names: Sequence[str] | None = None, with_commands: bool = False,
             task: str = 'block') -> BagReport:
    """Read one bag: every episode with its arrays (if whole) or its reason to be skipped.

    ``partition`` and ``joint_names`` default to the hand model of ``task`` (the same hand for
    every task). ``with_commands`` also decodes the agents' commands (for plots).
    """
    if partition is None or joint_names is None:
        partition, joint_names = hand_names(task)
    decoder = _Decoder(partition, joint_names, with_commands)
    report = BagReport(path=str(path))
    steps: dict[tuple[int, int], _Step] = {}
    segment_of: dict[str, int] = {}
    last_tick: dict[str, int] = {}
    contents = reader.BagContents()
    try:
        for message in reader.read_messages(path, contents):
            _take(message, decoder, report, steps, segment_of, last_tick)
    except (OSError, KeyError) as error:
        # KeyError: a message of a channel the file never defined (a corrupt file).
        report.read_error = f'{type(error).__name__}: {error}'
        return report
    if contents.stopped and contents.stopped.startswith('corrupt'):
        # What was read before the corrupt record is intact and kept; the rest is not readable.
        report.first_errors.append(f'reading stopped: {contents.stopped}')
    report.finalized = contents.finalized
    report.profile = contents.profile
    report.run_info = dict(contents.metadata.get('magcla', {}))
    if contents.profile and contents.profile != 'ros2':
        report.first_errors.append(f'header profile {contents.profile!r}, expected ros2')
    report.segments = max(segment_of.values(), default=-1) + 1
    report.episodes = _assemble(report, steps, partition, with_commands)
    return report


def _take(message: reader.BagMessage, decoder: _Decoder, report: BagReport,
          steps: dict[tuple[int, int], _Step], segment_of: dict[str, int],
          last_tick: dict[str, int]) -> None:
    topic = message.topic
    report.messages += 1
    report.topic_counts[topic] = report.topic_counts.get(topic, 0) + 1
    report.topic_types.setdefault(topic, message.type_name)
    if report.first_log_ns is None:
        report.first_log_ns = message.log_time_ns
    report.last_log_ns = max(report.last_log_ns or 0, message.log_time_ns)
    expected = decoder.expected_type(topic)
    if expected is None:
        report.foreign_topics.setdefault(topic, 'not a topic of the graph')
        return
    if message.type_name != expected:
        report.foreign_topics.setdefault(
            topic, f'type {message.type_name or "unknown"}, the graph publishes {expected}')
        return
    if not decoder.wanted(topic):
        return
    try:
        tick, field, value = decoder.decode(topic, message.data)
    except ValueError as error:  # MessageError is a ValueError
        report.rejected[topic] = report.rejected.get(topic, 0) + 1
        if len(report.first_errors) < 5:
            report.first_errors.append(f'{topic} at {message.log_time_ns} ns: {error}')
        return
    # A topic's ticks only go back when a new simulator starts at tick 0.
    segment = segment_of.setdefault(topic, 0)
    if tick < last_tick.get(topic, -1):
        segment += 1
        segment_of[topic] = segment
    last_tick[topic] = tick
    _store(steps.setdefault((segment, tick), _Step()), field, value, topic)


def _assemble(report: BagReport, steps: dict[tuple[int, int], _Step],
              partition: HandPartition, with_commands: bool) -> list[EpisodeRecord]:
    from magcla_ros.core.env.observation import split_tick

    by_episode: dict[tuple[int, int], dict[int, _Step]] = {}
    for (segment, tick), step in steps.items():
        episode, index = split_tick(tick)
        by_episode.setdefault((segment, episode), {})[index] = step
    records = []
    last_key = max(by_episode, default=None)
    for key in sorted(by_episode):
        # A message that failed validation leaves its field empty: reported as missing.
        record = _episode(report.path, key, by_episode[key], partition, with_commands)
        if record.skipped and key == last_key and record.steps_recorded < STATE_STEPS:
            record.skipped += ' (the bag ends here)'
        records.append(record)
    return records


def _episode(path: str, key: tuple[int, int], steps: dict[int, _Step],
             partition: HandPartition, with_commands: bool) -> EpisodeRecord:
    segment, episode = key
    statuses = {i: s.status for i, s in steps.items() if s.status is not None}
    seeds = {v.get('seed') for v in statuses.values()}
    last_status = statuses[max(statuses)] if statuses else None
    record = EpisodeRecord(
        bag=path, segment=segment, episode=episode,
        seed=int(next(iter(seeds))) if len(seeds) == 1 and None not in seeds else None,
        success=bool(last_status.get('success')) if last_status else None,
        steps_recorded=sum(1 for s in steps.values() if s.joints is not None),
        faults={i: str(v.get('faults', NO_FAULT)) for i, v in sorted(statuses.items())},
        stale_agents={i: str(v.get('stale_agents', NO_FAULT))
                      for i, v in sorted(statuses.items())},
        successes={i: bool(v.get('success')) for i, v in sorted(statuses.items())})
    problems = []
    for field, what in (('joints', 'joint state'), ('object_state', 'object odometry'),
                        ('goal', 'goal pose'), ('status', 'episode status')):
        missing = [i for i in range(STATE_STEPS)
                   if steps.get(i) is None or getattr(steps[i], field) is None]
        if missing:
            problems.append(f'no {what} at steps {_ranges(missing)}')
    for finger in AGENT_NAMES:
        missing = [i for i in range(ACTION_STEPS)
                   if steps.get(i) is None or finger not in steps[i].effective]
        if missing:
            problems.append(f'no effective action of {finger} at steps {_ranges(missing)}')
    broken = sorted({f'step {i}: {p}' for i, s in steps.items() for p in s.problems})
    problems.extend(broken)
    extra = sorted(i for i in steps if i >= STATE_STEPS)
    if extra:
        problems.append(f'steps beyond {STATE_STEPS - 1}: {_ranges(extra)}')
    if len(seeds) > 1:
        problems.append(f'the seed changes within the episode: {sorted(map(str, seeds))}')
    if with_commands:
        record.commands = _commands(steps)
    if problems:
        record.skipped = '; '.join(problems)
        return record
    goals = np.stack([steps[i].goal for i in range(STATE_STEPS)])
    changed = np.flatnonzero(np.any(goals != goals[0], axis=1))
    if changed.size:
        record.skipped = f'the goal changes within the episode (first at step {changed[0]})'
        return record
    if not statuses[STATE_STEPS - 1].get('done', False):
        record.skipped = 'the status of step 100 is not marked done'
        return record
    obs = np.stack([np.concatenate([steps[i].joints, steps[i].object_state])
                    for i in range(STATE_STEPS)])
    actions = np.zeros((ACTION_STEPS, partition.n_actuators), dtype=np.float64)
    for i in range(ACTION_STEPS):
        for finger, values in steps[i].effective.items():
            actions[i, partition.actuators_of(finger)] = values
    if not (np.isfinite(obs).all() and np.isfinite(actions).all()):
        record.skipped = 'NaN or inf in the state or actions'
        return record
    disabled, problem = _disabled_mask(record.faults, actions, partition)
    if problem:
        record.skipped = problem
        return record
    record.obs, record.goal, record.actions, record.disabled = obs, goals[0], actions, disabled
    return record


def _disabled_mask(faults: dict[int, str], actions: np.ndarray, partition: HandPartition
                   ) -> tuple[np.ndarray, str | None]:
    """Return the (100, n_agents) mask of the fault sets of steps 0..99, or why it is bad."""
    from magcla_ros.core.learning.faults import disabled_from_fault_sets

    try:
        sets = [partition.parse_faults(faults[i]) for i in range(ACTION_STEPS)]
    except ValueError as error:
        return np.zeros(0), f'episode status: {error}'
    disabled = disabled_from_fault_sets(sets, partition.agents)
    # What sim_node executes for a disabled finger: the open pose, cast to float32.
    open_action = partition.open_action.astype(np.float32).astype(np.float64)
    for step, agent in zip(*np.nonzero(disabled)):
        held = partition.actuators_of(partition.agents[agent])
        if not np.array_equal(actions[step, held], open_action[held]):
            return disabled, (f'step {step}: {partition.agents[agent]} is disabled but its '
                              'executed action is not the open pose')
    return disabled, None


def _commands(steps: dict[int, _Step]) -> dict[str, tuple[tuple[str, ...], np.ndarray]]:
    out: dict[str, tuple[tuple[str, ...], np.ndarray]] = {}
    agents = sorted({a for s in steps.values() for a in s.commands})
    for agent in agents:
        names = next(s.commands[agent][0] for s in steps.values() if agent in s.commands)
        values = np.full((ACTION_STEPS, len(names)), np.nan)
        for i, step in steps.items():
            entry = step.commands.get(agent)
            if entry is not None and i < ACTION_STEPS and entry[0] == names:
                values[i] = entry[1]
        out[agent] = (names, values)
    return out


# ------------------------------------------------------------------------------ many bags

def hand_names(task: str = 'block') -> tuple[HandPartition, tuple[str, ...]]:
    """Return the hand's partition and its 24 joint names in observation order."""
    from magcla_ros.core.env.hand import partition_from_model
    from magcla_ros.core.env.observation import HandNames
    from magcla_ros.core.env.tasks import load_hand_model

    model = load_hand_model(task)
    return partition_from_model(model), HandNames.from_model(model).joints


def expand_bag_paths(patterns: Iterable[str]) -> list[pathlib.Path]:
    """Expand files, folders (their ``*.mcap``) and glob patterns; sorted, each once."""
    import glob

    out: list[pathlib.Path] = []
    for pattern in patterns:
        path = pathlib.Path(pattern)
        if path.is_dir():
            matches = sorted(path.glob('*.mcap'))
        elif any(c in pattern for c in '*?['):
            matches = sorted(pathlib.Path(p) for p in glob.glob(pattern))
        else:
            matches = [path]
        for match in matches:
            if match not in out:
                out.append(match)
    return out


def episode_batch(records: Sequence[EpisodeRecord], n_actuators: int = 20) -> EpisodeBatch:
    """Stack used episodes into a float32 :class:`EpisodeBatch` (may hold 0 episodes)."""
    from magcla_ros.core.env.observation import GOAL_DIM, OBS_DIM

    used = [r for r in records if r.used]
    if not used:
        return EpisodeBatch(np.zeros((0, STATE_STEPS, OBS_DIM)),
                            np.zeros((0, STATE_STEPS, GOAL_DIM)),
                            np.zeros((0, ACTION_STEPS, GOAL_DIM)),
                            np.zeros((0, ACTION_STEPS, n_actuators)))
    obs = np.stack([r.obs for r in used])
    desired = np.stack([np.broadcast_to(r.goal, (ACTION_STEPS, GOAL_DIM)) for r in used])
    # Only faulted data carries a mask: healthy bags train exactly as before masks existed.
    masks = [r.disabled for r in used]
    disabled = (np.stack(masks) if all(m is not None for m in masks)
                and any(m.any() for m in masks) else None)
    return EpisodeBatch(obs, obs[:, :, OBS_DIM - GOAL_DIM:], desired,
                        np.stack([r.actions for r in used]), disabled)


def read_episodes(paths: Iterable[str | os.PathLike[str]], task: str = 'block'
                  ) -> tuple[EpisodeBatch, EpisodesReport]:
    """Read bags into one :class:`EpisodeBatch` of every whole episode, and the report.

    Bags are read in the order given; a file that cannot be read is reported, not raised.
    """
    partition, joint_names = hand_names(task)
    report = EpisodesReport()
    for path in paths:
        if not pathlib.Path(path).is_file():
            report.bags.append(BagReport(path=str(path), read_error='no such file'))
            continue
        report.bags.append(read_bag(path, partition, joint_names))
    return episode_batch(report.used, partition.n_actuators), report
