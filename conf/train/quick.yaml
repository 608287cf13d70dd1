# Quick preset: the default job, sized for a small CPU.
# Replay ratio = updates_per_step * batch_size / num_envs samples drawn per stored experience.
enabled: true
num_envs: 128          # episodes run side by side (one batched env)
episodes: 512          # -> ceil(512 / 128) = 4 rounds, 512k frames
episode_len: 1000      # slots per episode (paper: 40000)
# on a fixed network whose mean age x this exceeds episode_len, episodes become longer and
# fewer, same frames and updates (laa_rl.episodes.episode_plan); null: as configured
episode_len_mean_ages: 8.0
# slots: episodes at least this long, made fewer to keep the frames and updates (the same
# plan); by default the system's own minimum (system.min_train_episode_len: the cartpole's
# 4000); null: none
episode_len_min: ${oc.select:system.min_train_episode_len,null}
chunk_len: 50          # slots collected between update bursts (paper: 1)
updates_per_step: 4.0  # gradient steps per batched slot -> replay ratio 4*256/128 = 8
batch_size: 256
buffer_size: 524288    # holds all 512k frames (no eviction); the paper preset has 2e6
lr: 1.0e-3             # paper: 1e-4 (the quick budget has ~16k updates, not ~8e6)
lr_schedule: cosine    # constant (paper) | cosine (lr -> lr_min over the planned updates)
lr_min: 0.0
weight_decay: 1.0e-3
# the optimizer, completed with the LAA's parameters, lr and weight_decay (Adam's weight
# decay is the paper's coupled L2); e.g. {_target_: torch.optim.AdamW, _partial_: true}
optimizer:
  _target_: torch.optim.Adam
  _partial_: true
# clip the global gradient norm before each step (null: no clipping, Algorithm 1 as written)
max_grad_norm: null
# increment: the squared error divided by the LAA's squared increment scale (a constant), so
# Adam's coupled L2 decay does not outweigh small errors; measurement: the paper's loss in
# y's units (why increment is the default: docs/training.md, "Loss units").
loss_units: increment
# what each replayed sample counts for: none (Algorithm 1) | hold (each squared error over the
# hold estimator's mean squared error at that age: long outages no longer drown fresh slots)
# | age_power (weights (1 + age / loss_age_scale) ** -loss_age_power)
loss_weighting: hold
# the hold weighting's exponent alpha in (0, 1]: each squared error over the hold MSE at its
# age to the power alpha (docs/training.md); null: 1, the full balance
loss_hold_power: null
loss_age_scale: 10.0   # slots, for loss_weighting=age_power
loss_age_power: 3.0
replay: transition     # transition (Algorithm 1) | sequence (slices with burn-in)
# zero: a replayed transition starts its LSTM cell from zeros (a literal Algorithm 1, which
# stores only I(t)) and the test zeroes (h, c) every slot too; stored: R2D2-style (h, c) saved
# with each sample, state carried at test (why zero is the default: docs/training.md).
replay_state: zero
seq_len: 32            # sequence replay: slots per slice ...
burn_in: 8             # ... of which the first burn_in only refresh the state
learning_starts: 256   # experiences in the buffer before the first update
# the warm-up rollout that fits the LAA's scales: its own scaling_envs episodes of
# scaling_warmup slots (random controls), whatever num_envs is, so every preset fits the same
scaling_envs: 256
scaling_warmup: 1000
checkpoint_every: 1    # rounds between checkpoints
save_buffer: true      # put the replay buffer in the checkpoint (exact resume)
resume: auto           # auto | true | false (see laa_rl/train.py)
init_from: null        # a checkpoint to start the weights from
# gradient-step counts after which the weights are also kept in snapshots/ (learning curves;
# each is saved at the end of the round that passes it)
snapshot_updates: []
progress: true         # tqdm bar over frames
