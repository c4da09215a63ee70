"""``magcla bag info|report|replay|render|record``: look at, plot, replay or record a bag.

- ``info BAG``: topics (count, type), duration, whether the file is finalized, episodes (whole
  and skipped, with the reason), successes, faults and stale agents per episode.
- ``report BAG [--out DIR] [--episode N ...]``: one PNG per episode (object x, y, z; rotation
  about Z and its speed; every agent's commands; fault shading, success marks) and a markdown
  summary (:mod:`magcla_ros.bag.report`).
- ``replay BAG [--rate 2.0] [--domain-id N] [--topic T ...]``: publish the recorded messages
  at their recorded timing (:mod:`magcla_ros.bag.replay`). ``play BAG -r 2.0 --topics T ...
  -d 1`` is the same in ros2 bag play's spelling.
- ``render BAG [--episode N ...] [--out x.mp4|x.gif] [--keyframes K --out x.png]``: a video
  of the recorded states, no re-simulation (:func:`magcla_ros.commands.render.render_bag`).
- ``record [-o x.mcap] [--domain-id N]``: ``ros2 bag record -a``: every topic of a running
  graph into one bag until Ctrl-C, by recorder_node (this process becomes it).
"""
from __future__ import annotations

import argparse
import pathlib
import sys
from typing import Any

from magcla_ros.commands.graph_client import add_domain_argument, graph_domain, reports_failure


def add_parser(subparsers: Any, name: str) -> argparse.ArgumentParser:
    """Register ``magcla bag`` and its subcommands."""
    parser = subparsers.add_parser(
        name, help='record, inspect, plot, render or replay bags (ros2 bag)',
        description='Bags of the graph: record, info, report (PNG plots + markdown), render, '
                    'replay (or play).')
    actions = parser.add_subparsers(dest='bag_command', metavar='ACTION')
    actions.required = True
    info = actions.add_parser('info', help='topics, counts, duration, episodes, faults')
    info.add_argument('bag')
    info.add_argument('--task', default='block', help='hand task (joint and actuator names)')
    info.set_defaults(run=run_info)
    report = actions.add_parser('report', help='PNG plots per episode and a markdown summary')
    report.add_argument('bag')
    report.add_argument('--out', help='output folder (default: <bag folder>/<bag name>_report)')
    report.add_argument('--episode', type=int, action='append',
                        help='plot only this episode number (repeatable; default: all)')
    report.add_argument('--task', default='block', help='hand task (joint and actuator names)')
    report.set_defaults(run=run_report)
    # `play` and its short options are ros2 bag play's, so its commands work with magcla.
    replay = actions.add_parser('replay', aliases=['play'],
                                help='publish the recorded topics again (ros2 bag play)')
    replay.add_argument('bag')
    replay.add_argument('-r', '--rate', type=float, default=1.0,
                        help='speed factor: 2.0 plays twice as fast')
    add_domain_argument(replay)
    replay.add_argument('--topic', action='append', help='replay only this topic (repeatable)')
    replay.add_argument('--topics', nargs='+', action='extend', dest='topic', metavar='TOPIC',
                        help='replay only these topics (as ros2 bag play --topics)')
    replay.add_argument('-d', '--wait', '--delay', type=float, default=1.0,
                        help='seconds to wait for subscribers before publishing (default: 1)')
    replay.add_argument('--wait-for-subscribers', action='store_true',
                        help='start as soon as every topic has a subscriber (at most --wait)')
    replay.add_argument('--wait-for-all-acked', type=float, default=None, metavar='S',
                        help='after each message of a reliable topic wait at most S seconds '
                             'until every subscriber acknowledged it (ros2 bag play '
                             '--wait-for-all-acked): none lost, at the cost of timing')
    replay.set_defaults(run=run_replay)
    record = actions.add_parser(
        'record', help='record every topic of a running graph until Ctrl-C (ros2 bag record -a)')
    record.add_argument('-a', '--all', action='store_true',
                        help='as ros2 bag record -a: every topic is recorded, with it or not')
    record.add_argument('-o', '--output',
                        help='the bag file (default: <bag-dir>/magcla_<task>_<date>.mcap)')
    record.add_argument('--bag-dir', default='bags', help='folder of the default name (bags)')
    record.add_argument('--task', default='block', help='task, for the default name (block)')
    record.add_argument('--compression', choices=('zstd', 'none'), default='zstd',
                        help='chunk compression (default: zstd)')
    add_domain_argument(record)
    record.set_defaults(run=run_record)
    render = actions.add_parser(
        'render', help='video or keyframes of the recorded episodes (no re-simulation)')
    render.add_argument('bag')
    render.add_argument('--episode', type=int, action='append',
                        help='draw only this episode number (repeatable; default: all whole '
                             'episodes, one after the other)')
    render.add_argument('--task', default='block', help='hand task (the model drawn)')
    from magcla_ros.commands.render import add_output_arguments

    add_output_arguments(render, out_required=False)
    render.set_defaults(run=run_render)
    return parser


MCAP_MAGIC = b'\x89MCAP0\r\n'
"""The eight bytes every MCAP file starts with (the recorder writes them when it opens one)."""


def _not_a_bag(bag: str) -> str | None:
    """Say why ``bag`` is no MCAP file at all, or None; a cut-off MCAP file is still a bag."""
    path = pathlib.Path(bag)
    if path.is_dir():
        return f'{bag} is a folder; name a bag file in it ({bag}/*.mcap)'
    if not path.is_file():
        return f'no such file: {bag}'
    with open(path, 'rb') as stream:
        head = stream.read(len(MCAP_MAGIC))
    if not head:
        return f'{bag} is empty (0 bytes): nothing was recorded in it'
    if head != MCAP_MAGIC[:len(head)]:  # a shorter head that matches is a bag cut off early
        return f'{bag} is not an MCAP file (it does not start with the MCAP magic bytes)'
    return None


def _missing(bag: str) -> int | None:
    problem = _not_a_bag(bag)
    if problem:
        print(f'magcla bag: {problem}', file=sys.stderr)
        return 2
    return None


def run_info(args: argparse.Namespace) -> int:
    """Print what the bag holds."""
    from magcla_ros.bag.episodes import read_bag
    from magcla_ros.bag.report import info_text

    code = _missing(args.bag)
    if code is not None:
        return code
    report = read_bag(args.bag, task=args.task)
    if report.read_error:
        print(f'magcla bag: {args.bag}: {report.read_error}', file=sys.stderr)
        return 1
    print(info_text(report))
    return 0


def run_report(args: argparse.Namespace) -> int:
    """Write the plots and the summary."""
    from magcla_ros.bag.report import ReportError, write_report

    code = _missing(args.bag)
    if code is not None:
        return code
    bag = pathlib.Path(args.bag)
    out = pathlib.Path(args.out) if args.out else bag.parent / f'{bag.stem}_report'
    try:
        markdown, images = write_report(bag, out, args.episode, args.task)
    except ReportError as error:
        print(f'magcla bag report: {bag}: {error}', file=sys.stderr)
        return 2
    print(markdown.read_text(), end='')
    print(f'magcla bag report: wrote {markdown} and {len(images)} plots to {out}')
    return 0


@reports_failure('bag replay')
def run_replay(args: argparse.Namespace) -> int:
    """Publish the bag again."""
    from magcla_ros.bag.replay import check_replay, replay

    code = _missing(args.bag)
    if code is not None:
        return code
    try:
        check_replay(args.bag, args.rate, args.topic, args.wait, args.wait_for_all_acked)
    except ValueError as error:  # ReplayError
        print(f'magcla bag replay: {error}', file=sys.stderr)
        return 2
    from magcla_ros.launcher import keep_discovery_local

    domain = graph_domain(args)
    keep_discovery_local()
    print(f'magcla bag replay: {args.bag} at {args.rate}x on ROS_DOMAIN_ID={domain}')
    try:
        result = replay(args.bag, rate=args.rate, domain_id=domain, topics=args.topic,
                        discovery_wait_s=args.wait,
                        wait_for_subscribers=args.wait_for_subscribers,
                        wait_acked_s=args.wait_for_all_acked)
    except KeyboardInterrupt:
        print('magcla bag replay: interrupted', file=sys.stderr)
        return 130
    total = sum(result.published.values())
    print(f'published {total} messages on {len(result.published)} topics in '
          f'{result.wall_time_s:.1f} s' + (f'; skipped {sorted(result.skipped_topics)}'
                                           if result.skipped_topics else ''))
    return 0


@reports_failure('bag record')
def run_record(args: argparse.Namespace) -> int:
    """Become recorder_node on the graph's domain: Ctrl-C or SIGTERM finalizes the bag."""
    import os

    from magcla_ros.launcher import graph_environment, node_command

    domain = graph_domain(args)
    if args.output and pathlib.Path(args.output).exists():
        print(f'magcla bag record: {args.output} exists; name a new file', file=sys.stderr)
        return 2
    parameters = {'task': args.task, 'bag_dir': args.bag_dir, 'compression': args.compression}
    if args.output:
        parameters['path'] = args.output
    argv = node_command('recorder_node', parameters)
    print(f'magcla bag record: every topic on ROS_DOMAIN_ID={domain} until Ctrl-C',
          flush=True)
    # exec, not a child: the signals, the exit code and the output are the recorder's own.
    os.execve(argv[0], argv, graph_environment(domain))
    return 1  # not reached


def run_render(args: argparse.Namespace) -> int:
    """Draw the bag's recorded episodes into a video or a keyframe strip."""
    from magcla_ros.commands.render import BagRenderError, check_output, load_config, render_bag
    from magcla_ros.core.files.config import ConfigError
    from magcla_ros.core.render.opengl import RenderUnavailable

    code = _missing(args.bag)
    if code is not None:
        return code
    bag = pathlib.Path(args.bag)
    if args.out:
        out = pathlib.Path(args.out)
    else:
        episodes = '_episode' + '-'.join(map(str, args.episode)) if args.episode else ''
        suffix = '_keyframes.png' if args.keyframes is not None else '.mp4'
        out = bag.parent / f'{bag.stem}{episodes}{suffix}'
    problem = check_output(out, args.keyframes, 'magcla bag render')
    if problem:
        print(problem, file=sys.stderr)
        return 2
    try:
        config = load_config(args)
        path, what, _ = render_bag(bag, args.episode, out, config, args.keyframes, args.task)
    except (ConfigError, BagRenderError) as error:
        print(f'magcla bag render: {error}', file=sys.stderr)
        return 2
    except RenderUnavailable as error:
        print(f'magcla bag render: {error}', file=sys.stderr)
        return 1
    print(f'magcla bag render: wrote {path} ({what}; {path.stat().st_size / 1e6:.2f} MB)')
    return 0
