# SPDX-License-Identifier: BSD-3-Clause
"""Wait on one subscription without the executor's per-call overhead, and drain others.

``SingleThreadedExecutor.spin_once`` rebuilds its wait set from every entity of the node
(parameter services, timers, ...) and costs about 0.2 ms per call in Jazzy's rclpy, as much as
a controller step. In a lockstep loop that cost is paid every step, so the hot subscription gets
a wait set of its own (the technique of ``rclpy.wait_for_message``) and the executor only serves
services and timers every few milliseconds. Both use rclpy's implementation module; when it
differs, :attr:`SubscriptionWaiter.available` is false and callers fall back to the executor.
"""

from __future__ import annotations

import contextlib
import time
from typing import Any, Callable, List, Optional, Tuple


# A draining wake-up of SubscriptionWaiter hands over at most this many messages per
# subscription, within this much wall time (the rest come at the next wake-up).
DRAIN_MAX = 100_000
DRAIN_BUDGET_S = 0.05


class SubscriptionWaiter:
    """Block on subscriptions; hand each message to its callback (as the executor would).

    ``SubscriptionWaiter(node, sub, callback)`` takes one message per wake-up. Extra
    ``(subscription, callback)`` pairs are waited on as well; with ``drain`` every message
    queued on a ready subscription is handed over in one wake-up (within DRAIN_MAX and
    DRAIN_BUDGET_S), the subscriptions in the order given.
    """

    def __init__(self, node, subscription, callback: Callable[[Any], None],
                 *more: Tuple[Any, Callable[[Any], None]], drain: bool = False) -> None:
        self._subs = [(subscription, callback)] + [tuple(pair) for pair in more]
        self._drain = drain
        self._ws = None
        try:
            from rclpy.impl.implementation_singleton import rclpy_implementation
            self._ws = rclpy_implementation.WaitSet(len(self._subs), 0, 0, 0, 0, 0,
                                                    node.context.handle)
        except (ImportError, AttributeError, TypeError, RuntimeError):
            self._ws = None

    @property
    def available(self) -> bool:
        return self._ws is not None

    def wait(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for messages; run the callbacks; True if one came."""
        ws = self._ws
        try:
            with contextlib.ExitStack() as stack:
                for sub, _ in self._subs:
                    stack.enter_context(sub.handle)
                ws.clear_entities()
                for sub, _ in self._subs:
                    ws.add_subscription(sub.handle)
                ws.wait(max(int(timeout_s * 1e9), 0))
                if not ws.get_ready_entities('subscription'):
                    return False
                taken = []
                deadline = time.monotonic() + DRAIN_BUDGET_S
                for sub, callback in self._subs:
                    msgs = _take_queued(sub, DRAIN_MAX if self._drain else 1, deadline)
                    taken.extend((callback, msg) for msg in msgs)
                    if taken and not self._drain:
                        break
        except Exception:  # implementation mismatch or shutdown: the executor from now on
            self._ws = None
            return False
        for callback, msg in taken:
            callback(msg)
        return bool(taken)


def _take_queued(subscription, max_count: int, deadline: float,
                 out: Optional[List[Any]] = None) -> List[Any]:
    """The queued messages of a subscription, oldest first, appended to ``out``: at most
    ``max_count`` and none once the monotonic ``deadline`` has passed, so that a publisher
    as fast as the take (a flood) cannot hold the caller, its timers and its services, for
    good. The caller holds ``subscription.handle``."""
    out = [] if out is None else out
    while len(out) < max_count:
        taken = subscription.handle.take_message(subscription.msg_type, subscription.raw)
        if taken is None:
            break
        out.append(taken[0])
        if time.monotonic() > deadline:
            break
    return out


def take_all(subscription, max_count: int = 1000, budget_s: float = 0.002) -> List[Any]:
    """Take the queued messages of a subscription now (see :func:`_take_queued`): at most
    ``max_count``, for at most ``budget_s`` of wall time."""
    out: List[Any] = []
    try:
        with subscription.handle:
            _take_queued(subscription, max_count, time.monotonic() + budget_s, out)
    except Exception:  # destroyed or unsupported: the executor delivers them instead
        pass
    return out


def take_latest(subscription, max_count: int = 1000, budget_s: float = 0.002) -> Optional[Any]:
    """The newest of the messages :func:`take_all` takes now (None if none)."""
    taken = take_all(subscription, max_count, budget_s)
    return taken[-1] if taken else None


def spin_with_fast_path(executor, waiter: SubscriptionWaiter, ok: Callable[[], bool],
                        service_period_s: float = 0.02) -> None:
    """Serve ``waiter`` at once and everything else through ``executor`` every period."""
    last_poll = 0.0
    while ok():
        if not waiter.available:
            executor.spin_once(timeout_sec=0.1)
            continue
        got = waiter.wait(service_period_s)
        now = time.monotonic()
        if not got or now - last_poll >= service_period_s:
            last_poll = now
            executor.spin_once(timeout_sec=0.0)
