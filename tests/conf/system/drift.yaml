# A system of the user's (tests/_systems_user.py), with a baseline of theirs: nothing under
# laa_rl/ names either. Only _target_ is needed; the other keys say more.
_target_: _systems_user.UnbatchedDrift
step_size: 0.2
baselines:
  - hold
  - {name: twice, _target_: _systems_user.ScaledHold, _partial_: true, gain: 2.0}
