# SPDX-License-Identifier: BSD-3-Clause
"""Helpers for tests that start ROS processes: isolated domains and process groups."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from typing import Callable, Iterator, List, Optional

_LEASE = None     # (the lease's context manager, its domain) for the life of this process


def isolate_domain() -> int:
    """The ROS domain of this test run, localhost only, set before rclpy.init.

    The domain is leased for the life of the process (:func:`impact_qp.study.engine.ros_domain`,
    a lock file per id), as studies, sweeps and other test runs on this host lease theirs: two
    of them never share a domain. A random id without a lease could (a pytest run beside a
    study or another pytest run, 1 in 100 per pair)."""
    global _LEASE
    if _LEASE is None:
        from impact_qp.study.engine import ros_domain
        lease = ros_domain()
        _LEASE = (lease, lease.__enter__())   # released when the process exits
    os.environ['ROS_DOMAIN_ID'] = str(_LEASE[1])
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    return _LEASE[1]


def domain_env(**extra) -> dict:
    """The environment of a child process on this run's leased domain."""
    isolate_domain()
    return dict(os.environ, **extra)


@contextlib.contextmanager
def node_process(module: str, args: List[str], log_path) -> Iterator[subprocess.Popen]:
    """Run ``python -m module args`` in its own process group; killed on exit, even on failure."""
    env = dict(os.environ, PYTHONUNBUFFERED='1')
    with open(log_path, 'w') as log:
        proc = subprocess.Popen([sys.executable, '-m', module] + args, stdout=log,
                                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env,
                                start_new_session=True)
    try:
        yield proc
    finally:
        stop(proc)


def stop(proc: subprocess.Popen, sig: int = signal.SIGINT, grace_s: float = 10.0) -> int:
    """Signal the process group, then SIGKILL after the grace period; return the exit code."""
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, sig)
        try:
            proc.wait(grace_s)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)
    return proc.returncode


def spin_until(rclpy, node, predicate: Callable[[], bool], timeout_s: float,
               proc: Optional[subprocess.Popen] = None) -> bool:
    """Spin ``node`` until predicate() or timeout; fail fast if ``proc`` died."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        if proc is not None and proc.poll() is not None:
            return predicate()
        rclpy.spin_once(node, timeout_sec=0.02)
    return predicate()
