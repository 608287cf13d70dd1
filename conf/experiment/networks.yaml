# @package _global_
# LAA vs the KF and hold on each network model (docs/networks.md) at the paper's (p, q) =
# (0.1, 0.3) and (0.3, 0.5) loads, one run (train + evaluate) per (model, load):
#
#   python scripts/run.py -m +experiment=networks                   # 3 disciplines x 2 loads
#   python scripts/run.py +experiment=networks network/model=trace  # the shipped trace (p, q unused)
#
# The FCFS queue at both loads is the default network (conf/experiment/fixed.yaml's runs).
defaults:
  - override /network: fixed
eval:
  age_keys: [age]
hydra:
  sweeper:
    params:
      network/model: lcfs_preemptive,blocking,replace
      +pq: q03_p01,q05_p03
