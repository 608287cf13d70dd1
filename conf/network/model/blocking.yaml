# Network model (network/model=blocking): Geo/Geo/1/1, an arrival finding the server busy is dropped.
_target_: laa_rl.network.Blocking
loss: null
gilbert_elliott: null
service_trace: null
dt: ${system.env.dt}
