# Evaluation: `num_episodes` episodes of `episode_len` slots, all estimators side by side in
# one batched pass per network setting, one instance of each per age key.
# Presets: quick (32 x 1000, this file), tiny (tests), reduced (200 x 4000), paper (200 x 40000).
num_episodes: 32
episode_len: 1000
seed_offset: 1000        # eval env seed = seed + seed_offset (held-out episodes)
# names in laa_rl.baselines.BASELINES: a list, or {system name: list}; null: system.baselines
# (system.baselines_known_control with age.known_control=true)
baselines: null
age_keys: [age]          # evaluate with the true age and/or noisy_age (each estimator per key)
noisy_age_model: null    # per_packet | per_slot: how noisy_age is drawn; null: as trained (age.noisy_age_model)
networks: null           # list of network configs to test on; null: the training network
checkpoint: null         # with train.enabled=false: evaluate this checkpoint (+experiment=evaluate)
