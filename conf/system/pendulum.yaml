# @package _global_
# gymnasium's Pendulum-v1 (dt = 0.05 s, g = 10 m/s^2, m = l = 1, torque in [-2, 2] N m).
# Its observation (cos theta, sin theta, theta_dot) is estimated; y(t) appends the torque
# u(t-1) (docs/systems.md).
system:
  _target_: laa_rl.systems.gym.gym_system
  env_name: Pendulum-v1
  name: pendulum
  components: [cos_theta, sin_theta, theta_dot]   # 1, 1, rad/s
  units: ["", "", rad/s]
  angle_components: []        # theta enters through cos and sin, which need no wrapping
  invariant_components: []
  # the model its filters are completed with (laa_rl.baselines.make_baseline): gymnasium's step
  # in torch on the observation, the torque held between packets with the variance below
  model:
    transition: {_target_: laa_rl.systems.pendulum.pendulum_step, _partial_: true}
    dt: 0.05                        # s
    process_var: 1.0e-6             # per slot, on (cos, sin, theta_dot)
    control_var: 2.6666666666666665  # (N m)^2: Var(u - u') of two torques U[-2, 2]
    linearize_at: [1.0, 0.0, 0.0]   # b, the torque response, taken at rest (theta = 0)
  # hold, and the UKF of that model with the torque held between packets
  baselines:
    - hold
    - {name: ukf_held, _target_: laa_rl.estimators.UKFEstimator, _partial_: true, control_model: held}
  baselines_known_control:   # ... with age.known_control=true: every torque known
    - hold
    - {name: ukf_known, _target_: laa_rl.estimators.UKFEstimator, _partial_: true, control_model: known}
  min_train_episode_len: null
  slot_seconds: 0.05   # s, Pendulum-v1's dt (the error-by-age tables, the online estimator)

# How the LAA learns on this plant, over every train preset (a command-line key still wins;
# docs/systems.md, "A system's own training settings"). The budget (episodes, slots, envs,
# updates, batch) stays the preset's; what each setting does on the varying network, measured:
# outputs/reference/systems/README.md.
train:
  lr: 3.0e-3            # the quick preset's 1e-3 under-trains the swing in 16k updates
  weight_decay: 0.0     # the coupled L2 of 1e-3 holds the weights back from the fine structure
  loss_weighting: none  # the RMSE scored is the unweighted mean, which this loss is
  max_grad_norm: 1.0    # the squared errors of long outages are heavy-tailed: clip each step
estimator:
  hidden_size: 128
