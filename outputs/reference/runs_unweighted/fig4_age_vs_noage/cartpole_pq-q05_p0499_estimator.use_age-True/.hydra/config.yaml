system:
  name: cartpole
  env:
    dt: 0.01
    force_mag: 10.0
    half_length: 1.0
    mass_cart: 5.0
    mass_pole: 1.0
    gravity: 9.8
    vel_limit: 10.0
    integrator: euler
  components:
  - theta
  - theta_dot
  - x_dot
  angle_components:
  - 0
  invariant_components: []
  baselines:
  - hold
  - ukf_held
  baselines_known_control:
  - hold
  - ukf_known
  min_train_episode_len: 4000
network:
  mode: fixed
  p: 0.499
  q: 0.5
age:
  known_control: false
  noisy_age_model: per_packet
estimator:
  name: laa
  hidden_size: 64
  use_age: true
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
  max_grad_norm: null
  loss_units: increment
  loss_weighting: none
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
  - noisy_age
  noisy_age_model: null
  networks: null
  checkpoint: null
seed: 0
device: cpu
allow_config_change: false
num_threads: 1
logger:
  backend: csv
  project: laa-rl
