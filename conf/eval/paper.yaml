# The paper's evaluation: 200 episodes x 40000 slots.
# Measured (2-core CPU, 1 thread, benchmarks/bench.py eval, one setting, true age): linear
# vehicle, LAA + hold + 3 KFs: 1.84 min; cartpole, LAA + hold + 2 UKFs at p = 0.1, q = 0.3:
# 2.68 min, at p = 0.297: 6.28 min (3.69 with the held UKF only). Memory ~0.9 GB.
# eval=reduced is 1/10 of the slots.
defaults:
  - quick
  - _self_
num_episodes: 200
episode_len: 40000
