defaults:
  - quick
  - _self_
num_episodes: 8
episode_len: 100
