"""Systems a user might bring, defined in tests/ only (laa_rl/ knows none of them)."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from laa_rl.estimators.laa import LAA
from laa_rl.estimators.simple import HoldEstimator


class UnbatchedDrift(EnvBase):
    """An unbatched env (batch ``[]``): x(t + 1) = x(t) + u(t) + noise; laa-rl batches it.

    Takes ``seed`` only through TorchRL's ``set_seed`` (its signature does not name it)."""

    def __init__(self, step_size: float = 1.0, obs_key: str = "observation") -> None:
        super().__init__(batch_size=())
        self.step_size, self.obs_key = step_size, obs_key
        self.observation_spec = Composite({obs_key: Unbounded(shape=(2,))})
        self.action_spec = Bounded(-1.0, 1.0, shape=(2,))
        self.reward_spec = Unbounded(shape=(1,))
        self.x = torch.zeros(2)
        self.rng = torch.Generator()

    def _set_seed(self, seed: int | None) -> None:
        self.rng.manual_seed(int(seed or 0))

    def _out(self) -> TensorDict:
        false = torch.zeros(1, dtype=torch.bool)
        return TensorDict(
            {self.obs_key: self.x.clone(), "done": false, "terminated": false.clone()}, []
        )

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        self.x = torch.randn(2, generator=self.rng)
        return self._out()

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        noise = 0.01 * torch.randn(2, generator=self.rng)
        self.x = self.x + self.step_size * tensordict["action"] + noise
        return self._out().set("reward", torch.zeros(1))


class ImageEnv(UnbatchedDrift):
    """An env whose observation is no vector (``[2, 2]``)."""

    def __init__(self) -> None:
        super().__init__()
        self.observation_spec = Composite(observation=Unbounded(shape=(2, 2)))


class TwoActions(UnbatchedDrift):
    """An env with two actions: laa-rl drives one."""

    def __init__(self) -> None:
        super().__init__()
        self.full_action_spec = Composite(
            a=Bounded(-1.0, 1.0, shape=(1,)), b=Categorical(3, shape=())
        )


def not_an_env(num_envs: int = 1) -> dict:
    """Returns something that is no TorchRL env."""
    return {"num_envs": num_envs}


def wrongly_batched(num_envs: int = 1) -> EnvBase:
    """A batched env of the wrong size."""
    from laa_rl.systems import LinearVehicleEnv

    return LinearVehicleEnv(batch_size=(num_envs + 1,))


class ConstantPolicy:
    """Controls held at ``value`` (a policy of the user's: any callable td -> td)."""

    def __init__(self, action_spec, value: float = 0.5) -> None:
        self.action_spec, self.value = action_spec, float(value)

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = torch.full(self.action_spec.shape, self.value, dtype=self.action_spec.dtype)
        return tensordict.set("action", action)


def out_of_spec_policy(action_spec):
    """A policy whose actions do not fit the spec."""
    return lambda td: td.set("action", torch.zeros(*action_spec.shape, 7))


class ScaledHold(HoldEstimator):
    """A baseline of the user's: the held state part of y~ times ``gain``.

    laa-rl builds it from ``{_target_: _systems_user.ScaledHold, _partial_: true, gain: g}``,
    completing it with ``target_dim``, ``measurement_dim``, ``age_key`` and ``out_key``."""

    def __init__(self, target_dim: int, measurement_dim: int, *, gain: float = 1.0, **keys):
        super().__init__(target_dim, measurement_dim, **keys)
        self.gain = float(gain)

    def _step(self, inputs, state):
        estimate, new_state, next_state = super()._step(inputs, state)
        return self.gain * estimate, new_state, next_state

    def _filter_sequence(self, inputs):
        return self.gain * super()._filter_sequence(inputs)


class TaggedLAA(LAA):
    """A variant of the LAA of the user's: the LAA with one more setting, ``tag``.

    laa-rl builds it from ``conf/estimator``-style YAML (``_target_: _systems_user.TaggedLAA``,
    ``_partial_: true``), completing it with the dims, the system's components and
    ``carry_lstm_state``; ``clone`` (the evaluation's copies) keeps the tag."""

    def __init__(self, measurement_dim: int, target_dim: int, *, tag: str = "", **options):
        super().__init__(measurement_dim, target_dim, **options)
        self.tag = tag
        self.init_kwargs = {**self.init_kwargs, "tag": tag}


def not_an_laa(**options) -> torch.nn.Module:
    """An estimator factory that builds no LAA."""
    return torch.nn.Linear(2, 2)
