# laa-rl: train LAA by Algorithm 1 and evaluate it against baselines.
#   python scripts/run.py                          # quick preset: linear vehicle, p=0.1, q=0.3
#   python scripts/run.py +experiment=ablation_noage
#   python scripts/run.py -m network.p=0.01,0.1,0.297            # a sweep (multirun)
#   python scripts/run.py -m +experiment=fixed +pq='glob(*)'     # the paper's (p, q) grid
#   python scripts/run.py -m ... hydra/launcher=local            # in parallel on this machine
#   python scripts/run.py -m ... hydra/launcher=slurm            # on a Slurm cluster (submitit)
defaults:
  - policy: random    # the controls (conf/policy/): random, checkpoint, or your _target_
  - network: fixed
  - age: default
  - estimator: laa
  - train: quick
  - eval: quick
  # after estimator, train and eval: a system file may tune their keys for its plant (a
  # `# @package _global_` file, as conf/system/pendulum.yaml; docs/systems.md), over any
  # preset (train=medium system=pendulum keeps them); a command-line key still wins
  - system: linear_vehicle
  - _self_

seed: 0
device: cpu
# Rerunning a run directory resumes its checkpoint; a rerun whose model-defining settings
# (system, policy, network, age, estimator, train, seed) differ from the checkpoint's is
# refused, naming them. true: go on training the stored model under the new settings (metrics.json
# lists the changes). See docs/runs.md.
allow_config_change: false
# A run that blows up ends as failed, saying why (docs/runs.md); null turns a test off.
divergence:
  loss_factor: 1.0e4  # training stops at a mini-batch loss above this x the first update's
  rmse_factor: 10.0   # the run fails if the LAA's RMSE is above this x hold's (same episodes)
# torch intra-op threads (why 1: docs/training.md, "Threads"); null keeps torch's default.
num_threads: 1

logger:
  backend: csv        # csv | tensorboard | wandb | none (torchrl.record.loggers)
  project: laa-rl     # wandb project

hydra:
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    # flat_dirname (laa_rl.runs.sweep) turns the "/" of a group override (network/model=...)
    # into ".", so each job gets one directory, not nested ones
    subdir: ${hydra.job.num}_${flat_dirname:${hydra.job.override_dirname}}
  job:
    chdir: false
  # .hydra/ is written by the job (laa_rl.storage.rundir.record_config) once it owns the run
  # directory, so a refused run does not overwrite the record of the run that owns it.
  output_subdir: null
  callbacks:
    output_dir_check:  # an empty or read-only run directory is refused before Hydra makes it
      _target_: laa_rl.runs.validate.OutputDirCheck
    sweep_report:  # each job's outcome; a summary of the failures when a multirun ends
      _target_: laa_rl.runs.sweep.SweepReport
