"""ActionNetworkTransform, the action channel: TorchRL's transform contract, and the
channel: the applied action is the freshest delivered one (the default before the first),
its age is written, a fixed delay is TorchRL's ActionDelay by hand, and both channels run
at once on one env (the system's measurement carries the applied action).

The map of all the transform tests: ``_transform_contract.py``.
"""

from __future__ import annotations

import pytest
import torch
from _transform_contract import ContractBase
from tensordict import TensorDict
from torchrl.data import Composite, LazyTensorStorage, ReplayBuffer, Unbounded
from torchrl.envs import EnvBase, TransformedEnv

from laa_rl.envs import make_env
from laa_rl.network import FixedDelay, RandomDelay
from laa_rl.transforms import ActionNetworkTransform


class ActuatorEcho(EnvBase):
    """Its observation is the action it was given (what the actuator applied)."""

    def __init__(self, num_envs: int) -> None:
        super().__init__(batch_size=(num_envs,))
        self.observation_spec = Composite(applied=Unbounded((num_envs, 1)), shape=(num_envs,))
        self.action_spec = Unbounded((num_envs, 1))
        self.reward_spec = Unbounded((num_envs, 1))

    def _reset(self, tensordict=None, **kwargs):
        applied = torch.full((*self.batch_size, 1), float("nan"))
        return TensorDict(
            {"applied": applied, "done": torch.zeros(*self.batch_size, 1, dtype=torch.bool)},
            batch_size=self.batch_size,
        )

    def _step(self, tensordict):
        done = torch.zeros(*self.batch_size, 1, dtype=torch.bool)
        return TensorDict(
            {
                "applied": tensordict["action"].clone(),
                "done": done,
                "reward": torch.zeros(*self.batch_size, 1),
            },
            batch_size=self.batch_size,
        )

    def _set_seed(self, seed):
        pass


def _rollout(transform, num_envs=4, steps=40):
    env = TransformedEnv(ActuatorEcho(num_envs), transform)
    actions = torch.arange(1, steps + 1, dtype=torch.float32)
    td = env.reset()
    out = []
    for t in range(steps):
        td["action"] = actions[t].expand(num_envs, 1).clone()
        td = env.step(td)
        out.append(td["next"].clone())
        td = td["next"]
    return torch.stack(out, 1)  # [env, step]


class TestActionNetworkTransformContract(ContractBase):
    """TorchRL's transform contract on ActionNetworkTransform (its path is the inverse
    one)."""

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


class TestActionChannel:
    """The applied action and its age, one channel and both."""

    def test_fixed_delay_applies_the_action_of_d_steps_ago(self):
        """ActionDelay by hand: u_applied(t) = u(t - d), the default (-1) before."""
        nxt = _rollout(
            ActionNetworkTransform(1.0, 1.0, model=FixedDelay(delay=3), default_action=-1.0, seed=0)
        )
        applied = nxt["applied"][..., 0]
        want = torch.tensor([-1.0] * 3 + [float(t - 3 + 1) for t in range(3, 40)])
        assert torch.equal(applied, want.expand_as(applied))
        assert bool((nxt["action_age"][:, 3:] == 3).all())
        assert nxt["action_age"][0, :3, 0].tolist() == [1, 2, 3]  # the default, sent at reset

    def test_random_delays_apply_the_freshest_action_and_its_age(self):
        nxt = _rollout(ActionNetworkTransform(0.7, 0.3, model=RandomDelay(), seed=1), steps=80)
        applied, age = nxt["applied"][..., 0], nxt["action_age"][..., 0]
        step = torch.arange(1, 81).expand_as(age)  # the network slot of each step
        sent = step - age  # the stamp of the applied action: the action of that step, or 0
        assert torch.equal(applied, torch.where(sent > 0, sent.float(), torch.zeros(())))
        assert bool((age[:, 1:] <= age[:, :-1] + 1).all())  # never older on a delivery
        assert bool((sent[:, 1:] >= sent[:, :-1]).all())
        assert bool((age == 0).any()) and bool((age > 3).any())

    def test_both_channels_on_one_env(self):
        env = make_env(
            {"name": "linear_vehicle"}, {"mode": "fixed", "p": 0.3, "q": 0.5}, num_envs=3, seed=0
        )
        env.append_transform(ActionNetworkTransform(1.0, 0.6, seed=2))
        td = env.rollout(60, break_when_any_done=False)
        nxt = td["next"]
        control = nxt["measurement"][..., 4:]  # y(t+1) carries the control applied at t
        age = nxt["action_age"][..., 0]
        # the applied control is the policy's action of step t - age (zero before the first)
        for env_index in range(3):
            for t in range(60):
                a = int(age[env_index, t])
                want = td["action"][env_index, t - a] if a <= t else torch.zeros(2)
                assert torch.allclose(control[env_index, t], want)
        assert bool((age > 0).any())
        assert bool((nxt["age"] >= 0).all())
