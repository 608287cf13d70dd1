# Network model (network/model=replace): Geo/Geo/1/2*, one waiting place the newest arrival takes.
_target_: laa_rl.network.Replace
loss: null
gilbert_elliott: null
service_trace: null
dt: ${system.env.dt}
