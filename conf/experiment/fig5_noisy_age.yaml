# @package _global_
# Figure 5 (paper section VI.C, "when age estimates are noisy"): LAA trained with the true
# age, controls over the network, tested with the true age AND the noisy age
# Delta x U(0, 2) + N(0, (0.1 Delta)^2) (the `noisy_age` key; only the estimators read it).
# Every estimator is built once per age key: LAA, the TVKF / UKF holding the last control
# (kalman_held / ukf_held), the hold floor and, for the vehicle, the noise-control KF.
# q = 0.3, p in {0.01, 0.1, 0.297}; one run per (system, p), as a multirun:
#
#   python scripts/run.py -m +experiment=fig5_noisy_age                 # 2 systems x 3 p
#   python scripts/make_figures.py 'multirun/*/*' --out figures/
#
# The with-age runs of +experiment=fig4_age_vs_noage at q = 0.3 are the same runs (same
# config): make_figures draws Figure 5 from either. Without -m: one run at p = 0.1.
defaults:
  - /baselines: network_control  # eval.baselines (conf/baselines)
  - override /network: fixed
age:
  known_control: false
estimator:
  use_age: true
  age_key: age            # trained with the true age; the noisy age is a test-time input
network:
  p: 0.1
  q: 0.3
eval:
  age_keys: [age, noisy_age]
hydra:
  sweeper:
    params:
      system: linear_vehicle,cartpole
      network.p: 0.01,0.1,0.297
