# The paper's evaluation: 200 episodes x 40000 slots.
defaults:
  - quick
  - _self_
num_episodes: 200
episode_len: 40000
