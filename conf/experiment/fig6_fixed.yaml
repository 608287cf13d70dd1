# @package _global_
# Figure 6 (paper section VI.D), the fixed-network half: one LAA per fixed setting, trained
# and tested on that setting (with age, controls over the network), to compare with the one
# time-varying model of +experiment=fig67_varying at the same test settings: q = 0.3
# (p in {0.01, 0.1, 0.297}) and q = 0.5 (p in {0.01, 0.3, 0.499}). Same baselines as Fig. 4.
#
#   python scripts/run.py -m +experiment=fig6_fixed                     # 2 systems x 6 settings
#   python scripts/run.py -m +experiment=fig67_varying                  # the varying models
#   python scripts/make_figures.py 'multirun/*/*' --out figures/
#
# These runs are the with-age runs of +experiment=fig4_age_vs_noage (same config): either
# serves. Without -m: one run at p = 0.1, q = 0.3.
defaults:
  - /pq: q03_p01          # the swept setting (conf/pq, package network)
  - /baselines: network_control  # eval.baselines (conf/baselines)
  - override /network: fixed
age:
  known_control: false
estimator:
  use_age: true
eval:
  age_keys: [age]
hydra:
  sweeper:
    params:
      system: linear_vehicle,cartpole
      pq: glob(*)
