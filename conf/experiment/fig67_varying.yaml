# @package _global_
# Figures 6 and 7 (paper section VI.D), the time-varying half: ONE LAA per system trained on
# the time-varying network (per episode q ~ logU(0.01, 1), p ~ logU(0.001, q)), controls over
# the network, then evaluated (no retraining) on every fixed test setting of Figs 6 and 7:
# q = 0.3 (p in {0.01, 0.1, 0.297}), q = 0.5 (p in {0.01, 0.3, 0.499}) and q = 0.007 with
# very small p (p in {0.0007, 0.0035, 0.0069}: p/q = 0.1, 0.5, 0.99; the paper gives q = 0.007
# and plots p = 0.0007 but not its other p, so these are our choice). q = 0.007 lies outside
# the training range of q: a test of generalisation, as in the paper.
# The fixed-network models to compare with: +experiment=fig6_fixed and +experiment=fig7_fixed.
#
#   python scripts/run.py -m +experiment=fig67_varying                  # 2 runs (2 systems)
#   python scripts/run.py +experiment=fig67_varying system=cartpole     # one system
#   python scripts/make_figures.py 'multirun/*/*' --out figures/
#
# At q = 0.007 the mean age is ~500-10000 slots: episodes of 1000 slots (eval=quick) see few
# packets; use eval=reduced (4000 slots) or eval=paper (40000).
defaults:
  - /baselines: network_control  # eval.baselines (conf/baselines)
  - override /network: varying
age:
  known_control: false
estimator:
  use_age: true
eval:
  age_keys: [age]
  networks:
    - {mode: fixed, p: 0.01, q: 0.3}
    - {mode: fixed, p: 0.1, q: 0.3}
    - {mode: fixed, p: 0.297, q: 0.3}
    - {mode: fixed, p: 0.01, q: 0.5}
    - {mode: fixed, p: 0.3, q: 0.5}
    - {mode: fixed, p: 0.499, q: 0.5}
    - {mode: fixed, p: 0.0007, q: 0.007}
    - {mode: fixed, p: 0.0035, q: 0.007}
    - {mode: fixed, p: 0.0069, q: 0.007}
hydra:
  sweeper:
    params:
      system: linear_vehicle,cartpole
