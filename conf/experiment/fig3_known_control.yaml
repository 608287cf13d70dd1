# @package _global_
# Figure 3 (paper section VI.A, "Baselining LAA using the known control setting"):
# LAA trained and tested with known control (the current control reaches the estimator with
# age 0) vs the optimal TVKF (kalman_known, linear vehicle) and the UKF (ukf_known, cartpole)
# that know every past control; also the hold floor and, for the vehicle, the noise-control KF.
# q = 0.3, p in {0.01, 0.1, 0.297}: one run (train + evaluate) per (system, p), as a multirun:
#
#   python scripts/run.py -m +experiment=fig3_known_control              # 2 systems x 3 p
#   python scripts/run.py -m +experiment=fig3_known_control system=cartpole   # one system
#   python scripts/run.py -m +experiment=fig3_known_control train=paper eval=paper  # paper budget
#   python scripts/make_figures.py 'multirun/*/*' --out figures/          # then the figure
#
# Without -m it is one run at p = 0.1 (the sweep below is Hydra's multirun sweep).
# At p = 0.297 the cartpole UKF costs most (its work grows with the ~230-slot age; timings in
# benchmarks/README.md).
defaults:
  - /baselines: known_control  # eval.baselines (conf/baselines)
  - override /network: fixed
age:
  known_control: true
network:
  p: 0.1
  q: 0.3
eval:
  age_keys: [age]
hydra:
  sweeper:
    params:
      system: linear_vehicle,cartpole
      network.p: 0.01,0.1,0.297
