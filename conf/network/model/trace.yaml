# Network model (network/model=trace): replay of a recorded per-packet log (CSV sent_at, received_at in s).
_target_: laa_rl.network.PacketTrace
path: examples/traces/link.csv  # relative to the working directory (the repo root)
dt: ${system.env.dt}   # s, the slot the trace is quantised to
loss: null
gilbert_elliott: null
