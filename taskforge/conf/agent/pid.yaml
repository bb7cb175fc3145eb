# PID on the Dynamixel tasks' joint (gains in mA per radian, mA per rad/s).
type: pid
kp: 3000.0
ki: 0.0
kd: 150.0
position: dxl.position_rad
velocity: dxl.velocity_rad_s
target: goal
