# SPDX-License-Identifier: BSD-3-Clause
"""The controller watchdog's rules: when it moves its inputs to a new DDS participant, and when
it sends its last answer again (docs/reliability.md)."""

import numpy as np
import pytest

from impact_qp.nodes.controller import (ANSWER_RESEND_S, INTAKE_DISCOVERY_GRACE_S,
                                        INTAKE_REBUILD_PERIOD_S, STALL_S, ControllerNode,
                                        answer_resend_due, intake_rebuild_due)

LIMIT = 1.0     # the stale-state limit [s]


@pytest.mark.parametrize('silent, age, matched, due', [
    (0.5, 10.0, 10.0, False),                            # states come: never
    (1.5, INTAKE_REBUILD_PERIOD_S - 0.1, 10.0, False),   # deaf, but rebuilt just now
    (1.5, INTAKE_REBUILD_PERIOD_S, 10.0, True),          # deaf to a matched writer: rebuild
    (1.5, INTAKE_REBUILD_PERIOD_S, None, False),         # still discovering: let it finish
    (1.5, INTAKE_DISCOVERY_GRACE_S - 0.1, None, False),
    (1.5, INTAKE_DISCOVERY_GRACE_S, None, True),         # nothing found for that long
    # Matched on the reader's side a moment ago: the writer's side may learn of it at its
    # next announcement (seconds on one host); a rebuild would start discovery again.
    (2.4, INTAKE_REBUILD_PERIOD_S + 0.4, 0.3, False),
    (2.4, INTAKE_REBUILD_PERIOD_S + 0.4, LIMIT, False),
    (2.4, INTAKE_REBUILD_PERIOD_S + 0.4, LIMIT + 0.05, True),
    (INTAKE_DISCOVERY_GRACE_S, INTAKE_DISCOVERY_GRACE_S, 0.3, True),
])
def test_a_participant_still_discovering_is_not_rebuilt(silent, age, matched, due):
    assert intake_rebuild_due(silent, LIMIT, age, matched) is due
    assert INTAKE_REBUILD_PERIOD_S < INTAKE_DISCOVERY_GRACE_S


class _Node:
    """The fields ControllerNode.note_stall reads and writes, without a ROS node."""

    def __init__(self, last_state):
        self._alive_wall = None
        self._state_msg_wall = last_state
        self.counters = {'stalls': 0}
        self.logged = []

    def warn_limited(self, key, message):
        self.logged.append(message)


def test_a_frozen_node_counts_its_silence_from_the_resume_not_from_the_last_state():
    """A stop of 2 s: right after the SIGCONT the last state is 2 s old, over the stale limit,
    and rebuilding the intake then would make the loop wait for a new participant's discovery
    (bench/stall_recovery.py: back in up to 3.5 s with it, within 0.89 s without). The
    silence that makes the intake deaf starts again at the resume."""
    note = ControllerNode.note_stall
    node = _Node(last_state=100.0)
    assert note(node, 100.0) is False                          # the first pass
    assert note(node, 100.0 + STALL_S * 0.9) is False          # a slow pass, not frozen
    assert node._state_msg_wall == 100.0
    resumed = 102.45                                           # 2.0 s frozen
    assert note(node, resumed) is True
    assert node.counters['stalls'] == 1 and 'did not run for 2.0 s' in node.logged[0]
    assert node._state_msg_wall == resumed
    assert not intake_rebuild_due(resumed - node._state_msg_wall, LIMIT, 10.0, 10.0)
    # Still no state for the stale limit after the resume: deaf, rebuilt then.
    later = resumed + LIMIT + 0.05
    passes = np.arange(resumed + 0.02, later, 0.02).tolist() + [later]   # the loop's 20 ms
    assert not any(note(node, now) for now in passes)
    assert intake_rebuild_due(later - node._state_msg_wall, LIMIT, 10.0, 10.0)


class _Reader:
    writers = 0

    def get_publisher_count(self):
        return self.writers


def test_the_state_reader_counts_as_matched_from_its_first_writer_on():
    """What the watchdog hands the rule on each pass: how long the reader has had a writer,
    from the pass that first saw one; a writer lost starts it again."""
    node = type('N', (), {})()
    node.state_sub, node._reader_matched_wall = _Reader(), None
    matched = ControllerNode._state_reader_matched_s
    assert matched(node, 10.0) is None
    node.state_sub.writers = 1
    assert matched(node, 10.5) == 0.0
    assert matched(node, 12.0) == pytest.approx(1.5)
    node.state_sub.writers = 0
    assert matched(node, 12.05) is None
    node.state_sub.writers = 2
    assert matched(node, 13.0) == 0.0 and matched(node, 13.25) == pytest.approx(0.25)


@pytest.mark.parametrize('since, state_since, left, due', [
    (ANSWER_RESEND_S - 0.01, False, 2, False),   # the simulator is stepping
    (ANSWER_RESEND_S, False, 2, True),           # it waits on an answer it has not got
    (ANSWER_RESEND_S, True, 2, False),           # a state came since: that one is answered
    (5.0, False, 0, False),                      # resends spent
])
def test_the_last_answer_goes_again_only_while_no_state_follows(since, state_since, left, due):
    assert answer_resend_due(since, state_since, left) is due


@pytest.mark.parametrize('sec, nanosec', [(0, 0), (12, 345_678_901), (-3, 999_999_999),
                                          (2_000_000_000, 1)])
def test_the_stamp_read_from_a_serialized_state_is_its_header_stamp(sec, nanosec):
    """The controller orders a backlog by the stamps read from the bytes: each must be the
    message's own, in either byte order; bytes that cannot hold a header give None."""
    import struct

    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState

    from impact_qp.nodes.controller import cdr_header_stamp_ns
    msg = JointState(name=['a', 'b'], position=[1.0, 2.0])
    msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nanosec
    msg.header.frame_id = 'source'
    data = serialize_message(msg)
    assert cdr_header_stamp_ns(data) == sec * 1_000_000_000 + nanosec
    big_endian = b'\x00\x00\x00\x00' + struct.pack('>iI', sec, nanosec) + data[12:]
    assert cdr_header_stamp_ns(big_endian) == sec * 1_000_000_000 + nanosec
    for bad in (data[:11], b'', b'\x01' + data[1:], b'\x00\x07' + data[2:]):
        assert cdr_header_stamp_ns(bad) is None
