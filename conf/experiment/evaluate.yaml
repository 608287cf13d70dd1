# @package _global_
# Evaluate a trained checkpoint, no training (train.enabled=false):
#
#   python scripts/run.py +experiment=evaluate checkpoint=outputs/RUN/checkpoint.pt
#   python scripts/run.py +experiment=evaluate checkpoint=... eval=paper            # 200 x 40000
#   python scripts/run.py +experiment=evaluate checkpoint=... eval.age_keys=[age,noisy_age]
#   python scripts/run.py +experiment=evaluate checkpoint=... \
#       'eval.networks=[{mode:fixed,p:0.3,q:0.5},{mode:fixed,p:0.0007,q:0.007}]'
#
# The model-defining sections (system, policy, network, age, estimator, train, seed) come
# from the config stored in the checkpoint (laa_rl.evaluate.config_for_checkpoint), so the LAA is
# rebuilt exactly as trained and, by default, tested on its training network with the same
# held-out episodes as its training run; everything under eval (budget, age keys, networks,
# baselines) comes from this command. Results go to this run's metrics.json and
# evaluations/ (run.checkpoint names the checkpoint): a new directory by default, or the
# checkpoint's own run directory (hydra.run.dir=outputs/RUN: the evaluation joins that run's
# record); another run's directory is refused (docs/runs.md).
checkpoint: ???
train:
  enabled: false
eval:
  checkpoint: ${checkpoint}
