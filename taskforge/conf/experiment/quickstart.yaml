# @package _global_
# A small complete study on the simulated Dynamixel (no hardware): PPO learns DXL-Reacher for the
# study's 50,000 steps, the scripted PID agent runs beside it, and the report draws the learning
# curve with the PID's level (multirun/quickstart_*/report/curves_DXL-Reacher.png):
#   taskforge run -m +experiment=quickstart
defaults:
  - override /task: dxl_reacher
  - override /hydra/launcher: joblib
steps: 50000
progress: false
hydra:
  launcher:
    n_jobs: 2
  sweep:
    dir: multirun/quickstart_${now:%Y-%m-%d_%H-%M-%S}
  sweeper:
    params:
      agent: ppo,pid
