# Network model (network/model=fixed_delay): every packet arrives `delay` slots after it was generated.
_target_: laa_rl.network.FixedDelay
delay: 1           # slots, or [low, high]: uniform per env and episode
loss: null
gilbert_elliott: null
