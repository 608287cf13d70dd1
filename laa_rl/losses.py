"""The training losses of Algorithm 1 (:mod:`laa_rl.train`), on replayed experiences.

A replayed batch holds the experiences :func:`laa_rl.train.experiences` stores: ``prev``
(y^(t-1)), ``y_tilde`` (y~(t)), ``age`` (what the LAA reads), ``target`` (y(t), the target
components), ``loss_age`` (the true state-group age, which the age-balanced loss weights by)
and, for stored-state or sequence replay, ``h``, ``c`` and ``is_init``.

* :func:`transition_loss`: one cell step per experience (Algorithm 1);
* :func:`sequence_loss`: slices with burn-in, the estimate fed back inside the slice;
* :func:`make_loss_reduction`: what each squared error counts for (``train.loss_weighting``,
  ``train.loss_units``), see ``docs/training.md`` for the measured choice;
* :func:`make_loss_fn`: the configured one, ``batch -> scalar``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import torch
from tensordict import TensorDictBase

from laa_rl.estimators.laa import LAA
from laa_rl.settings import TrainSettings

#: ``(squared_error [..., C], loss_age [..., 1] or None) -> scalar loss``
LossReduction = Callable[[torch.Tensor, "torch.Tensor | None"], torch.Tensor]


def _age(laa: LAA, batch: TensorDictBase) -> torch.Tensor | None:
    return batch.get("age") if laa.use_age else None


def paper_reduction(squared_error: torch.Tensor, loss_age: torch.Tensor) -> torch.Tensor:
    """Algorithm 1's loss: ``||y(t) - y^(t)||^2`` summed over components, mean over samples."""
    return squared_error.sum(-1).mean()


def transition_loss(
    laa: LAA, batch: TensorDictBase, reduction: LossReduction = paper_reduction
) -> torch.Tensor:
    """Algorithm 1: one cell step per replayed experience from its stored (or zero) state."""
    if laa.carry_lstm_state:
        h, c = batch["h"], batch["c"]
    else:
        h = c = batch["prev"].new_zeros(*batch.batch_size, laa.hidden_size)
    est, _, _ = laa.step(batch["prev"], batch["y_tilde"], _age(laa, batch), h, c)
    return reduction((est - batch["target"]).pow(2), batch.get("loss_age", None))


def sequence_loss(
    laa: LAA,
    batch: TensorDictBase,
    seq_len: int,
    burn_in: int,
    zero_state: bool,
    reduction: LossReduction = paper_reduction,
) -> torch.Tensor:
    """Slices ``[S, seq_len]``: burn-in, then the loss with the estimate fed back."""
    batch = batch.reshape(-1, seq_len)
    prev, h, c = batch["prev"][:, 0], batch["h"][:, 0], batch["c"][:, 0]
    if zero_state:
        h, c = torch.zeros_like(h), torch.zeros_like(c)
    squared_errors = []
    for t in range(seq_len):
        step = batch[:, t]
        if t > 0:  # an episode start inside the slice restarts as online (stored values)
            init = step["is_init"]
            prev = torch.where(init, step["prev"], prev)
            h, c = torch.where(init, step["h"], h), torch.where(init, step["c"], c)
        with torch.set_grad_enabled(t >= burn_in and torch.is_grad_enabled()):
            est, h, c = laa.step(prev, step["y_tilde"], _age(laa, step), h, c)
        if t >= burn_in:
            squared_errors.append((est - step["target"]).pow(2))
        prev = est
    loss_age = batch.get("loss_age", None)
    loss_age = None if loss_age is None else loss_age[:, burn_in:]
    return reduction(torch.stack(squared_errors, 1), loss_age)


def make_loss_reduction(
    laa: LAA, train: TrainSettings | Mapping, *, per_model: bool = False
) -> LossReduction:
    """``(squared_error [..., C], loss_age [..., 1]) -> scalar`` of the configured loss.

    ``train.loss_weighting`` (what each sample counts for):

    * ``"none"``: Algorithm 1's unweighted mean;
    * ``"hold"``: each component's squared error divided by ``sigma_c(Delta)^2``, the hold
      estimator's mean squared error at that sample's state-group age (the LAA's fitted
      curve, :meth:`~laa_rl.estimators.laa.LAA.hold_error_at`): every age counts by how much
      better than holding the estimate is, so the rare long outages, whose errors are
      orders of magnitude larger, no longer drown the frequent fresh slots. The weight
      depends on the input alone, so the minimiser for each input is unchanged.
      ``train.loss_hold_power`` alpha in (0, 1] tempers it: the squared error over
      ``sigma_c(Delta)^(2 alpha) * mean(delta_scale^2)^(1 - alpha)`` (1, or null: the full
      balance; towards 0, the unweighted mean in increment units);
    * ``"age_power"``: a weighted mean with weights ``(1 + Delta / loss_age_scale) **
      -loss_age_power``.

    ``train.loss_units`` applies to ``none`` and ``age_power``: ``"measurement"`` (the
    paper's) keeps the units of ``y``; ``"increment"`` divides by ``mean(delta_scale^2)``, a
    constant (same minimiser). With Adam's coupled L2 weight decay the balance between the
    loss gradient and the decay depends on the units: where the errors are small (cartpole,
    p = 0.3, q = 0.5) the decay wins, every weight goes to 0 and the LAA ends as the hold
    estimator; in increment units (and with ``hold``, which is unitless) the loss gradient
    is O(1) for every system.

    ``train``: the settings (:class:`~laa_rl.settings.TrainSettings`, which check each of
    these), or a ``train`` section they are built from. ``per_model``: the tensors, ``laa``'s
    ``delta_scale`` and hold-error curves included, carry a leading model dim K (the
    stacked LAA of :mod:`laa_rl.ensemble`): each model's loss is reduced over its own
    samples, ``[K]`` out, the same function of model k's batch as its lone loss.
    """
    train = TrainSettings.from_config(train)
    over = _SampleReduce(per_model)
    if train.loss_weighting == "hold":
        return _hold_reduction(laa, train.loss_hold_power, over)
    if train.loss_weighting == "age_power":
        age_scale, power = train.loss_age_scale, train.loss_age_power

        def reduction(sq, age):
            weight = (1.0 + _need(age) / age_scale).pow(-power)
            return over.sum(sq.sum(-1, keepdim=True) * weight) / over.sum(weight)
    else:

        def reduction(sq, age):
            return over.mean(sq.sum(-1))

    if train.loss_units == "measurement":
        return reduction
    return lambda sq, age: reduction(sq, age) / over.mean(laa.delta_scale.pow(2))


class _SampleReduce:
    """Means and sums over the samples: every dim of one model's tensors, or every dim but
    the leading model dim (``per_model``)."""

    def __init__(self, per_model: bool) -> None:
        self.per_model = per_model

    def mean(self, x: torch.Tensor) -> torch.Tensor:
        return x.flatten(1).mean(1) if self.per_model else x.mean()

    def sum(self, x: torch.Tensor) -> torch.Tensor:
        return x.flatten(1).sum(1) if self.per_model else x.sum()

    def like(self, per_model: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """``per_model`` (a scalar, or ``[K]``) shaped to broadcast against ``x``."""
        return per_model.reshape(per_model.shape + (1,) * (x.dim() - per_model.dim()))


def _hold_reduction(laa: LAA, power: float | None, over: _SampleReduce) -> LossReduction:
    """The age-balanced loss, tempered by ``power`` (``train.loss_hold_power``, in (0, 1]
    or None)."""
    if power is None or power == 1:  # the default: no powers in the train step
        return lambda sq, age: over.mean((sq / laa.hold_error_at(_need(age)).pow(2)).sum(-1))

    def reduction(sq: torch.Tensor, age: torch.Tensor | None) -> torch.Tensor:
        hold_mse = laa.hold_error_at(_need(age)).pow(2)
        units = over.like(over.mean(laa.delta_scale.pow(2)), hold_mse)
        return over.mean((sq / (hold_mse.pow(power) * units.pow(1.0 - power))).sum(-1))

    return reduction


def make_loss_fn(laa: LAA, train: TrainSettings | Mapping):
    """The loss of the configured replay mode and weighting, ``batch -> scalar``
    (see :func:`make_loss_reduction`)."""
    train = TrainSettings.from_config(train)
    reduction = make_loss_reduction(laa, train)
    if train.replay == "sequence":
        seq_len, burn_in = train.seq_len, train.burn_in
        zero = train.replay_state == "zero"
        return lambda batch: sequence_loss(laa, batch, seq_len, burn_in, zero, reduction)
    return lambda batch: transition_loss(laa, batch, reduction)


def _need(loss_age: torch.Tensor | None) -> torch.Tensor:
    if loss_age is None:
        raise KeyError("an age-weighted loss needs 'loss_age' in the batch (see experiences())")
    return loss_age
