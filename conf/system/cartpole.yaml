# The paper's cartpole (gym dynamics, l = 1 m, m_c = 5 kg, m_p = 1 kg). `env` goes to CartpoleEnv.
_target_: laa_rl.systems.CartpoleEnv   # called with batch_size, seed, device, dtype + env
name: cartpole
env:
  dt: 0.01           # s
  force_mag: 10.0    # N, force +-F with equal probability
  half_length: 1.0   # m
  mass_cart: 5.0     # kg
  mass_pole: 1.0     # kg
  gravity: 9.8       # m/s^2
  vel_limit: 10.0    # m/s, cart speed
  integrator: euler
components: [theta, theta_dot, x_dot]   # rad (unwrapped), rad/s, m/s
angle_components: [0]
invariant_components: []
baselines: [hold, ukf_held]         # compared in the eval (laa_rl.baselines.BASELINES)
baselines_known_control: [hold, ukf_known]  # ... with age.known_control=true
# slots: the shortest training episode (train.episode_len_min's default). The explicit Euler
# integration adds energy, so the pole spins up over an episode and a test's late slots reach
# states a shorter episode never shows (the measurement: docs/training.md, "Training episodes
# as long as the test's").
min_train_episode_len: 4000
