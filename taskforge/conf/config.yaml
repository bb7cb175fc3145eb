# The root config of `taskforge run` and `taskforge check`.
defaults:
  - task: dxl_reacher
  - agent: pid
  - _self_

clock: sim        # sim: in-process simulators, deterministic; wall: real time, real drivers
steps: 5000       # environment steps of the run
seed: 0           # seeds targets, resets, simulators and the agent
progress: true    # show a progress bar

hydra:
  run:
    dir: runs/${now:%Y-%m-%d_%H-%M-%S}_${hydra:runtime.choices.task}_${hydra:runtime.choices.agent}
  sweep:
    dir: multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra:job.num}_${hydra:runtime.choices.task}_${hydra:runtime.choices.agent}
  job:
    chdir: false
