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

from typing import Iterable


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
