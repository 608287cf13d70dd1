# @package _global_
# Figure 7 (paper section VI.D), the fixed-network half at a slow network: q = 0.007 and very
# small p in {0.0007, 0.0035, 0.0069} (p/q = 0.1, 0.5, 0.99; our choice, see fig67_varying).
# One LAA per (system, p), trained and tested there (with age, controls over the network), to
# compare with the time-varying model of +experiment=fig67_varying.
#
#   python scripts/run.py -m +experiment=fig7_fixed                     # 2 systems x 3 p
#   python scripts/make_figures.py 'multirun/*/*' --out figures/
#
# The mean age is ~500-10000 slots here: training episodes of 1000 slots (train=quick) see
# a handful of packets; use longer ones (train.episode_len, train=paper) and eval=reduced.
# Without -m: one run at p = 0.0035.
defaults:
  - /baselines: network_control  # eval.baselines (conf/baselines)
  - override /network: fixed
age:
  known_control: false
estimator:
  use_age: true
network:
  p: 0.0035
  q: 0.007
eval:
  age_keys: [age]
hydra:
  sweeper:
    params:
      system: linear_vehicle,cartpole
      network.p: 0.0007,0.0035,0.0069
