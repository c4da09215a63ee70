"""ROS domain ids for the tests' graphs and nodes: each one used once in a session.

A stopped graph's ports may linger, so no domain is used twice. With pytest-xdist the workers
are processes of their own: they claim their domains in one file (:func:`claims_file`), so
that two workers never pick the same free domain before either has bound its ports. Sessions
running side by side on one machine (two checkouts' suites) keep off each other's domains
claimed in the last :data:`RECENT_S` seconds too (:data:`RECENT_CLAIMS`): a domain is free
to them once its graph has bound its ports, which the probe of ``free_domain_id`` then sees.
All claims are made under the lock of that one machine-wide file.
"""
from __future__ import annotations

import fcntl
import os
import pathlib
import tempfile
import time

from magcla_ros.launcher import free_domain_id

RUN_VARIABLE = 'MAGCLA_TEST_RUN'
"""Names the session (set by conftest.py in the main process; xdist's workers inherit it)."""


def claims_file() -> pathlib.Path:
    """The file where this session's domains are claimed."""
    run = os.environ.get(RUN_VARIABLE) or f'pid{os.getpid()}'
    return pathlib.Path(tempfile.gettempdir()) / f'magcla-test-domains-{run}'


RECENT_CLAIMS = pathlib.Path(tempfile.gettempdir()) / 'magcla-test-domains-recent'
"""Every session's claims of the last ``RECENT_S`` seconds: ``domain time session`` lines."""
RECENT_S = 120.0
"""How long another session's claim keeps a domain off limits: far longer than a graph takes to
bind its ports on a loaded machine, far shorter than a suite (which claims some 50 of the 82)."""


def new_domain(start: int = 20) -> int:
    """Claim a free ROS_DOMAIN_ID from ``start`` on that no test of the session had.

    Nor one that another session claimed in the last ``RECENT_S`` seconds.
    """
    session = claims_file()
    with open(RECENT_CLAIMS, 'a+') as recent, open(session, 'a+') as claims:
        fcntl.flock(recent, fcntl.LOCK_EX)  # until the file is closed: every session's claims
        claims.seek(0)
        taken = [int(line) for line in claims.read().split()]
        recent.seek(0)
        now = time.time()
        kept = [(int(domain), float(at), run) for domain, at, run in
                (line.split() for line in recent.read().splitlines() if line.count(' ') == 2)
                if now - float(at) < RECENT_S]
        others = [domain for domain, _, run in kept if run != session.name]
        domain = free_domain_id(start=start, avoid=taken + others)
        claims.write(f'{domain}\n')
        recent.seek(0)
        recent.truncate()
        recent.writelines(f'{d} {at:.3f} {run}\n' for d, at, run in
                          [*kept, (domain, now, session.name)])
    return domain
