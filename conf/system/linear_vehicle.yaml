# The paper's vehicle in the plane (eq. 7). `env` goes to LinearVehicleEnv.
_target_: laa_rl.systems.LinearVehicleEnv   # called with batch_size, seed, device, dtype + env
name: linear_vehicle
env:
  dt: 0.1            # s
  noise_var: 0.2     # variance of each component of w, (m or m/s)^2
  accel_max: 3.0     # m/s^2, controls U[-3, 3]^2
  pos_limit: 1000.0  # m
  vel_limit: 10.0    # m/s
components: [p_x, p_y, v_x, v_y]   # the estimated part of y, units m, m, m/s, m/s
angle_components: []               # measurement indices that are angles (wrapped by LAA)
invariant_components: [0, 1]       # positions: fed to LAA only relative to y~ (translation-invariant)
baselines: [hold, kalman_noise]    # compared in the eval (laa_rl.baselines.BASELINES)
baselines_known_control: [hold, kalman_known]  # ... with age.known_control=true
# slots, train.episode_len_min's default; null: none (its state distribution settles within
# the first slots, so longer episodes show it nothing new: docs/training.md, "Training
# episodes as long as the test's")
min_train_episode_len: null
