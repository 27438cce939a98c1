# The default uncertainty set of `impact_qp study` (docs/study.md): what the simulator gets
# wrong against the controller's nominal model (UR5 URDF, c̄ = 0.8, μ = 0.7, wall_normal,
# exact sensing, no delay). Each entry: {dist: uniform, low, high} | {dist: normal, mean,
# std[, low, high]} (clipped to [low, high], default the parameter's range) | {dist: fixed,
# value}. The names are bridge parameters (impact_qp params-table --node sim_bridge).
description: default uncertainty set (docs/study.md)
parameters:
  wall_distance: {dist: uniform, low: 0.08, high: 0.25}       # where the wall is [m]
  link_mass_error: {dist: uniform, low: -0.05, high: 0.05}    # link masses +-5 %
  link_inertia_error: {dist: uniform, low: -0.1, high: 0.1}   # link inertias +-10 %
  link_com_error: {dist: uniform, low: -0.1, high: 0.1}       # CoM offsets +-10 %
  restitution: {dist: uniform, low: 0.7, high: 0.9}           # c of the wall (c̄ = 0.8)
  friction: {dist: uniform, low: 0.4, high: 1.0}              # μ of the wall (0.7 nominal)
  wall_tilt_deg: {dist: uniform, low: 0.0, high: 5.0}         # wall normal vs wall_normal
  wall_tilt_azimuth_deg: {dist: uniform, low: -180.0, high: 180.0}
  wrench_noise_std: {dist: uniform, low: 0.0, high: 0.5}      # force sensor white noise [N]
  wrench_bias: {dist: normal, mean: 0.0, std: 0.5}            # force sensor bias [N]
  joint_position_noise_std: {dist: uniform, low: 0.0, high: 0.0005}   # [rad]
  joint_velocity_noise_std: {dist: uniform, low: 0.0, high: 0.005}    # [rad/s]
  control_delay_steps: {dist: uniform, low: 0, high: 1}       # 0 or 1 control period late
