"""TorchRL transforms that put a network between a system and its estimator.

* :class:`NetworkTransform`: the measurement goes through a network model (the FCFS
  Geo/Geo/1 queue by default, :mod:`laa_rl.network`); writes what is delivered each slot.
* :class:`AgeTransform`: the freshest received measurement ``y~(t)`` and its (true and
  noisy) age per group.
* :class:`ActionNetworkTransform`: the policy's action goes through a network to the
  actuator, which applies the freshest delivered action.

Both take their keys as arguments, so they wrap any TorchRL env, e.g.
``GymEnv("Pendulum-v1")`` with ``in_keys=["observation"]``.
"""

from laa_rl.transforms.action import ActionNetworkTransform
from laa_rl.transforms.age import AgeTransform
from laa_rl.transforms.network import NetworkTransform

__all__ = ["ActionNetworkTransform", "AgeTransform", "NetworkTransform"]
