# The paper's evaluation: 200 episodes x 40000 slots.
# Wall time and memory of a pass: benchmarks/README.md (python benchmarks/bench.py eval).
# eval=reduced is 1/10 of the slots.
defaults:
  - quick
  - _self_
num_episodes: 200
episode_len: 40000
