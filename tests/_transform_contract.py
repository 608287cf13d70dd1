"""TorchRL's transform contract, and the map of the transform tests.

TorchRL checks each of its transforms with the methods of ``TransformBase`` (its transform
tests): single, serial, parallel, transformed-serial, transformed-parallel, no-env,
compose, env, model, replay buffer, inverse. ``ContractBase`` below is that set; each
transform's test file subclasses it (naming the transform and what it needs below it) and
runs it over a foreign env (gymnasium's ``Pendulum-v1`` through TorchRL's ``GymEnv``),
against TorchRL's own ``check_env_specs`` or the behaviour a stateful transform owes: it
runs inside ``env.reset`` / ``env.step`` only and says so anywhere else.

The transform tests, one file per transform and one class per aspect (the network and
the age transforms stacked, as a user stacks them, have a file of their own):

- NetworkTransform, ``test_transforms_network.py``: the contract, reset and step (the
  received measurement is the one generated at its stamp), partial resets and steps, the
  rates (long-run mean age, varying rates), bad inputs. Also ``test_network_transform.py``
  (outputs, specs, per-env rates, seeds, missing keys); its queue: ``test_network_queue.py``.
- AgeTransform, ``test_transforms_age.py``: the contract, the noisy age (per slot, per
  packet, its distribution), target_dim and the known control, partial resets, seeding,
  the state spec, bad inputs.
- ActionNetworkTransform, ``test_transforms_action.py``: the contract (its path is the
  inverse one), the action channel (fixed and random delays, both channels on one env).
- NetworkTransform + AgeTransform, ``test_transforms_pair.py``: ``check_env_specs`` in
  every mode, foreign and batched envs, payloads (multi-dim, integer, scalar), clone /
  state_dict / to, seeding (seeds, set_seed, collectors' workers), wrong stacks.
- Shared: this contract; the stand-in env and the stacks in ``_transform_envs.py``. The
  transforms' doctests run in ``test_examples.py``, the estimators over custom keys of the
  age transform in ``test_estimator_keys.py``.
"""

from __future__ import annotations

from collections.abc import Callable

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import (
    Compose,
    EnvBase,
    GymEnv,
    InitTracker,
    ParallelEnv,
    SerialEnv,
    TransformedEnv,
)
from torchrl.envs.utils import check_env_specs

from laa_rl.transforms import AgeTransform, NetworkTransform

STATEFUL = "is stateful: it runs inside env.reset / env.step only"


def pendulum() -> GymEnv:
    return GymEnv("Pendulum-v1")


def network() -> NetworkTransform:
    return NetworkTransform(0.3, 0.5, in_keys=["observation"], seed=0)


def age() -> AgeTransform:
    return AgeTransform(in_keys=["observation"], seed=1)


class ContractBase:
    """The contract's methods; a subclass names the transform and what it needs below it."""

    #: the transform under test, a fresh one per call
    make: Callable[[], nn.Module]
    #: the transforms it needs before it (none: it stands on the base env)
    below: Callable[[], list[nn.Module]] = staticmethod(list)

    def stack(self, base: EnvBase) -> TransformedEnv:
        return TransformedEnv(base, Compose(*self.below(), self.make()))

    def test_single_trans_env_check(self):
        check_env_specs(self.stack(pendulum()))

    def test_serial_trans_env_check(self):
        check_env_specs(SerialEnv(2, lambda: self.stack(pendulum())))

    def test_parallel_trans_env_check(self):
        env = ParallelEnv(2, lambda: self.stack(pendulum()), mp_start_method="fork")
        try:
            check_env_specs(env)
        finally:
            env.close()

    def test_trans_serial_env_check(self):
        check_env_specs(self.stack(SerialEnv(2, pendulum)))

    def test_trans_parallel_env_check(self):
        env = self.stack(ParallelEnv(2, pendulum, mp_start_method="fork"))
        try:
            check_env_specs(env)
        finally:
            env.close()

    def test_transform_no_env(self):
        td = TensorDict({"observation": torch.zeros(2, 3)}, batch_size=[2])
        with pytest.raises(NotImplementedError, match=STATEFUL):
            self.make()(td)

    def test_transform_compose(self):
        # inside a Compose (nested in another) the transform writes what it writes alone.
        # (InitTracker leads: in torchrl 0.15 ``Transform.parent`` of the first transform of
        # a Compose nested first raises IndexError, TorchRL's own StepCounter's too.)
        flat = TransformedEnv(pendulum(), Compose(InitTracker(), *self.below(), self.make()))
        nested = Compose(InitTracker(), *self.below(), Compose(self.make()))
        nested = TransformedEnv(pendulum(), nested)
        for env in (flat, nested):
            env.set_seed(0)
        torch.manual_seed(0)
        first = flat.rollout(30, break_when_any_done=False)
        torch.manual_seed(0)
        second = nested.rollout(30, break_when_any_done=False)
        for key in self.make().out_keys:
            assert torch.equal(first["next", key], second["next", key]), key

    def test_transform_env(self):
        env = self.stack(pendulum())
        rollout = env.rollout(30, break_when_any_done=False)
        for key in self.make().out_keys:
            assert env.observation_spec[key].is_in(rollout["next", key][0]), key

    def test_transform_model(self):
        model = nn.Sequential(self.make(), nn.Identity())
        td = TensorDict({"observation": torch.zeros(2, 3)}, batch_size=[2])
        with pytest.raises(NotImplementedError, match=STATEFUL):
            model(td)

    def test_transform_rb(self):
        buffer = ReplayBuffer(storage=LazyTensorStorage(10), transform=self.make())
        buffer.extend(TensorDict({"observation": torch.zeros(4, 3)}, batch_size=[4]))
        with pytest.raises(NotImplementedError, match=STATEFUL):
            buffer.sample(2)

    def test_transform_inverse(self):
        # no inverse keys: the action reaches the base env as the policy gave it
        transform = self.make()
        assert list(transform.in_keys_inv) == []
        td = TensorDict({"action": torch.ones(2, 1)}, batch_size=[2])
        assert torch.equal(transform.inv(td.clone())["action"], td["action"])
