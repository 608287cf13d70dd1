"""A counting env with TorchRL's native auto-reset, for testing the transforms outside the
project's own envs."""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.data import Composite, Unbounded
from torchrl.envs import EnvBase


class AutoResetCounter(EnvBase):
    """Resets itself inside ``step`` when an episode of ``horizon`` slots ends (TorchRL's
    native auto-reset, the next episode's y(0) comes out); ``y = [t]`` (``entries=1``) or
    ``[t, -t]`` (``entries=2``) with ``t`` the slots since the env's reset.
    ``measure_in_step=False``: ``step`` returns no measurement (an env that breaks the
    contract)."""

    batch_locked = True

    def __init__(
        self, horizon: torch.Tensor, entries: int = 1, measure_in_step: bool = True
    ) -> None:
        super().__init__(batch_size=horizon.shape)
        self.entries, self.measure_in_step = entries, measure_in_step
        self._torchrl_native_autoreset = True
        shape = self.batch_size
        self.observation_spec = Composite(measurement=Unbounded((*shape, entries)), shape=shape)
        self.action_spec = Unbounded((*shape, 1))
        self.reward_spec = Unbounded((*shape, 1))
        self.horizon, self.t = horizon, torch.zeros(shape)

    def _measurement(self) -> torch.Tensor:
        return self.t.unsqueeze(-1) if self.entries == 1 else torch.stack([self.t, -self.t], -1)

    def _out(self, done: torch.Tensor) -> TensorDict:
        out = {"measurement": self._measurement(), "done": done.unsqueeze(-1)}
        out["terminated"] = done.unsqueeze(-1).clone()
        out["reward"] = torch.zeros(*self.batch_size, 1)
        return TensorDict(out, batch_size=self.batch_size)

    def _reset(self, tensordict=None, **kwargs) -> TensorDict:
        mask = None if tensordict is None else tensordict.get("_reset", None)
        self.t = (
            torch.zeros(self.batch_size) if mask is None else self.t.masked_fill(mask[..., 0], 0)
        )
        return self._out(torch.zeros(self.batch_size, dtype=torch.bool)).exclude("reward")

    def _step(self, tensordict) -> TensorDict:
        done = self.t + 1 >= self.horizon
        self.t = torch.where(done, 0.0, self.t + 1)
        out = self._out(done)
        return out if self.measure_in_step else out.exclude("measurement")

    def _set_seed(self, seed) -> None:
        pass
