# The paper's evaluation: 200 episodes x 40000 slots.
# Measured (2-core CPU, 1 thread): linear vehicle, LAA + hold + 3 KFs: ~4 min per network
# setting and age key; cartpole with the UKF at p = 0.297, q = 0.3: an hour or more
# (sequential catch-up over ~230-slot ages). eval=reduced is 1/10 of the slots.
defaults:
  - quick
  - _self_
num_episodes: 200
episode_len: 40000
