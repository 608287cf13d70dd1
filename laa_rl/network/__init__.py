"""The network layer: a batched discrete-time FCFS Geo/Geo/1 queue and its mean age.

Pure torch; nothing here imports TorchRL (the TorchRL transforms live in
:mod:`laa_rl.transforms`).
"""

from laa_rl.network.queue import Delivery, FCFSQueue
from laa_rl.network.theory import average_age

__all__ = ["Delivery", "FCFSQueue", "average_age"]
