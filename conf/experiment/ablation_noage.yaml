# @package _global_
# No-Age ablation (paper section VI.B): LAA without Delta(t) at its input (10 -> 4, 7 -> 3).
estimator:
  use_age: false
  increment_scale: constant  # the age-scaled increment reads the age
