# @package _global_
# A fresh random search: 30 configurations drawn (seeded by agent.search_seed) from the study's
# ranges, mapped to the task (gamma and lambda from N, the 100,000-weight cap), then the report:
#   taskforge run -m +experiment=random_search agent=trpo task=ur_reacher_2 agent.search_seed=1
steps: 50000
progress: false
agent:
  search_seed: 0
hydra:
  sweep:
    dir: multirun/random_search_${hydra:runtime.choices.task}_${hydra:runtime.choices.agent}_${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra:job.num}_draw-${agent.search_draw}
  sweeper:
    params:
      agent.search_draw: range(0,30)
