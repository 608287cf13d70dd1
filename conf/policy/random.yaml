# The paper's exogenous driver: controls drawn uniformly from the system's action spec.
# laa-rl passes action_spec (and env, where the signature names it) to the _target_.
_target_: torchrl.envs.utils.RandomPolicy
