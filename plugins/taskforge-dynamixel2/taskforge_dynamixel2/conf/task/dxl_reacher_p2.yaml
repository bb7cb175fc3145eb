# DXL-Reacher (Mahmood et al., CoRL 2018) on a Protocol 2.0 servo: an MX-64 with the 2.0 firmware
# (or an X-series servo: set task.devices.dxl.model) in current control, moved to a target angle
# drawn each episode. The same observations, reward, target and reset as taskforge's dxl_reacher:
# only the device differs. Shipped by the taskforge-dynamixel2 plugin.
# Real servo: task.devices.dxl.transport=serial:///dev/ttyUSB0
name: DXL-Reacher-P2
description: Reach a random target angle with a Protocol 2.0 Dynamixel (MX-64(2.0)) in current control.
timing:
  action_cycle: 0.040           # s, the agent's step
  episode: 2.0                  # s, 50 steps
  reward_scale: 1.0
  reward_reference_cycle: 0.040 # reward x action_cycle / 0.04
devices:
  dxl:
    type: dxl_x
    transport: sim              # or serial:///dev/ttyUSB0
    id: 1
    model: 311                  # MX-64(2.0): Goal Current 3.36 mA per unit
    baud: 1000000
    rw_cycle: 0.010             # s, one READ (126..146) and one Goal Current WRITE
    command_timeout: 1.0        # s, then zero current
    bus_watchdog_ms: 100        # the servo zeroes its goal if the bus is silent this long
    limits:
      current_ma: 100
      angle_deg: [-150, 0]
      temperature_c: 60
      push_back_ma: 50
    sim:
      position_deg: -75
actions:
  - {device: dxl, command: goal_current_ma, range: [-100, 100]}
targets:
  goal: {type: uniform_angle, low_deg: -150, high_deg: 0}
observations:
  - {type: joint_position, device: dxl}
  - {type: joint_velocity, device: dxl}
  - {type: target, name: goal}
  - {type: previous_action}
rewards:
  distance: {type: abs_distance, weight: -1.0, device: dxl, target: goal}
terminations:
  - {type: time_limit}
  - {type: device_limit, device: dxl, field: temperature_c, above: 60}
reset:
  - {type: wait_cool, device: dxl, below_c: 50}
  # the true centre of [-150, 0]
  - {type: move_to, device: dxl, position_deg: -75, gain: 2000, damping: 150, max_command: 100,
     tolerance_rad: 0.017, timeout_s: 5}
