# Age layer. known_control: the estimator also sees the current control, age 0.
known_control: false
# noisy_age: per_packet (one delay error drawn per received packet) or per_slot (redrawn each slot)
noisy_age_model: per_packet
