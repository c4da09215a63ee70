"""``magcla launch``: run the whole ROS 2 graph as separate processes, on one domain.

Processes: ``recorder`` (unless ``--no-record``), ``fault``, one agent per agent of the model
(``wrist``, ``thumb``, ... or ``all``), ``camera`` (with ``--camera``), ``foxglove`` (with
``--foxglove``: the topics served to the Foxglove app on ``ws://127.0.0.1:8765``) and ``sim``.
Parameters come from ``config/graph.yaml``; the options here override them. The simulator
runs ``--episodes`` episodes and exits; then the launcher stops the rest (SIGTERM, then
SIGKILL) and prints the exit codes and a summary. Ctrl-C, SIGINT, SIGTERM and SIGHUP stop
everything the same way (exit code 128 + the signal's number: 130 for Ctrl-C); if the
launcher itself is killed, its nodes die with it (:mod:`magcla_ros.launcher`).

One graph per domain: on a domain given by ``--domain-id`` or ``$ROS_DOMAIN_ID`` the launcher
first looks for another graph's nodes (:func:`check_domain`) and, finding some, starts nothing
and says which domain is busy (exit code 2).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import signal
import sys
import tempfile
from typing import Any, Mapping

import magcla_ros

from magcla_ros.commands.common_args import (add_fault_arguments, add_start_domain_argument,
                                             count_argument)
from magcla_ros.core.viz.foxglove_relay import DEFAULT_PORT
from magcla_ros.launcher import (
    describe_exit, domain_is_free, environment_domain_id, fifo_core_warning, free_domain_id,
    graph_environment, keep_discovery_local, Launcher, node_command, ProcessSpec,
    SchedulingError, stop_signals, StopRequested)
from magcla_ros.nodes.parameter_checks import check_agent_parameters, check_sim_parameters, MODES


def add_parser(subparsers: Any, name: str) -> argparse.ArgumentParser:
    """Register ``magcla launch``."""
    parser = subparsers.add_parser(
        name, help='run the ROS 2 graph (sim, six agents, fault, recorder) as processes',
        description='Start sim_node, one agent_node per agent of --model, fault_node and '
                    'recorder_node on one ROS_DOMAIN_ID with parameters from '
                    'config/graph.yaml; print every episode and a summary.')
    parser.add_argument('--model', help='exported model folder (default: graph.yaml launch.model)')
    parser.add_argument('--task', help="task (default: the model's)")
    parser.add_argument('--episodes', type=count_argument(0), default=None,
                        help='episodes to run, then stop (default: graph.yaml, 0 = forever)')
    parser.add_argument('--mode', choices=MODES, help='stepping mode')
    parser.add_argument('--seed', type=int, help='seed of the first episode (default: the '
                                                 "evaluator's test set, 2**31)")
    parser.add_argument('--record', action=argparse.BooleanOptionalAction, default=True,
                        help='record every topic to an MCAP bag under --bag-dir')
    parser.add_argument('--bag-dir', help='where bags go (default: bags)')
    add_fault_arguments(parser)
    parser.add_argument('--noise', type=float, help='exploration noise std of the agents')
    parser.add_argument('--agent-timeout', type=float,
                        help='seconds the simulator waits for an agent before holding its '
                             'finger open')
    parser.add_argument('--stop-timeout', type=float,
                        help='seconds between SIGTERM and SIGKILL when the graph stops '
                             '(default: graph.yaml launch.stop_timeout)')
    parser.add_argument('--respawn-agents', action='store_true',
                        help='restart an agent process that exits')
    parser.add_argument('--fifo-priority', type=int, metavar='1-99',
                        help='run the simulator and the agents under SCHED_FIFO at this '
                        'priority (needs root or CAP_SYS_NICE; default: graph.yaml '
                        'launch.fifo_priority, 0 = off)')
    add_start_domain_argument(parser)
    parser.add_argument('--results', help='also keep the per-episode JSON lines here')
    parser.add_argument('--camera', action='store_true',
                        help='also run camera_node: pictures of the hand on /hand/image '
                             '(CompressedImage, graph.yaml camera_node.rate; into the bag)')
    parser.add_argument('--foxglove', action='store_true',
                        help='also run foxglove_node: the topics served live to the Foxglove '
                             'app (WebSocket on localhost, docs/graph.md)')
    parser.add_argument('--foxglove-port', type=port_argument, metavar='PORT',
                        help=f'its port (default {DEFAULT_PORT}; 0: a free one)')
    parser.set_defaults(run=run)
    return parser


@dataclasses.dataclass
class GraphOptions:
    """What to run; None means graph.yaml's value."""

    model: str | None = None
    task: str | None = None
    episodes: int | None = None
    mode: str | None = None
    seed: int | None = None
    record: bool = True
    bag_dir: str | None = None
    faults: str | None = None
    fault_schedule: str | None = None
    noise: float | None = None
    agent_timeout: float | None = None
    respawn_agents: bool = False
    results_path: str | None = None
    fifo_priority: int | None = None
    sim_overrides: dict[str, Any] = dataclasses.field(default_factory=dict)
    """Any other sim_node parameter (tests and the benchmark use this)."""
    agent_overrides: dict[str, Any] = dataclasses.field(default_factory=dict)
    """Any other agent_node parameter, for every agent (e.g. ``inputs``)."""
    camera: bool = False
    """Run camera_node (pictures on /hand/image)."""
    camera_overrides: dict[str, Any] = dataclasses.field(default_factory=dict)
    """Any other camera_node parameter (tests and the benchmark use this)."""
    foxglove: bool = False
    """Run foxglove_node (the topics on a Foxglove WebSocket server)."""
    foxglove_overrides: dict[str, Any] = dataclasses.field(default_factory=dict)
    """foxglove_node parameters (``port``, ``host``, ...)."""


def port_argument(text: str) -> int:
    """Parse ``--foxglove-port`` (an argparse ``type``): 0 to 65535."""
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'{text!r} is not a port number') from None
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f'{port} is not a port (0-65535)')
    return port


def node_parameters(config: Mapping[str, Any], node: str) -> dict[str, Any]:
    """Return the ``ros__parameters`` of one section of graph.yaml."""
    section = config.get(node) or {}
    return dict(section.get('ros__parameters') or {})


def graph_specs(options: GraphOptions, config: Mapping[str, Any] | None = None
                ) -> tuple[list[ProcessSpec], dict[str, Any]]:
    """Build the graph's processes and a description (model, task, agents) for messages."""
    from magcla_ros.core.files.config import ConfigError, load_yaml
    from magcla_ros.core.files.shipped import find_model
    from magcla_ros.core.learning.policy import read_manifest

    config = config if config is not None else load_yaml('graph.yaml')
    launch = node_parameters(config, 'launch')
    if not (options.model or launch.get('model')):
        raise ConfigError('no model: give --model or set launch.model in graph.yaml')
    # As agent_node finds it: from here, else in the checkout or the install's share/.
    model = find_model(options.model or launch['model'])
    manifest = read_manifest(model)
    task = options.task or manifest['task']
    if task != manifest['task']:
        raise ConfigError(f'--task {task} but the model {model} was trained on '
                          f'{manifest["task"]}')
    agents = list(manifest['agents'])

    sim = node_parameters(config, 'sim_node')
    sim.update(task=task, agents=','.join(agents))
    for key, value in (('episodes', options.episodes), ('mode', options.mode),
                       ('seed', options.seed), ('agent_timeout', options.agent_timeout),
                       ('results_path', options.results_path)):
        if value is not None:
            sim[key] = value
    sim.update(options.sim_overrides)
    fault = node_parameters(config, 'fault_node')
    fault['task'] = task
    if options.faults is not None:
        fault['faults'] = options.faults
    if options.fault_schedule is not None:
        fault['schedule'] = options.fault_schedule
    check_faults(task, fault)
    agent = node_parameters(config, 'agent_node')
    if options.noise is not None:
        agent['noise'] = options.noise
    agent.update(options.agent_overrides)
    check_node_numbers(sim, agent)
    recorder = node_parameters(config, 'recorder_node')
    recorder.update(task=task, agents=','.join(agents))
    if options.bag_dir is not None:
        recorder['bag_dir'] = options.bag_dir
    # What a reader of the bag needs to know about the run, beside the topics.
    recorder['run_info'] = json.dumps({
        'task': task, 'model': str(model), 'algo': manifest.get('algo'),
        'replay': manifest.get('replay'), 'model_seed': manifest.get('seed'),
        'noise': agent.get('noise', 0.0), 'agent_seed': agent.get('seed', 0),
        'sim_seed': sim.get('seed'), 'mode': sim.get('mode'), 'episodes': sim.get('episodes'),
        'faults': fault.get('faults', ''), 'fault_schedule': fault.get('schedule', ''),
        'magcla_ros': magcla_ros.__version__})

    fifo = int(options.fifo_priority if options.fifo_priority is not None
               else launch.get('fifo_priority', 0))
    if not 0 <= fifo <= 99:
        raise ConfigError(f'fifo_priority must be 0 (off) or 1 to 99, got {fifo}')
    specs = []
    if options.record:
        # SIGTERM when the launcher dies: the recorder finishes its bag's footer.
        specs.append(ProcessSpec('recorder', node_command('recorder_node', recorder),
                                 death_signal=signal.SIGTERM))
    specs.append(ProcessSpec('fault', node_command('fault_node', fault)))
    base_seed = int(agent.get('seed', 0))
    for index, name in enumerate(agents):
        parameters = {**agent, 'finger': name, 'model': str(model), 'task': task,
                      'seed': base_seed + index}
        specs.append(ProcessSpec(name, node_command('agent_node', parameters, f'agent_{name}'),
                                 respawn=options.respawn_agents, fifo_priority=fifo))
    if options.camera:
        # Ordinary scheduling (and its own lower priority): pictures are not on a step's path.
        camera = {**node_parameters(config, 'camera_node'), 'task': task,
                  **options.camera_overrides}
        specs.append(ProcessSpec('camera', node_command('camera_node', camera)))
    if options.foxglove:
        # Ordinary scheduling: a viewer is not on a step's path either.
        foxglove = {'agents': ','.join(agents), **options.foxglove_overrides}
        specs.append(ProcessSpec('foxglove', node_command('foxglove_node', foxglove)))
    # The recorder and fault_node stay ordinary: neither is on a step's path.
    specs.append(ProcessSpec('sim', node_command('sim_node', sim), fifo_priority=fifo))
    return specs, {'model': str(model), 'task': task, 'agents': agents,
                   'algo': manifest.get('algo'), 'stop_timeout': launch.get('stop_timeout', 5.0)}


def check_node_numbers(sim: Mapping[str, Any], agent: Mapping[str, Any]) -> None:
    """Refuse simulator and agent values out of range before anything starts (ConfigError).

    The nodes' own rules (:mod:`magcla_ros.nodes.parameter_checks`): the node a bad value
    reached would exit at start-up, and the rest of the graph wait for it.
    """
    from magcla_ros.core.files.config import ConfigError

    for node, check, parameters in (('sim_node', check_sim_parameters, sim),
                                    ('agent_node', check_agent_parameters, agent)):
        try:
            check(parameters)
        except (TypeError, ValueError) as error:
            raise ConfigError(f'{node}: {error}') from None


def check_faults(task: str, fault: Mapping[str, Any]) -> None:
    """Refuse bad ``faults``/``schedule`` values before anything starts (``ConfigError``).

    fault_node would exit at start-up with them, and the simulator, waiting for its latched
    fault state, would then never step.
    """
    from magcla_ros.core.env.fault_schedule import parse_fault_schedule
    from magcla_ros.core.env.hand import partition_from_model
    from magcla_ros.core.env.tasks import load_hand_model
    from magcla_ros.core.files.config import ConfigError

    partition = partition_from_model(load_hand_model(task))
    try:
        partition.parse_faults(str(fault.get('faults', 'none')))
        parse_fault_schedule(str(fault.get('schedule', '')), partition)
    except ValueError as error:
        raise ConfigError(str(error)) from None


def choose_domain(requested: int | None) -> int:
    """Return the ROS domain a graph runs on: ``requested``, else ROS_DOMAIN_ID, else a free one.

    Raises ConfigError for a ROS_DOMAIN_ID that is not a domain id (rather than a traceback
    from int() deep in a command, or DDS' own errors).
    """
    if requested is not None:
        return requested
    try:
        from_env = environment_domain_id()
    except ValueError as error:
        from magcla_ros.core.files.config import ConfigError

        raise ConfigError(str(error)) from None
    return free_domain_id() if from_env is None else from_env


def check_domain(domain: int) -> str | None:
    """Return why ``domain`` cannot take a graph (another one's nodes run on it), or None.

    Without a participant on the domain on this machine (the launcher's port probe) and with
    localhost-only discovery (what the graph uses unless told otherwise), free at once; else
    the answer of a look at the domain's nodes (``spinning.graph_nodes_on_domain``, a few
    seconds: see ``DISCOVERY_WAIT_S`` there).
    """
    keep_discovery_local()  # the range graph_environment gives the graph
    local_only = (os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
                  and not os.environ.get('ROS_STATIC_PEERS'))
    if local_only and domain_is_free(domain):
        return None
    from magcla_ros.nodes.spinning import graph_nodes_on_domain

    nodes = graph_nodes_on_domain(domain)
    if not nodes:
        return None
    return (f'ROS_DOMAIN_ID={domain} is busy: another graph runs on it ({", ".join(nodes)}); '
            'one graph per domain. Stop that graph, or choose another --domain-id (without '
            '--domain-id and $ROS_DOMAIN_ID a free one is picked)')


def free_graph_domain(requested: int | None) -> int:
    """Return the domain a new graph starts on (:func:`choose_domain`), no other graph on it.

    Raises ConfigError for a ROS_DOMAIN_ID that is no id, and for a busy domain, saying which
    graph holds it (:func:`check_domain`).
    """
    from magcla_ros.core.files.config import ConfigError

    domain = choose_domain(requested)
    busy = check_domain(domain)
    if busy:
        raise ConfigError(busy)
    return domain


def read_results(path: pathlib.Path) -> tuple[list[dict[str, Any]], dict[str, Any] | None]:
    """Read the episodes and the summary from the simulator's JSON lines."""
    episodes, summary = [], None
    if path.is_file():
        for line in path.read_text().splitlines():
            if not line.strip():
                continue
            record = json.loads(line)
            if 'summary' in record:
                summary = record['summary']
            else:
                episodes.append(record)
    return episodes, summary


def print_summary(episodes: list[dict[str, Any]], summary: dict[str, Any] | None) -> None:
    """Per-episode table and totals."""
    if not episodes:
        print('no episode finished')
        return
    print(f'{"episode":>7}  {"seed":>10}  {"success":>7}  {"faults":<16} stale agents')
    for e in episodes:
        print(f'{e["episode"] + 1:>7}  {e["seed"]:>10}  {"yes" if e["success"] else "no":>7}  '
              f'{e["faults"]:<16} {",".join(e["stale_agents"]) or "none"}')
    successes = sum(e['success'] for e in episodes)
    line = (f'{successes}/{len(episodes)} episodes succeeded '
            f'({100.0 * successes / len(episodes):.0f}%)')
    if summary:
        line += f'; {summary["steps"]} steps at {summary["steps_per_s"]:.0f} steps/s'
        if 'period_ms_p50' in summary:
            line += (f'; step period p50 {summary["period_ms_p50"]:.2f} ms, p99 '
                     f'{summary["period_ms_p99"]:.2f} ms, {summary["late_steps"]} late '
                     f'steps, {summary.get("late_commands", 0)} late commands')
    print(line)


def run(args: argparse.Namespace) -> int:
    """Start the graph, wait for the simulator, stop the rest, report."""
    from magcla_ros.core.files.config import ConfigError
    from magcla_ros.core.learning.policy import PolicyError

    with tempfile.TemporaryDirectory(prefix='magcla-launch-') as scratch:
        results = pathlib.Path(args.results or pathlib.Path(scratch) / 'results.jsonl')
        options = GraphOptions(
            model=args.model, task=args.task, episodes=args.episodes, mode=args.mode,
            seed=args.seed, record=args.record, bag_dir=args.bag_dir, faults=args.faults,
            fault_schedule=args.fault_schedule, noise=args.noise,
            agent_timeout=args.agent_timeout, respawn_agents=args.respawn_agents,
            results_path=str(results), fifo_priority=args.fifo_priority, camera=args.camera,
            foxglove=args.foxglove or args.foxglove_port is not None,
            foxglove_overrides={} if args.foxglove_port is None else {'port': args.foxglove_port})
        if args.stop_timeout is not None and not args.stop_timeout > 0:  # also NaN
            print(f'magcla launch: --stop-timeout must be positive, got {args.stop_timeout}',
                  file=sys.stderr)
            return 2
        try:
            specs, about = graph_specs(options)
        except (ConfigError, PolicyError) as error:
            print(f'magcla launch: {error}', file=sys.stderr)
            return 2
        if args.camera:
            from magcla_ros.core.render.opengl import check_rendering, RenderUnavailable

            try:
                check_rendering()
            except RenderUnavailable as error:  # before anything starts, as a bad option
                print(f'magcla launch: --camera: {error}', file=sys.stderr)
                return 2
        try:
            domain = free_graph_domain(args.domain_id)
        except ConfigError as error:
            print(f'magcla launch: {error}', file=sys.stderr)
            return 2
        print(f'magcla launch: model {about["model"]} ({about["algo"]}, task {about["task"]}), '
              f'ROS_DOMAIN_ID={domain}, processes: {", ".join(s.name for s in specs)}')
        crowded = fifo_core_warning([s.name for s in specs if s.fifo_priority > 0],
                                    len(os.sched_getaffinity(0)))
        if crowded:
            print(f'magcla launch: {crowded}', file=sys.stderr)
        stop_timeout = (float(about['stop_timeout']) if args.stop_timeout is None
                        else args.stop_timeout)
        launcher = Launcher(specs, graph_environment(domain), stop_timeout=stop_timeout)
        interrupted: int | None = None
        refused = False
        sim_code: int | None = None
        # SIGINT, SIGTERM (a service manager, a CI timeout), SIGHUP (a closed terminal).
        with stop_signals():
            try:
                launcher.start()
                sim_code = launcher.wait_for('sim')
            except KeyboardInterrupt as stop:
                interrupted = stop.exit_code if isinstance(stop, StopRequested) else 130
                print(f'magcla launch: {stop or "SIGINT"}: stopping the graph', flush=True)
            except SchedulingError as error:  # nothing stepped yet: a refused option
                print(f'magcla launch: {error}', file=sys.stderr)
                refused = True
            finally:
                codes = launcher.stop()
        print('exit codes: ' + ', '.join(f'{n} {describe_exit(c)}' for n, c in codes.items()))
        print_summary(*read_results(results))
        if interrupted is not None:
            return interrupted
        if refused:
            return 2
        return 0 if sim_code == 0 else 1
