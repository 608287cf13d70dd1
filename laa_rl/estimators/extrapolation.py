"""Dead reckoning for any system: extrapolate the last two fresh packets' rate of change.

:class:`~laa_rl.estimators.DeadReckoningEstimator` dead-reckons the paper's vehicle from its
measured velocities. A system brought by ``_target_`` has no such pairing of a position
with its velocity, so its model-free floor beside hold is a finite difference: with the
two freshest received state parts ``y_a`` (stamp ``s_a``) and ``y_b`` (stamp ``s_b > s_a``)
and the current age ``Delta`` of ``y_b``,

    y^(t) = y_b + r Delta,        r = (y_b - y_a) / (s_b - s_a)   (per slot),

the stamps inferred from the ages (``s = t - Delta``). At a reset there is one packet and
``r = 0`` (hold); a packet whose inferred stamp is not later than the previous one's (a
noisy age) sets ``r = 0`` too. Angle components take the wrapped difference and their
estimate is wrapped to ``[-pi, pi)``. ``max_age`` caps the extrapolated age (an estimate
from a rate measured long ago then stops growing).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from tensordict.utils import NestedKey

from laa_rl import keys
from laa_rl.estimators.base import EstimatorBase, StepInputs, where_rows
from laa_rl.estimators.laa_scaling import wrap_angle

State = dict[str, torch.Tensor]


class ExtrapolationEstimator(EstimatorBase):
    """y^(t) = y~(t) + r Delta(t): the last two fresh packets' rate, extrapolated over the age.

    Args:
        target_dim: size of the estimate (the state part of y).
        measurement_dim: size of y, checked when given.
        angle_components: indices (into the state part) of angles in radians: their
            difference and estimate are wrapped to ``[-pi, pi)``.
        max_age: the largest age (slots) the rate is extrapolated over; ``None``: no cap.
        age_key: the age key (``"age"``, ``"noisy_age"`` or any); a noisy age places the
            packets at the stamps it implies, as a clock with that error would.
        out_key: key of the estimate; the state is ``f"{out_key}_last"``,
            ``f"{out_key}_last_age"`` and ``f"{out_key}_rate"``.
        **keys_and_mode: ``measurement_key``, ``received_key``, ``is_init_key``,
            ``default_recurrent_mode`` (see :class:`~laa_rl.estimators.base.EstimatorBase`).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> est = ExtrapolationEstimator(target_dim=1)
        >>> def slot(y, age, received, is_init):
        ...     return TensorDict(
        ...         received_measurement=torch.tensor([[y, 0.0]]),
        ...         age=torch.tensor([[age, age]]),
        ...         received=torch.tensor([[received]]),
        ...         is_init=torch.tensor([[is_init]]),
        ...         batch_size=[1],
        ...     )
        >>> td = est(slot(1.0, 0.0, False, True))  # slot 0, the reset: y(0) = 1, held
        >>> td = est(slot(3.0, 0.0, True, False).update(td["next"]))  # y(1) = 3 comes at once
        >>> td = est(slot(3.0, 1.0, False, False).update(td["next"]))  # slot 2: age 1
        >>> td["estimate"]  # 3 + (3 - 1) per slot x 1 slot
        tensor([[5.]], dtype=torch.float64)
    """

    def __init__(
        self,
        target_dim: int,
        measurement_dim: int | None = None,
        *,
        angle_components: Sequence[int] = (),
        max_age: float | None = None,
        age_key: NestedKey = keys.AGE,
        out_key: NestedKey = keys.ESTIMATE,
        **keys_and_mode: Any,
    ) -> None:
        if int(target_dim) < 1:
            raise ValueError(f"target_dim={target_dim} must be >= 1")
        bad = [i for i in angle_components if not 0 <= int(i) < int(target_dim)]
        if bad:
            raise ValueError(
                f"angle_components={list(angle_components)}: {bad} outside [0, {target_dim})"
            )
        if max_age is not None and not max_age >= 0:
            raise ValueError(f"max_age={max_age} must be >= 0 (slots) or None")
        self.state_specs = {
            "last": ((int(target_dim),), torch.float64),
            "last_age": ((1,), torch.float64),
            "rate": ((int(target_dim),), torch.float64),
        }
        super().__init__(measurement_dim, target_dim, age_key, out_key, **keys_and_mode)
        mask = torch.zeros(int(target_dim), dtype=torch.bool)
        mask[list(map(int, angle_components))] = True
        self.register_buffer("angle_mask", mask, persistent=False)
        self.max_age = None if max_age is None else float(max_age)

    fast_sequence = True

    def _difference(self, new: torch.Tensor, old: torch.Tensor) -> torch.Tensor:
        diff = new - old
        return torch.where(self.angle_mask, wrap_angle(diff), diff)

    def _extrapolate(self, y: torch.Tensor, rate: torch.Tensor, age: torch.Tensor) -> torch.Tensor:
        lag = age.clamp_min(0) if self.max_age is None else age.clamp(0, self.max_age)
        estimate = y + rate * lag
        return torch.where(self.angle_mask, wrap_angle(estimate), estimate)

    def _rate(
        self,
        y_new: torch.Tensor,
        age_new: torch.Tensor,
        y_old: torch.Tensor,
        age_old_now: torch.Tensor,
    ) -> torch.Tensor:
        """Rate per slot between a packet of age ``age_new`` and one of age ``age_old_now``
        (both now); 0 where the newer is not later (``gap <= 0``)."""
        gap = age_old_now - age_new
        rate = self._difference(y_new, y_old) / gap.clamp_min(1e-12)
        return torch.where(gap > 0, rate, torch.zeros_like(rate))

    def _step(self, inputs: StepInputs, state: State) -> tuple[torch.Tensor, State, State]:
        y = inputs.measurement[:, : self.target_dim]
        age = inputs.age[:, :1]
        new_rate = self._rate(y, age, state["last"], state["last_age"] + 1)
        rate = where_rows(inputs.received, new_rate, state["rate"])
        rate = where_rows(inputs.is_init, torch.zeros_like(rate), rate)  # a reset: hold
        # the held packet's age counted from its own slot (a per-slot noisy age is redrawn
        # every slot; the rate needs the stamps the packets had when they came)
        event = inputs.received | inputs.is_init
        last_age = where_rows(event, age, state["last_age"] + 1)
        next_state = {"last": y.clone(), "last_age": last_age, "rate": rate}
        return self._extrapolate(y, rate, age), next_state, {}

    def _filter_sequence(self, inputs: StepInputs) -> torch.Tensor:
        """The same estimates, batched: each slot's last event (a fresh packet or a reset)
        and the event before it are found by a running maximum of event indices."""
        y = inputs.measurement[..., : self.target_dim]  # [N, T, D]
        age = inputs.age[..., :1]  # [N, T, 1]
        n, t_len = inputs.is_init.shape
        event = inputs.received | inputs.is_init
        slots = torch.arange(t_len, device=y.device).expand(n, t_len)
        last = torch.where(event, slots, torch.full_like(slots, -1)).cummax(dim=1).values
        before = torch.cat([last.new_full((n, 1), -1), last[:, :-1]], dim=1)
        prev = before.gather(1, last).clamp_min(0)  # the event before each slot's last one

        def at(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
            return x.gather(1, idx.unsqueeze(-1).expand(-1, -1, x.shape[-1]))

        y_last, age_last = at(y, last), at(age, last)
        y_prev, age_prev = at(y, prev), at(age, prev)
        # the older packet's age at the newer one's slot: its age then plus the slots between
        age_prev_then = age_prev + (last - prev).unsqueeze(-1).to(age.dtype)
        rate = self._rate(y_last, age_last, y_prev, age_prev_then)
        reset = inputs.is_init.gather(1, last).unsqueeze(-1)
        rate = torch.where(reset, torch.zeros_like(rate), rate)
        return self._extrapolate(y, rate, age)
