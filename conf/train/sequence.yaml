# Quick preset with sequence replay: slices of 32 slots, 8 of burn-in, state carried at test.
defaults:
  - quick
  - _self_
replay: sequence
