# SPDX-License-Identifier: BSD-3-Clause
"""Everything that defines a simulated world: :class:`WorldConfig` and its checks.

ROS-free and pybullet-free; the bridge node's parameters map onto these fields
(:func:`sim_bridge.params.world_config`).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Optional, Sequence, Tuple, Union

from impact_qp.core.errors import ConfigurationError
from impact_qp.core.robots import DEFAULT_GRAVITY, vector3
from impact_qp.names import ENGINES
from sim_bridge.robot import TIP_SHAPES
from sim_bridge.uncertainty import check as check_uncertainty, UncertaintyFields

WALL_COLLISION_MODES = ('all', 'tip')


@dataclasses.dataclass
class WorldConfig(UncertaintyFields):
    """Everything that defines a :class:`sim_bridge.world.SimWorld`.

    Attributes:
        engine: the physics engine: 'pybullet' (default), 'dart' or 'mujoco'
            (:mod:`sim_bridge.engines`, docs/sim_bridge.md "Engines").
        robot: example-robot-data name ('ur5', 'panda', ...) or a URDF path.
        contact_frame: frame carrying the contact point (None: the robot spec's).
        contact_offset: contact point in ``contact_frame`` [m] (None: the spec's).
        tool_axis: direction the tool faces in ``contact_frame`` (None: +z); the tip's shape
            lies behind the contact point along it.
        q0: start configuration [rad] in model joint order (None: the spec's q0).
        tip: 'sphere' (default) or 'palm' (thin flat box whose front face holds the contact
            point).
        tip_radius: sphere radius [m].
        tip_mass: mass of the tip body [kg].
        palm_size: palm box edge lengths (x, y, thickness along z) [m].
        wall_normal: outward unit normal of the wall face, towards the robot (normalised here).
        wall_distance: distance [m] along -n from the tip's start contact point to the wall face;
            None draws it from ``seed``, uniform in [wall_distance_min, wall_distance_max].
        wall_distance_min, wall_distance_max: range of the random distance [m].
        wall_size: edge length of the square wall face [m] (the box is 0.1 m thick).
        wall_collision: 'all' (every robot link collides with the wall) or 'tip' (only the tip;
            the rest of the arm passes through the wall).
        seed: seed of the wall placement.
        restitution: effective restitution coefficient of tip-wall contacts.
        friction: effective Coulomb friction coefficient of tip-wall contacts.
        restitution_velocity_threshold: Bullet applies no restitution to contacts approaching
            slower than this [m/s]; needed so that a pressed tip does not micro-bounce
            (docs/sim_bridge.md). Impacts slower than it are fully inelastic.
        contact_processing_threshold: Bullet solves contacts whose gap is below this [m].
        solver_iterations: sequential-impulse iterations per physics step.
        physics_rate_hz: physics steps per second (fixed step 1/rate).
        gravity: gravity in the world (the URDF's root link) [m/s²]; True is the default
            (0, 0, -9.81) and False is none.
        gui: open the pybullet GUI (needs a display; pybullet only).
        torque_limit: torque limits [Nm] (None: the URDF's effort attributes; required where
            the URDF has none).
        max_command_ratio: a command above this multiple of the effort limit is absurd (the ROS
            node rejects it; the world only clips).
        impact_duration: δt of the paper [s]: ``average_force_N = impulse_Ns / impact_duration``.
        impact_window_steps: physics steps (from the first contact step, while the contact
            lasts) whose contact impulse makes one impact event.
        link_mass_scale: every link's mass and rotational inertia are multiplied by this in
            the simulator only (1.1 = the controller's model is 10 % light): a model error.

    The base :class:`sim_bridge.uncertainty.UncertaintyFields` adds the other simulator-side
    errors (link masses, inertias and centres of mass, wall tilt and compliance, sensor noise,
    control delay), one field per parameter of :data:`sim_bridge.uncertainty.UNCERTAINTY_PARAMS`.

    """

    engine: str = 'pybullet'
    robot: str = 'ur5'
    contact_frame: Optional[str] = None
    contact_offset: Optional[Sequence[float]] = None
    tool_axis: Optional[Sequence[float]] = None
    q0: Optional[Sequence[float]] = None
    tip: str = 'sphere'
    tip_radius: float = 0.01
    tip_mass: float = 1e-3
    palm_size: Tuple[float, float, float] = (0.06, 0.06, 0.01)
    wall_normal: Sequence[float] = (-1.0, 0.0, 0.0)
    wall_distance: Optional[float] = None
    wall_distance_min: float = 0.08
    wall_distance_max: float = 0.25
    wall_size: float = 2.0
    wall_collision: str = 'all'
    seed: int = 0
    restitution: float = 0.8
    friction: float = 0.7
    restitution_velocity_threshold: float = 0.08
    contact_processing_threshold: float = 1e-6
    solver_iterations: int = 50
    physics_rate_hz: float = 1000.0
    gravity: Union[bool, Sequence[float]] = DEFAULT_GRAVITY
    gui: bool = False
    torque_limit: Optional[Sequence[float]] = None
    max_command_ratio: float = 10.0
    impact_duration: float = 0.005
    impact_window_steps: int = 1
    link_mass_scale: float = 1.0

    def gravity_vector(self) -> Tuple[float, float, float]:
        """``gravity`` as a 3-vector [m/s²]."""
        if self.gravity is True:
            return DEFAULT_GRAVITY
        if self.gravity is False:
            return (0.0, 0.0, 0.0)
        return vector3('gravity', self.gravity, error=ConfigurationError)

    def validate(self) -> None:
        """Raise :class:`ConfigurationError` naming the first invalid field."""
        def positive(name: str) -> None:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigurationError(f'{name} must be a finite number > 0, got {value!r}')

        for name in ('tip_radius', 'tip_mass', 'physics_rate_hz', 'max_command_ratio',
                     'impact_duration', 'wall_size', 'link_mass_scale'):
            positive(name)
        if self.engine not in ENGINES:
            raise ConfigurationError(f'engine must be one of {ENGINES}, got {self.engine!r}')
        if self.gui and self.engine != 'pybullet':
            raise ConfigurationError(f"gui is pybullet's only, not {self.engine}'s")
        if self.tip not in TIP_SHAPES:
            raise ConfigurationError(f'tip must be one of {TIP_SHAPES}, got {self.tip!r}')
        if self.wall_collision not in WALL_COLLISION_MODES:
            raise ConfigurationError(f'wall_collision must be one of {WALL_COLLISION_MODES}, '
                                     f'got {self.wall_collision!r}')
        if len(self.palm_size) != 3 or min(self.palm_size) <= 0:
            raise ConfigurationError(f'palm_size needs 3 positive values, got {self.palm_size}')
        self.gravity_vector()
        if self.tool_axis is not None:
            vector3('tool_axis', self.tool_axis, nonzero=True, error=ConfigurationError)
        vector3('wall_normal', self.wall_normal, nonzero=True, error=ConfigurationError)
        lo, hi = self.wall_distance_min, self.wall_distance_max
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo <= hi):
            raise ConfigurationError(
                f'need 0 <= wall_distance_min <= wall_distance_max, got [{lo}, {hi}]')
        if self.wall_distance is not None and not (math.isfinite(self.wall_distance)
                                                   and self.wall_distance >= 0):
            raise ConfigurationError(
                f'wall_distance must be >= 0 m (or None for random), got {self.wall_distance}')
        if not 0.0 <= self.restitution <= 1.0:
            raise ConfigurationError(f'restitution must be in [0, 1], got {self.restitution}')
        if not (math.isfinite(self.friction) and 0.0 <= self.friction <= 10.0):
            raise ConfigurationError(f'friction must be in [0, 10], got {self.friction}')
        if not (math.isfinite(self.restitution_velocity_threshold)
                and self.restitution_velocity_threshold >= 0):
            raise ConfigurationError('restitution_velocity_threshold must be >= 0 m/s, got '
                                     f'{self.restitution_velocity_threshold}')
        if not (math.isfinite(self.contact_processing_threshold)
                and self.contact_processing_threshold >= 0):
            raise ConfigurationError('contact_processing_threshold must be >= 0 m, got '
                                     f'{self.contact_processing_threshold}')
        if int(self.solver_iterations) < 1:
            raise ConfigurationError(
                f'solver_iterations must be >= 1, got {self.solver_iterations}')
        if int(self.impact_window_steps) < 1:
            raise ConfigurationError(
                f'impact_window_steps must be >= 1, got {self.impact_window_steps}')
        check_uncertainty(self)
