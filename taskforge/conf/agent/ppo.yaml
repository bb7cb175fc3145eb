# PPO (stable-baselines3) in the study's hyper-parameter names. Leave a value null to take it from
# the chosen configuration (paper_config: 0-29, the study's own; search_draw: k, a fresh draw of
# search_seed), else from the defaults in taskforge/agents/learning.py.
type: ppo
paper_config: null
search_draw: null
batch_size: null       # samples per update (n_steps)
step_size: null        # Adam learning rate
opt_batch_size: null   # minibatch size
hidden_layers: null
hidden_size: null
u_gamma: null          # or gamma / c_gamma: gamma = 1 - 1/(c_gamma N), N from the task
u_lambda: null         # or lam / c_lambda
