# TRPO (sb3-contrib) in the study's hyper-parameter names. Leave a value null to take it from
# the chosen configuration (paper_config: 0-29, the study's own; search_draw: k, a fresh draw of
# search_seed), else from the defaults in taskforge/agents/learning.py.
type: trpo
paper_config: null
search_draw: null
batch_size: null       # samples per update (n_steps)
delta_kl: null         # the trust region's KL step size
vf_step_size: null     # value function's Adam rate
hidden_layers: null
hidden_size: null
u_gamma: null          # or gamma / c_gamma: gamma = 1 - 1/(c_gamma N), N from the task
u_lambda: null         # or lam / c_lambda
