# Network model (network/model=lcfs_preemptive): the newest packet replaces the one in service.
_target_: laa_rl.network.LCFSPreemptive
loss: null
gilbert_elliott: null
service_trace: null
dt: ${system.env.dt}
