"""The trainer's public names, and the entry ``torchrun`` runs.

The training code lives in :mod:`magcla_ros.core.training` (one job per module: the loop, the
run folder, collection, recorded episodes, warm start, the epoch log, the workers); the CLI,
the tests, bench/ and tools/ import it from here. Several workers::

    torchrun --nproc_per_node N -m magcla_ros.core.trainer --task block --run-dir runs/b4 ...

take the arguments of ``magcla train``.
"""
from __future__ import annotations

import sys
from typing import Sequence

from magcla_ros.core.training.collection import (
    BackgroundCollector,
    collect_episodes,
    TrainingEpisodes,
    Validation,
)
from magcla_ros.core.training.epoch_log import EpochLog, format_profile, peak_rss_mb, SectionTimer
from magcla_ros.core.training.loop import (
    EXPLORE_RNG,
    SAMPLE_RNG,
    train,
    TrainingRun,
    TrainResult,
)
from magcla_ros.core.training.recorded import normalize_recorded, RecordedEpisodes
from magcla_ros.core.training.run_folder import (
    CHECKPOINT_FILE,
    CHECKPOINT_FORMAT,
    CSV_FIELDS,
    PROGRESS_FILE,
    Progress,
    REPLAY_DIR,
    RESUMABLE_CHANGES,
    RUN_FILE,
    RunFolder,
    TENSORBOARD_DIR,
)
from magcla_ros.core.training.warm_start import (
    check_init_source,
    export_checkpoint_policy,
    init_checkpoint_path,
    INIT_STRUCTURE,
    InitSource,
    learner_from_checkpoint,
    read_init_source,
    SNAPSHOT_FILE,
    warm_start,
)
from magcla_ros.core.training.workers import (
    AllReduce,
    fix_cpu_thread_count,
    init_workers,
    single_torch_thread,
    start_workers,
    Workers,
)

__all__ = [
    'AllReduce', 'BackgroundCollector', 'CHECKPOINT_FILE', 'CHECKPOINT_FORMAT',
    'check_init_source', 'collect_episodes', 'CSV_FIELDS', 'EpochLog', 'EXPLORE_RNG',
    'export_checkpoint_policy', 'fix_cpu_thread_count', 'format_profile', 'init_checkpoint_path',
    'INIT_STRUCTURE', 'init_workers', 'InitSource', 'learner_from_checkpoint', 'main',
    'normalize_recorded', 'peak_rss_mb', 'Progress', 'PROGRESS_FILE', 'read_init_source',
    'RecordedEpisodes', 'REPLAY_DIR', 'RESUMABLE_CHANGES', 'RUN_FILE', 'RunFolder',
    'SAMPLE_RNG', 'SectionTimer', 'single_torch_thread', 'SNAPSHOT_FILE', 'start_workers',
    'TENSORBOARD_DIR', 'train', 'TrainingEpisodes', 'TrainingRun', 'TrainResult', 'Validation',
    'warm_start', 'Workers',
]


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m magcla_ros.core.trainer ...`` (what torchrun runs): ``magcla train ...``."""
    from magcla_ros.cli import main as cli_main

    return cli_main(['train', *(sys.argv[1:] if argv is None else argv)])


if __name__ == '__main__':
    sys.exit(main())
