# SPDX-License-Identifier: BSD-3-Clause
"""What the bridge shows viewers: ``/robot_description`` and ``/impact_qp/markers``.

- ``/robot_description`` (std_msgs/String, reliable, transient local, depth 1, as
  robot_state_publisher offers it): the URDF the bridge simulates, tip included, mesh URIs
  ``package://example-robot-data/...`` or ``file://...``; published once at start-up, a late
  viewer gets it from the publisher's history.
- ``/impact_qp/markers`` (visualization_msgs/MarkerArray, reliable, volatile):
  :mod:`impact_qp.viz.markers` every ``1 / marker_rate_hz`` s of sim time, on the first state
  published at or after each tick, skipped while nobody subscribes. With a recorder handshake
  (``min_subscribers``, ``wait_for_subscriber``) the first one waits until every
  subscription in view is matched.

The predicted-impulse arrow needs the controller's prediction: the bridge subscribes to
``marker_status_topic`` (the full JSON status: joint order, phase, status) and to the per-step
array beside it (``step_status`` in the same namespace: time and predicted δτ), both best
effort with depth 1 (the newest message replaces the older ones in the middleware, and the
controller's reliable publishers never wait for this reader). It decodes the last ones
received only when it draws, the per-step fields over the held ones
(:func:`impact_qp.status.decode_step`; a change of phase or status publishes a full
status). The arrow is then F̄ = (Jᵀ)⁺ Δτ with the simulator's contact Jacobian at the state
drawn (:func:`impact_qp.viz.markers.predicted_impulsive_force`), times δt
(``impact_duration``, which the scenarios set equal to the controller's
``impact_duration_s``) for the impulse; a status more than ``STATUS_MAX_AGE_S`` of sim time
older than the state is not drawn.
"""

from __future__ import annotations

import json
import posixpath
import time
from typing import Any, Dict, Mapping, Optional

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from std_msgs.msg import Float64MultiArray, String

from impact_qp.nodes.graph import flush_publishers
from impact_qp.status import decode_step, STEP_STATUS_TOPIC_NAME
from impact_qp.viz.markers import MARKERS_TOPIC, MarkerBuilder, predicted_impulsive_force
from sim_bridge.scene import SceneReader

ROBOT_DESCRIPTION_TOPIC = '/robot_description'
MARKERS_DEPTH = 100
STATUS_MAX_AGE_S = 0.1
# Before the first step, wait at most this long for the controller's status publishers.
STATUS_MATCH_WAIT_S = 3.0


class ViewerOutputs:
    """The bridge's publishers for viewers on ``node``, for ``world`` (a SimWorld)."""

    def __init__(self, node: Node, world, params: Mapping[str, Any], min_subscribers: int,
                 wait_for_subscriber: str) -> None:
        self._node = node
        self._params = params
        self.scene = SceneReader(world)
        latched = QoSProfile(reliability=ReliabilityPolicy.RELIABLE,
                             history=HistoryPolicy.KEEP_LAST, depth=1,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.pub_description = node.create_publisher(String, ROBOT_DESCRIPTION_TOPIC, latched)
        self.pub_description.publish(String(data=self.scene.urdf_text))
        self.published: Dict[str, int] = {ROBOT_DESCRIPTION_TOPIC: 1, MARKERS_TOPIC: 0}
        self.pub_markers = None
        self._handshake = min_subscribers > 0 or bool(wait_for_subscriber)
        self._markers_ready = False
        self._next_ns: Optional[int] = None
        self._status_raw: Optional[bytes] = None
        self._step_raw: Optional[bytes] = None
        self._sub = None
        self._step_sub = None
        self._first_match_ask = 0.0
        rate = float(params['marker_rate_hz'])
        if rate <= 0.0:
            return
        from visualization_msgs.msg import MarkerArray
        self.pub_markers = node.create_publisher(
            MarkerArray, MARKERS_TOPIC,
            QoSProfile(reliability=ReliabilityPolicy.RELIABLE,
                       history=HistoryPolicy.KEEP_LAST, depth=MARKERS_DEPTH))
        self.builder = MarkerBuilder(self.scene.tree.visuals, params['marker_force_scale'],
                                     params['marker_impulse_scale'])
        self.period_ns = max(1, int(round(1e9 / rate)))
        topic = params['marker_status_topic']
        if topic:
            newest = QoSProfile(reliability=ReliabilityPolicy.BEST_EFFORT,
                                history=HistoryPolicy.KEEP_LAST, depth=1)
            self._sub = node.create_subscription(String, topic, self._on_status, newest,
                                                 raw=True)
            step_topic = posixpath.join(posixpath.dirname(topic), STEP_STATUS_TOPIC_NAME)
            self._step_sub = node.create_subscription(Float64MultiArray, step_topic,
                                                      self._on_step, newest, raw=True)

    def _on_status(self, data: bytes) -> None:
        self._status_raw = data

    def _on_step(self, data: bytes) -> None:
        self._step_raw = data

    @staticmethod
    def _take(sub, last: Optional[bytes]) -> Optional[bytes]:
        """The newest message of ``sub`` taken now (the executor serves the callbacks only
        every few tens of ms), else ``last``."""
        if sub is None:
            return last
        try:
            with sub.handle:
                taken = sub.handle.take_message(sub.msg_type, True)
        except Exception:   # noqa: B902 - destroyed: keep the last one
            taken = None
        return last if taken is None else taken[0]

    def _status(self) -> Optional[dict]:
        """The newest status: the last full one, its per-step fields replaced by the newest
        per-step array's when that is newer."""
        self._status_raw = self._take(self._sub, self._status_raw)
        self._step_raw = self._take(self._step_sub, self._step_raw)
        if self._status_raw is None:
            return None
        try:
            status = json.loads(deserialize_message(self._status_raw, String).data)
        except (ValueError, TypeError):
            return None
        if self._step_raw is not None and isinstance(status, dict):
            msg = deserialize_message(self._step_raw, Float64MultiArray)
            label = msg.layout.dim[0].label if msg.layout.dim else ''
            step = decode_step(label, msg.data)
            if step is not None and step['t'] >= float(status.get('t', -1e300)):
                status.update(step)
        return status

    def inputs_matched(self) -> bool:
        """With a handshake, the controller's status topics have their publisher, so that the
        markers carry the predicted impulse from the first step on; True without a handshake,
        without markers, or once STATUS_MATCH_WAIT_S have passed since the first call."""
        if not self._handshake or self._sub is None or self.pub_markers is None:
            return True
        if self._sub.get_publisher_count() > 0 and self._step_sub.get_publisher_count() > 0:
            return True
        now = time.monotonic()
        self._first_match_ask = self._first_match_ask or now
        return now - self._first_match_ask > STATUS_MATCH_WAIT_S

    def _ready(self) -> bool:
        """Markers go out once every subscription in view is matched (with a handshake)."""
        if self._markers_ready or not self._handshake:
            return True
        infos = self._node.get_subscriptions_info_by_topic(MARKERS_TOPIC)
        self._markers_ready = bool(infos) and \
            self.pub_markers.get_subscription_count() >= len(infos)
        return self._markers_ready

    def after_state(self, time_ns: int) -> None:
        """Called after each state publish: the markers when a tick of sim time is due."""
        pub = self.pub_markers
        if pub is None or (self._next_ns is not None and time_ns < self._next_ns):
            return
        if pub.get_subscription_count() == 0 or not self._ready():
            return
        self._next_ns = (time_ns // self.period_ns + 1) * self.period_ns
        try:
            msg = self._markers()
        except Exception as exc:    # noqa: B902 - a viewer's problem must not stop the run
            self.pub_markers = None
            self._node.get_logger().error(f'markers off: {type(exc).__name__}: {exc}')
            return
        pub.publish(msg)
        self.published[MARKERS_TOPIC] += 1

    def _markers(self):
        world = self.scene.world
        predicted = None
        status = self._status()
        if status is not None and isinstance(status.get('t'), (int, float)) and \
                0.0 <= world.time - status['t'] <= STATUS_MAX_AGE_S:
            force = predicted_impulsive_force(status, world.joint_names,
                                              world.contact_jacobian())
            if force is not None:   # F̄ over δt: the controller's δt, the bridge's equal one
                predicted = force * float(self._params['impact_duration'])
        self.builder.force_scale = float(self._params['marker_force_scale'])
        self.builder.impulse_scale = float(self._params['marker_impulse_scale'])
        return self.builder.marker_array(self.scene.state(predicted))

    def flush(self, timeout_s: float = 1.0) -> bool:
        """Wait until every matched reliable reader acknowledged the last markers."""
        return flush_publishers((self.pub_description, self.pub_markers), timeout_s)
