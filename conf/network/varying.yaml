# Time-varying network: per episode q ~ logU(q_range), p ~ logU(p_low, q).
mode: varying
q_range: [0.01, 1.0]
p_low: 0.001
