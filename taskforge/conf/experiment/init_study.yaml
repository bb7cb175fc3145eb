# @package _global_
# The study's initialization study: four of the 30 configurations, each with the same five network
# initializations (seeds), then the report (learning curves per configuration):
#   taskforge run -m +experiment=init_study agent=ppo task=dxl_reacher
# Choose the four with e.g. 'hydra.sweeper.params.agent.paper_config=3,11,16,24'.
steps: 50000
progress: false
hydra:
  sweep:
    dir: multirun/init_study_${hydra:runtime.choices.task}_${hydra:runtime.choices.agent}_${now:%Y-%m-%d_%H-%M-%S}
    subdir: ${hydra:job.num}_paper-${agent.paper_config}_seed-${seed}
  sweeper:
    params:
      agent.paper_config: 4,11,16,24
      seed: range(0,5)
