# @package hydra.launcher
# Slurm via hydra-submitit-launcher: python scripts/run.py -m ... hydra/launcher=slurm
# Override per cluster, e.g. hydra.launcher.partition=gpu hydra.launcher.timeout_min=2880.
defaults:
  - submitit_slurm
timeout_min: 240
cpus_per_task: 2
gpus_per_node: 0
tasks_per_node: 1
mem_gb: 8
nodes: 1
partition: null
name: laa-${hydra.job.name}
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
