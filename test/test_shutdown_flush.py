# SPDX-License-Identifier: BSD-3-Clause
"""A controller stopped while a reader runs behind leaves that reader every message it sent.

A process that exits takes the samples its reliable readers have not acknowledged with it. In a
loaded 1 kHz experiment the recorder ran 85 ms behind when the runner stopped the controller,
and the bag ended 85 commands short of the controller's count. The controller now waits for
the acknowledgements at shutdown (at most 1 s per output topic, ``ControllerNode.flush``), as
the bridge does. Here the reader is a separate process frozen with SIGSTOP while the
controller answers and is stopped; it is let go 0.5 s after the SIGINT.
"""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest
from ros_helpers import isolate_domain, node_process, stop

isolate_domain()

from test_controller_node import Probe  # noqa: E402

FROZEN_STEPS = 20        # states answered while the reader is frozen
HELD_AFTER_SIGINT_S = 0.5

READER = textwrap.dedent("""
    import json, signal, sys
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64MultiArray
    stop = []
    signal.signal(signal.SIGINT, lambda *a: stop.append(1))
    rclpy.init(signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    node = rclpy.create_node('late_reader')
    seen = []
    sub = node.create_subscription(
        Float64MultiArray, '/impact_qp_controller/step_status',
        lambda m: seen.append(m.data[0]),
        QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE))
    ready = got = False
    while not stop:
        rclpy.spin_once(node, timeout_sec=0.02)
        if not ready and sub.get_publisher_count() > 0:
            ready = True
            print('ready', flush=True)
        if not got and seen:
            got = True
            print('got', flush=True)
    for _ in range(50):                     # what is queued
        rclpy.spin_once(node, timeout_sec=0.02)
    with open(sys.argv[1], 'w') as fh:
        json.dump(seen, fh)
""")


def test_a_reader_behind_gets_the_last_steps_of_a_stopped_controller(tmp_path):
    report = tmp_path / 'report.json'
    seen_path = tmp_path / 'seen.json'
    script = tmp_path / 'reader.py'
    script.write_text(READER)
    reader_out = tmp_path / 'reader.out'
    with open(reader_out, 'w') as out:
        reader = subprocess.Popen([sys.executable, str(script), str(seen_path)], stdout=out,
                                  stderr=subprocess.STDOUT, start_new_session=True)
    log = tmp_path / 'controller.log'
    try:
        with node_process('impact_qp.nodes.controller',
                          ['--ros-args', '-p', f'report_path:={report}', '-p',
                           'uncertainty_delay_steps:=0'], log) as proc:
            probe = Probe()
            try:
                assert probe.spin_until(
                    lambda: probe.state_pub.get_subscription_count() > 0 and
                    probe.wrench_pub.get_subscription_count() > 0 and
                    probe.answers_sub.get_publisher_count() > 0 and
                    'ready' in reader_out.read_text(), 60, proc), log.read_text()
                probe.first_answer(proc, log)
                # Frozen only once a step reached it: the controller's writer has matched it.
                for _ in range(100):
                    probe.send_state()
                    if 'got' in reader_out.read_text():
                        break
                else:
                    pytest.fail('the reader got no step_status in 100 steps')
                os.kill(reader.pid, signal.SIGSTOP)
                frozen = []
                for _ in range(FROZEN_STEPS):
                    probe.send_state()
                    frozen.append(probe.stamp * 1e-9)
            finally:
                probe.close()
            os.killpg(proc.pid, signal.SIGINT)
            time.sleep(HELD_AFTER_SIGINT_S)
            os.kill(reader.pid, signal.SIGCONT)
            # No second SIGINT (stop() would send one): it kills a node that has already
            # restored its signal handlers on the way out.
            code = proc.wait(30)
        stop(reader)
        seen = {round(t, 9) for t in json.loads(seen_path.read_text())}
    finally:
        if reader.poll() is None:
            os.kill(reader.pid, signal.SIGCONT)
        stop(reader)
    published = json.loads(report.read_text())['published']['step_status']
    lost = [t for t in frozen if round(t, 9) not in seen]
    assert code == 0, log.read_text()
    assert not lost, (f'{len(lost)} of the {FROZEN_STEPS} steps answered while the reader was '
                      f'frozen never reached it ({published} published, {len(seen)} seen)')
