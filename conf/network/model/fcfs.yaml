# Network model (network/model=fcfs): FCFS, the paper's queue; buffer: null is infinite.
_target_: laa_rl.network.FCFS
buffer: null       # packets held (waiting or in service); null: infinite
drop: arrival      # full buffer: arrival | oldest | newest (see docs/networks.md)
loss: null         # i.i.d. erasure probability of a delivered packet, or [low, high] per episode
gilbert_elliott: null  # {good_to_bad, bad_to_good, loss_good, loss_bad}: bursty loss
service_trace: null    # mahimahi delivery-opportunity trace replacing Bernoulli(q) service
dt: ${system.env.dt}   # s, the slot the trace is quantised to
