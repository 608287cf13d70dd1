"""TorchRL transforms that put a network between a system and its estimator.

* :class:`NetworkTransform`: the measurement goes through a FCFS Geo/Geo/1 queue
  (:mod:`laa_rl.network`); writes what is delivered in each slot.
* :class:`AgeTransform`: the freshest received measurement ``y~(t)`` and its (true and
  noisy) age per group.

Both take their keys as arguments, so they wrap any TorchRL env, e.g.
``GymEnv("Pendulum-v1")`` with ``in_keys=["observation"]``.
"""

from laa_rl.transforms.age import AgeTransform
from laa_rl.transforms.network import NetworkTransform

__all__ = ["AgeTransform", "NetworkTransform"]
