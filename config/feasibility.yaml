# Sec. VI-A, Figs. 3-6: hit a wall of unknown position as fast as possible along its normal.
# The generic QP (10) and the impact-aware QP (23) get the same tasks and parameters; only
# `formulation` differs (impact_qp experiment --mode sets it). The controller stays unaware of
# the impact (no contact tasks), as in the paper.
impact_qp_controller:
  ros__parameters:
    robot: ur5
    control_rate_hz: 200.0
    task_set: feasibility
    formulation: impact-aware
    approach_tasks: [orientation, plane, max_normal_velocity, posture]
    wall_normal: [-1.0, 0.0, 0.0]
    restitution_max: 0.8
    # The uncertainty the controller is robust to (core/robust.py, docs/departures.md): the
    # default set of config/uncertainty.yaml. robust: false is the paper's nominal form.
    robust: true
    uncertainty_restitution_max: 0.9     # c in [0.7, 0.9]
    uncertainty_inertia: 0.17            # masses +-5 %, inertias and CoM +-10 %: up to 1.17 x
    uncertainty_delay_steps: 1           # a command may act 0 or 1 control period late
    uncertainty_force_noise_std: 0.5     # force noise std up to 0.5 N per axis
    uncertainty_force_bias: 2.0          # force bias N(0, 0.5 N): 4 sigma
    impact_duration_s: 0.005
    friction_mu: 0.7
    impulsive_torque_max: [200.0]
    w_normal_velocity: 100.0
sim_bridge:
  ros__parameters:
    robot: ur5
    control_rate_hz: 200.0
    physics_rate_hz: 1000.0
    wall_normal: [-1.0, 0.0, 0.0]
    wall_distance_min: 0.08
    wall_distance_max: 0.25
    restitution: 0.8
    friction: 0.7
    impact_duration: 0.005
