"""Transform behaviour the mutation run (tools/mutation) found untested."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Composite, Unbounded
from torchrl.envs import EnvBase, TransformedEnv

from laa_rl.transforms import NetworkTransform
from laa_rl.transforms._common import MissingKeyError


class AutoResetCounter(EnvBase):
    """Resets itself inside ``step`` when an episode of ``horizon`` slots ends (TorchRL's
    native auto-reset); ``y = [t]`` with ``t`` the slots since the env's reset."""

    batch_locked = True

    def __init__(self, horizon: torch.Tensor, measure_in_step: bool = True) -> None:
        super().__init__(batch_size=horizon.shape)
        self.measure_in_step = measure_in_step
        self._torchrl_native_autoreset = True
        shape = self.batch_size
        self.observation_spec = Composite(measurement=Unbounded((*shape, 1)), shape=shape)
        self.action_spec = Unbounded((*shape, 1))
        self.reward_spec = Unbounded((*shape, 1))
        self.horizon, self.t = horizon, torch.zeros(shape)

    def _out(self, done: torch.Tensor) -> TensorDict:
        out = {"measurement": self.t.unsqueeze(-1), "done": done.unsqueeze(-1)}
        out["terminated"] = done.unsqueeze(-1).clone()
        out["reward"] = torch.zeros(*self.batch_size, 1)
        return TensorDict(out, batch_size=self.batch_size)

    def _reset(self, tensordict=None, **kwargs) -> TensorDict:
        self.t = torch.zeros(self.batch_size)
        return self._out(torch.zeros(self.batch_size, dtype=torch.bool)).exclude("reward")

    def _step(self, tensordict) -> TensorDict:
        done = self.t + 1 >= self.horizon
        self.t = torch.where(done, 0.0, self.t + 1)
        out = self._out(done)
        return out if self.measure_in_step else out.exclude("measurement")

    def _set_seed(self, seed) -> None:
        pass


def test_native_auto_reset_writes_the_diagnostics_of_a_fresh_episode():
    # p > q: the queue of the long episode grows, the reset ones restart empty
    network = NetworkTransform(
        0.6, 0.3, in_keys=["measurement"], seed=0, diagnostics=True, allow_unstable=True
    )
    env = TransformedEnv(AutoResetCounter(torch.tensor([5.0, 1000.0])), network)
    td, roots = env.reset(), []
    for _ in range(40):
        _, td = env.step_and_maybe_reset(td.set("action", torch.zeros(2, 1)))
        roots.append(td.clone())
    roots = torch.stack(roots, -1)
    slot, length = roots["slot"][..., 0], roots["queue_length"][..., 0]
    assert torch.equal(slot[0], torch.arange(1, 41) % 5)
    assert (length[0][slot[0] == 0] == 0).all()  # an auto-reset empties the queue
    assert length[1, -1] > 0  # the other env's queue is kept
    assert torch.equal(roots["network_p"], torch.full((2, 40, 1), 0.6))
    assert torch.equal(roots["network_q"], torch.full((2, 40, 1), 0.3))


def test_reset_writes_no_delivery_and_the_no_stamp_value():
    env = TransformedEnv(AutoResetCounter(torch.tensor([5.0, 7.0])), _network())
    td = env.reset()
    assert not td["delivered"].any()
    assert torch.equal(td["delivered_stamp"], torch.full((2, 1), -1))  # keys.DELIVERED_STAMP
    assert torch.equal(td["delivered_measurement"], torch.zeros(2, 1))


def test_a_step_without_the_measurement_says_which_key_is_missing():
    env = TransformedEnv(AutoResetCounter(torch.tensor([5.0]), measure_in_step=False), _network())
    td = env.reset()
    with pytest.raises(MissingKeyError, match="NetworkTransform: no 'measurement'"):
        env.step(td.set("action", torch.zeros(1, 1)))


def _network() -> NetworkTransform:
    return NetworkTransform(0.3, 0.5, in_keys=["measurement"], seed=0)
