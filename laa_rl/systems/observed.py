"""Any TorchRL env as a laa-rl system: its observation as the state part of y, the previous
action as the control part.

laa-rl's own systems write ``y(t) = [x(t), u(t-1)]`` under ``"measurement"`` themselves. Any
other env (a ``GymEnv``, a user's ``EnvBase``) gets it from :class:`ObservedSystemEnv`:
TorchRL's ``LastAction`` keeps ``u(t-1)`` (zeros at a reset), and
:class:`ObservationMeasurement` concatenates the observation ``x(t)`` and that action, cast
to one float dtype and flattened, as the paper's measurement (Sec. II): the whole
observation is what the estimators estimate (``target_dim``), the action is the control
group the age layer ages separately.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite, Unbounded
from torchrl.envs import Compose, EnvBase, LastAction, Transform, TransformedEnv

from laa_rl import keys

LAST_ACTION = "last_action"


class ObservationMeasurement(Transform):
    """``measurement = cat(observation, last_action)`` along the last dim, in ``dtype``.

    The observation must be a vector ``[*batch, d]``; the last action may be ``[*batch, k]``
    (a continuous or one-hot action) or ``[*batch]`` (a categorical index, one component).

    Args:
        observation_key: the env's observation (``"observation"`` by default).
        action_key: where ``LastAction`` put ``u(t-1)``.
        out_key: the measurement key (``"measurement"``).
        dtype: the measurement's float dtype.
    """

    def __init__(
        self,
        observation_key: NestedKey = "observation",
        action_key: NestedKey = LAST_ACTION,
        out_key: NestedKey = keys.MEASUREMENT,
        *,
        dtype: torch.dtype = torch.float32,
    ) -> None:
        super().__init__(in_keys=[observation_key, action_key], out_keys=[out_key])
        self.dtype = dtype

    def _measurement(self, observation: torch.Tensor, action: torch.Tensor, ndim: int):
        if action.ndim == ndim:  # a categorical index: one component
            action = action.unsqueeze(-1)
        parts = [observation.to(self.dtype), action.to(self.dtype)]
        return torch.cat(parts, dim=-1)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        observation = next_tensordict.get(self.in_keys[0])
        action = next_tensordict.get(self.in_keys[1])
        batch_ndim = len(next_tensordict.batch_size)
        value = self._measurement(observation, action, batch_ndim)
        return next_tensordict.set(self.out_keys[0], value)

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        obs = observation_spec[self.in_keys[0]]
        action = observation_spec[self.in_keys[1]]
        batch = observation_spec.shape
        width = obs.shape[-1] + (1 if action.shape == batch else action.shape[-1])
        observation_spec[self.out_keys[0]] = Unbounded(
            shape=(*batch, width), dtype=self.dtype, device=obs.device
        )
        return observation_spec


class ObservedSystemEnv(TransformedEnv):
    """``env`` with laa-rl's measurement ``y(t) = [observation(t), u(t-1)]``.

    Attributes:
        measurement_dim: size of y.
        target_dim: size of the estimated part (the whole observation).
        observation_key: where the observation is read.

    Args:
        env: a TorchRL env with a vector observation ``[*batch, d]`` under
            ``observation_key`` and one action.
        observation_key: the observation that becomes the state part of y.
        dtype: the measurement's float dtype.
    """

    def __init__(
        self,
        env: EnvBase,
        observation_key: NestedKey = "observation",
        *,
        dtype: torch.dtype = torch.float32,
    ) -> None:
        action_key = env.action_key
        transforms = Compose(
            LastAction(in_keys=[action_key], out_keys=[LAST_ACTION]),
            ObservationMeasurement(observation_key, LAST_ACTION, dtype=dtype),
        )
        super().__init__(env, transforms)
        self.observation_key = observation_key
        width = self.observation_spec[keys.MEASUREMENT].shape[-1]
        self.measurement_dim = int(width)
        self.target_dim = int(env.observation_spec[observation_key].shape[-1])


def vector_shape_problem(shape: Sequence[int], batch: Sequence[int]) -> str | None:
    """Why a spec of ``shape`` is no vector ``[*batch, d]`` (``None`` if it is one)."""
    shape, batch = tuple(shape), tuple(batch)
    if shape[: len(batch)] != batch or len(shape) != len(batch) + 1 or shape[-1] < 1:
        return f"shape {list(shape)} is not a vector [*batch_size, d] with batch_size {list(batch)}"
    return None
