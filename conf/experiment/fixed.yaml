# @package _global_
# Fixed network (paper section VI.B/C): train at one (p, q), test with the true and the noisy
# age. The paper's six settings: python scripts/run.py -m +experiment=fixed +pq='glob(*)'
defaults:
  - override /network: fixed
eval:
  age_keys: [age, noisy_age]
