# @package eval.baselines
# The baselines when the controls come over the network (Figs. 4-7): the hold floor, the
# filters that hold the last received control (the paper's TVKF / UKF) and, for the vehicle,
# the KF that treats the unknown controls as noise (the best linear estimator there).
# Names in laa_rl.baselines.BASELINES. Used by the experiments as
#   defaults: [/baselines: network_control]
linear_vehicle: [hold, kalman_noise, kalman_held]
cartpole: [hold, ukf_held]
