"""Model-free floors: hold the last received measurement, or dead-reckon from it.

Any estimator worth its model must beat these. Neither keeps recurrent state: the age layer
already holds y~(t) and its age, so both are pure functions of the slot's inputs (they still
expose an empty :meth:`make_tensordict_primer` for a uniform interface), and their
whole-sequence path is one vectorised expression. Estimates are float64.
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict.utils import NestedKey

from laa_rl import keys
from laa_rl.estimators.base import EstimatorBase, StepInputs

State = dict[str, torch.Tensor]


class HoldEstimator(EstimatorBase):
    """y^(t) = state part of y~(t): the last received measurement, held.

    Args:
        target_dim: size of the estimate (4 for the linear vehicle, 3 for the cartpole).
        measurement_dim: size of y, checked when given (6 / 4).
        age_key: read only to keep the interface uniform (``"age"``, ``"noisy_age"`` or any
            age key).
        out_key: key of the estimate.
        **keys_and_mode: ``measurement_key``, ``received_key``, ``is_init_key``,
            ``default_recurrent_mode`` (see :class:`~laa_rl.estimators.base.EstimatorBase`).
    """

    def __init__(
        self,
        target_dim: int = 4,
        measurement_dim: int | None = None,
        *,
        age_key: NestedKey = keys.AGE,
        out_key: NestedKey = keys.ESTIMATE,
        **keys_and_mode: Any,
    ) -> None:
        if target_dim < 1:
            raise ValueError(f"target_dim={target_dim} must be >= 1")
        super().__init__(measurement_dim, target_dim, age_key, out_key, **keys_and_mode)

    fast_sequence = True

    def _step(self, inputs: StepInputs, state: State) -> tuple[torch.Tensor, State, State]:
        return inputs.measurement[:, : self.target_dim], {}, {}

    def _filter_sequence(self, inputs: StepInputs) -> torch.Tensor:
        return inputs.measurement[..., : self.target_dim]


class DeadReckoningEstimator(EstimatorBase):
    """Linear vehicle: position + velocity * age * dt, velocity held.

    With y~ = [px, py, vx, vy, ux, uy] of age Delta (state group, in slots),
    ``y^ = [px + vx Delta dt, py + vy Delta dt, vx, vy]``. A noisy age is used as given
    (clamped at 0), so age errors turn into position errors.

    Args:
        dt: slot length in seconds (0.1 for the paper's vehicle).
        age_key: ``"age"``, ``"noisy_age"`` or any age key.
        out_key: key of the estimate.
        **keys_and_mode: ``measurement_key``, ``received_key``, ``is_init_key``,
            ``default_recurrent_mode`` (see :class:`~laa_rl.estimators.base.EstimatorBase`).
    """

    def __init__(
        self,
        dt: float = 0.1,
        *,
        age_key: NestedKey = keys.AGE,
        out_key: NestedKey = keys.ESTIMATE,
        **keys_and_mode: Any,
    ) -> None:
        if not dt > 0:
            raise ValueError(f"dt={dt} must be > 0 (seconds)")
        super().__init__(6, 4, age_key, out_key, **keys_and_mode)
        self.dt = float(dt)

    fast_sequence = True

    def _step(self, inputs: StepInputs, state: State) -> tuple[torch.Tensor, State, State]:
        return self._filter_sequence(inputs), {}, {}

    def _filter_sequence(self, inputs: StepInputs) -> torch.Tensor:
        y = inputs.measurement  # [N, 6] or [N, T, 6]: pure in the slot's inputs
        elapsed_s = inputs.age[..., :1].clamp_min(0) * self.dt
        pos = y[..., 0:2] + y[..., 2:4] * elapsed_s
        return torch.cat([pos, y[..., 2:4]], dim=-1)
