# The root config of `taskforge run` and `taskforge check`.
defaults:
  - task: dxl_reacher
  - agent: pid
  - _self_

clock: sim        # sim: in-process simulators, deterministic; wall: real time, real drivers
steps: 5000       # environment steps (the run ends at the first episode end from here)
seed: 0           # seeds targets, resets, simulators and the agent
progress: true    # show a progress bar
checkpoint_every: 5000   # steps between checkpoints (taken at the next episode end)
keep_checkpoints: 2      # newest checkpoints kept
tensorboard: true        # TensorBoard events under <run dir>/tb
resume: null             # taskforge run resume=<run dir> continues an interrupted run

hydra:
  run:
    dir: runs/${now:%Y-%m-%d_%H-%M-%S}_${hydra:runtime.choices.task}_${hydra:runtime.choices.agent}
  sweep:
    dir: multirun/${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra:job.num}_${hydra:runtime.choices.task}_${hydra:runtime.choices.agent}
  job:
    chdir: false
  callbacks:
    report:  # every multirun ends with <sweep dir>/report (figures and tables)
      _target_: taskforge.report.ReportCallback
