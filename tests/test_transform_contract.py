"""TorchRL's transform contract, one class per transform.

TorchRL checks each of its transforms with the methods of ``TransformBase`` (its transform
tests): single, serial, parallel, transformed-serial, transformed-parallel, no-env,
compose, env, model, replay buffer, inverse. Each class below runs that set on one laa-rl
transform over a foreign env (gymnasium's ``Pendulum-v1`` through TorchRL's ``GymEnv``),
against TorchRL's own ``check_env_specs`` or the behaviour a stateful transform owes: it
runs inside ``env.reset`` / ``env.step`` only and says so anywhere else. The transforms'
other behaviour (queue, ages, seeding, clones, state dicts, the action channel) is in
``test_transforms*.py``, ``test_action_channel.py``,
``test_network_transform.py`` and ``test_age_transform.py``.
"""

from __future__ import annotations

from collections.abc import Callable

import pytest
import torch
from tensordict import TensorDict
from test_action_channel import ActuatorEcho
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import (
    Compose,
    EnvBase,
    InitTracker,
    ParallelEnv,
    SerialEnv,
    TransformedEnv,
)
from torchrl.envs.libs.gym import GymEnv
from torchrl.envs.utils import check_env_specs

from laa_rl.network import FixedDelay
from laa_rl.transforms import ActionNetworkTransform, AgeTransform, NetworkTransform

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


class TestNetworkTransform(ContractBase):
    make = staticmethod(network)


class TestAgeTransform(ContractBase):
    make = staticmethod(age)
    below = staticmethod(lambda: [network()])


class TestActionNetworkTransform(ContractBase):
    make = staticmethod(lambda: ActionNetworkTransform(1.0, 1.0, model=FixedDelay(delay=2)))

    def test_transform_rb(self):
        # in a replay buffer the inverse runs on extend: refused, no env has reset it
        buffer = ReplayBuffer(storage=LazyTensorStorage(10), transform=self.make())
        with pytest.raises(RuntimeError, match="call env.reset"):
            buffer.extend(TensorDict({"action": torch.zeros(4, 1)}, batch_size=[4]))

    def test_transform_inverse(self):
        # the action path is the inverse one: the base env applies the action of 2 steps
        # ago (the default, 0, before); ActuatorEcho observes what it applied
        transform = self.make()
        assert list(transform.in_keys_inv) == ["action"]
        with pytest.raises(RuntimeError, match="call env.reset"):
            transform.inv(TensorDict({"action": torch.ones(1, 1)}, batch_size=[1]))
        env = TransformedEnv(ActuatorEcho(1), transform)
        td, applied = env.reset(), []
        for t in range(1, 6):
            td = env.step(td.set("action", torch.full((1, 1), float(t))))
            applied.append(float(td["next", "applied"].item()))
            td = td["next"]
        assert applied == [0.0, 0.0, 1.0, 2.0, 3.0]
