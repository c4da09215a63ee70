"""Evaluation: how good a policy is and how it moves, and where training runs stand.

- :mod:`~.evaluate`: the fixed test set, the malfunction tests, the paper's Table I;
- :mod:`~.stats`: the N-1 chi-squared tests of Table II;
- :mod:`~.plots`: learning curves (Fig. 5), by epoch or environment steps;
- :mod:`~.motion`: how an episode moves (speed about Z, height, wrist travel, contacts; Fig. 7);
- :mod:`~.run_status`: epochs, validation, pace and time left of run folders (``magcla runs``).

Callers import each name from its module; this package re-exports nothing.
"""
