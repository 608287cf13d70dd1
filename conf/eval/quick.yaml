# Evaluation: `num_episodes` episodes of `episode_len` slots, all estimators side by side.
num_episodes: 32
episode_len: 1000
seed_offset: 1000        # eval env seed = seed + seed_offset (held-out episodes)
baselines: null          # names in laa_rl.evaluate.BASELINES; null: system.baselines
age_keys: [age]          # evaluate with the true age and/or noisy_age
networks: null           # list of network configs to test on; null: the training network
checkpoint: null         # with train.enabled=false: evaluate this checkpoint
