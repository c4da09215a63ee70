"""``magcla render``: a video or keyframes of a policy's episodes, to see what the hand does.

    magcla render MODEL [MODEL ...] [--task block] [--seed S] [--episodes N]
                  [--faults thumb [--fault-step 50]] [--side-by-side] [--keyframes K | --plot]
                  --out x.mp4|x.gif|x.png

Runs the evaluator's episodes (env seeds S, S+1, ...; by default 2**31, the first trial of the
test set, as ``magcla launch`` numbers them) with each exported policy in this process and
draws every state with :class:`magcla_ros.core.render.scene.HandScene`: one frame per control step
at 25 frames/s (real time), a caption in the frame (step, rotation error, success, disabled
fingers). ``--faults`` disables fingers from ``--fault-step`` on; ``--side-by-side`` puts the
healthy run and the faulted run of the same seed next to each other; several models are
drawn next to each other too. ``--keyframes K`` writes a PNG strip instead: K frames of each
run spread over the episode, one row per run (the layout of the paper's Fig. 6).

``--plot`` writes the paper's Fig. 7 instead, without OpenGL: the object's x, y, z, its
rotation about Z and the rotation's speed against time, one colour per run, and per run which
agents touch the object when (:mod:`magcla_ros.core.evaluation.motion`); each episode's motion
(time to the goal, rotation speed, height range, wrist travel, contacts) is printed too.

``magcla bag render`` (:func:`render_bag`) draws a bag's recorded states the same way.
Rendering needs offscreen OpenGL (Mesa's EGL, or OSMesa); without it these commands stop with
one message that names the packages to install, and nothing else of the package needs it.
"""
from __future__ import annotations

import argparse
import os
import pathlib
import sys
import time
from typing import Any, Sequence

DEFAULT_KEYFRAMES = 5
OUTPUT_SUFFIXES = ('.mp4', '.gif', '.png')


def add_parser(subparsers: Any, name: str) -> argparse.ArgumentParser:
    """Register ``magcla render``."""
    parser = subparsers.add_parser(
        name, help="video or keyframes of a policy's episodes (healthy or with a finger off)",
        description="Run the evaluator's episodes of exported policies and write a video "
                    '(.mp4, .gif; one frame per control step, 25 frames/s) or a PNG strip of '
                    'keyframes (--keyframes). Frames: config/render.yaml.')
    parser.add_argument('models', nargs='+', metavar='MODEL',
                        help='exported model folder(s); several are drawn side by side')
    parser.add_argument('--task', help="task (default: the model's; must match it)")
    parser.add_argument('--seed', type=int, default=None,
                        help='env seed of the first episode (default: 2**31, the first test '
                             'trial, as magcla launch)')
    parser.add_argument('--episodes', type=int, default=1,
                        help='episodes, one after the other (seeds S, S+1, ...; default 1)')
    parser.add_argument('--faults', default='none',
                        help='fingers to disable, e.g. thumb or thumb,index (default: none)')
    parser.add_argument('--fault-step', type=int, default=0,
                        help='the step the fingers fail at (default 0: the whole episode)')
    parser.add_argument('--side-by-side', action='store_true',
                        help='the healthy and the faulted run of the same seed side by side')
    parser.add_argument('--plot', action='store_true',
                        help="write the paper's Fig. 7 (.png): object position, rotation about "
                             'Z and its speed, and contacts, one colour per run; no OpenGL')
    add_output_arguments(parser)
    parser.set_defaults(run=run)
    return parser


def add_output_arguments(parser: argparse.ArgumentParser, out_required: bool = True) -> None:
    """Add the options every render command shares: --out, --keyframes, size, captions."""
    parser.add_argument('--out', required=out_required,
                        help='output file: .mp4 or .gif (video), .png (with --keyframes)')
    parser.add_argument('--keyframes', type=int, metavar='K',
                        help='write a PNG strip of K keyframes per run instead of a video')
    parser.add_argument('--width', type=int, help='frame width (default: render.yaml)')
    parser.add_argument('--height', type=int, help='frame height (default: render.yaml)')
    parser.add_argument('--caption', action=argparse.BooleanOptionalAction, default=None,
                        help='step, rotation error, success and faults in the frame '
                             '(default: render.yaml)')


def check_output(out: pathlib.Path, keyframes: int | None, command: str,
                 plot: bool = False) -> str | None:
    """Return why ``--out``/``--keyframes``/``--plot`` do not fit together, or None."""
    from magcla_ros.core.files.atomic_files import output_file_problem

    unwritable = output_file_problem(out)
    if unwritable:
        return f'{command}: --out: {unwritable}'
    suffix = out.suffix.lower()
    if plot:
        if keyframes is not None:
            return f'{command}: --plot and --keyframes are two different pictures; pick one'
        return None if suffix == '.png' else f'{command}: --plot writes a .png, got {out}'
    if suffix not in OUTPUT_SUFFIXES:
        return f'{command}: --out must end in .mp4, .gif or .png, got {out}'
    if keyframes is not None and keyframes < 1:
        return f'{command}: --keyframes must be at least 1'
    if (keyframes is not None) != (suffix == '.png'):
        return f'{command}: keyframes are written as .png (--keyframes K --out x.png), ' \
               'videos as .mp4 or .gif'
    return None


def load_config(args: argparse.Namespace) -> Any:
    """Return render.yaml's settings with the command line's size and caption on top."""
    from magcla_ros.core.render.settings import load_render_config

    return load_render_config({'width': args.width, 'height': args.height,
                               'caption': args.caption})


def write_output(out: pathlib.Path, runs: Sequence[Sequence[Any]], scene: Any,
                 keyframes: int | None, caption: bool, fps: float) -> tuple[pathlib.Path, str]:
    """Draw the runs (each a list of episodes) and write the video or the keyframe strip.

    Runs go side by side in a video (their episodes one after the other) and one row per
    episode in a strip. Returns the path and a line describing what was written.
    """
    from magcla_ros.core.render import compose, episodes, files

    if keyframes is not None:
        rows = []
        for episode in (e for run in runs for e in run):
            steps = compose.keyframe_steps(len(episode), keyframes)  # only these are drawn
            rows.append((episode.title, episode,
                         dict(zip(steps, episodes.episode_frames(scene, episode, steps)))))
        strip = compose.keyframe_strip(rows, keyframes)
        path = files.write_png(out, strip)
        return path, (f'{len(rows)} row{"s" if len(rows) > 1 else ""} of up to {keyframes} '
                      f'keyframes, {strip.shape[1]}x{strip.shape[0]} pixels')
    frames = [[episodes.episode_frames(scene, episode) for episode in run] for run in runs]
    panels = []
    for run, run_frames in zip(runs, frames):
        panel: list[Any] = []
        for episode, episode_frames in zip(run, run_frames):
            panel.extend(compose.captioned(episode_frames, episode) if caption
                         else episode_frames)
        panels.append(panel)
    video = compose.side_by_side(panels)
    path = files.write_video(out, video, fps)
    height, width = video[0].shape[:2]
    return path, (f'{len(video)} frames of {width}x{height} at {fps:g} frames/s '
                  f'({len(video) / fps:.1f} s)')


def describe(episode: Any) -> str:
    """One line about an episode's outcome: seed, success at the end, final error."""
    final = episode.info(len(episode) - 1)
    return (f'{episode.title}: {"success" if final.success else "failure"}, final rotation '
            f'error {final.rotation_error:.2f} rad')


def run(args: argparse.Namespace) -> int:
    """Run the episodes and write the video or the keyframes."""
    from magcla_ros.core.env.hand import partition_from_model
    from magcla_ros.core.env.posed_hand import PosedHand
    from magcla_ros.core.evaluation.evaluate import episode_steps, TEST_SEED_BASE
    from magcla_ros.core.files.config import ConfigError
    from magcla_ros.core.learning.policy import PolicyError, read_manifest
    from magcla_ros.core.render.episodes import FaultPlan, live_episodes
    from magcla_ros.core.render.opengl import RenderUnavailable
    from magcla_ros.core.render.scene import HandScene

    out = pathlib.Path(args.out)
    problem = check_output(out, args.keyframes, 'magcla render', args.plot)
    seed = TEST_SEED_BASE if args.seed is None else args.seed
    if problem is None and args.episodes < 1:
        problem = 'magcla render: --episodes must be at least 1'
    if problem is None and seed < 0:
        problem = 'magcla render: --seed must be a non-negative integer'
    try:
        config = load_config(args)
        tasks = {str(model): read_manifest(model)['task'] for model in args.models}
    except (ConfigError, PolicyError) as error:
        problem = problem or f'magcla render: {error}'
    if problem:
        print(problem, file=sys.stderr)
        return 2
    task = args.task or next(iter(tasks.values()))
    wrong = {m: t for m, t in tasks.items() if t != task}
    if wrong:
        print(f'magcla render: task {task}, but ' + ', '.join(
            f'{m} was trained on {t}' for m, t in wrong.items()), file=sys.stderr)
        return 2
    try:
        hand = PosedHand(task)
    except ValueError as error:  # a task without a hand (the toy task)
        print(f'magcla render: {error}', file=sys.stderr)
        return 2
    partition = partition_from_model(hand.model)
    try:
        fingers = partition.parse_faults(args.faults)
    except ValueError as error:
        print(f'magcla render: --faults: {error}', file=sys.stderr)
        return 2
    steps = episode_steps(task)
    if not 0 <= args.fault_step < steps:
        print(f'magcla render: --fault-step must lie in 0..{steps - 1}', file=sys.stderr)
        return 2
    if args.side_by_side and not fingers:
        print('magcla render: --side-by-side needs --faults (healthy next to faulted)',
              file=sys.stderr)
        return 2
    faulted = FaultPlan(tuple(a for a in partition.agents if a in fingers), args.fault_step)
    plans = [FaultPlan(), faulted] if args.side_by_side else [faulted]
    try:  # before the episodes run: without OpenGL, fail at once
        scene = None if args.plot else HandScene(task, config=config)
    except RenderUnavailable as error:
        print(f'magcla render: {error}', file=sys.stderr)
        return 1
    seeds = [seed + i for i in range(args.episodes)]
    started = time.monotonic()
    runs = []
    for model in args.models:
        prefix = f'{pathlib.Path(model).name}: ' if len(args.models) > 1 else ''
        for plan in plans:
            runs.append(live_episodes(model, seeds, plan, prefix))
    if scene is None:
        return write_plot(out, runs, hand, started)
    with scene:
        path, what = write_output(out, runs, scene, args.keyframes, config.caption, config.fps)
    for episode in (e for run_ in runs for e in run_):
        print(describe(episode))
    print(f'magcla render: wrote {path} ({what}; {path.stat().st_size / 1e6:.2f} MB, '
          f'{time.monotonic() - started:.0f} s, OpenGL {scene.backend})')
    return 0


def write_plot(out: pathlib.Path, runs: Sequence[Sequence[Any]], hand: Any,
               started: float) -> int:
    """Write Fig. 7 of the runs' episodes and print each episode's motion."""
    from magcla_ros.core.evaluation.motion import episode_motion, motion_line, plot_trajectories

    episodes = [e for run_ in runs for e in run_]
    path = plot_trajectories(episodes, [e.title for e in episodes], out, hand,
                             title=f'{hand.task.name}: the object and who touches it')
    for episode in episodes:
        print(describe(episode))
        print(f'  {motion_line(episode_motion(episode, hand))}')
    print(f'magcla render: wrote {path} ({len(episodes)} episode'
          f'{"s" if len(episodes) > 1 else ""}; {time.monotonic() - started:.0f} s)')
    return 0


class BagRenderError(ValueError):
    """A bag that holds nothing to draw (no such episode, only partial ones)."""


def render_bag(bag: str | os.PathLike[str], episodes: Sequence[int] | None,
               out: pathlib.Path, config: Any, keyframes: int | None = None,
               task: str = 'block', most: int | None = None
               ) -> tuple[pathlib.Path, str, list[Any]]:
    """Draw a bag's whole episodes (all, or the numbers in ``episodes``) from its states.

    ``most`` draws only the first that many of them (``magcla demo``: one short video).

    No simulation: each frame is the recorded ``/hand/joint_states``, ``/object/odom`` and
    ``/object/goal_pose`` of one step, the caption its ``/episode/status``. Returns the path,
    a description and the episodes drawn; ``BagRenderError`` if there is nothing to draw,
    ``RenderUnavailable`` without OpenGL.
    """
    from magcla_ros.bag.episodes import read_bag
    from magcla_ros.core.render.episodes import EpisodeStates
    from magcla_ros.core.render.scene import HandScene

    bag = pathlib.Path(bag)
    report = read_bag(bag, task=task)
    if report.read_error:
        raise BagRenderError(f'{bag}: {report.read_error}')
    missing = report.missing_episodes(episodes)
    if missing:
        raise BagRenderError(f'{bag}: {missing}')
    chosen = [r for r in report.episodes if episodes is None or r.episode in episodes]
    skipped = [r for r in chosen if not r.used]
    drawn = [r for r in chosen if r.used][:most]
    if not drawn:
        reasons = '; '.join(f'{r.label}: {r.skipped}' for r in skipped) or 'no episodes'
        raise BagRenderError(f'{bag}: no whole episode to draw ({reasons})')
    states = [EpisodeStates.from_record(r, f'{bag.stem} {r.label}, seed {r.seed}') for r in drawn]
    with HandScene(task, config=config) as scene:
        path, what = write_output(out, [states], scene, keyframes, config.caption, config.fps)
    notes = [f'left out {r.label} (not whole: {r.skipped})' for r in skipped]
    return path, '; '.join([what, *notes]), states
