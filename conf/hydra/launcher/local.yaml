# @package hydra.launcher
# Parallel jobs on this machine (hydra-joblib-launcher): hydra/launcher=local
# (`hydra/launcher=joblib` works too, with the plugin's defaults).
defaults:
  - joblib
n_jobs: 2
backend: loky
