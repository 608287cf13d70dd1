# Medium preset: 8x the quick budget (4096 episodes x 1000 slots, 4M frames, ~128k updates).
# Used to check whether a gap seen at the quick budget closes with more training
# (outputs/reference/README.md).
defaults:
  - quick
  - _self_
episodes: 4096
buffer_size: 2000000  # the paper's replay memory (4M frames: the oldest are evicted)
