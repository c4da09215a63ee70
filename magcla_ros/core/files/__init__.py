"""Files: configuration read, states and run folders written crash-safe, shipped models found.

- :mod:`~.config`: find ``config/*.yaml``, typed dataclasses, errors that name the key;
- :mod:`~.atomic_files`: atomic writes and output-path checks (no torch);
- :mod:`~.checkpoint`: nested states as safetensors + JSON (no pickle);
- :mod:`~.run_files`: the names of a run folder's files (importable without torch);
- :mod:`~.shipped`: where the shipped models are (checkout, ament share), a task's default.

Callers import each name from its module; this package re-exports nothing.
"""
