# DXL-Tracker (Mahmood et al., CoRL 2018): follow a target that starts uniformly in +-60 deg and
# moves at constant speed to reach 0 deg at the end of the episode. See shared/reference/tasks.md.
# Real servo: task.devices.dxl.transport=serial:///dev/ttyUSB0
name: DXL-Tracker
description: Track a moving target angle with an MX-64AT in current control.
timing:
  action_cycle: 0.040
  episode: 4.0                  # s, 100 steps
  reward_scale: 1.0
  reward_reference_cycle: 0.040
devices:
  dxl:
    type: dxl_mx64
    transport: sim
    id: 1
    baud: 1000000
    rw_cycle: 0.010
    command_timeout: 1.0
    limits:
      current_ma: 50
      angle_deg: [-90, 90]      # the +-60 deg range of the target with a margin
      temperature_c: 60
      push_back_ma: 50
    sim:
      position_deg: 0
actions:
  - {device: dxl, command: goal_current_ma, range: [-50, 50]}
targets:
  goal: {type: moving_angle, low_deg: -60, high_deg: 60, end_deg: 0}
observations:
  - {type: joint_position, device: dxl}
  - {type: joint_velocity, device: dxl}
  - {type: target, name: goal}
  - {type: target, name: goal, delay_s: 0.05}
  - {type: previous_action}
rewards:
  distance: {type: abs_distance, weight: -1.0, device: dxl, target: goal}
terminations:
  - {type: time_limit}
  - {type: device_limit, device: dxl, field: temperature_c, above: 60}
reset:
  - {type: wait_cool, device: dxl, below_c: 50}
  - {type: move_to, device: dxl, position_deg: 0, gain: 2000, damping: 150, max_command: 50,
     tolerance_rad: 0.017, timeout_s: 5}
