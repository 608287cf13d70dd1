# Reduced budget for the paper's experiments: the paper's 200 episodes, 4000 slots each
# (1/10 of the paper's 40000). Measured (2-core CPU, 1 thread): linear vehicle, LAA + hold +
# 3 KFs ~25 s per network setting and age key; cartpole UKF at p = 0.297, q = 0.3 ~4 min.
defaults:
  - quick
  - _self_
num_episodes: 200
episode_len: 4000
