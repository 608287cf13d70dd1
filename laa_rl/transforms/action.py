"""``ActionNetworkTransform``: the policy's action reaches the actuator over a network.

The controller-to-actuator channel (sim2real actuation delay, as a superset of TorchRL's
``ActionDelay``): in every ``env.step`` the policy's action ``u(t)`` is a packet sent into a
network model (:mod:`laa_rl.network.models`; stamp ``t + 1`` in the network's slot
count, as a measurement of that slot), and the base env applies the freshest action
delivered so far, or ``default_action`` before the first delivery (it counts as sent at the
reset, stamp 0). An older action delivered after a fresher one changes nothing. The
action's age, ``slot - stamp`` (0: the action sent in this step), is written as
``action_age`` in the step's output.

Where the state lives: as in :class:`~laa_rl.transforms.NetworkTransform`, the network and
the held action are module state (``clone()``, ``state_dict()``), partial resets restart
only the reset envs, and ``seed=None`` re-seeds the network from torch's global RNG at every
full reset. Both channels on one env: ``Compose(NetworkTransform(...), AgeTransform(...),
ActionNetworkTransform(...))``.
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Composite
from torchrl.envs.transforms import Transform

from laa_rl import keys
from laa_rl.checks import check_seed
from laa_rl.network.models import SIMULATORS, LCFSPreemptive, NetworkModel
from laa_rl.transforms._common import INT64_MAX, read, reset_mask, single_reset_key, write

__all__ = ["ActionNetworkTransform"]


class ActionNetworkTransform(Transform):
    """Sends the policy's action through a network; the env applies the freshest delivered.

    Args:
        p: probability per step that the action is sent (default 1: every action).
        q: the network's service probability per slot.
        action_key: the action the policy writes and the base env reads (``"action"``).

    Keyword Args:
        model: the network model; default :class:`~laa_rl.network.LCFSPreemptive` (only
            the newest action waits: an actuator has no use for a stale one).
        mode, q_range, p_low: the rates' mode, as in ``NetworkTransform``.
        default_action: what is applied before the first delivery (a number or a tensor
            broadcast to the action's shape; default 0).
        seed: the network's seed (``None``: from torch's global RNG at every full reset).
        action_age_key: the output key of the applied action's age (int64 ``[*B, 1]``).
        reset_key: the partial-reset key; defaults to the parent env's only reset key.
    """

    invertible = False

    def __init__(
        self,
        p: float = 1.0,
        q: float = 0.5,
        action_key: NestedKey = keys.ACTION,
        *,
        model: NetworkModel | None = None,
        mode: str = "fixed",
        q_range: tuple[float, float] = (1e-2, 1.0),
        p_low: float = 1e-3,
        default_action: float | torch.Tensor = 0.0,
        seed: int | None = None,
        action_age_key: NestedKey = keys.ACTION_AGE,
        reset_key: NestedKey | None = None,
    ) -> None:
        model = LCFSPreemptive() if model is None else model
        if not isinstance(model, NetworkModel):
            raise ValueError(f"model must be a laa_rl.network NetworkModel, got {model!r}")
        check_seed(seed)
        super().__init__(
            in_keys=[],
            out_keys=[action_age_key],
            in_keys_inv=[action_key],
            out_keys_inv=[action_key],
        )
        self.model, self.action_key, self.action_age_key = model, action_key, action_age_key
        self.rates = {"p": p, "q": q, "mode": mode, "q_range": q_range, "p_low": p_low}
        model.build(1, (), rates=self.rates, seed=0)  # refuses bad rates now
        self.default_action = torch.as_tensor(default_action)
        self._seed, self._reset_key = seed, reset_key
        self.network = None
        self._held: torch.Tensor | None = None  # [N, *A], the action being applied
        self._held_stamp: torch.Tensor | None = None  # [N], its stamp
        self._age: torch.Tensor | None = None

    @property
    def reset_key(self) -> NestedKey:
        return single_reset_key(self, self._reset_key)

    def set_seed(self, seed: int | None) -> None:
        """Seed the network (now if built); ``None``: from torch's global RNG at resets."""
        check_seed(seed)
        self._seed = seed
        if self.network is not None:
            self.network.manual_seed(seed)

    def generators(self) -> dict[str, torch.Generator]:
        """The transform's random stream by name (for checkpoints: :mod:`laa_rl.rng`):
        ``"network"`` once the first reset has built the network, else none."""
        return {} if self.network is None else {"network": self.network.generator}

    # ----------------------------------------------------------------- module state
    def get_extra_state(self) -> dict[str, Any]:
        network = self.network  # (a submodule: its own state is saved with it)
        return {
            "seed": self._seed,
            "simulator": None if network is None else type(network).__name__,
            "settings": None if network is None else network.settings,
            "held": (self._held, self._held_stamp, self._age),
        }

    def set_extra_state(self, state: dict[str, Any]) -> None:
        # loaded before the submodule: build the saved simulator, whose own state loads next
        if "network" in state:
            raise ValueError(
                "this ActionNetworkTransform state was saved by an older laa-rl, which kept "
                "the network's attributes in the transform's extra state; it cannot be loaded"
            )
        self._seed = state["seed"]
        self.network = None
        if state["simulator"] is not None:
            self.network = SIMULATORS[state["simulator"]](**state["settings"], seed=0)
        self._held, self._held_stamp, self._age = state["held"]

    def clone(self) -> ActionNetworkTransform:
        """A copy with no parent and its own network (same packets and generator):
        TorchRL's ``Transform.clone`` shares the submodules, so the network is copied."""
        other = super().clone()
        if self.network is not None:
            other.network = self.network.clone()
        return other

    # -------------------------------------------------------------------- reset/step
    def _action_shape(self) -> tuple[torch.Size, torch.dtype, torch.device]:
        spec = self.parent.full_action_spec[self.action_key]
        batch = self.parent.batch_size
        return spec.shape[len(batch) :], spec.dtype, spec.device

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        batch = tensordict_reset.batch_size
        num_envs = batch.numel()
        shape, dtype, device = self._action_shape()
        mask = reset_mask(tensordict, self.reset_key)
        default = self.default_action.to(dtype=dtype, device=device).expand(num_envs, *shape)
        if self.network is None or self.network.num_envs != num_envs or mask is None:
            self.network = self.model.build(
                num_envs, shape, rates=self.rates, dtype=dtype, device=device, seed=self._seed
            )
            self._held = default.clone()
            self._held_stamp = torch.zeros(num_envs, dtype=torch.int64, device=device)
        else:
            flat = mask.reshape(num_envs).to(device)
            self.network.reset(flat)
            view = flat.view(num_envs, *[1] * len(shape))
            self._held = torch.where(view, default, self._held)
            self._held_stamp = self._held_stamp.masked_fill(flat, 0)
        self._age = self.network.slot - self._held_stamp
        write(tensordict_reset, self.action_age_key, self._age.view(*batch, 1))
        return tensordict_reset

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.network is None:
            raise RuntimeError("ActionNetworkTransform: call env.reset() before env.step()")
        action = tensordict.get(self.action_key)
        num_envs = self.network.num_envs
        payload = action.reshape(num_envs, *self._held.shape[1:])
        delivery = self.network.step(payload, active=read(tensordict, "_step"))
        fresh = delivery.delivered & (delivery.stamp > self._held_stamp)
        view = fresh.view(num_envs, *[1] * (payload.ndim - 1))
        self._held = torch.where(view, delivery.payload.to(payload.dtype), self._held)
        self._held_stamp = torch.where(fresh, delivery.stamp, self._held_stamp)
        self._age = self.network.slot - self._held_stamp
        tensordict.set(self.action_key, self._held.view(action.shape))
        return tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        write(next_tensordict, self.action_age_key, self._age.view(*next_tensordict.batch_size, 1))
        return next_tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        shape = (*observation_spec.shape, 1)
        observation_spec[self.action_age_key] = Bounded(
            0, INT64_MAX, shape=shape, dtype=torch.int64, device=observation_spec.device
        )
        return observation_spec

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise NotImplementedError(
            "ActionNetworkTransform is stateful: it runs inside env.reset / env.step only"
        )
