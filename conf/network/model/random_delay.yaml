# Network model (network/model=random_delay): independent per-packet delays (out-of-order deliveries).
_target_: laa_rl.network.RandomDelay
distribution: geometric  # geometric (P(D=k) = (1-q)^k q) | uniform (low..high) | pmf
low: 0                   # slots, the uniform delay's ends
high: 0
pmf: null                # [P(D=0), P(D=1), ...] for distribution=pmf
loss: null
gilbert_elliott: null
