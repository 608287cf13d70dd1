"""Shared plumbing of the batched pure-torch system envs (private).

Both systems are *stateful* TorchRL envs: the physical state ``x(t)`` and the last applied
control ``u(t-1)`` live in buffers of the env (shape ``[*batch_size, ...]``), so a partial
reset changes only the envs it names even when the reset tensordict carries nothing but
``"_reset"`` (as ``EnvBase.step_and_maybe_reset`` sends it). ``reset(td, set_state=True)``
puts the state found in ``td["state"]`` into the env instead of drawing a fresh one.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from laa_rl import keys


def _check_batch_size(batch_size: Sequence[int] | int | torch.Size) -> torch.Size:
    if isinstance(batch_size, int):
        batch_size = (batch_size,)
    batch_size = torch.Size(batch_size)
    if any(int(s) < 1 for s in batch_size):
        raise ValueError(f"batch_size entries must be integers >= 1, got {tuple(batch_size)}")
    return batch_size


def _check_dtype(dtype: torch.dtype) -> torch.dtype:
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise ValueError(f"dtype must be a floating torch.dtype (e.g. torch.float32), got {dtype}")
    return dtype


class BatchedSystemEnv(EnvBase):
    """Base class: batch size, device, dtype, seeding, done specs and reset masks.

    Subclasses build their specs in ``_make_specs`` and keep their state in buffers.
    """

    batch_locked = True
    # TorchRL's one way for an env to say that its _reset honours the state passed in the
    # reset tensordict (reset(td, set_state=True)): a class attribute its subclasses set
    # (EnvBase documents it so; TorchRL's PendulumEnv and mujoco envs do the same); no
    # public argument or setter exists in TorchRL 0.15
    _supports_set_state = True

    def __init__(
        self,
        batch_size: Sequence[int] | int | torch.Size = (),
        *,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
        seed: int | None = None,
    ) -> None:
        batch_size = _check_batch_size(batch_size)
        device = torch.device("cpu") if device is None else torch.device(device)
        super().__init__(device=device, batch_size=batch_size)
        self.dtype = _check_dtype(dtype)
        self.rng: torch.Generator | None = None
        self.full_done_spec = Composite(
            done=Categorical(2, shape=(*batch_size, 1), dtype=torch.bool, device=device),
            terminated=Categorical(2, shape=(*batch_size, 1), dtype=torch.bool, device=device),
            shape=batch_size,
            device=device,
        )
        self.reward_spec = Unbounded(shape=(*batch_size, 1), dtype=dtype, device=device)
        if seed is None:
            seed = int(torch.empty((), dtype=torch.int64).random_().item())
        self.set_seed(seed)

    # --- seeding ----------------------------------------------------------------------
    def _set_seed(self, seed: int | None) -> None:
        """One ``torch.Generator`` per env instance drives its resets and process noise."""
        if seed is None:
            seed = int(torch.empty((), dtype=torch.int64).random_().item())
        rng = torch.Generator(device=self.device)
        rng.manual_seed(int(seed))
        self.rng = rng

    # --- helpers for subclasses ------------------------------------------------------
    def _reset_mask(self, tensordict: TensorDictBase | None) -> torch.Tensor | None:
        """The ``"_reset"`` entry reshaped to ``batch_size`` (``None``: reset all envs)."""
        if tensordict is None:
            return None
        reset = tensordict.get("_reset", None)
        if reset is None:
            return None
        return reset.reshape(self.batch_size)

    def _step_mask(self, tensordict: TensorDictBase) -> torch.Tensor | None:
        """The ``"_step"`` entry (partial steps) reshaped to ``batch_size``, if any."""
        partial = tensordict.get("_step", None)
        return None if partial is None else partial.reshape(self.batch_size)

    def _given_state(self, tensordict: TensorDictBase | None, kwargs: dict) -> torch.Tensor | None:
        """The state to reset to under ``reset(td, set_state=True)``, else ``None``."""
        if not kwargs.get("set_state") or tensordict is None:
            return None
        state = tensordict.get(keys.STATE, None)
        if state is None:
            raise ValueError(
                f"reset(set_state=True) needs a {keys.STATE!r} entry in the tensordict"
            )
        return state.to(device=self.device, dtype=self.dtype).reshape(*self.batch_size, -1)

    def _output(
        self, state: torch.Tensor, measurement: torch.Tensor, *, reward: bool = True
    ) -> TensorDict:
        """The tensordict ``_step`` (``reward=True``) or ``_reset`` returns: observations,
        zero reward, done and terminated ``False``."""
        batch = self.batch_size
        false = torch.zeros((*batch, 1), dtype=torch.bool, device=self.device)
        out = {
            keys.MEASUREMENT: measurement,
            keys.STATE: state,
            "done": false,
            "terminated": false.clone(),
        }
        if reward:
            out["reward"] = torch.zeros((*batch, 1), dtype=self.dtype, device=self.device)
        return TensorDict(out, batch_size=batch)
