# @package _global_
# Learning curve: the quick preset's settings (replay ratio, lr schedule planned over the whole
# run) at 32x its gradient updates (512k; the paper's Algorithm 1 takes ~8M), with the weights
# kept at 1x, 2x, ..., 32x the quick budget. scripts/learning_curve.py scores every snapshot
# on held-out episodes and plots RMSE against updates.
#   python scripts/run.py +experiment=learning_curve                     # varying network
#   python scripts/run.py +experiment=learning_curve network=fixed       # p = 0.1, q = 0.3
#   python scripts/learning_curve.py <run dir> --out <dir>
train:
  episodes: 16384          # 128 rounds of 128 episodes x 1000 slots: 16M frames, 512k updates
  buffer_size: 2000000     # the paper's replay memory (the oldest frames are evicted)
  save_buffer: false       # a resumed run restarts its buffer empty (checkpoints stay small)
  checkpoint_every: 4
  snapshot_updates: [16000, 32000, 64000, 128000, 256000, 512000]
  progress: false
