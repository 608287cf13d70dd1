"""laa-rl: learning to estimate a dynamic system from measurements received over a network.

Layers (imports point one way, see DESIGN.md)::

    laa_rl.network     batched FCFS Geo/Geo/1 queue and its closed-form mean age (pure torch)
    laa_rl.transforms  NetworkTransform, AgeTransform (TorchRL transforms over the network)
    laa_rl.systems     LinearVehicleEnv, CartpoleEnv (batched pure-torch TorchRL EnvBase)
    laa_rl.envs        make_env: system + network + age from a config
    laa_rl.estimators  LAA, KalmanFilterEstimator, UKFEstimator, HoldEstimator, ...
    laa_rl.train       the paper's Algorithm 1
    laa_rl.evaluate    episodes -> RMSE -> metrics.json
    laa_rl.plots       the paper's figures
"""

__version__ = "0.1.0"
