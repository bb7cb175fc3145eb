# Soft Q-learning (Haarnoja et al. 2017): soft Q-function and an amortized-SVGD sampling network
# (taskforge/agents/soft_q.py). The study's hyper-parameters (batch_size, step_size, epochs,
# reward_scale, hidden_layers, hidden_size, gamma / c_gamma / u_gamma) are left unset: they come
# from paper_config (one of the study's 30, 0-29) or search_draw if given, else the defaults
# (batch 128, step 3e-4, 1 epoch, reward_scale 10, 2 x 128, gamma 0.99); any set here wins.
# The algorithm's own settings default to the authors' code: value_n_particles 16,
# kernel_n_particles 16, kernel_update_ratio 0.5, td_target_update_interval 1; plus
# buffer_size 1e6 and learning_starts 1000 (uniform random actions until then).
type: soft_q
