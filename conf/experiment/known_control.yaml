# @package _global_
# Known control (paper section VI.A): the estimator sees the current control with age 0;
# the baselines are system.baselines_known_control (the TVKF knows every past control).
age:
  known_control: true
