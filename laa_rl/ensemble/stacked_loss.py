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
from laa_rl.losses import LossReduction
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
    reduction = stacked_reduction(stacked.template, train)

    def loss(laa: LAA, fields: dict) -> torch.Tensor:
        prev = fields["prev"]
        if laa.carry_lstm_state:
            h, c = fields["h"], fields["c"]
        else:
            h = c = prev.new_zeros(*prev.shape[:-1], laa.hidden_size)
        age = fields.get("age") if laa.use_age else None
        est, _, _ = laa.step(prev, fields["y_tilde"], age, h, c)
        return reduction((est - fields["target"]).pow(2), fields.get("loss_age"))

    return lambda batch: stacked.batched(loss, batch.to_dict())


def stacked_reduction(laa: LAA, train: TrainSettings) -> LossReduction:
    """:func:`laa_rl.losses.make_loss_reduction` per model: ``(squared_error [K, B, C],
    loss_age [K, B, 1]) -> [K]``, ``laa`` read inside :meth:`StackedLAA.batched` (its
    ``delta_scale`` ``[K, 1, C]``, its hold-error curves stacked)."""
    if train.loss_weighting == "hold":
        return _hold_reduction(laa, train.loss_hold_power)
    if train.loss_weighting == "age_power":
        age_scale, power = train.loss_age_scale, train.loss_age_power

        def reduction(sq, age):
            weight = (1.0 + _need(age) / age_scale).pow(-power)
            return (sq.sum(-1, keepdim=True) * weight).sum((-2, -1)) / weight.sum((-2, -1))
    else:

        def reduction(sq, age):
            return sq.sum(-1).mean(-1)

    if train.loss_units == "measurement":
        return reduction
    return lambda sq, age: reduction(sq, age) / laa.delta_scale.pow(2).mean((-2, -1))


def _hold_reduction(laa: LAA, power: float | None) -> LossReduction:
    """The age-balanced loss per model (``train.loss_hold_power``: in (0, 1] or None)."""
    if power is None or power == 1:
        return lambda sq, age: (sq / laa.hold_error_at(_need(age)).pow(2)).sum(-1).mean(-1)

    def reduction(sq: torch.Tensor, age: torch.Tensor | None) -> torch.Tensor:
        hold_mse = laa.hold_error_at(_need(age)).pow(2)
        units = laa.delta_scale.pow(2).mean(-1, keepdim=True).pow(1.0 - power)
        return (sq / (hold_mse.pow(power) * units)).sum(-1).mean(-1)

    return reduction


def _need(loss_age: torch.Tensor | None) -> torch.Tensor:
    if loss_age is None:
        raise KeyError("an age-weighted loss needs 'loss_age' in the batch (see experiences())")
    return loss_age
