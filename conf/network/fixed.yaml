# FCFS Geo/Geo/1 network with fixed arrival p and service q (0 < p < q <= 1, or q = 1 with
# any p: every packet delivered in its own slot).
defaults:
  # network/model=<name> picks a model of conf/network/model; none: the FCFS queue with
  # an infinite buffer (every model: docs/networks.md)
  - model: null
  - _self_
mode: fixed
p: 0.1
q: 0.3
