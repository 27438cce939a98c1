# SPDX-License-Identifier: BSD-3-Clause
"""ROS 2 node ``sim_bridge``: the pybullet world of :mod:`sim_bridge.world` behind
ros2_control-like topics, stepped in lockstep with a controller (or paced on the wall clock).

Run: ``python -m sim_bridge.node --ros-args -p robot:=ur5 -p control_rate_hz:=200.0``.
Topics, parameters, the lockstep protocol and the impact-event JSON layout are documented in
``docs/sim_bridge.md``. The node wires the pieces together: parameters
(:mod:`sim_bridge.params`), the drive (:mod:`sim_bridge.drive`), the protocol and its loops
(:mod:`sim_bridge.lockstep`), the outputs (:mod:`sim_bridge.outputs`) and the report
(:mod:`sim_bridge.report`).

The bridge publishes ``/clock`` and never uses sim time itself: every wait is on the wall clock.
"""

from __future__ import annotations

import math
import os
import sys
import time
from typing import List, Optional, Sequence

import rclpy
from rcl_interfaces.msg import SetParametersResult
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.logging import get_logger
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import SetBool, Trigger

from impact_qp.core.errors import ConfigurationError, ImpactQPError
from impact_qp.nodes.fastwait import SubscriptionWaiter
from impact_qp.nodes.params import NodeParameters, node_entry
from sim_bridge.drive import Drive
from sim_bridge.lockstep import (AnswerMatcher, CommandIntake, CommandLedger, LockstepLoop,
                                 StopRequested)
from sim_bridge.outputs import PUBLISHER_DEPTH, BridgeOutputs
from sim_bridge.params import (BRIDGE_PARAMS, CONTACT_PARAMS, WALL_RANGE_PARAMS,
                               bridge_param_specs, check_consistency, substeps, world_config)
from sim_bridge.report import BridgeRecords, write_report
from sim_bridge.viz_outputs import ViewerOutputs
from sim_bridge.world import SimWorld, StepResult

__all__ = ['NODE_NAME', 'SimBridgeNode', 'bridge_param_specs', 'main']

NODE_NAME = 'sim_bridge'
EFFORT_TOPIC = '/effort_controller/commands'
# Stamped effort commands (sensor_msgs/JointState: name, effort, header.stamp = the stamp of the
# /joint_states message answered), the convention of topic_based_ros2_control and Isaac Sim.
JOINT_COMMAND_TOPIC = '/effort_controller/joint_commands'
ACCELERATION_TOPIC = '/acceleration_controller/commands'
MAX_REPORTED_IMPACTS = 10000   # impacts kept for the exit report (all are published)

_STOP = {'requested': False, 'signals': 0}


class SimBridgeNode(Node):
    """The ``sim_bridge`` node; :meth:`run` is its (blocking) main loop."""

    def __init__(self, **kwargs) -> None:
        super().__init__(NODE_NAME, **kwargs)
        self.parameters = NodeParameters(self, BRIDGE_PARAMS, check_consistency,
                                         self._on_params)
        self.unknown_parameters = self.parameters.unknown
        self.params = self._p = p = self.parameters.values
        if self.get_parameter('use_sim_time').value:
            self.get_logger().warning('use_sim_time=true ignored: the bridge publishes /clock '
                                      'and runs on the wall clock')
            self.set_parameters([Parameter('use_sim_time', Parameter.Type.BOOL, False)])
        self.add_on_set_parameters_callback(self._refuse_sim_time)
        self.world = SimWorld(world_config(p))
        for msg in self.world.warnings:
            self.get_logger().warning(msg)
        self.ledger = CommandLedger(self.get_logger().warning)
        self.counters = self.ledger.counters
        try:
            self.drive = Drive(self.world, p['joints'], substeps(p), p, self.counters)
        except ConfigurationError:
            self.world.close()
            raise
        self.joints, self.dof = self.drive.joints, self.drive.dof
        self.control_period_s = 1.0 / p['control_rate_hz']
        # The source id of this process's states (its sim time never goes back): a controller
        # tells a restarted simulator (a new id) from copies of old states (the same id).
        self.state_source_id = (f'{self.get_fully_qualified_name()}#{os.getpid()}-'
                                f'{os.urandom(3).hex()}')
        self.outputs = BridgeOutputs(self, self.joints, self.state_source_id,
                                     p['min_subscribers'], p['wait_for_subscriber'])
        # /robot_description and /impact_qp/markers (docs/visualize.md)
        self.viewer = ViewerOutputs(self, self.world, p, p['min_subscribers'],
                                    p['wait_for_subscriber'])
        reliable = QoSProfile(reliability=ReliabilityPolicy.RELIABLE,
                              history=HistoryPolicy.KEEP_LAST, depth=PUBLISHER_DEPTH)
        topic = ACCELERATION_TOPIC if self.drive.acceleration else EFFORT_TOPIC
        self.sub_cmd = self.create_subscription(Float64MultiArray, topic, self._on_command,
                                                reliable)
        # Stamped commands (effort interface): each names the state it answers. Commands are
        # waited for on a wait set of their own (impact_qp.nodes.fastwait); stamped ones are
        # handed over before bare ones of the same wake-up.
        waited = [(self.sub_cmd, self._on_command)]
        self.sub_joint_cmd = None
        if not self.drive.acceleration:
            self.sub_joint_cmd = self.create_subscription(
                JointState, JOINT_COMMAND_TOPIC, self._on_joint_command, reliable)
            waited.insert(0, (self.sub_joint_cmd, self._on_joint_command))
        self._waiter = SubscriptionWaiter(self, *waited[0], *waited[1:], drain=True)
        self.matcher = AnswerMatcher(
            self.ledger, p['timing'] == 'realtime',
            lambda: p['max_missed_commands'] * p['command_timeout_s'],
            self.sub_joint_cmd and self.sub_joint_cmd.get_publisher_count,
            self.get_logger().info)
        self.intake = CommandIntake(self.matcher, self.drive, self.ledger)
        self.srv_reset = self.create_service(Trigger, '~/reset', self._on_reset)
        self.srv_pause = self.create_service(SetBool, '~/pause', self._on_pause)
        self.records = BridgeRecords(self.world, self.ledger, self.matcher, self.drive,
                                     self.outputs, p, MAX_REPORTED_IMPACTS)
        self.loop: Optional[LockstepLoop] = None
        self.episode = 0
        self.paused = False
        self.state_dirty = False  # a reset happened: republish before stepping
        self.mode = 'waiting_first_command'
        self.exit_reason = ''
        self._last_status_wall = -math.inf
        self.get_logger().info(
            f'sim_bridge: {self.world.spec.name}, {self.dof} joints {self.joints}, '
            f'{p["timing"]} at {p["control_rate_hz"]:g} Hz control / '
            f'{p["physics_rate_hz"]:g} Hz physics, {p["command_interface"]} '
            f'commands on {topic}, wall at {self.world.wall_distance:.4f} m')

    # ------------------------------------------------------------------ parameters
    def _on_params(self, changes: dict) -> None:
        """Live changes the world takes at once (the others are read when needed)."""
        contact = {k: v for k, v in changes.items() if k in CONTACT_PARAMS}
        for name in WALL_RANGE_PARAMS:
            if name in changes:
                setattr(self.world.config, name, float(changes[name]))
        if contact:
            self.world.set_contact_parameters(**contact)

    @staticmethod
    def _refuse_sim_time(params: List[Parameter]) -> SetParametersResult:
        if any(p.name == 'use_sim_time' and p.value for p in params):
            return SetParametersResult(successful=False, reason='sim_bridge publishes /clock '
                                       'and must not use sim time itself')
        return SetParametersResult(successful=True)

    # ------------------------------------------------------------------ commands, services
    def _on_joint_command(self, msg: JointState) -> None:
        stamp = msg.header.stamp
        self.intake.stamped(int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec),
                            msg.header.frame_id, msg.name, msg.effort)

    def _on_command(self, msg: Float64MultiArray) -> None:
        self.intake.bare(msg.data)

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response):
        seed = int(self._p['seed'])
        try:
            distance = self.drive.reset(seed, self._p['wall_distance'])
        except ImpactQPError as exc:
            response.success = False
            response.message = str(exc)
            return response
        self.episode += 1
        self.counters['resets'] += 1
        self.counters['consecutive_missed'] = 0
        self.state_dirty = True
        response.success = True
        response.message = f'episode {self.episode}: seed {seed}, wall distance {distance:.6f} m'
        self.get_logger().info(f'reset: {response.message}')
        return response

    def _on_pause(self, request: SetBool.Request, response: SetBool.Response):
        self.paused = bool(request.data)
        self.state_dirty = True
        response.success = True
        response.message = 'paused' if self.paused else 'running'
        return response

    # ------------------------------------------------------------------ the loop's host
    def running(self) -> bool:
        """No stop requested (SIGINT/SIGTERM) and the context is valid."""
        return not _STOP['requested'] and rclpy.ok(context=self.context)

    def done(self) -> bool:
        duration = self._p['duration_s']
        if duration > 0 and self.records.sim_elapsed() >= duration - 1e-12:
            self.exit_reason = f'duration_s={duration:g} reached'
            return True
        return False

    def start_clock(self) -> None:
        self.records.start_clock()

    def commanded(self) -> bool:
        return self.drive.command is not None

    def subscribers_ready(self) -> bool:
        """A command publisher matched, the outputs' handshake done, the viewer's status inputs
        matched and, with a handshake, a controller (a /joint_states reader besides the
        awaited node) in view.

        The start state goes out only once this bridge's command reader has matched a
        controller's writer: an answer published before that is lost, and the start state's
        next copy comes a second later (START_REPUBLISH_PERIOD_S). A bridge restarted beside a
        running controller had its first answer 3 s late that way, while the controller,
        hearing a copy a second, took itself for deaf and moved its inputs. The controller is
        looked for before the outputs: their check then counts its readers among those in
        view, each of which must be matched (a reader that came into view between the two
        checks would otherwise get a state its writer did not send it)."""
        return (self.command_writers() > 0 and self.outputs.controller_in_view() and
                self.outputs.subscribers_ready() and self.viewer.inputs_matched())

    def command_writers(self) -> int:
        """Publishers matched on the command topics (bare, and stamped with the effort drive)."""
        subs = [self.sub_cmd] + ([self.sub_joint_cmd] if self.sub_joint_cmd else [])
        return sum(sub.get_publisher_count() for sub in subs)

    def state_readers(self) -> int:
        return self.outputs.pub_joints.get_subscription_count()

    def publish_state(self) -> None:
        """The wrench, /joint_states, then /clock (all stamped with the sim time)."""
        world, perm = self.world, self.drive.perm
        stamp_ns = int(world.time_ns)
        self.matcher.published(stamp_ns)
        force, torque = world.contact_wrench()
        q, dq = world.state()
        self.outputs.state(stamp_ns, self._p['wrench_frame'], force, torque, q[perm], dq[perm],
                           self.drive.tau_last[perm])
        self.viewer.after_state(stamp_ns)

    def maybe_publish_status(self, force: bool = False) -> None:
        now = time.monotonic()
        if force or now - self._last_status_wall >= self._p['status_period_s']:
            self._last_status_wall = now
            self.outputs.status(self.status())

    def control_step(self, safe: bool) -> None:
        """Apply the current (or safe) command for one control period."""
        self.outputs.stepped = True
        result, diverged = self.drive.step(safe)
        if diverged:
            self.get_logger().error('simulation diverged (non-finite state): resetting the '
                                    'world')
            self.episode += 1
        self._publish_impacts(result)

    def _publish_impacts(self, result: StepResult) -> None:
        for event in result.new_impacts:
            record = self.records.impacts.add(event, self.episode, self.world.joint_names)
            self.outputs.impact(record)

    # ------------------------------------------------------------------ run and report
    def run(self, executor: Optional[SingleThreadedExecutor] = None) -> int:
        """Main loop; returns the process exit code."""
        own = executor is None
        executor = executor or SingleThreadedExecutor()
        executor.add_node(self)
        self.loop = LockstepLoop(self, self.matcher, self.ledger, executor, self._waiter)
        try:
            self.loop.run()
        except (KeyboardInterrupt, ExternalShutdownException, StopRequested):
            self.exit_reason = self.exit_reason or 'shutdown'
        except Exception:
            if self.running():
                raise
            # The context went away under a call (shutdown from outside): a stop, not a crash.
            self.exit_reason = self.exit_reason or 'shutdown'
        finally:
            self.mode = 'stopped'
            self.records.stop_clock()      # the flush below waits on readers, not on the loop
            try:
                self.maybe_publish_status(force=True)
                if self.running():
                    self.outputs.flush()      # the run's last messages reach every reader
                    self.viewer.flush()
            except Exception:  # context may be gone already
                pass
            self.write_report()
            try:
                executor.remove_node(self)
                if own:
                    executor.shutdown()
            except Exception:  # context may be gone already
                pass
        return 0

    @property
    def published_phase(self) -> dict:
        return self.outputs.published_phase

    def status(self) -> dict:
        """Counters and state as a JSON-safe dict (also the body of the report)."""
        return self.records.status(self.mode, self.paused, self.episode)

    def report(self) -> dict:
        """Build the JSON-safe exit report."""
        return self.records.report(self.status(), self.exit_reason,
                                   self.loop.ms_per_step() if self.loop else None)

    def write_report(self) -> None:
        if self._p.get('report_path'):
            write_report(self._p['report_path'], self.report(), self._log_late)

    def _log_late(self, level: str, message: str) -> None:
        """Log also after the context is shut down (then to stderr, not to /rosout)."""
        if self.context.ok():
            getattr(self.get_logger(), level)(message)
        else:
            print(f'[{level.upper()}] [{NODE_NAME}]: {message}', file=sys.stderr)


@node_entry(NODE_NAME, _STOP)
def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point: ``python -m sim_bridge.node --ros-args -p name:=value ...``
    (SIGINT/SIGTERM set _STOP, which the loops check: node_entry)."""
    node = None
    code = 0
    try:
        try:
            node = SimBridgeNode()
        except (ConfigurationError, ImpactQPError) as exc:
            get_logger(NODE_NAME).fatal(f'invalid configuration: {exc}')
            return 2
        code = node.run()
    except (KeyboardInterrupt, ExternalShutdownException, StopRequested):
        code = 0
    finally:
        if node is not None:
            node.world.close()
            node.destroy_node()
    return code


if __name__ == '__main__':
    sys.exit(main())
