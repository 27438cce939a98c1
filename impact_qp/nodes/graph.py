# SPDX-License-Identifier: BSD-3-Clause
"""Start-up handshake with a recorder: every output topic matched to every subscriber in view.

``get_subscription_count()`` counts the subscriptions a publisher has matched, whoever they
are: with ``min_subscribers`` alone, a /joint_states matched to the controller passes while the
recorder's subscription to it is still being discovered, and the bag misses the first steps
(seen on a loaded 2-core machine: 1.1 s of /clock lost). Naming the node that must be there
closes that gap: it has to appear among the topic's subscribers in the ROS graph, and the
publisher has to have matched at least as many subscriptions as the graph shows, so the named
one is matched too (a reliable publisher then delivers everything it publishes from there on).
"""

from __future__ import annotations

import time
from typing import Iterable, Set


def outputs_ready(node, publishers: Iterable, min_subscribers: int, wait_for_node: str) -> bool:
    """True once every publisher has ``min_subscribers`` matches and, if ``wait_for_node`` is
    set, that node subscribes to its topic and every subscription in view is matched."""
    for pub in publishers:
        matched = pub.get_subscription_count()
        if matched < min_subscribers:
            return False
        if wait_for_node:
            infos = node.get_subscriptions_info_by_topic(pub.topic_name)
            if matched < len(infos) or not any(i.node_name == wait_for_node for i in infos):
                return False
    return True


# A subscriber's side of the handshake. A best-effort reader drops what a writer sends before
# the reader has matched that writer, and the two sides of a match are discovered apart: the
# bridge's writer may have matched the controller's reader (and send it the start state) some
# 100 ms before the reader matches the writer (measured on a loaded 2-core machine), and the
# start state is lost. A node whose input readers wait for their writers says so in the ROS
# graph with a publisher on INPUTS_PENDING_TOPIC, made before the readers (so that it is in
# view with them), and replaces it by one on INPUTS_MATCHED_TOPIC once they have matched.
# Both are relative to that node and never publish.
INPUTS_PENDING_TOPIC = '~/inputs_pending'
INPUTS_MATCHED_TOPIC = '~/inputs_matched'


def input_marks(node, node_name: str, node_namespace: str) -> Set[str]:
    """The marks ('pending', 'matched') that node ``node_namespace``/``node_name`` shows in
    the graph seen from ``node``; empty for a node without them (or gone from the graph)."""
    try:
        topics = node.get_publisher_names_and_types_by_node(node_name, node_namespace)
    except Exception:       # the node left the graph (NodeNameNonExistentError) or is new
        return set()
    base = node_namespace.rstrip('/') + '/' + node_name + '/'
    marks = {INPUTS_PENDING_TOPIC[2:]: 'pending', INPUTS_MATCHED_TOPIC[2:]: 'matched'}
    return {marks[name[len(base):]] for name, _ in topics
            if name.startswith(base) and name[len(base):] in marks}


def flush_publishers(publishers: Iterable, timeout_s: float = 1.0) -> bool:
    """Wait until every matched reliable reader has acknowledged what each publisher sent,
    at most ``timeout_s`` for all of them together (``None`` entries skipped); True if all
    did.

    The shutdown side of the handshake: a process that exits takes the samples its readers have
    not acknowledged with it, so a recorder running behind would lose the run's last messages
    (seen: the bag of a loaded 1 kHz run ended 85 commands short of the controller's count).
    A reader whose process has just exited stays matched until its participant's lease ends
    and never acknowledges: one bound for all publishers keeps such a stop at ``timeout_s``
    rather than that per publisher (the experiment's 10 s grace before SIGKILL).
    """
    from rclpy.duration import Duration
    ok = True
    deadline = time.monotonic() + timeout_s
    for pub in publishers:
        if pub is None:
            continue
        left = max(0.0, deadline - time.monotonic())
        try:
            ok = pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9))) and ok
        except Exception:   # noqa: B902 - context gone, publisher destroyed: nothing to wait on
            ok = False
    return ok
