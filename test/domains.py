"""ROS domain ids for the tests' graphs and nodes: each one used once in a session.

A stopped graph's ports may linger, so no domain is used twice. With pytest-xdist the workers
are processes of their own: they claim their domains in one file (``CLAIMS``, under a lock),
so that two workers never pick the same free domain before either has bound its ports.
"""
from __future__ import annotations

import fcntl
import os
import pathlib
import tempfile

from magcla_ros.launcher import free_domain_id

RUN_VARIABLE = 'MAGCLA_TEST_RUN'
"""Names the session (set by conftest.py in the main process; xdist's workers inherit it)."""


def claims_file() -> pathlib.Path:
    """The file where this session's domains are claimed."""
    run = os.environ.get(RUN_VARIABLE) or f'pid{os.getpid()}'
    return pathlib.Path(tempfile.gettempdir()) / f'magcla-test-domains-{run}'


def new_domain(start: int = 20) -> int:
    """Claim a ROS_DOMAIN_ID from ``start`` on that is free and no test of the session had."""
    with open(claims_file(), 'a+') as claims:
        fcntl.flock(claims, fcntl.LOCK_EX)  # until the file is closed
        claims.seek(0)
        taken = [int(line) for line in claims.read().split()]
        domain = free_domain_id(start=start, avoid=taken)
        claims.write(f'{domain}\n')
    return domain
