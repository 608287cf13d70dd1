# @package _global_
# No-Age ablation (paper section VI.B): LAA without Delta(t) at its input (10 -> 4, 7 -> 3).
estimator:
  use_age: false
