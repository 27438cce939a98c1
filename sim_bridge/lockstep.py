# SPDX-License-Identifier: BSD-3-Clause
"""The lockstep protocol of the bridge: which command answers which state, the bookkeeping of
commands, and the loops that pace the simulation (lockstep, real time, the watchdog hold).

No rclpy import: the loops get the executor and the fast command waiter
(:class:`impact_qp.nodes.fastwait.SubscriptionWaiter`) from the node, and drive it through
the few members of :class:`LoopHost`. The protocol itself is documented in
``docs/sim_bridge.md``.
"""

from __future__ import annotations

import collections
import math
import time
from typing import Any, Callable, Deque, Dict, Mapping, Optional, Protocol, Sequence

import numpy as np

REPUBLISH_PERIOD_S = 0.05
START_REPUBLISH_PERIOD_S = 1.0     # before the first command (see wait_first_command)
SETTLE_S = 0.03
# While waiting for commands on the fast path, services and parameters are served this often.
SERVICE_POLL_PERIOD_S = 0.02
REJECT_LOG_PERIOD_S = 1.0
# A second source of stamped commands is taken only once the current one has been silent this
# long (at least), so that a stalled controller is not replaced by a rogue publisher.
SOURCE_SILENCE_MIN_S = 2.0
STAMP_HISTORY = 4096   # published state stamps remembered to tell stale from unknown answers
# Why a command was ignored (not applied, not a rejection of its content).
IGNORE_REASONS = ('stale', 'duplicate', 'unknown_stamp', 'unknown_source', 'bare_superseded')
COUNTERS = ('commands_received', 'commands_accepted', 'commands_rejected', 'commands_ignored',
            'missed_commands', 'consecutive_missed', 'safe_steps', 'control_steps',
            'clipped_steps', 'resets', 'diverged', 'republished', 'watchdog_steps',
            'watchdog_entries', 'source_changes')


class StopRequested(Exception):
    """SIGINT or SIGTERM arrived: leave the main loop and exit 0."""


class RateLimitedLog:
    """At most one log line per period and key, with the number of suppressed lines."""

    def __init__(self, log: Callable[[str], None], period_s: float) -> None:
        self._log = log
        self._period = period_s
        self._last: Dict[str, float] = {}
        self._suppressed: Dict[str, int] = {}

    def __call__(self, key: str, message: str) -> None:
        now = time.monotonic()
        if now - self._last.get(key, -math.inf) >= self._period:
            extra = self._suppressed.pop(key, 0)
            self._log(message + (f' ({extra} similar suppressed)' if extra else ''))
            self._last[key] = now
        else:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1


class CommandLedger:
    """What happened to the commands: the counters of the status, why commands were rejected
    (their content) or ignored (whom or what they answer), and the misses; rate-limited
    warnings through ``warn``."""

    def __init__(self, warn: Callable[[str], None]) -> None:
        self.counters: Dict[str, int] = dict.fromkeys(COUNTERS, 0)
        self.ignore_reasons: Dict[str, int] = dict.fromkeys(IGNORE_REASONS, 0)
        self.reject_reasons: Dict[str, int] = {}
        self.last_reject_reason = ''
        self._log_reject = RateLimitedLog(warn, REJECT_LOG_PERIOD_S)
        self._log_miss = RateLimitedLog(warn, REJECT_LOG_PERIOD_S)

    def reject(self, key: str, message: str) -> None:
        """A command whose content is invalid: the last good command stays applied."""
        self.counters['commands_rejected'] += 1
        self.reject_reasons[key] = self.reject_reasons.get(key, 0) + 1
        self.last_reject_reason = message
        self._log_reject(key, f'command rejected: {message}; last good command stays '
                         f'applied ({self.counters["commands_rejected"]} rejected so far)')

    def ignore(self, reason: str, message: str) -> None:
        """A command not applied because of whom or what it answers (see IGNORE_REASONS)."""
        self.counters['commands_ignored'] += 1
        self.ignore_reasons[reason] += 1
        if reason != 'bare_superseded':
            self._log_reject('ignored_' + reason, f'command ignored ({reason}): {message} '
                             f'({self.counters["commands_ignored"]} ignored so far)')

    def got_answer(self) -> None:
        self.counters['consecutive_missed'] = 0

    def missed(self, timeout_s: Optional[float] = None) -> None:
        """No answer within the timeout (logged, rate-limited, when ``timeout_s`` is given)."""
        self.counters['missed_commands'] += 1
        self.counters['consecutive_missed'] += 1
        if timeout_s is not None:
            self._log_miss('miss', f'no command within command_timeout_s={timeout_s:g} s '
                           f'({self.counters["consecutive_missed"]} in a row)')

    def safe(self, max_missed: int) -> bool:
        """Too many misses in a row: the safe torque applies."""
        return self.counters['consecutive_missed'] >= max_missed


class AnswerMatcher:
    """Which command answers which published state.

    A stamped command (``/effort_controller/joint_commands``) names the stamp of the state it
    answers and, in ``frame_id``, its source. In lockstep it applies only as the first answer
    to the latest state; in real time the newest answer applies. One source is followed at a
    time; another takes over only once it is gone (:meth:`source_gone`) and with an answer to
    the latest state. A bare command (``Float64MultiArray``) is the answer to the latest state
    while no stamped commands are published. ``alive`` counts a controller's progress (an
    answer to a newer state than before), which ends the watchdog hold.

    ``silence_s()`` is how long the source must be silent to be gone; ``stamped_publishers()``
    the number of publishers of stamped commands (None: no such subscription).
    """

    def __init__(self, ledger: CommandLedger, realtime: bool, silence_s: Callable[[], float],
                 stamped_publishers: Optional[Callable[[], int]],
                 info: Callable[[str], None]) -> None:
        self._ledger = ledger
        self._realtime = realtime
        self._silence_s = silence_s
        self._publishers = stamped_publishers
        self._info = info
        # The stamp of the last published state, whether it has been answered, and the stamps
        # published recently (an answer to one of them is stale, an answer to any other stamp
        # comes from an unknown source).
        self.pub_stamp_ns: Optional[int] = None
        self.answered = False
        self._stamps: Deque[int] = collections.deque()
        self._stamp_set = set()
        self.source: Optional[str] = None        # frame_id of the stamped commands applied
        self._source_wall = -math.inf             # last message from that source
        self._newest_answer_ns = -1               # newest stamp answered by that source
        self._applied_ns = -1                     # stamp of the last applied answer
        self.alive = 0
        self.cmd_wall = -math.inf                 # wall time of the last applied answer

    def published(self, stamp_ns: int) -> None:
        """A state with this stamp went out (a new stamp needs a new answer)."""
        if stamp_ns != self.pub_stamp_ns:
            self.pub_stamp_ns = stamp_ns
            self.answered = False
            self._stamps.append(stamp_ns)
            self._stamp_set.add(stamp_ns)
            if len(self._stamps) > STAMP_HISTORY:
                self._stamp_set.discard(self._stamps.popleft())

    def source_gone(self, now: float) -> bool:
        """The stamped source applied so far stopped: silent for ``silence_s()`` and at least
        SOURCE_SILENCE_MIN_S, or no longer matched."""
        if now - self._source_wall > max(SOURCE_SILENCE_MIN_S, self._silence_s()):
            return True
        return self._publishers() <= 1

    def stamped(self, stamp: int, source: str, now: float) -> bool:
        """A stamped command answering ``stamp`` from ``source``: True if it is the answer to
        apply (its content is checked next), False if ignored (recorded in the ledger)."""
        ignore = self._ledger.ignore
        known = stamp in self._stamp_set
        # Real-time mode: the newest answer applies, whatever state it answers; lockstep:
        # only the answer to the latest state.
        current = (stamp > self._applied_ns if self._realtime
                   else stamp == self.pub_stamp_ns)
        if source != self.source:
            if not known:
                ignore('unknown_stamp', f'stamp {stamp * 1e-9:.6f} s was never published '
                       f'(source {source!r})')
                return False
            if self.source is not None and not self.source_gone(now):
                ignore('unknown_source', f'source {source!r} while {self.source!r} is active')
                return False
            if self.source is not None and not current:
                # A source takes over only with an answer to the latest state: one that
                # answers old states (a replay, a stuck second controller) never captures the
                # arm while the controller in use is stalled.
                ignore('unknown_source', f'source {source!r} answers {stamp * 1e-9:.6f} s, '
                       'not the latest state')
                return False
            if self.source is not None:
                self._ledger.counters['source_changes'] += 1
                self._info(f'stamped commands now from {source!r} (was {self.source!r})')
            self.source = source
            self._newest_answer_ns = -1
        elif not known:
            ignore('unknown_stamp', f'stamp {stamp * 1e-9:.6f} s was never published')
            return False
        self._source_wall = now
        if stamp > self._newest_answer_ns:
            self._newest_answer_ns = stamp
            self.alive += 1
        if not current:
            ignore('stale', f'answer to {stamp * 1e-9:.6f} s after a newer one' if self._realtime
                   else f'answer to {stamp * 1e-9:.6f} s, the latest state is '
                   f'{(self.pub_stamp_ns or 0) * 1e-9:.6f} s')
            return False
        if not self._realtime and self.answered:
            ignore('duplicate', f'second answer to {stamp * 1e-9:.6f} s')
            return False
        self.answered = True
        self._applied_ns = stamp
        self.cmd_wall = now
        return True

    def bare(self, now: float) -> bool:
        """A bare command: True if it is the answer to apply, False if stamped commands
        supersede it (recorded in the ledger)."""
        if self._publishers is not None and (
                self._publishers() > 0 or (self.source is not None
                                           and not self.source_gone(now))):
            self._ledger.ignore('bare_superseded', 'stamped commands are published')
            return False
        self.answered = True
        self.alive += 1
        self.cmd_wall = now
        return True


class CommandIntake:
    """A command's way in: matched to the state it answers (:class:`AnswerMatcher`), then its
    content checked and applied by ``drive`` (:class:`sim_bridge.drive.Drive`); every
    outcome is counted in the ledger. Never raises (a message must not crash the node)."""

    def __init__(self, matcher: AnswerMatcher, drive, ledger: CommandLedger) -> None:
        self._matcher = matcher
        self._drive = drive
        self._ledger = ledger

    def stamped(self, stamp_ns: int, source: str, names: Sequence[str],
                efforts: Sequence[float]) -> None:
        """A stamped effort command: applied only as the first answer to the latest state."""
        try:
            self._ledger.counters['commands_received'] += 1
            if self._matcher.stamped(stamp_ns, source, time.monotonic()):
                values, rejection = self._drive.named_efforts(names, efforts)
                if rejection is None:
                    self._apply(values)
                else:
                    self._ledger.reject(*rejection)
        except Exception as exc:  # never crash on a message
            self._ledger.reject('error', f'cannot process the message: {exc!r}')

    def bare(self, data: Sequence[float]) -> None:
        """A bare command (no stamp): the answer to the latest state, while no stamped
        commands are published."""
        try:
            self._ledger.counters['commands_received'] += 1
            if self._matcher.bare(time.monotonic()):
                self._apply(np.asarray(data, dtype=float))
        except Exception as exc:  # never crash on a message
            self._ledger.reject('error', f'cannot process the message: {exc!r}')

    def _apply(self, values: np.ndarray) -> None:
        rejection = self._drive.accept(values)
        if rejection is not None:
            self._ledger.reject(*rejection)
        else:
            self._ledger.counters['commands_accepted'] += 1


class LoopHost(Protocol):
    """What :class:`LockstepLoop` needs from the node (the bridge node is one)."""

    params: Mapping[str, Any]
    mode: str
    paused: bool
    state_dirty: bool           # a reset happened: republish before stepping
    control_period_s: float

    def running(self) -> bool: ...          # no stop requested, context valid
    def done(self) -> bool: ...             # duration_s reached
    def start_clock(self) -> None: ...      # the run's wall and sim time start now
    def publish_state(self) -> None: ...
    def maybe_publish_status(self, force: bool = False) -> None: ...
    def control_step(self, safe: bool) -> None: ...
    def commanded(self) -> bool: ...        # a command has been accepted
    def subscribers_ready(self) -> bool: ...
    def state_readers(self) -> int: ...     # subscriptions matched on /joint_states
    def get_logger(self): ...


class LockstepLoop:
    """The bridge's main loops on ``host``: wait for the first command, then step in lockstep
    with the controller or on the wall clock; hold the arm when no controller answers.

    Commands are taken on the fast path (``waiter``, when available); the executor serves
    services and parameters at least every SERVICE_POLL_PERIOD_S.
    """

    def __init__(self, host: LoopHost, matcher: AnswerMatcher, ledger: CommandLedger,
                 executor, waiter) -> None:
        self.host = host
        self.matcher = matcher
        self.ledger = ledger
        self.executor = executor
        self.waiter = waiter
        self._last_service_poll = -math.inf
        # Where a lockstep period's wall time goes (bench and report): waiting for the
        # controller's answer, stepping the physics, publishing.
        self.timing = {'steps': 0, 'wait_command_s': 0.0, 'physics_s': 0.0, 'publish_s': 0.0}

    def run(self) -> None:
        host = self.host
        self.wait_first_command()
        if host.params['timing'] == 'lockstep':
            self.run_lockstep()
        else:
            self.run_realtime()

    def ms_per_step(self) -> dict:
        """Mean wall time per lockstep period in each part [ms] (empty in real-time mode)."""
        steps = self.timing['steps']
        if not steps:
            return {}
        return {key[:-2] + '_ms': 1e3 * value / steps for key, value in self.timing.items()
                if key.endswith('_s')}

    def spin_until(self, deadline: float, stop: Callable[[], bool]) -> bool:
        """Serve callbacks until ``stop()`` or the wall-clock deadline; True if ``stop()``.

        Raises :class:`StopRequested` on SIGINT/SIGTERM.
        """
        waiter, executor = self.waiter, self.executor
        while True:
            if stop():
                return True
            if not self.host.running():
                raise StopRequested()
            now = time.monotonic()
            remaining = deadline - now
            if remaining <= 0:
                return stop()
            if not waiter.available:
                executor.spin_once(timeout_sec=min(remaining, 0.02))
                continue
            if now - self._last_service_poll >= SERVICE_POLL_PERIOD_S:
                self._last_service_poll = now
                executor.spin_once(timeout_sec=0.0)
                continue
            waiter.wait(min(remaining, SERVICE_POLL_PERIOD_S))

    def hold(self, stop: Callable[[], bool], timeout_s: float,
             period_s: float = REPUBLISH_PERIOD_S, on_new_reader: bool = False) -> bool:
        """Republish every ``period_s`` without stepping until ``stop()`` or the timeout (0 =
        none). With ``on_new_reader`` (the start), nothing goes out before the subscribers are
        ready, then the state goes out once they are and again as soon as one more reader has
        matched /joint_states.

        Returns True if ``stop()`` became true.
        """
        host = self.host
        start = time.monotonic()
        while host.running():
            ready = not on_new_reader or host.subscribers_ready()
            if ready:
                host.publish_state()
                self.ledger.counters['republished'] += 1
            host.maybe_publish_status()
            deadline = time.monotonic() + period_s
            if timeout_s > 0:
                deadline = min(deadline, start + timeout_s)
            known = host.state_readers() if on_new_reader else -1

            def stop_or_news():
                return stop() or (on_new_reader and (
                    host.state_readers() > known or (not ready and host.subscribers_ready())))
            if self.spin_until(deadline, stop_or_news):
                if stop():
                    return True
                continue            # ready, or a reader matched since: the state, for it
            if timeout_s > 0 and time.monotonic() - start >= timeout_s:
                return False
        return False

    def hold_safe(self) -> None:
        """Watchdog: no controller answers. Step with the safe torque in real time (state,
        wrench and /clock published every control period of wall time, as a robot's drive
        holds the arm) until a controller makes progress again: an answer, from the source
        in use or (once it is gone) from a new one, to a newer state than it answered before.
        """
        host, matcher, counters = self.host, self.matcher, self.ledger.counters
        counters['watchdog_entries'] += 1
        host.get_logger().warning(
            f'{counters["consecutive_missed"]} commands missed: holding the arm with the '
            f'safe torque ({host.params["safe_mode"]}) in real time until a controller answers')
        period = host.control_period_s
        alive = matcher.alive
        next_tick = time.monotonic()
        while host.running() and not host.done():
            if host.paused or host.state_dirty:
                return
            host.mode = 'safe'
            next_tick += period
            now = time.monotonic()
            if next_tick < now - 10 * period:   # far behind (loaded machine): resynchronise
                next_tick = now
            if self.spin_until(next_tick, lambda: matcher.alive != alive
                               or host.paused or host.state_dirty):
                if matcher.alive != alive:
                    host.get_logger().info('a controller answers again: back in lockstep')
                    counters['consecutive_missed'] = 0
                    return
                continue
            host.control_step(True)
            counters['watchdog_steps'] += 1
            host.publish_state()
            host.maybe_publish_status()

    def wait_first_command(self) -> None:
        host, matcher = self.host, self.matcher
        host.mode = 'waiting_first_command'
        timeout = host.params['startup_timeout_s']
        # The start state goes out once the subscribers are ready (with a handshake: the
        # awaited reader and a controller's subscription matched), again when one more reader
        # matches, and every START_REPUBLISH_PERIOD_S as the net for a lost copy: one copy at
        # t = 0 in a run's bag rather than one per 50 ms of discovery.
        got = self.hold(lambda: matcher.answered and host.subscribers_ready(), timeout,
                        period_s=START_REPUBLISH_PERIOD_S, on_new_reader=True)
        if not got and host.running():
            host.get_logger().warning(
                f'no command within startup_timeout_s={timeout:g} s: starting with the safe '
                'torque')
            self.ledger.counters['consecutive_missed'] = host.params['max_missed_commands']
        host.mode = 'running'

    def run_lockstep(self) -> None:
        host, matcher, ledger, params = self.host, self.matcher, self.ledger, self.host.params
        host.start_clock()
        # Bare commands carry no stamp: after republishing one state several times (start-up,
        # pause) or a reset, a controller may have bare answers to older copies in flight;
        # absorbing them for SETTLE_S before stepping keeps it from running one command ahead
        # for good. Stamped answers need no such wait (a second answer is a duplicate).
        settle = True
        while host.running() and not host.done():
            if host.paused or host.state_dirty:
                dirty, host.state_dirty = host.state_dirty, False
                settle = True
                if host.paused:
                    host.mode = 'paused'
                    self.hold(lambda: not host.paused or host.state_dirty, 0.0)
                    continue
                if dirty:       # a reset: the new state (same stamp) needs its own answer
                    matcher.answered = False
                host.publish_state()
            if ledger.safe(params['max_missed_commands']):
                self.hold_safe()
                continue
            # Wait for the answer to the last publish.
            t_wait = time.perf_counter()
            got = matcher.answered
            if not got:
                deadline = time.monotonic() + params['command_timeout_s']
                got = self.spin_until(
                    deadline, lambda: matcher.answered or host.state_dirty or host.paused)
                if host.state_dirty or host.paused:
                    continue
                got = matcher.answered
            if got and settle and matcher.source is None:
                self.spin_until(time.monotonic() + SETTLE_S,
                                lambda: host.state_dirty or host.paused)
                if host.state_dirty or host.paused:
                    continue
            settle = False
            if got:
                ledger.got_answer()
            else:
                ledger.missed(params['command_timeout_s'])
            self._step(time.perf_counter() - t_wait)

    def _step(self, waited_s: Optional[float] = None) -> None:
        """One control step (safe torque after too many misses), then publish; timed in
        lockstep (``waited_s``: the wall time spent waiting for the command)."""
        host = self.host
        safe = self.ledger.safe(host.params['max_missed_commands'])
        host.mode = 'safe' if safe or not host.commanded() else 'running'
        t_step = time.perf_counter()
        host.control_step(safe)
        t_publish = time.perf_counter()
        host.publish_state()
        host.maybe_publish_status()
        if waited_s is not None:
            timing = self.timing
            timing['steps'] += 1
            timing['wait_command_s'] += waited_s
            timing['physics_s'] += t_publish - t_step
            timing['publish_s'] += time.perf_counter() - t_publish

    def run_realtime(self) -> None:
        host, matcher, ledger = self.host, self.matcher, self.ledger
        period = host.control_period_s
        host.start_clock()
        next_tick = time.monotonic()
        while host.running() and not host.done():
            if host.paused:
                host.mode = 'paused'
                self.hold(lambda: not host.paused, 0.0)
                next_tick = time.monotonic()
                continue
            host.state_dirty = False
            next_tick += period
            now = time.monotonic()
            if next_tick < now - 10 * period:  # far behind (e.g. debugger): resynchronise
                next_tick = now
            self.spin_until(next_tick, lambda: False)
            if time.monotonic() - matcher.cmd_wall <= host.params['command_timeout_s']:
                ledger.got_answer()
            else:
                ledger.missed()
            self._step()
