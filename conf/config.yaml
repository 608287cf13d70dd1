# laa-rl: train LAA by Algorithm 1 and evaluate it against baselines.
#   python scripts/run.py                          # quick preset: linear vehicle, p=0.1, q=0.3
#   python scripts/run.py +experiment=ablation_noage
#   python scripts/run.py -m network.p=0.01,0.1,0.297            # a sweep (multirun)
#   python scripts/run.py -m +experiment=fixed +pq='glob(*)'     # the paper's (p, q) grid
#   python scripts/run.py -m ... hydra/launcher=joblib           # in parallel on this machine
#   python scripts/run.py -m ... hydra/launcher=slurm            # on a Slurm cluster (submitit)
defaults:
  - system: linear_vehicle
  - network: fixed
  - age: default
  - estimator: laa
  - train: quick
  - eval: quick
  - _self_

seed: 0
device: cpu
# torch intra-op threads; 1 is fastest for these small batches on a shared CPU (2 threads
# spin against other processes). null keeps torch's default.
num_threads: 1

logger:
  backend: csv        # csv | tensorboard | wandb | none (torchrl.record.loggers)
  project: laa-rl     # wandb project

hydra:
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}_${hydra.job.override_dirname}
  job:
    chdir: false
