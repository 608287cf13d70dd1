"""Dynamic systems of the paper as batched pure-torch TorchRL envs.

* :class:`LinearVehicleEnv`: the vehicle of eq. 7 (state ``(p_x, p_y, v_x, v_y)``,
  action the acceleration), measurement ``(p, v, u(t-1))``.
* :class:`CartpoleEnv`: gym's cartpole with the paper's parameters (eq. 8), action
  ``Categorical(2)`` -> force ``-+F``, measurement ``(theta, theta_dot, x_dot, F(t-1))``.

Their parameters, with every default, are one frozen dataclass each
(:class:`CartpoleParams`, :class:`LinearVehicleParams`, in :mod:`laa_rl.systems.params`),
shared by the env, its model functions and the filters. The model functions the filters
use live beside the envs: :func:`laa_rl.systems.linear_vehicle.transition_matrices`,
:func:`laa_rl.systems.linear_vehicle.process_noise_cov`,
:func:`laa_rl.systems.cartpole.cartpole_step`.

Any other TorchRL env is a system too (docs/systems.md): :class:`ObservedSystemEnv` gives it
the measurement ``y(t) = [observation(t), u(t-1)]``, and
:func:`laa_rl.systems.gym.gym_system` makes a gymnasium id one (``conf/system/gym.yaml``).
A config's system mapping becomes one in :mod:`laa_rl.systems.config` (``make_system``).
"""

from laa_rl.systems.cartpole import CartpoleEnv, cartpole_step
from laa_rl.systems.linear_vehicle import (
    LinearVehicleEnv,
    process_noise_cov,
    transition_matrices,
)
from laa_rl.systems.observed import ObservationMeasurement, ObservedSystemEnv
from laa_rl.systems.params import CartpoleParams, LinearVehicleParams

__all__ = [
    "CartpoleEnv",
    "CartpoleParams",
    "LinearVehicleEnv",
    "LinearVehicleParams",
    "ObservationMeasurement",
    "ObservedSystemEnv",
    "cartpole_step",
    "process_noise_cov",
    "transition_matrices",
]
