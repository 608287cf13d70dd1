"""laa-rl: learning to estimate a dynamic system from measurements received over a network.

Layers (imports point one way; the picture, the data flow and where each thing lives are in
``docs/architecture.md``)::

    laa_rl.keys, laa_rl.checks, laa_rl.ring_buffer
                       key names + timing contract; argument checks; ring buffers (bottom)
    laa_rl.network     batched FCFS Geo/Geo/1 queue and its closed-form mean age (pure torch)
    laa_rl.transforms  NetworkTransform, AgeTransform (TorchRL transforms over the network)
    laa_rl.systems     LinearVehicleEnv, CartpoleEnv (batched pure-torch TorchRL EnvBase)
    laa_rl.envs        make_env: system + network + age from a config
    laa_rl.estimators  LAA, KalmanFilterEstimator, UKFEstimator, HoldEstimator, ...
                       (the filter equations: laa_rl.estimators.filtering)
    laa_rl.factories   a run's config -> env, LAA, baselines, replay buffer, optimizer
    laa_rl.rng         seeding and the RNG states a checkpoint keeps
    laa_rl.losses      the training losses (transition / sequence, age-balanced weights)
    laa_rl.episodes    the training episodes' plan and the LAA's scale warm-up
    laa_rl.train       the paper's Algorithm 1
    laa_rl.checkpoint  checkpoint files: contents, atomic writes, loading
    laa_rl.scoring     episodes -> RMSE per estimator (no config)
    laa_rl.evaluate    a run's config -> scores on held-out episodes -> metrics.json
    laa_rl.metrics_table  the printed table of a metrics.json
    laa_rl.validate    the whole config checked before any work
    laa_rl.rundir      run directories: lock, rerun checks, config record
    laa_rl.jobs        one job of scripts/run.py (check, own, train, evaluate, write)
    laa_rl.sweep       multirun outcomes and the failures' summary
    laa_rl.report, laa_rl.plots, laa_rl.age_vs_rate
                       the paper's figures and tables
"""

__version__ = "0.1.0"
