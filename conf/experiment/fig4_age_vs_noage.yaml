# @package _global_
# Figure 4 (paper section VI.B, "with and without age inputs"): the controls come over the
# network (age.known_control=false). LAA with age vs LAA without age (the No-Age ablation,
# estimator.use_age=false) vs the TVKF / UKF that hold the last received control
# (kalman_held / ukf_held), the hold floor and, for the vehicle, the noise-control KF.
# Every fixed setting of the paper, q = 0.3 (p in {0.01, 0.1, 0.297}) and q = 0.5
# (p in {0.01, 0.3, 0.499}); one run per (system, setting, use_age), as a multirun:
#
#   python scripts/run.py -m +experiment=fig4_age_vs_noage                # 2 x 6 x 2 = 24 runs
#   python scripts/run.py -m +experiment=fig4_age_vs_noage system=linear_vehicle 'pq=glob(q03*)'
#   python scripts/make_figures.py 'multirun/*/*' --out figures/
#
# Each run is also tested with the noisy age (eval.age_keys), so the with-age runs at q = 0.3
# give Figure 5 too, and the with-age runs are the fixed-network models of Figure 6.
# Without -m: one run at p = 0.1, q = 0.3 with age.
defaults:
  - /pq: q03_p01          # the swept setting (conf/pq, package network)
  - /baselines: network_control  # eval.baselines (conf/baselines)
  - override /network: fixed
age:
  known_control: false
eval:
  age_keys: [age, noisy_age]
hydra:
  sweeper:
    params:
      system: linear_vehicle,cartpole
      pq: glob(*)
      estimator.use_age: true,false
