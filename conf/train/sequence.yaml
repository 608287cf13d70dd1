# Quick preset with sequence replay: slices of 32 slots, 8 of burn-in, state carried at test.
defaults:
  - quick
  - _self_
replay: sequence
replay_state: stored   # slices start from the stored (h, c) (zero: from zeros + burn-in)
updates_per_step: 1.0  # a sequence update costs many transition updates (docs/training.md)
