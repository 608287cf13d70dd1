# A system outside the package (examples/custom_system.py), put on Hydra's search path:
#   PYTHONPATH=examples python scripts/run.py --config-dir examples/conf system=damped_oscillator
# Only _target_ is needed; the other keys go to the class, laa-rl's defaults do the rest.
_target_: custom_system.DampedOscillatorEnv
omega: 2.0       # rad/s
zeta: 0.1
dt: 0.05         # s
force_max: 2.0   # m/s^2
