# SPDX-License-Identifier: BSD-3-Clause
"""Dask as the engine of many independent runs (``impact_qp study`` and ``impact_qp sweep``).

:func:`run_tasks` submits one task per run to a ``dask.distributed`` cluster: by default a
``LocalCluster`` with one single-threaded worker process per core, started and stopped here;
with ``scheduler`` an existing cluster (``dask scheduler`` with ``dask worker`` processes on
other machines, or dask-jobqueue on SLURM) whose workers have the package installed. Results
come back as they finish, to a callback (a study stores each at once, so it can resume), with
a progress bar of runs done, rate and ETA.

Runs that go through ROS lease a ROS domain for their duration (:func:`ros_domain`): two runs on
one host never share one, whichever worker or process started them.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import logging
import os
import random
import sys
import tempfile
import time
from typing import Any, Callable, Dict, Iterator, List, Optional, Sequence

from impact_qp.core.errors import ConfigurationError

# ROS domain ids a run may lease (the usual 0-101 without 0, the default domain of users).
ROS_DOMAINS = range(1, 102)
DOMAIN_LOCK_DIR = os.path.join(tempfile.gettempdir(), 'impact_qp_ros_domains')


@contextlib.contextmanager
def ros_domain(wait_s: float = 600.0) -> Iterator[int]:
    """Lease a ROS domain id no other run on this host holds (an exclusive lock on a file per
    id, released when the block ends or the process dies)."""
    os.makedirs(DOMAIN_LOCK_DIR, exist_ok=True)
    ids = list(ROS_DOMAINS)
    random.Random(os.getpid() ^ time.time_ns()).shuffle(ids)
    deadline = time.monotonic() + wait_s
    while True:
        for domain in ids:
            fh = open(os.path.join(DOMAIN_LOCK_DIR, f'{domain}.lock'), 'w')
            try:
                fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                fh.close()
                if exc.errno not in (errno.EAGAIN, errno.EACCES):
                    raise
                continue
            try:
                yield domain
            finally:
                fcntl.flock(fh, fcntl.LOCK_UN)
                fh.close()
            return
        if time.monotonic() > deadline:
            raise RuntimeError(f'no free ROS domain among {ROS_DOMAINS.start}-'
                               f'{ROS_DOMAINS.stop - 1} for {wait_s:g} s')
        time.sleep(0.5)


class Cluster:
    """A Dask client: on ``scheduler`` (an address), else on a LocalCluster of ``workers``
    single-threaded worker processes (default: the number of cores). A context manager that
    closes what it started."""

    def __init__(self, scheduler: Optional[str] = None, workers: Optional[int] = None) -> None:
        try:
            from dask.distributed import Client, LocalCluster
        except ImportError as exc:   # pragma: no cover - the package pins dask
            raise ConfigurationError(f'dask.distributed is not installed ({exc}); '
                                     'pip install -r requirements.txt') from None
        self.local = None
        if scheduler:
            try:
                self.client = Client(scheduler, timeout=30)
            except (OSError, TimeoutError) as exc:
                raise ConfigurationError(f'cannot reach the Dask scheduler {scheduler}: '
                                         f'{exc}') from None
            self.description = f'Dask scheduler {scheduler}'
        else:
            n = int(workers or os.cpu_count() or 1)
            if n < 1:
                raise ConfigurationError(f'need at least 1 worker, got {n}')
            self.local = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                      dashboard_address=':0', silence_logs=logging.ERROR)
            self.client = Client(self.local)
            self.description = f'Dask LocalCluster, {n} worker process(es)'

    def workers(self) -> int:
        """Worker threads of the cluster now."""
        info = self.client.scheduler_info()
        return sum(w.get('nthreads', 1) for w in info.get('workers', {}).values())

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.client.close()
        if self.local is not None:
            with contextlib.suppress(Exception):
                self.local.close()

    def __enter__(self) -> 'Cluster':
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Progress:
    """Runs done, rate and ETA: a tqdm bar on a terminal, else a line every ``period_s``."""

    def __init__(self, label: str, total: int, done: int = 0, period_s: float = 10.0,
                 unit: str = 'sample') -> None:
        self.label, self.total, self.done, self.period = label, total, done, period_s
        self.unit = unit
        self.start_done = done
        self.t0 = time.monotonic()
        self._last = -1e9
        self.postfix = ''
        self.bar = None
        if sys.stderr.isatty():
            from tqdm import tqdm
            self.bar = tqdm(total=total, initial=done, desc=label, unit=unit, file=sys.stderr,
                            smoothing=0.1)

    def rate_per_min(self) -> float:
        elapsed = time.monotonic() - self.t0
        return 60.0 * (self.done - self.start_done) / elapsed if elapsed > 0 else 0.0

    def update(self, postfix: str = '') -> None:
        self.done += 1
        self.postfix = postfix
        if self.bar is not None:
            self.bar.set_postfix_str(postfix, refresh=False)
            self.bar.update(1)
            return
        now = time.monotonic()
        if now - self._last >= self.period or self.done == self.total:
            self._last = now
            rate = self.rate_per_min()
            left = self.total - self.done
            eta = f'{left / rate:.1f} min' if rate > 0 else '?'
            sys.stderr.write(f'[{self.label}] {self.done}/{self.total} {self.unit}s, '
                             f'{rate:.1f}/min, ETA {eta}' + (f', {postfix}' if postfix else '')
                             + '\n')
            sys.stderr.flush()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run_tasks(func: Callable[[Any], Dict[str, Any]], tasks: Sequence[Any],
              on_result: Callable[[Dict[str, Any]], Optional[str]], *,
              scheduler: Optional[str] = None, workers: Optional[int] = None,
              label: str = 'runs', done: int = 0, total: Optional[int] = None,
              unit: str = 'sample',
              on_error: Optional[Callable[[Any, BaseException], Dict[str, Any]]] = None
              ) -> List[Dict[str, Any]]:
    """Run ``func(task)`` for every task on Dask; call ``on_result(result)`` (which may return
    a progress postfix) as each finishes; return the results in completion order.

    ``done`` runs already finished before (a resumed study) count in the progress bar. A task
    whose worker died (or whose function raised) gives ``on_error(task, exception)`` as its
    result; without ``on_error`` the exception propagates.
    """
    results: List[Dict[str, Any]] = []
    if not tasks:
        return results
    from dask.distributed import as_completed
    with Cluster(scheduler, workers) as cluster:
        sys.stderr.write(f'[{label}] {len(tasks)} {unit}(s) on {cluster.description}\n')
        progress = Progress(label, total if total is not None else done + len(tasks), done,
                            unit=unit)
        try:
            # pure=False: two equal tasks are two runs; each task is small, so the whole
            # list goes to the scheduler at once.
            futures = cluster.client.map(func, list(tasks), pure=False)
            task_of = {future.key: task for future, task in zip(futures, tasks)}
            for future in as_completed(futures):
                try:
                    result = future.result()
                except Exception as exc:
                    if on_error is None:
                        raise
                    result = on_error(task_of[future.key], exc)
                results.append(result)
                progress.update(on_result(result) or '')
                future.release()
        finally:
            progress.close()
    return results
