# Controls of the user's: every action held at `value`.
_target_: _systems_user.ConstantPolicy
value: 0.5
