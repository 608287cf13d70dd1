# The paper's Algorithm 1 exactly: one env, M = 200 episodes x T = 40000 slots, one gradient
# step per slot on a mini-batch of 256, replay memory 2e6, Adam 1e-4, L2 weight decay 1e-3.
# Replay ratio = 1 * 256 / 1 = 256. (~8e6 updates.) Replayed transitions start
# from zero LSTM state (train.replay_state=zero, inherited): Algorithm 1 stores only {I(t), y(t)}.
defaults:
  - quick
  - _self_
num_envs: 1
episodes: 200
episode_len: 40000
chunk_len: 1
updates_per_step: 1.0
batch_size: 256
buffer_size: 2000000
lr: 1.0e-4
lr_schedule: constant
weight_decay: 1.0e-3
learning_starts: 256
checkpoint_every: 1
episode_len_mean_ages: null  # the paper's 40000-slot episodes at every setting
