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


# Participants an Intake keeps after replacing them (see Intake.rebuild).
RETIRED_MAX = 8


class Intake:
    """Subscriptions on a DDS participant of their own, which can be built anew.

    Fast DDS (2.14, the Jazzy wheels) on one host delivers through a shared-memory port per
    participant. When a process is frozen for a second or more (SIGSTOP, a debugger, swap),
    the other processes' shared-memory watchdogs mark its port as broken; when it runs again,
    its listener and the writers all rebuild the port, and they can race: the writer goes on
    pushing into a segment nobody reads any more while the reader listens on a new one. The
    reader then gets nothing from that writer until its port breaks again (seen: 3 s to
    147 s). rmw_fastrtps always adds the shared-memory transport for
    ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, so it cannot be turned off from here.

    A new participant has a new port (and is discovered anew within tens of milliseconds), so
    the input subscriptions live on one that :meth:`rebuild` replaces, in this process.
    ``make(node)`` creates the subscriptions on the new node and returns
    ``[(subscription, callback), ...]``, the first being the one :meth:`wait` blocks on.
    """

    def __init__(self, name: str, make: Callable[[Any], List[Tuple[Any, Callable]]],
                 domain_id: Optional[int] = None) -> None:
        self._name = name
        self._make = make
        self._domain_id = domain_id
        self.context = self.node = self.executor = self.waiter = None
        self.subscriptions: List[Any] = []
        self.rebuilds = 0
        self._retired: List[Tuple[Any, Any, Any]] = []   # (context, node, executor)
        self._build()

    def _build(self) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions
        context = rclpy.Context()
        kwargs = {} if self._domain_id is None else {'domain_id': self._domain_id}
        # No command-line arguments: the owner resolves the topic names (remaps included).
        rclpy.init(args=[], context=context, signal_handler_options=SignalHandlerOptions.NO,
                   **kwargs)
        self.context = context
        self.node = rclpy.create_node(self._name, context=context, use_global_arguments=False,
                                      start_parameter_services=False,
                                      enable_rosout=False)
        pairs = self._make(self.node)
        self.subscriptions = [sub for sub, _ in pairs]
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self.waiter = SubscriptionWaiter(self.node, *pairs[0], *pairs[1:])

    def rebuild(self) -> None:
        """Replace the participant (and so its shared-memory port) and the subscriptions.

        The old participant is kept, without its subscriptions, while the new one is made and
        afterwards (at most RETIRED_MAX of them): a new participant takes the lowest free
        participant id, and with it the port number, and the writers' cached handle of the old
        port may be the orphan, so that number must not come back."""
        old = (self.context, self.node, self.executor)
        for sub in self.subscriptions:
            with contextlib.suppress(Exception):
                self.node.destroy_subscription(sub)
        self._build()
        self._retired.append(old)
        while len(self._retired) > RETIRED_MAX:
            self._close(*self._retired.pop(0))
        self.rebuilds += 1

    def wait(self, timeout_s: float) -> bool:
        """Wait for one message and hand it to its callback; True if one came."""
        if self.waiter.available:
            return self.waiter.wait(timeout_s)
        self.executor.spin_once(timeout_sec=timeout_s)
        return True

    def close(self) -> None:
        """Destroy the nodes and shut their participants down (idempotent)."""
        for retired in self._retired:
            self._close(*retired)
        self._retired.clear()
        if self.context is not None:
            self._close(self.context, self.node, self.executor)
        self.context = self.node = self.executor = self.waiter = None

    @staticmethod
    def _close(context, node, executor) -> None:
        import rclpy
        with contextlib.suppress(Exception):
            executor.shutdown(timeout_sec=0.0)
        with contextlib.suppress(Exception):
            node.destroy_node()
        with contextlib.suppress(Exception):
            if rclpy.ok(context=context):
                rclpy.shutdown(context=context)
