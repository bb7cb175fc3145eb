# DDPG (stable-baselines3) with rllab's Ornstein-Uhlenbeck exploration, in the study's names.
# Leave a value null to take it from the chosen configuration (paper_config: 0-29, the study's
# own; search_draw: k, a fresh draw of search_seed), else from taskforge/agents/learning.py.
type: ddpg
paper_config: null
search_draw: null
batch_size: null          # minibatch size
step_size: null           # Adam rate of actor and critic
exploration_sigma: null   # OU noise sigma
reward_scale: null        # rewards are stored x this
hidden_layers: null
hidden_size: null
u_gamma: null             # or gamma / c_gamma: gamma = 1 - 1/(c_gamma N), N from the task
learning_starts: 1000     # uniform random actions before this many steps
