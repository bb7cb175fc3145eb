# @package _global_
# The study's random search, its own 30 configurations of one algorithm on one task (one network
# initialization each), then the report:
#   taskforge run -m +experiment=paper_search agent=ppo task=dxl_reacher hydra/launcher=joblib
# agent: ppo, trpo, ddpg or soft_q; a cluster: hydra/launcher=submitit_slurm (see README).
steps: 50000
progress: false
hydra:
  sweep:
    dir: multirun/paper_search_${hydra:runtime.choices.task}_${hydra:runtime.choices.agent}_${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra:job.num}_paper-${agent.paper_config}
  sweeper:
    params:
      agent.paper_config: range(0,30)
