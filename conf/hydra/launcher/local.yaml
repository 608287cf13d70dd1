# @package hydra.launcher
# Parallel jobs on this machine: hydra/launcher=local. hydra-joblib-launcher's settings, each
# job in a process of its own, so a killed job (kill -9, the out-of-memory killer) fails
# alone and the others finish (laa_rl.runs.sweep.ProcessPerJobLauncher; the plugin's own
# hydra/launcher=joblib loses every unfinished job when one of its workers is killed).
defaults:
  - joblib
_target_: hydra_plugins.laa_rl_launcher.ProcessJoblibLauncher
n_jobs: 2
