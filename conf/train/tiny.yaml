# Smoke-test budget (tests, CI).
defaults:
  - quick
  - _self_
num_envs: 8
episodes: 16
episode_len: 100
chunk_len: 25
updates_per_step: 1.0
buffer_size: 10000
scaling_warmup: 50
progress: false
episode_len_mean_ages: null  # smoke budget: the episodes as configured
episode_len_min: null
