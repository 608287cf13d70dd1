# @package eval.baselines
# The baselines with known controls (Fig. 3): the hold floor, the optimal TVKF / the UKF that
# know every past control and, for the vehicle, the noise-control KF.
# Names in laa_rl.baselines.BASELINES. Used by the experiments as
#   defaults: [/baselines: known_control]
linear_vehicle: [hold, kalman_noise, kalman_known]
cartpole: [hold, ukf_known]
