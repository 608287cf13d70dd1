# LAA (paper section IV): LSTM(64) -> FC1(64, ReLU) -> FC2(target_dim).
# A _target_ like every part a user may swap (a variant: a subclass of the LAA), completed by
# laa-rl with the dims, the system's angle and invariant components and the replay's
# carry_lstm_state (laa_rl.factories.make_laa).
_target_: laa_rl.estimators.LAA
_partial_: true
name: laa
hidden_size: 64
use_age: true            # false: the paper's No-Age ablation
age_key: age             # age | noisy_age (the age the LAA reads while training)
# relative (default): increments over the last received measurement, scaled inputs;
# raw: the paper's raw form I(t) = [y^(t-1), y~(t), Delta(t)] -> y^(t).
parameterisation: relative
age_transform: scale     # scale (Delta / age_scale) | log1p | none
age_scale: 100.0         # slots, for age_transform=scale
feature_scale: null      # per measurement component; null: RMS on the warm-up rollout
delta_scale: null        # per target component; null: std of y - y~ on the warm-up rollout
# what one unit of FC2's output is worth: constant (delta_scale) | age (the hold estimator's
# error at the current state-group age, fitted on the warm-up; needs use_age)
increment_scale: constant
