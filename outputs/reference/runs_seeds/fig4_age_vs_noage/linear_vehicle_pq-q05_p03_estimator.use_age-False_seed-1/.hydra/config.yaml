system:
  _target_: laa_rl.systems.LinearVehicleEnv
  name: linear_vehicle
  env:
    dt: 0.1
    noise_var: 0.2
    accel_max: 3.0
    pos_limit: 1000.0
    vel_limit: 10.0
  components:
  - p_x
  - p_y
  - v_x
  - v_y
  angle_components: []
  invariant_components:
  - 0
  - 1
  baselines:
  - hold
  - kalman_noise
  baselines_known_control:
  - hold
  - kalman_known
  min_train_episode_len: null
policy:
  _target_: torchrl.envs.utils.RandomPolicy
network:
  mode: fixed
  p: 0.3
  q: 0.5
age:
  known_control: false
  noisy_age_model: per_packet
estimator:
  _target_: laa_rl.estimators.LAA
  _partial_: true
  name: laa
  hidden_size: 64
  use_age: false
  age_key: age
  parameterisation: relative
  age_transform: scale
  age_scale: 100.0
  feature_scale: null
  delta_scale: null
  increment_scale: constant
train:
  enabled: true
  num_envs: 128
  episodes: 512
  episode_len: 1000
  episode_len_mean_ages: 8.0
  episode_len_min: ${oc.select:system.min_train_episode_len,null}
  chunk_len: 50
  updates_per_step: 4.0
  batch_size: 256
  buffer_size: 524288
  lr: 0.001
  lr_schedule: cosine
  lr_min: 0.0
  weight_decay: 0.001
  optimizer:
    _target_: torch.optim.Adam
    _partial_: true
  max_grad_norm: null
  loss_units: increment
  loss_weighting: hold
  loss_hold_power: null
  loss_age_scale: 10.0
  loss_age_power: 3.0
  replay: transition
  replay_state: zero
  seq_len: 32
  burn_in: 8
  learning_starts: 256
  scaling_envs: 256
  scaling_warmup: 1000
  checkpoint_every: 1
  save_buffer: false
  resume: auto
  init_from: null
  snapshot_updates: []
  progress: false
eval:
  num_episodes: 200
  episode_len: 4000
  seed_offset: 1000
  baselines:
    linear_vehicle:
    - hold
    - kalman_noise
    - kalman_held
    cartpole:
    - hold
    - ukf_held
  age_keys:
  - age
  noisy_age_model: null
  networks: null
  checkpoint: null
seed: 1
device: cpu
allow_config_change: false
divergence:
  loss_factor: 10000.0
  rmse_factor: 10.0
num_threads: 1
logger:
  backend: csv
  project: laa-rl
