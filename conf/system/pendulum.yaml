# gymnasium's Pendulum-v1 (dt = 0.05 s, g = 10 m/s^2, m = l = 1, torque in [-2, 2] N m).
# Its observation (cos theta, sin theta, theta_dot) is estimated; y(t) appends the torque
# u(t-1) (docs/systems.md).
_target_: laa_rl.systems.gym.gym_system
env_name: Pendulum-v1
name: pendulum
components: [cos_theta, sin_theta, theta_dot]   # 1, 1, rad/s
units: ["", "", rad/s]
angle_components: []        # theta enters through cos and sin, which need no wrapping
invariant_components: []
baselines: [hold]
baselines_known_control: [hold]
min_train_episode_len: null
slot_seconds: 0.05   # s, Pendulum-v1's dt (the error-by-age tables, the online estimator)
