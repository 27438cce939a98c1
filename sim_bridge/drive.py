# SPDX-License-Identifier: BSD-3-Clause
"""The arm's drive: what the bridge does with a command once it is the answer to apply.

It checks the command's content (joint names, length, finite values, a torque within
``max_command_ratio`` times the limit), turns it into a torque (an acceleration command through
inverse dynamics), holds the arm with the safe torque when there is no command, and steps the
world one control period. ROS-free; the parameters are read live from the node's values.
"""

from __future__ import annotations

from typing import Any, Dict, Mapping, Optional, Sequence, Tuple

import numpy as np

from impact_qp.core.errors import ConfigurationError
from sim_bridge.world import SimWorld, StepResult

# A rejected command: (reason key of the status, message).
Rejection = Tuple[str, str]


class Drive:
    """Commands in ``joints`` order (a permutation of the world's model order) to torques.

    ``params`` is the node's live parameter values (``command_interface``,
    ``max_command_ratio``, ``safe_mode``, ``safe_damping_time_s``); ``counters`` the status
    counters it updates (``safe_steps``, ``control_steps``, ``clipped_steps``, ``diverged``).
    """

    def __init__(self, world: SimWorld, joints: Sequence[str], substeps: int,
                 params: Mapping[str, Any], counters: Dict[str, int]) -> None:
        names = world.joint_names
        joints = list(joints) or list(names)
        if sorted(joints) != sorted(names) or len(set(joints)) != len(joints):
            raise ConfigurationError(f'joints must be a permutation of the model joints '
                                     f'{names}, got {joints}')
        self.world = world
        self.joints = joints
        self.dof = len(joints)
        # cmd index i -> model index perm[i]
        self.perm = np.array([names.index(j) for j in joints], dtype=int)
        self.substeps = int(substeps)
        self.acceleration = params['command_interface'] == 'acceleration'
        self._params = params
        self._counters = counters
        self.command: Optional[np.ndarray] = None     # torque or acceleration, model order
        self.clipped_per_joint = np.zeros(self.dof, dtype=int)
        self._names_cache: Tuple[tuple, Optional[np.ndarray]] = ((), None)
        # Before the first step the drive holds the arm with the safe torque (what it applies
        # without commands); /joint_states reports it as the effort, so a controller starting
        # bumpless from the measured effort starts from it.
        self.tau_last = self.hold_torque()
        self.stepped = False
        self.start_time_ns: Optional[int] = None

    # ------------------------------------------------------------------ commands
    def named_efforts(self, names: Sequence[str],
                      efforts: Sequence[float]) -> Tuple[Optional[np.ndarray],
                                                         Optional[Rejection]]:
        """Efforts of a stamped command in ``joints`` order (``names`` empty: already so)."""
        names = tuple(names)
        order = None
        if names:
            cached_names, order = self._names_cache
            if names != cached_names:
                order = None
                if sorted(names) == sorted(self.joints) and len(set(names)) == len(names):
                    order = np.array([self.joints.index(n) for n in names], dtype=int)
                self._names_cache = (names, order)
            if order is None:
                return None, ('wrong_names', f'joint names {list(names)} are not a '
                              f'permutation of {self.joints}')
        values = np.asarray(efforts, dtype=float)
        if values.shape != (self.dof,):
            return None, ('wrong_length', f'{values.size} efforts, expected {self.dof}')
        if names:
            ordered = np.empty(self.dof)
            ordered[order] = values
            values = ordered
        return values, None

    def accept(self, data: np.ndarray) -> Optional[Rejection]:
        """Make a command in ``joints`` order the applied one; or the reason it is not."""
        if data.shape != (self.dof,):
            return ('wrong_length', f'{data.size} values, expected {self.dof} '
                    f'({", ".join(self.joints)})')
        bad = ~np.isfinite(data)
        if bad.any():
            return ('not_finite', f'non-finite value for joint '
                    f'{self.joints[int(np.argmax(bad))]}')
        cmd = np.empty(self.dof)
        cmd[self.perm] = data
        tau = self.torque_of(cmd)
        limit = self.world.effort_limits * self._params['max_command_ratio']
        over = np.abs(tau) > limit
        if over.any():
            i = int(np.argmax(over))
            kind = 'torque from acceleration' if self.acceleration else 'torque'
            return ('absurd', f'{kind} {tau[i]:.4g} Nm for joint {self.world.joint_names[i]} '
                    f'exceeds max_command_ratio x limit = {limit[i]:.4g} Nm')
        self.command = cmd
        return None

    def torque_of(self, cmd_model: np.ndarray) -> np.ndarray:
        """Torque of a command in model order: itself, or for an acceleration command the
        inverse dynamics τ = M q̈ + h(q, q̇) − J_tipᵀ f with f the wrench the tip sensor
        measured in the last physics step (a drive with a wrist force/torque sensor; without
        the term a pressing arm would not get the −Jᵀ K λ of (21) and could not hold f*)."""
        if not self.acceleration:
            return cmd_model
        world = self.world
        q, dq = world.state()
        force, _ = world.contact_wrench(last_physics_step=True)
        return world.inverse_dynamics(q, dq, cmd_model) - world.contact_jacobian(q).T @ force

    # ------------------------------------------------------------------ torques and steps
    def safe_torque(self):
        """The safe torque: zero, or a callable τ(q, q̇) of gravity and inertia-scaled
        damping (``safe_mode``)."""
        if self._params['safe_mode'] == 'zero':
            return np.zeros(self.dof)
        damping = self._params['safe_damping_time_s']
        # g(q) is zero in a world without gravity: compensation needs no switch.
        return lambda q, dq: self.world.safe_torque(q, dq, damping)

    def hold_torque(self) -> np.ndarray:
        """The safe torque at the current state (model order): what the drive holds with."""
        q, dq = self.world.state()
        tau = self.safe_torque()
        return np.asarray(tau(q, dq) if callable(tau) else tau, dtype=float)

    def reset(self, seed: int, wall_distance: float) -> float:
        """A new episode: the arm back at q0, the wall at ``wall_distance`` (< 0: drawn from
        ``seed``); the drive holds the new state. Returns the wall distance [m]."""
        world = self.world
        distance = world.reset(seed=seed, wall_distance=world.wall_distance_for_seed(seed)
                               if wall_distance < 0 else wall_distance)
        self.tau_last = self.hold_torque()
        return distance

    def step(self, safe: bool) -> Tuple[StepResult, bool]:
        """Apply the current (or safe) command for one control period.

        Returns the world's step result and whether the simulation diverged (a non-finite
        state; the world is then reset).
        """
        world, counters = self.world, self._counters
        if not self.stepped:
            self.stepped = True
            self.start_time_ns = int(world.time_ns)
        if safe or self.command is None:
            tau = self.safe_torque()
            counters['safe_steps'] += 1
        else:
            tau = self.torque_of(self.command)
        result = world.step(tau, self.substeps)
        counters['control_steps'] += 1
        if result.clipped_joints:
            counters['clipped_steps'] += 1
            for name in result.clipped_joints:
                self.clipped_per_joint[world.joint_names.index(name)] += 1
        self.tau_last = result.tau_applied
        q, dq = world.state()
        diverged = not (np.all(np.isfinite(q)) and np.all(np.isfinite(dq)))
        if diverged:
            counters['diverged'] += 1
            world.reset()
            self.tau_last = self.hold_torque()
        return result, diverged
