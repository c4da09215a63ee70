"""The names of the files in a run folder: one place, importable without torch.

``runs/<name>/`` holds what :mod:`magcla_ros.core.training.run_folder` writes. The readers that
must stay light (``magcla runs``, ``magcla plot``, the CLI's argument checks, tools/) import the
names from here rather than spell them again.
"""
RUN_FILE = 'run.json'
"""The run's configuration, software versions and recorded-bag sources (JSON)."""
PROGRESS_FILE = 'progress.csv'
"""One row per epoch (run_folder.CSV_FIELDS)."""
SESSIONS_FILE = 'sessions.csv'
"""One row per process that trained the run, for provenance (run_folder.SESSION_FIELDS)."""
CHECKPOINT_FILE = 'checkpoint.safetensors'
"""Networks, optimizers and normalizers of the latest epoch."""
FAULTS_FILE = 'faults.csv'
"""The record of the faulted training episodes (core.learning.faults.FAULTS_CSV_FIELDS), if any."""
TENSORBOARD_DIR = 'tb'
REPLAY_DIR = 'replay'
