# Time-varying network: per episode q ~ logU(q_range), p ~ logU(p_low, q).
defaults:
  # network/model=<name> picks a model of conf/network/model; none: the FCFS queue with
  # an infinite buffer (every model: docs/networks.md)
  - model: null
  - _self_
mode: varying
q_range: [0.01, 1.0]
p_low: 0.001
