"""The network layer: batched network models (queues, losses, delays, traces), their age.

Pure torch; nothing here imports TorchRL (the TorchRL transforms live in
:mod:`laa_rl.transforms`). :mod:`laa_rl.network.models` holds the models a
``NetworkTransform`` takes; :func:`average_age` the closed forms and
:func:`chain_average_age` the exact chain of the finite-buffer disciplines.
"""

from laa_rl.network.chain import chain_average_age
from laa_rl.network.models import (
    FCFS,
    MODELS,
    Blocking,
    FixedDelay,
    LCFSPreemptive,
    NetworkModel,
    PacketTrace,
    RandomDelay,
    Replace,
)
from laa_rl.network.queue import Delivery, FCFSQueue
from laa_rl.network.theory import DISCIPLINES, average_age

__all__ = [
    "DISCIPLINES",
    "FCFS",
    "MODELS",
    "Blocking",
    "Delivery",
    "FCFSQueue",
    "FixedDelay",
    "LCFSPreemptive",
    "NetworkModel",
    "PacketTrace",
    "RandomDelay",
    "Replace",
    "average_age",
    "chain_average_age",
]
