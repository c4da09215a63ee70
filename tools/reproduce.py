"""Start or resume the paper's eight training runs; export and evaluate each when it ends.

Runs, in this order (the most important first): MAGCLA+SHER, DDPG+HER, MAGCLA+HER, MADDPG+SHER
on ``block``, then the same four on ``egg``, then the ablation ``block-magcla-sher-agent``
(MAGCLA+SHER with per-agent random exploration, ``--random-scope agent``, how runs were trained
before the joint default), then the four-worker check ``block-magcla-sher-paper-4w`` (MAGCLA+SHER
under the ``paper-4w`` preset, whatever ``--preset`` says); seeds from ``--seeds``. For each one
this calls

    magcla train --task T --algo A --replay R --seed S --preset P --run-dir runs/T-A-R-sS \
        --resume --export models/T-A-R[-sS]
    magcla eval models/T-A-R[-sS] --trials 100 --malfunction all \
        --json results/T-A-R-sS/eval.json --markdown results/T-A-R-sS/table1.md

skipping a run whose export already holds the preset's epochs and an evaluation. The log of
each run (``progress.csv``, run.json, sessions.csv, TensorBoard events) is copied to
``results/T-A-R-sS/``. While a run trains, its text logs (progress.csv, run.json, sessions.csv,
faults.csv; whole rows only) are mirrored every minute into ``results/T-A-R-sS-partial/``, in
the working tree: a session cut off before it could copy them by hand keeps them there
(removed when the run ends and its results are written).
A training run stopped by SIGTERM or Ctrl-C (``pkill -TERM -f 'magcla train'``) keeps its last
checkpoint; reproduce.py then says so, starts no further run and exits with 143.
Killed at any point, it picks up where it stopped the next time (``--resume``); a run folder
only lives on the machine that wrote it, because replay buffers are not committed. So every
run also leaves a lifeboat, ``results/lifeboats/T-A-R-sS.safetensors`` (its compact resumable
state, a few MB: ``magcla train --lifeboat``, every ``lifeboat_every`` epochs and when it
stops), to be committed at the end of every session in which it advanced: on a machine
without the run folder the run goes on from there, refilling its replay buffer, and its
sessions.csv says so (``restored_from``). A finished run's lifeboat moves to
``results/T-A-R-sS/lifeboat.safetensors``. A partial
folder left by an attempt whose run folder is gone (a new machine) and that left no lifeboat
is not overwritten: it is renamed ``results/T-A-R-sS-lost-eN/`` (N: its last epoch) before the
new attempt mirrors.

``--parallel N`` keeps N runs going side by side, each on one torch thread and one env thread
(``--threads 1 --env-threads 1``), starting the next run of the list when one ends. On the
2-core machines two side by side gave 1.7x (2026-12-14) and 1.24x (2026-12-15) the throughput
of one at a time on both cores (docs/training.md). Each run's output then goes to
``runs/T-A-R-sS.log``. When one run is all that is left to do at the start, it runs alone on
both cores whatever ``--parallel`` says; a run left alone when its neighbour finishes keeps its
one thread until the next start.

    .venv/bin/python tools/reproduce.py                 # everything, seed 0, paper schedule
    .venv/bin/python tools/reproduce.py --only block-magcla-sher --epochs 200
    nohup .venv/bin/python tools/reproduce.py --parallel 2 > runs/reproduce.log 2>&1 &
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import queue
import shutil
import signal
import subprocess
import sys
import threading
import time
from typing import IO

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from magcla_ros.core.files.run_files import (  # noqa: E402 (after the path it is found on)
    FAULTS_FILE, PROGRESS_FILE, RUN_FILE, SESSIONS_FILE)
from magcla_ros.core.training.lifeboat import (  # noqa: E402
    lifeboat_first_progress_row)
CONFIGS = (('magcla', 'sher'), ('ddpg', 'her'), ('magcla', 'her'), ('maddpg', 'sher'))
TASKS = ('block', 'egg')
# (task, algo, replay, random_scope, preset): runs beyond the paper's eight, after them.
# The paper-4w campaign after the first four-worker run: the paper's other configurations at
# its budget, in the order they answer its claims (docs/training.md).
EXTRA_RUNS = (('block', 'magcla', 'sher', 'agent', None),
              ('block', 'magcla', 'sher', None, 'paper-4w'),
              ('block', 'ddpg', 'her', None, 'paper-4w'),
              ('block', 'maddpg', 'sher', None, 'paper-4w'),
              ('egg', 'magcla', 'sher', None, 'paper-4w'),
              ('egg', 'ddpg', 'her', None, 'paper-4w'),
              ('block', 'magcla', 'her', None, 'paper-4w'))
PRINT_LOCK = threading.Lock()
MIRRORED = (PROGRESS_FILE, RUN_FILE, SESSIONS_FILE, FAULTS_FILE)
"""A run folder's text logs, mirrored into results/<run>-partial/ while it trains."""
MIRROR_EVERY_S = 60.0


@dataclasses.dataclass(frozen=True)
class Run:
    """One training run of the campaign and where its outputs go."""

    task: str
    algo: str
    replay: str
    seed: int
    random_scope: str | None = None
    """None: the config's default (joint); else an ablation's scope, named in the run."""
    preset: str | None = None
    """None: the campaign's ``--preset``; else this run's own, named in the run."""

    @property
    def name(self) -> str:
        """Configuration name, ``task-algo-replay[-scope][-preset]``."""
        suffix = ''.join(f'-{part}' for part in (self.random_scope, self.preset) if part)
        return f'{self.task}-{self.algo}-{self.replay}{suffix}'

    @property
    def run_id(self) -> str:
        """Run folder name under ``runs/``, ``task-algo-replay-sS``."""
        return f'{self.name}-s{self.seed}'

    @property
    def model(self) -> pathlib.Path:
        """Export folder: ``models/task-algo-replay`` for seed 0, else with the seed."""
        return REPO / 'models' / (self.name if self.seed == 0 else self.run_id)

    @property
    def results(self) -> pathlib.Path:
        """Results folder: ``results/task-algo-replay-sS``."""
        return REPO / 'results' / self.run_id

    @property
    def lifeboat(self) -> pathlib.Path:
        """The run's compact resumable state while it trains: ``results/lifeboats/<run>``."""
        return REPO / 'results' / 'lifeboats' / f'{self.run_id}.safetensors'

    @property
    def partial(self) -> pathlib.Path:
        """Where the logs of the run in progress are mirrored: ``results/<run>-partial``."""
        return REPO / 'results' / f'{self.run_id}-partial'


def _complete_rows(data: bytes) -> bytes:
    """``data`` up to its last newline: a row being appended waits for the next copy."""
    return data[:data.rfind(b'\n') + 1]


def _first_row(path: pathlib.Path) -> bytes | None:
    """The first data row of a CSV file (its header left out), None if it has none."""
    try:
        lines = path.read_bytes().split(b'\n')
    except FileNotFoundError:
        return None
    return lines[1] if len(lines) > 2 else None


def mirror_logs(run_dir: pathlib.Path, partial: pathlib.Path) -> list[str]:
    """Copy the run's text logs that changed into ``partial``, atomically; return their names.

    CSV files are copied up to their last complete row. Each file lands under a temporary name
    and is renamed into place, so a reader (or a commit) never sees half a file.
    """
    copied = []
    for name in MIRRORED:
        try:
            data = (run_dir / name).read_bytes()
        except FileNotFoundError:
            continue
        if name.endswith('.csv'):
            data = _complete_rows(data)
        target = partial / name
        if target.exists() and target.read_bytes() == data:
            continue
        partial.mkdir(parents=True, exist_ok=True)
        temporary = partial / f'.{name}.tmp'
        temporary.write_bytes(data)
        os.replace(temporary, target)
        copied.append(name)
    return copied


def set_aside_lost_partial(run_dir: pathlib.Path, partial: pathlib.Path,
                           lifeboat: pathlib.Path | None = None) -> pathlib.Path | None:
    """Rename a partial folder that belongs to another attempt of the run; return where to.

    The mirror of this attempt has the same first progress row (epoch 1, with its wall time
    to the millisecond) as the run folder, or, where the run folder is gone, as the
    ``lifeboat`` the attempt goes on from; an attempt whose run folder was lost (a new
    machine) and left no lifeboat does not. Its folder becomes ``<run>-lost-e<last epoch>``
    (``-2``, ... if taken).
    """
    mine = _first_row(partial / PROGRESS_FILE)
    ours = _first_row(run_dir / PROGRESS_FILE)
    if ours is None and lifeboat is not None:
        ours = lifeboat_first_progress_row(lifeboat)
    if mine is None or mine == ours:
        return None
    rows = _complete_rows((partial / PROGRESS_FILE).read_bytes()).split(b'\n')
    last_epoch = rows[-2].split(b',')[0].decode()
    base = partial.with_name(partial.name.removesuffix('-partial') + f'-lost-e{last_epoch}')
    target, n = base, 1
    while target.exists():
        n += 1
        target = base.with_name(f'{base.name}-{n}')
    partial.rename(target)
    return target


class LogMirror:
    """While the block runs, mirror ``run_dir``'s logs into ``partial`` every ``every_s``."""

    def __init__(self, run_dir: pathlib.Path, partial: pathlib.Path,
                 every_s: float = MIRROR_EVERY_S, lifeboat: pathlib.Path | None = None) -> None:
        self.run_dir, self.partial, self.every_s = run_dir, partial, every_s
        self.lifeboat = lifeboat
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._loop, daemon=True)

    def _copy(self) -> None:
        try:
            mirror_logs(self.run_dir, self.partial)
        except OSError as error:  # a full disk must not stop the training it reports on
            say(f'reproduce: could not mirror {self.run_dir} to {self.partial}: {error}')

    def _loop(self) -> None:
        while not self.stop.wait(self.every_s):
            self._copy()

    def __enter__(self) -> LogMirror:
        moved = set_aside_lost_partial(self.run_dir, self.partial, self.lifeboat)
        if moved is not None:
            where = moved.relative_to(REPO) if moved.is_relative_to(REPO) else moved
            say(f'reproduce: {self.partial.name} held an earlier attempt whose run folder is '
                f'gone; kept as {where}')
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join()
        self._copy()  # the last epoch, also when training failed or was interrupted


def stopped_by_signal(returncode: int) -> bool:
    """Whether a training process ended because it was told to stop, not because it failed.

    ``magcla train`` turns SIGINT and SIGTERM into a normal stop at its last checkpoint and exits
    with 128 + the signal's number; a process without that handler dies with the signal itself
    (a negative return code from subprocess).
    """
    stops = (signal.SIGINT, signal.SIGTERM)
    return returncode in {-stop for stop in stops} | {128 + stop for stop in stops}


def say(*words: object) -> None:
    """Print one whole line (the run slots print from their own threads)."""
    with PRINT_LOCK:
        print(*words, flush=True)


def magcla(args: list[str], log: IO[str] | None = None) -> None:
    """Run ``magcla`` from the venv (output to ``log`` if given); raise on failure."""
    command = [str(REPO / '.venv' / 'bin' / 'magcla'), *args]
    if log is None:
        say('$', ' '.join(command))
    else:
        print('$', ' '.join(command), file=log, flush=True)
    subprocess.run(command, check=True, cwd=REPO, stdout=log, stderr=log)


def exported_epochs(model: pathlib.Path) -> int | None:
    """Epochs the exported policy in ``model`` was trained for, None if there is none."""
    manifest = model / 'manifest.json'
    if not manifest.exists():
        return None
    return int(json.loads(manifest.read_text()).get('training', {}).get('epochs', 0))


def selected_runs(only: list[str] | None, seeds: list[int]) -> list[Run]:
    """Every run of the campaign in order, restricted to ``only`` (configuration names)."""
    configs = [(task, algo, replay, None, None) for task in TASKS for algo, replay in CONFIGS]
    configs += list(EXTRA_RUNS)
    runs = [Run(task, algo, replay, seed, scope, preset)
            for task, algo, replay, scope, preset in configs for seed in seeds]
    names = [run.name for run in runs]
    unknown = sorted(set(only or ()) - set(names))
    if unknown:
        raise SystemExit(f'reproduce: unknown run(s) {unknown}; known: {sorted(set(names))}')
    return [run for run in runs if not only or run.name in only]


def do_run(run: Run, preset: str, epochs: int, epochs_override: bool, parallel: int,
           log: IO[str] | None, one_core: bool = False) -> None:
    """Train (or resume) ``run``, copy its log to results/, export and evaluate it."""
    extra = ['--epochs', str(epochs)] if epochs_override else []
    if run.random_scope:
        extra += ['--random-scope', run.random_scope]
    if parallel > 1 or one_core:
        # Side by side, each run gets one core: two OpenMP threads per run on two shared cores
        # stall at barriers (train_config.TrainConfig.threads).
        extra += ['--threads', '1', '--env-threads', '1']
    run_dir = REPO / 'runs' / run.run_id
    run.lifeboat.parent.mkdir(parents=True, exist_ok=True)
    with LogMirror(run_dir, run.partial, lifeboat=run.lifeboat):
        magcla(['train', '--task', run.task, '--algo', run.algo, '--replay', run.replay,
                '--seed', str(run.seed), '--preset', preset, '--run-dir', f'runs/{run.run_id}',
                '--resume', '--lifeboat', str(run.lifeboat.relative_to(REPO)),
                '--export', str(run.model.relative_to(REPO)), '--no-progress', *extra], log)
    run.results.mkdir(parents=True, exist_ok=True)
    if run.lifeboat.exists():
        # The finished run's compact state (its networks, for analyses such as critic_bias)
        # stays beside its results; the lifeboat's place is for runs in progress.
        os.replace(run.lifeboat, run.results / 'lifeboat.safetensors')
    for item in MIRRORED:
        if (run_dir / item).exists():  # sessions.csv: since 2026-12-22; faults.csv: if any
            shutil.copy(run_dir / item, run.results / item)
    shutil.copytree(run_dir / 'tb', run.results / 'tb', dirs_exist_ok=True)
    shutil.rmtree(run.partial, ignore_errors=True)  # the whole log is in results/ now
    magcla(['eval', str(run.model.relative_to(REPO)), '--trials', '100',
            '--malfunction', 'all', '--workers', '1' if parallel > 1 else '2', '--no-progress',
            '--json', str(run.results / 'eval.json'),
            '--markdown', str(run.results / 'table1.md')], log)


def main() -> int:
    """Start or resume every selected run, ``--parallel`` at a time."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--preset', default='paper', help='config/train.yaml preset')
    parser.add_argument('--epochs', type=int, default=None, help="override the preset's epochs")
    parser.add_argument('--seeds', type=int, nargs='+', default=[0])
    parser.add_argument('--only', nargs='+', default=None,
                        help='runs to do, as task-algo-replay (block-magcla-sher ...)')
    parser.add_argument('--parallel', type=int, default=1,
                        help='runs side by side, one torch and one env thread each (default 1)')
    parser.add_argument('--one-core', action='store_true',
                        help='one torch and one env thread per run even when a run is alone '
                             '(another job holds the other core)')
    args = parser.parse_args()
    if args.parallel < 1:
        parser.error('--parallel must be at least 1')
    from magcla_ros.core.learning.train_config import load_train_config

    def preset_of(run: Run) -> str:
        return run.preset or args.preset

    def epochs_of(run: Run) -> int:
        return args.epochs or load_train_config(preset_of(run)).epochs

    todo: queue.Queue[Run] = queue.Queue()
    for run in selected_runs(args.only, args.seeds):
        if exported_epochs(run.model) == epochs_of(run) and (run.results / 'eval.json').exists():
            say(f'{run.run_id}: done ({epochs_of(run)} epochs, evaluated)')
        else:
            todo.put(run)
    failed: list[str] = []
    # One run left to do gets both cores, whatever --parallel asks (make reproduce's default
    # is 2): pinned to one thread it would take about 1.6x as long.
    parallel = min(args.parallel, max(1, todo.qsize()))

    stopping = threading.Event()

    def slot() -> None:
        while not stopping.is_set():
            try:
                run = todo.get_nowait()
            except queue.Empty:
                return
            start = time.monotonic()
            say(f'{time.strftime("%H:%M:%S")} {run.run_id}: started')
            try:
                if parallel == 1:
                    do_run(run, preset_of(run), epochs_of(run), args.epochs is not None, 1,
                           None, args.one_core)
                else:
                    (REPO / 'runs').mkdir(exist_ok=True)
                    with open(REPO / 'runs' / f'{run.run_id}.log', 'a') as log:
                        do_run(run, preset_of(run), epochs_of(run), args.epochs is not None,
                               parallel, log, args.one_core)
            except subprocess.CalledProcessError as error:
                if stopped_by_signal(error.returncode):
                    # A stop is for the whole campaign: the other slots start nothing new.
                    stopping.set()
                    say(f'{time.strftime("%H:%M:%S")} {run.run_id}: stopped at its last '
                        'checkpoint; the same command resumes it')
                    return
                failed.append(run.run_id)
                where = f'runs/{run.run_id}.log' if parallel > 1 else 'its output above'
                say(f'{run.run_id}: failed ({error}); see {where}')
                continue
            hours = (time.monotonic() - start) / 3600
            say(f'{time.strftime("%H:%M:%S")} {run.run_id}: done in {hours:.2f} h')

    slots = [threading.Thread(target=slot) for _ in range(parallel)]
    for thread in slots:
        thread.start()
    for thread in slots:
        thread.join()
    if failed:
        say(f'reproduce: failed: {", ".join(failed)}')
        return 1
    return 128 + signal.SIGTERM if stopping.is_set() else 0


if __name__ == '__main__':
    sys.exit(main())
