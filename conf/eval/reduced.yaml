# Reduced budget for the paper's experiments: the paper's 200 episodes, 4000 slots each
# (1/10 of the paper's 40000). Measured on a 2-core CPU, one thread: about 1/10 of eval=paper
# (see the README's evaluation section); the UKF at p = 0.297, q = 0.3 dominates.
defaults:
  - quick
  - _self_
num_episodes: 200
episode_len: 4000
