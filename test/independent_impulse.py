# SPDX-License-Identifier: BSD-3-Clause
"""The whole arm's impulsive torque from a bag, independently of impact_qp's code.

Only rosbags and Pinocchio: for each pair of consecutive /joint_states samples (q⁻, q̇⁻) →
(q⁺, q̇⁺), Δt apart, with τ the effort of the later sample (the torque applied in between, in
lockstep), the generalised impulse from everything but the motors is
p = M(q⁻)(q̇⁺ − q̇⁻) − Δt (τ − C(q⁻, q̇⁻) q̇⁻ − g(q⁻)). The paper's impulsive torque is p / δt.
"""

from pathlib import Path

import numpy as np
import pinocchio as pin
from rosbags.highlevel import AnyReader


def joint_states(bag: Path, joint_names):
    """[(t, q, q̇, τ)] of the bag's /joint_states in the given joint order."""
    out = []
    with AnyReader([Path(bag)]) as reader:
        conns = [c for c in reader.connections if c.topic == '/joint_states']
        for conn, _t, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            idx = [list(msg.name).index(j) for j in joint_names]
            t = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
            out.append((t, np.asarray(msg.position)[idx], np.asarray(msg.velocity)[idx],
                        np.asarray(msg.effort)[idx]))
    return out


def impulsive_torques(bag: Path, urdf: Path, delta_t: float):
    """(times, p / δt per sample pair) for the arm of ``urdf`` [s, Nm]."""
    model = pin.buildModelFromUrdf(str(urdf))
    data = model.createData()
    names = [model.names[i] for i in range(1, model.njoints)]
    samples = joint_states(bag, names)
    times, torques = [], []
    for (t0, q0, v0, _), (t1, _q1, v1, tau) in zip(samples, samples[1:]):
        if t1 <= t0:
            continue
        M = pin.crba(model, data, q0)
        M = np.triu(M) + np.triu(M, 1).T
        h = pin.rnea(model, data, q0, v0, np.zeros(model.nv))     # C(q, q̇) q̇ + g(q)
        p = M @ (v1 - v0) - (t1 - t0) * (tau - h)
        times.append(t1)
        torques.append(p / delta_t)
    return np.array(times), np.array(torques)
