# A variant of the LAA of the user's (a subclass taking one more setting), on the LAA's own
# settings (conf/estimator/laa.yaml), with a smaller cell.
defaults:
  - laa
  - _self_
_target_: _systems_user.TaggedLAA
hidden_size: 16
tag: from-tests
