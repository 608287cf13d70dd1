"""The K models' transition losses in one call: Algorithm 1's loss of every model on its
own mini-batch, ``[K, B]`` -> ``[K]``, with the stacked network (:meth:`StackedLAA.batched
<laa_rl.ensemble.stacked.StackedLAA.batched>`: one ``baddbmm`` a layer for the K models).

Model k's loss is :func:`laa_rl.losses.transition_loss` with the reduction
:func:`laa_rl.losses.make_loss_reduction` configures (``train.loss_weighting``,
``train.loss_hold_power``, ``train.loss_units``), each mean taken over that model's own
samples: the same function of its parameters and batch as its lone run's loss, to float
rounding (tested against it, with the gradients).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import torch
from tensordict import TensorDictBase

from laa_rl.ensemble.stacked import StackedLAA
from laa_rl.estimators.laa import LAA
from laa_rl.losses import make_loss_reduction, transition_loss
from laa_rl.settings import TrainSettings

#: ``batch [K, B] -> losses [K]``
StackedLoss = Callable[[TensorDictBase], torch.Tensor]


def make_stacked_loss(stacked: StackedLAA, train: TrainSettings | Mapping) -> StackedLoss:
    """The configured transition loss of every model of ``stacked``, ``[K, B] -> [K]``
    (``train.replay=transition``: the replay an ensemble trains, see
    :func:`laa_rl.ensemble.grouping.check_batchable`)."""
    train = TrainSettings.from_config(train)
    if train.replay != "transition":
        raise ValueError(f"an ensemble trains train.replay=transition, not {train.replay!r}")
    reduction = make_loss_reduction(stacked.template, train, per_model=True)

    def loss(laa: LAA, batch: TensorDictBase) -> torch.Tensor:
        return transition_loss(laa, batch, reduction)

    return lambda batch: stacked.batched(loss, batch)
