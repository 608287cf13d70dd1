# The paper's raw input/output form (no scaling, absolute estimate).
defaults:
  - laa
  - _self_
parameterisation: raw
increment_scale: constant  # the age-scaled increment needs the relative form
