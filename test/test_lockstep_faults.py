# SPDX-License-Identifier: BSD-3-Clause
"""Faults injected from outside into the running loop (bridge, controller and injectors as
separate processes, the stabilization scenario): stalls, floods, restarts, resets.

The figure that matters is the lag: the torque the bridge applied in the step from state k
(the effort of state k+1) against the command the controller computed for state k (its
stamped joint command for that state, with the status and phase of the full status held at
that time: a change of either publishes one). Lag j means the applied torque is the command
computed j states earlier. Each test ends with a window starting 1 s of sim time after the last
fault, in which every step must have lag 0, no step may fall back and the arm must be on task
(in contact and pressing f* within ON_TASK_TOLERANCE in every step). Every test also checks
that no command and no applied torque was ever non-finite or above the torque limits.
"""

import bisect
import collections
import contextlib
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml
from ros_helpers import isolate_domain, node_process, spin_until, stop

isolate_domain()

import rclpy  # noqa: E402
from geometry_msgs.msg import WrenchStamped  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import String  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

from impact_qp.experiment import BRIDGE, CONTROLLER, build_parameters  # noqa: E402

TAU_MAX = np.array([150, 150, 150, 28, 28, 28], dtype=float)
F_DESIRED = 57.0
PERIOD_NS = 5_000_000
IMPULSIVE_TORQUE_MAX = 200.0     # Nm, config/stabilization.yaml
IMPACT_RATIO_MAX = 1.003         # every impact within 0.3 % of the bound (README)
COMPUTED_REFRESH_S = 0.05      # the watcher's command table is rebuilt at most this often
# "On task": in contact and the wall force within f* ± 5 % in every step of the window.
ON_TASK_TOLERANCE = 0.05
CTL = 'impact_qp.nodes.controller'
SIM = 'sim_bridge.node'
HERE = Path(__file__).resolve().parent


def params_file(tmp_path, **bridge):
    params = build_parameters('stabilization', 'impact-aware', duration=0.0)
    params[BRIDGE].update(dict(duration_s=0.0, command_timeout_s=0.2, max_missed_commands=3,
                               seed=4, wall_distance=0.1), **bridge)
    path = tmp_path / 'params.yaml'
    path.write_text(yaml.safe_dump({k: {'ros__parameters': v} for k, v in params.items()}))
    assert params[CONTROLLER]['desired_force'] == F_DESIRED
    return ['--ros-args', '--params-file', str(path)]


def _ns(stamp):
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


class Watcher:
    """Collects the loop's messages: states, wrenches, controller and bridge status."""

    def __init__(self):
        rclpy.init()
        self.node = rclpy.create_node('lockstep_fault_watcher')
        self.states = {}       # stamp -> (effort, velocity), joint order of the bridge
        self.force = {}        # stamp -> normal force of the wall on the tip [N]
        self.commands = {}     # stamp of the state answered -> commanded effort
        self.sources = {}      # stamp of the state answered -> the answering controller's id
        self.full = []         # (t [ns], status, phase) of every full controller status
        self.status, self.bridge = [], []
        self.node.create_subscription(JointState, '/joint_states', self._on_state, 1000)
        self.node.create_subscription(WrenchStamped, '/force_torque_sensor_broadcaster/wrench',
                                      self._on_wrench, 1000)
        self.node.create_subscription(String, '/impact_qp_controller/status', self._on_status,
                                      1000)
        self.node.create_subscription(JointState, '/effort_controller/joint_commands',
                                      self._on_command, 1000)
        self.node.create_subscription(String, '/sim_bridge/status',
                                      lambda m: self.bridge.append(json.loads(m.data)), 100)
        self.impacts = []      # the bridge's impact records
        self.node.create_subscription(
            String, '/sim_bridge/impacts', lambda m: self.impacts.append(json.loads(m.data)),
            QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.TRANSIENT_LOCAL))

    def _on_state(self, msg):
        stamp = _ns(msg.header.stamp)
        self.states[stamp] = (np.array(msg.effort), np.array(msg.velocity))
        # The newest stamp, kept as states come (a max over the dict on every spin made the
        # watcher fall behind a flood of 50 000 states).
        self._sim_ns = max(getattr(self, '_sim_ns', 0), stamp)

    def _on_wrench(self, msg):
        self.force[_ns(msg.header.stamp)] = -msg.wrench.force.x   # n = (-1, 0, 0)

    def _on_status(self, msg):
        s = json.loads(msg.data)
        self.status.append(s)
        if 't' in s:
            self.full.append((round(s['t'] * 1e9), s['status'], s.get('phase')))

    def _on_command(self, msg):
        self.commands[_ns(msg.header.stamp)] = np.array(msg.effort)
        self.sources[_ns(msg.header.stamp)] = msg.header.frame_id   # the controller's id

    @property
    def computed(self):
        """stamp -> (tau, status, phase) of every command seen that answers a state seen: its
        status and phase are the last full status's at or before its stamp (cached until a
        message arrives). The controller's watchdog fallbacks while no bridge runs answer the
        dead bridge's last state; once the states are forgotten they must not count."""
        key = (len(self.commands), len(self.full), len(self.states))
        cached = getattr(self, '_computed_key', None)
        # Rebuilt at most every 50 ms of wall time while messages stream in (the predicates
        # poll it after every message); any read 50 ms after the last rebuild is exact.
        if cached == key or (cached is not None and
                             time.monotonic() - self._computed_at < COMPUTED_REFRESH_S):
            return self._computed
        held = sorted(self.full)
        times = [h[0] for h in held]
        out = {}
        for stamp, tau in self.commands.items():
            if stamp not in self.states:
                continue
            i = bisect.bisect_right(times, stamp) - 1
            if i >= 0:
                out[stamp] = (tau, held[i][1], held[i][2])
        self._computed_key, self._computed = key, out
        self._computed_at = time.monotonic()
        return out

    def forget_commands(self):
        self.commands.clear()
        self.sources.clear()
        self.full.clear()
        self._computed_key = None

    @property
    def sim_ns(self):
        return getattr(self, '_sim_ns', 0) if self.states else 0

    def forget_states(self):
        self.states.clear()
        self._sim_ns = 0

    def until(self, predicate, timeout_s, proc=None):
        return spin_until(rclpy, self.node, predicate, timeout_s, proc)

    def run_sim(self, seconds, timeout_s, proc=None):
        """Spin until the sim time advanced by ``seconds``; True if it did."""
        end = self.sim_ns + int(seconds * 1e9)
        return self.until(lambda: self.sim_ns >= end, timeout_s, proc)

    def contact_since(self):
        """Sim time [ns] from which the controller has been in its contact phase, or None."""
        since = None
        for stamp in sorted(self.computed):
            since = (since or stamp) if self.computed[stamp][2] == 'contact' else None
        return since

    def close(self):
        self.node.destroy_node()
        rclpy.shutdown()


def lag(w, stamp):
    """Lag of the step from state ``stamp`` in control periods (None: no command matches;
    'missing': the watcher has not the command answering that state, lost on its way here,
    so the step cannot be judged, and a similar older command must not pass for it)."""
    nxt = w.states.get(stamp + PERIOD_NS)
    if nxt is None:
        return None
    if stamp not in w.computed:
        return 'missing'
    applied = nxt[0]
    for j in range(0, 30):
        c = w.computed.get(stamp - j * PERIOD_NS)
        if c is not None and c[0].shape == applied.shape and np.allclose(
                c[0], applied, rtol=0, atol=1e-5):
            return j
    return None


def window(w, t0_ns, t1_ns):
    """Figures of the steps from states stamped in [t0, t1)."""
    stamps = [s for s in sorted(w.states) if t0_ns <= s < t1_ns and s + PERIOD_NS in w.states]
    lags = [lag(w, s) for s in stamps]
    forces = [w.force[s] for s in stamps if s in w.force]
    computed = [w.computed[s] for s in stamps if s in w.computed]
    dq = [float(np.max(np.abs(w.states[s][1]))) for s in stamps]
    return {
        'steps': len(stamps),
        'forces': len(forces),
        'lag_hist': dict(collections.Counter('none' if v is None else v for v in lags)),
        'judged': sum(1 for v in lags if v != 'missing'),     # steps with their command seen
        'lag0_fraction': (sum(1 for v in lags if v == 0) / len(lags)) if lags else 0.0,
        'fallbacks': sum(1 for c in computed if c[1] != 'ok'),
        'contact_phase': sum(1 for c in computed if c[2] == 'contact'),
        'max_abs_dq': max(dq) if dq else None,
        'force_mean': float(np.mean(forces)) if forces else None,
        'force_max': float(np.max(forces)) if forces else None,
        'force_min': float(np.min(forces)) if forces else None,
    }


def assert_finite_and_within_limits(w, label):
    """Every command the watcher saw and every torque the bridge applied (the effort of each
    state) is finite and within the torque limits."""
    bad = [(s, c.tolist()) for s, c in w.commands.items()
           if c.shape != TAU_MAX.shape or not np.all(np.isfinite(c)) or
           np.any(np.abs(c) > TAU_MAX * (1 + 1e-9))]
    bad += [(s, e.tolist()) for s, (e, _) in w.states.items()
            if e.shape != TAU_MAX.shape or not np.all(np.isfinite(e)) or
            np.any(np.abs(e) > TAU_MAX * (1 + 1e-9))]
    assert w.commands and w.states, f'{label}: nothing recorded'
    assert not bad, f'{label}: {len(bad)} non-finite or over the limits, first {bad[:3]}'


BRIDGE_COUNTS = ('missed_commands', 'safe_steps', 'watchdog_steps', 'control_steps')


def bridge_counts(w, t0_ns, t1_ns, keys=BRIDGE_COUNTS):
    """What the bridge itself counted inside sim times [t0, t1], from its status (every 0.1 s
    of wall time): the first status at or after t0 to the last at or before t1, with the
    share of the window that span covers ('span'); None without two such statuses. A span
    reaching outside the window would count a fault's safe steps just before it."""
    seen = [(round(s['time_s'] * 1e9), s) for s in w.bridge
            if 'time_s' in s and all(k in s for k in keys)]
    inside = [(t, st) for t, st in seen if t0_ns <= t <= t1_ns]
    if len(inside) < 2:
        return dict.fromkeys(keys + ('span',))
    (ta, a), (tb, b) = inside[0], inside[-1]
    return {**{k: b[k] - a[k] for k in keys}, 'span': (tb - ta) / (t1_ns - t0_ns)}


def await_window(w, t0_ns, t1_ns, timeout_s=8.0, commands=True):
    """Wait until the watcher holds every state, wrench and command of [t0, t1) and a state
    after it. Its readers are reliable: a sample its shared-memory port dropped under load
    comes when the writer repairs it after its next heartbeat (seconds with Fast DDS's
    defaults), after the test has run past the window."""
    first = -(-t0_ns // PERIOD_NS) * PERIOD_NS
    grid = range(first, t1_ns + PERIOD_NS, PERIOD_NS)

    def complete():
        return all(s in w.states for s in grid) and all(
            s in w.force and (not commands or s in w.commands) for s in grid if s < t1_ns)
    return w.until(complete, timeout_s)


def await_bridge_status(w, t_ns, timeout_s):
    """Wait until the watcher holds a bridge status at or after sim time ``t_ns`` (the
    bridge's counts of a window end there); False if none came within ``timeout_s``."""
    return w.until(lambda: any(b.get('time_s', 0) * 1e9 >= t_ns for b in w.bridge), timeout_s)


# What the watcher judges: under a load of 4-9 on the 2 cores (a fresh-clone CI run and these
# modules beside it) it judged windows before lost samples had been repaired (158 of 200, 86
# of 400, 0 of 100 states; 157 of 200 commands), and a similar older command then passed for
# a lost one as lag 1 or 2. It waits for the window (await_window); lag 0 in every step is
# also the bridge's count inside the window (no command missed, no safe or watchdog step), and
# the watcher's lag, force and limits hold on every step it has with its command, at least
# this share of the window.
WATCHER_MIN_SHARE = 0.5


# A window the watcher lost too much of (its share below WATCHER_MIN_SHARE) grows by 0.5 s at
# a time, up to this long: every step it holds must pass and the bridge's counts cover all of
# it, so a longer window only adds steps that must hold. Under a load of 9-10 on the 2 cores
# the watcher held 30 and 48 of a window's 100 states (the bridge counted no missed command).
ON_TASK_WINDOW_MAX_S = 3.0


def grown_window(w, t0, enough, status_timeout_s, proc=None):
    """(figures, end [ns]) of the window from ``t0``: 0.5 s, grown at its end 0.5 s at a time
    up to ON_TASK_WINDOW_MAX_S until ``enough(figures)``, each try once the watcher holds the
    window's samples (await_window) and a bridge status at its end; (None, end) if the loop
    stopped stepping first."""
    t1 = t0 + 500_000_000
    while True:
        if not w.until(lambda: w.sim_ns >= t1 + PERIOD_NS, 60, proc):
            return None, t1
        await_window(w, t0, t1)
        await_bridge_status(w, t1, status_timeout_s)
        fig = window(w, t0, t1)
        if enough(fig) or t1 - t0 >= ON_TASK_WINDOW_MAX_S * 1e9:
            fig['window_s'] = (t1 - t0) * 1e-9
            return fig, t1
        t1 += 500_000_000


def assert_in_step_and_on_task(w, t_fault_end_ns, label, extra=''):
    """From 1 s of sim time after the fault, for 0.5 s (longer if the watcher lost samples,
    ON_TASK_WINDOW_MAX_S): lag 0, no fallback, and the arm on task: in contact in every step,
    the wall force within f* ± ON_TASK_TOLERANCE."""
    t0 = t_fault_end_ns + 1_000_000_000
    # States and wrenches reach the watcher on two subscriptions. Twice in fresh CI runs the
    # window after the flood had all its states and none of its wrenches: it waits for them
    # (8 s at most; if they never come, the checks below fail with the figures).
    fig, t1 = grown_window(
        w, t0, lambda f: min(f['judged'], f['forces']) >= WATCHER_MIN_SHARE * 100, 10.0)
    assert fig is not None, f'{label}: the loop stopped stepping; {extra}'
    counted = bridge_counts(w, t0, t1)
    last = [b for b in w.bridge if 'commands_ignored' in b][-1:] or w.bridge[-1:]
    msg = f'{label}: {fig}; bridge counted {counted}; bridge {last}; {extra}'
    # Every step of the window in lockstep with an answer in time, by the bridge's count ...
    # (statuses come every 0.1 s of wall time: a fast run may have fewer than two inside)
    if counted['span'] is not None:
        assert counted['missed_commands'] == 0 and counted['safe_steps'] == 0, msg
        assert counted['watchdog_steps'] == 0, msg
    # ... and at lag 0 in every step the watcher has with its command (all of them unless it
    # lost some; at least half a 0.5 s window's 100).
    judged = fig['judged']
    assert judged >= WATCHER_MIN_SHARE * 100, msg
    assert fig['lag_hist'].get(0, 0) == judged, msg
    assert fig['fallbacks'] == 0, msg
    # The force on every step the watcher has a wrench for, at least the same share (a
    # loaded run lost 5 of 76 wrenches for good: the writer's history no longer held them).
    assert fig['forces'] >= WATCHER_MIN_SHARE * 100, f'wrenches missing in the window: {msg}'
    assert fig['contact_phase'] == judged, f'not in contact in every step: {msg}'
    assert abs(fig['force_min'] / F_DESIRED - 1) <= ON_TASK_TOLERANCE, msg
    assert abs(fig['force_max'] / F_DESIRED - 1) <= ON_TASK_TOLERANCE, msg
    assert_finite_and_within_limits(w, label)
    return fig


def on_wall(w, proc, seconds=1.0, timeout_s=90):
    """Run until the controller has been in contact for ``seconds`` of sim time."""
    ok = w.until(lambda: w.contact_since() is not None and
                 w.sim_ns - w.contact_since() >= seconds * 1e9, timeout_s, proc)
    assert ok, f'no contact: {window(w, 0, w.sim_ns)}'


@contextlib.contextmanager
def loop_on_the_wall(tmp_path):
    """The bridge and the controller as processes, run until the arm presses on the wall;
    yields (watcher, bridge, controller)."""
    args = params_file(tmp_path)
    w = Watcher()
    try:
        with node_process(SIM, args, tmp_path / 'bridge.log') as bridge, \
                node_process(CTL, args, tmp_path / 'ctl.log') as ctl:
            on_wall(w, bridge)
            yield w, bridge, ctl
    finally:
        w.close()


# After SIGCONT the controller is back in step in the first window, 1 s after it: in 20 runs
# of this module beside a fresh-clone CI run (load average up to 6 on the 2 cores, commit
# 5fa94fc), 60 of 60 stops were; the loop's first state answered at lag 0 came within 0.89 s
# of the SIGCONT in 30 of 30 stops of 2 s at a load of 6-7, and within 1.08 s (2 of 30 over
# 1 s) at a load of 11 (bench/stall_recovery.py, docs/reliability.md): a machine loaded that
# deep can fail this. The stopped process's shared-memory ports are rebuilt meanwhile; the
# controller's inputs stay on their participant (moving them at once to a new one, as
# before, made the loop wait for its discovery: up to 3.5 s, 4-9 of 30 stops over 1 s).
SIGSTOP_RECOVERY_S = 1.0


def back_in_step(w, t_end_ns, proc, limit_s=SIGSTOP_RECOVERY_S):
    """(start [ns] and figures) of the first 0.5 s window, from 1 s after ``t_end_ns`` on in
    0.5 s steps, with lag 0 in every step and no command the bridge counted missed; (None,
    last figures) if none starts within ``limit_s``. A window the watcher lost more than 10 of
    100 steps of grows at its end (ON_TASK_WINDOW_MAX_S), never at its start."""
    half = 500_000_000
    t0 = t_end_ns + 1_000_000_000
    fig = {}
    while t0 - t_end_ns <= limit_s * 1e9:
        grown, t1 = grown_window(w, t0, lambda f: f['judged'] >= 90, 5.0, proc)
        if grown is None:
            return None, fig
        fig = grown
        counted = fig['bridge_counted'] = bridge_counts(w, t0, t1)
        if fig['judged'] >= 90 and fig['lag_hist'].get(0, 0) == fig['judged'] and \
                not counted['missed_commands']:
            return t0, fig
        t0 += half
    return None, fig


def test_sigstop_controller_three_times_back_in_step(tmp_path):
    """SIGSTOP/SIGCONT of the controller for 2 s, three times: back in step each time in a
    window starting within SIGSTOP_RECOVERY_S (1 s) of the SIGCONT, and on task once the
    last one is over."""
    with loop_on_the_wall(tmp_path) as (w, bridge, ctl):
        recovered = []
        for i in range(3):
            ctl.send_signal(signal.SIGSTOP)
            w.until(lambda: False, 2.0, bridge)
            ctl.send_signal(signal.SIGCONT)
            t_end = w.sim_ns
            t_back, fig = back_in_step(w, t_end, bridge)
            assert t_back is not None, f'stop {i + 1}: not back in step: {fig}; {recovered}'
            assert fig['fallbacks'] == 0, f'stop {i + 1}: {fig}'
            recovered.append(((t_back - t_end) * 1e-9, fig))
        print('after each stop (s, figures):', recovered)
        assert_in_step_and_on_task(w, t_back - 1_000_000_000, 'after the third SIGSTOP',
                                   f'after each stop: {recovered}')
        assert ctl.poll() is None and bridge.poll() is None


# The flood slows the bridge (it shares the 2 cores with the flood, the controller and the
# watcher): 10 s of flood were 362-2059 steps in 20 runs beside fresh-clone CI runs (commit
# 40f925d; 288-754 while the controller deserialized every copy). That is throughput, which a
# test must not hold; what it holds is that the loop kept stepping.
FLOOD_MIN_STEPS = 100
# Steps of the flood not at lag 0 (a late answer: the bridge holds the arm) at most this
# fraction: 1-6 of 342-2057 judged steps in those 20 runs (at most 0.6 %; 0.654 of one
# window at commit 5c4d1d0, before the controller took its states serialized, when the flood
# starved it into the bridge's watchdog), held at about eight times the worst. The bridge's own
# count of held steps in the window is below its whole-test count, at most 22.
FLOOD_LAG0_MISS_MAX = 0.05
# Rogue stamped commands the bridge counted as ignored, at least this many: the path was
# exercised. What share of those sent reaches the bridge is the host's (878 of 1000 and 976
# of 990 with other work on both cores, 506 of 726 beside a fresh-clone CI run at a load of
# 6-9); that every one that reached it was ignored is the bridge's source, never changed, and
# no step with the rogue's torque.
ROGUE_COUNTED_MIN = 100


# The flood's size: more states than this (2 kHz for 10 s).
FLOOD_MIN_STATES = 20000


def test_joint_state_flood_and_rogue_commands(tmp_path):
    """A third process floods /joint_states at 10 kHz for 10 s (copies of recent states) and
    sends stamped and bare commands as a second controller: all ignored and counted."""
    report = tmp_path / 'flood.json'
    with loop_on_the_wall(tmp_path) as (w, bridge, ctl):
        t_start = w.sim_ns
        # 10 s at 10 kHz asked, and on until it sent FLOOD_MIN_STATES (a loaded machine
        # reached 2 kHz: 19 665 states in 10 s)
        flood = subprocess.Popen([sys.executable, str(HERE / 'fault_tools.py'), 'flood',
                                  '10000', '10', str(report), str(FLOOD_MIN_STATES + 1)])
        try:
            assert w.until(lambda: flood.poll() is not None, 60)
        finally:
            stop(flood)
        t_end = w.sim_ns
        counts = json.loads(report.read_text())
        during = window(w, t_start, t_end)
        assert w.run_sim(1.6, 60, bridge)
        w.until(lambda: False, 0.3)
        last = [b for b in w.bridge if 'commands_ignored' in b][-1:]
        ctl_counters = [s['counters'] for s in w.status if 'counters' in s][-1]
        extra = (f'flood {counts}; during {during}; bridge {last}; controller '
                 f'{ctl_counters}')
        print(extra)
        assert counts['states'] > FLOOD_MIN_STATES, extra   # a real flood reached the graph
        # No step of the flood applied a rogue command: the rogue's torque is exactly zero,
        # the bridge never took it as its source, and every step applied the controller's
        # answer to its state (lag 0) but for those in which the starved controller's answer
        # came too late and the bridge held the arm (FLOOD_LAG0_MISS_MAX).
        assert during['steps'] >= FLOOD_MIN_STEPS, extra
        assert during['lag_hist'].get(0, 0) >= (1 - FLOOD_LAG0_MISS_MAX) * during['judged'], \
            extra
        # The steps the bridge held for a late answer, by its own count (the watcher may not
        # have those answers).
        held = bridge_counts(w, t_start, t_end)['missed_commands'] or 0
        assert held <= FLOOD_LAG0_MISS_MAX * during['steps'], extra
        assert during['fallbacks'] == 0 and during['max_abs_dq'] < 2.0, extra
        assert last and last[0]['source_changes'] == 0, extra   # never taken over
        flood_steps = [s for s in w.states if t_start <= s < t_end]
        assert not [s for s in flood_steps if not np.any(w.states[s][0])], extra
        # Counted: its stamped answers as from an unknown source (measured 878 of 1000 and 976
        # of 990 sent: the rest did not reach the bridge), its bare ones as superseded (with
        # the controller's own).
        ignored = last[0]['ignore_reasons']
        rogue = ignored['unknown_source'] + ignored['unknown_stamp']
        assert ROGUE_COUNTED_MIN <= rogue <= counts['rogue_stamped'], extra
        assert ignored['bare_superseded'] >= counts['rogue_bare'], extra
        assert_in_step_and_on_task(w, t_end, 'after the flood', extra)
        assert ctl.poll() is None and bridge.poll() is None


def _impact_ratios(events):
    """Each impact's largest whole-arm impulsive torque over the bound."""
    return [round(float(np.max(np.abs(ev['whole_arm_impulsive_torque_Nm']))) /
                  IMPULSIVE_TORQUE_MAX, 4) for ev in events]


def _restart_figures(w, t_restart, steps=400):
    """Largest per-step change of the applied torque (over the limit) and force after it."""
    stamps = [s for s in sorted(w.states) if s >= t_restart][:steps]
    efforts = [w.states[s][0] for s in stamps]
    jumps = [np.abs(b - a) / TAU_MAX for a, b in zip(efforts, efforts[1:])
             if a.shape == b.shape == TAU_MAX.shape]
    worst = np.max(jumps, axis=0) if jumps else np.zeros(6)
    forces = [w.force[s] for s in stamps if s in w.force]
    return {'max_step_change_over_limit': [round(float(v), 3) for v in worst],
            'force_max': max(forces) if forces else None,
            'force_max_over_f_desired': max(forces) / F_DESIRED if forces else None,
            'force_min': min(forces) if forces else None,
            'steps': len(stamps)}


# Largest per-step change of the applied torque (over the limit) after a restart or reset, and
# the force peak, as measured here (docs/reliability.md) and held with a margin of about twice
# the run-to-run spread seen: controller restart 0.10-0.12 (held at 0.2), reset 0.000 (0.02,
# since its first step's admittance set point is f*; 0.046-0.05 before, with the one-step dip
# below), bridge restart 0.36 (0.5, its new approach starts from rest at q0).
# The largest change between consecutive applied torques [× the limit]. A new controller that
# finds the arm off the wall re-approaches it under the robust default's bumpless window, which
# widens to 0.5 tau_max where the narrow one is infeasible (measured 0.38 in a full-suite run;
# 0.10 when it starts in contact).
STEP_CHANGE_MAX = {'controller restart': 0.5, 'controller reset': 0.02, 'bridge restart': 0.5}
# A start in contact: the force peak after it [× f*] (measured 1.02-1.04).
ON_WALL_FORCE_PEAK_MAX = 1.15
# A start off the wall: its re-contact is an impact within this fraction of the whole-arm
# impulsive-torque bound (measured 0.009-0.02: the arm is a hair off the wall) and the force
# peak stays below this many f* (measured 1.02-1.03; a fresh CI run under load saw 1.68, a
# full-suite run 2.06: the re-contact is an impact, and its force spike is the impact's).
RECONTACT_RATIO_MAX = 0.1
RECONTACT_FORCE_PEAK_MAX = 2.5
# A reset on the wall: every wrench of the 400 steps from the last one before it within this
# fraction of f* (measured 56.9997-57.0003 N, 0.001 %; a zero admittance set point at the
# reset's step dropped it to 45.6 N, 0.80 f*, for one step).
RESET_FORCE_TOLERANCE = 0.01


def _assert_bumpless(fig, label, on_wall=True):
    """Smooth torque; the force peak and every impact after it within the bound, in both
    branches: a start in contact keeps the force near f*; a start off the wall (the bridge's
    safe hold stopped the push) re-contacts as a small impact."""
    assert fig['steps'] >= 200, f'{label}: {fig}'
    assert max(fig['max_step_change_over_limit']) <= STEP_CHANGE_MAX[label], f'{label}: {fig}'
    assert fig['force_max'] is not None, f'{label}: no wrench recorded: {fig}'
    ratios = fig.get('impact_ratios') or []
    assert all(r <= IMPACT_RATIO_MAX for r in ratios), f'{label}: {fig}'   # whole-arm bound
    if on_wall:
        assert fig['force_max_over_f_desired'] <= ON_WALL_FORCE_PEAK_MAX, f'{label}: {fig}'
        assert max(ratios, default=0.0) <= RECONTACT_RATIO_MAX, f'{label}: {fig}'
        return
    assert ratios, f'{label}: started off the wall and no re-contact impact recorded: {fig}'
    assert max(ratios) <= RECONTACT_RATIO_MAX, f'{label}: {fig}'
    assert fig['force_max_over_f_desired'] <= RECONTACT_FORCE_PEAK_MAX, f'{label}: {fig}'


def test_controller_restart_on_the_wall_is_bumpless(tmp_path):
    """SIGKILL the controller pressing on the wall, start a new one: no slam, back in step."""
    args = params_file(tmp_path)
    w = Watcher()
    try:
        with node_process(SIM, args, tmp_path / 'bridge.log') as bridge:
            with node_process(CTL, args, tmp_path / 'ctl1.log') as ctl:
                on_wall(w, bridge)
                stop(ctl, signal.SIGKILL)
            w.until(lambda: False, 0.5)   # the killed one's last statuses still in flight
            t_kill = w.sim_ns
            old = set(w.sources.values())    # the killed controller's source id
            assert len(old) == 1, old

            def answered():
                # By the new controller: after the kill and from another source (under a load
                # of 12 the watcher's newest state was seconds behind the loop at the kill, and
                # the old controller's late commands passed for the new one's).
                return [s for s in w.computed if s > t_kill and w.sources.get(s) not in old]
            with node_process(CTL, args, tmp_path / 'ctl2.log') as ctl2:
                assert w.until(answered, 60, ctl2), 'the new controller never answered'
                first = min(answered())
                t_restart = first
                assert w.run_sim(2.0, 60, bridge), window(w, t_restart, w.sim_ns)
                w.until(lambda: False, 0.3)
                await_window(w, t_restart - PERIOD_NS, t_restart + 399 * PERIOD_NS,
                             commands=False)
                fig = _restart_figures(w, t_restart - PERIOD_NS)
                # The bridge's safe hold (gravity and damping) stops the push, so the arm may
                # have left the wall by a hair when the new controller starts. It then starts
                # in its approach phase and the re-contact is an impact: bounded by (20) on
                # the whole arm, not by the force goal of a bumpless start on the wall.
                phases = [w.computed[k][2] for k in sorted(w.computed) if k >= t_restart][:3]
                fig['started_in'] = phases[0] if phases else None
                again = [ev for ev in w.impacts if ev['t_s'] * 1e9 >= t_restart - PERIOD_NS]
                fig['impact_ratios'] = _impact_ratios(again)
                print('controller restart:', fig)
                _assert_bumpless(fig, 'controller restart',
                                 on_wall=fig['started_in'] != 'approach')
                counters = [s['counters'] for s in w.status if 'counters' in s][-1:]
                log = (tmp_path / 'ctl2.log').read_text()[-1500:]
                # On task from 1 s after the bridge took the new controller: the first step
                # that applied its answer (under load the watcher saw its first answers 1.8 s
                # before the bridge took it, and the safe hold was still on 1 s after them).
                taken = [s for s in sorted(w.computed) if s >= first and lag(w, s) == 0]
                assert_in_step_and_on_task(w, taken[0] if taken else first,
                                           'after the controller restart',
                                           f'restart {fig}; controller {counters}; log {log}')
                assert ctl2.poll() is None and bridge.poll() is None
    finally:
        w.close()


def bumpless_starts(w):
    """The controller's count of bumpless starts in the newest full status the watcher has."""
    full = [s for s in w.status if 'counters' in s]
    return full[-1]['counters'].get('bumpless_starts', 0) if full else 0


def reset_seen_at(w, before):
    """(t0, t1) [ns] bracketing the controller's reset step, from its full statuses: t1 the
    first counting more than ``before`` bumpless starts (the reset's step publishes one, so t1
    is that step unless the watcher lost it), t0 the last before it counting no more (the
    reset lies in (t0, t1]); None before there is one."""
    full = sorted((round(s['t'] * 1e9), s['counters'].get('bumpless_starts', 0))
                  for s in w.status if 't' in s and 'counters' in s)
    t1 = next((t for t, n in full if n > before), None)
    if t1 is None:
        return None
    t0 = max((t for t, n in full if n <= before and t < t1), default=t1 - PERIOD_NS)
    return t0, t1


def test_controller_reset_on_the_wall_is_bumpless(tmp_path):
    """~/reset of the controller pressing on the wall: no slam, still on task."""
    with loop_on_the_wall(tmp_path) as (w, bridge, ctl):
        client = w.node.create_client(Trigger, '/impact_qp_controller/reset')
        assert client.wait_for_service(10.0)
        before = bumpless_starts(w)
        assert before >= 1, w.status[-1:]     # the start's, seen in a full status
        future = client.call_async(Trigger.Request())
        assert w.until(future.done, 10, ctl) and future.result().success
        # The reset takes effect at the controller's next state. Under load the watcher's
        # newest state was 0.8 s behind the loop when the response came (the reset's
        # transient then fell in the window judged "1 s after" it): the loop's time of the
        # reset is that of the full status of its first step (a bumpless start publishes one).
        assert w.until(lambda: reset_seen_at(w, before) is not None, 10, ctl), w.status[-1:]
        # Figures from the last step known before it (they must hold the reset's step), the
        # on-task window from 1 s after the first step known after it.
        t_before, t_reset = reset_seen_at(w, before)
        assert w.run_sim(2.0, 60, bridge)
        w.until(lambda: False, 0.3)
        await_window(w, t_before, t_before + 400 * PERIOD_NS, commands=False)
        fig = _restart_figures(w, t_before)
        print('controller reset:', fig)
        again = [ev for ev in w.impacts if ev['t_s'] * 1e9 >= t_before]
        fig['impact_ratios'] = _impact_ratios(again)
        _assert_bumpless(fig, 'controller reset')
        assert abs(fig['force_min'] / F_DESIRED - 1) <= RESET_FORCE_TOLERANCE, fig
        assert abs(fig['force_max_over_f_desired'] - 1) <= RESET_FORCE_TOLERANCE, fig
        assert_in_step_and_on_task(w, t_reset, 'after the controller reset',
                                   f'reset {fig}')
        assert ctl.poll() is None and bridge.poll() is None


def test_bridge_restart_back_in_step(tmp_path):
    """SIGKILL the bridge with the arm on the wall, start a new one (arm back at q0, sim time
    from 0): the controller takes the new time base, starts bumpless, back in step."""
    args = params_file(tmp_path)
    w = Watcher()
    try:
        with node_process(CTL, args, tmp_path / 'ctl.log') as ctl:
            with node_process(SIM, args, tmp_path / 'bridge1.log') as b1:
                on_wall(w, b1)
                stop(b1, signal.SIGKILL)
            w.until(lambda: False, 1.5, ctl)
            w.forget_states()
            w.forget_commands()
            w.force.clear()
            w.impacts.clear()          # the first bridge's
            w.bridge.clear()
            with node_process(SIM, args, tmp_path / 'bridge2.log') as b2:
                on_wall(w, b2, seconds=1.5)
                w.until(lambda: False, 0.3)
                fig = _restart_figures(w, 0)
                # The first second this watcher saw of the new bridge: in one full-suite run
                # its reader matched the new bridge's writer only after the bridge's first
                # second (the window from 0 held no state), so the window starts at its first.
                t0 = min(w.states, default=0)
                await_window(w, t0, t0 + 1_000_000_000)
                first = window(w, t0, t0 + 1_000_000_000)
                fig['impact_ratios'] = _impact_ratios(w.impacts)
                print('bridge restart:', fig, first)
                assert max(fig['max_step_change_over_limit']) <= \
                    STEP_CHANGE_MAX['bridge restart'], f'{fig} {first}'
                # The new time base is taken at once: every step of its first second at lag 0
                # but a step whose answer the bridge counted missed (later than
                # command_timeout_s, 0.2 s: it then steps with the command it has, lag 1).
                # 200 of 200 in 2 of 3 fresh-clone CI runs and 3 of 3 loaded local ones, 199
                # in the third (before the bridge's misses were read here).
                counted = bridge_counts(w, t0, t0 + 1_000_000_000)
                missed = counted['missed_commands']
                msg = f'{t0} {fig} {first}; bridge counted {counted}; bridge {w.bridge[-1:]}'
                assert counted['safe_steps'] in (0, None), msg
                assert counted['watchdog_steps'] in (0, None), msg
                missed = missed or 0
                assert first['judged'] >= WATCHER_MIN_SHARE * (200 if t0 == 0 else 100), msg
                assert first['lag_hist'].get(0, 0) + min(first['lag_hist'].get(1, 0), missed) \
                    == first['judged'], msg
                assert first['fallbacks'] == 0, msg
                # Its approach hits the wall as a first impact does: within the bound to the
                # precision every impact is held to (README: 0.3 %; measured 1.0019).
                assert fig['impact_ratios'] and max(fig['impact_ratios']) <= IMPACT_RATIO_MAX, \
                    fig
                assert_in_step_and_on_task(w, w.contact_since(), 'after the bridge restart',
                                           f'restart {fig}, first second {first}')
                assert ctl.poll() is None and b2.poll() is None
    finally:
        w.close()
