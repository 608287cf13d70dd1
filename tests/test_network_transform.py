"""NetworkTransform: reset and step outputs, specs, per-env rates, seeds, missing keys."""

from __future__ import annotations

import pytest
import torch
from _counter_env import AutoResetCounter
from torchrl.envs import Compose, TransformedEnv, UnsqueezeTransform
from torchrl.envs.custom import PendulumEnv

from laa_rl.transforms import AgeTransform, NetworkTransform
from laa_rl.transforms._common import MissingKeyError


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


def test_observation_spec_bounds_hold_the_reset_and_the_steps():
    network = NetworkTransform(0.3, 0.5, in_keys=["measurement"], seed=0, diagnostics=True)
    env = TransformedEnv(AutoResetCounter(torch.tensor([5.0, 7.0])), network)
    spec = env.observation_spec
    # slot and queue length count from 0, the stamp from -1 (none), p and q are in [0, 1]
    lows = {"slot": 0, "queue_length": 0, "delivered_stamp": -1}
    for key, low in lows.items():
        assert (spec[key].space.low == low).all(), key
    for key in ("network_p", "network_q"):
        assert (spec[key].space.low == 0).all() and (spec[key].space.high == 1).all(), key
    td = env.reset()
    keys = [*lows, "network_p", "network_q", "delivered"]
    assert all(spec[key].is_in(td[key]) for key in keys)
    rollout = env.rollout(12, tensordict=td, auto_reset=False, break_when_any_done=False)
    # the roots: each slot as the next step sees it (TorchRL leaves NaN in the float
    # entries of "next" where an env auto-reset; its root holds the reset's outputs)
    steps = [rollout[:, t] for t in range(rollout.shape[1])]
    assert len(steps) == 12 and (rollout["slot"] == 0).sum() > 2
    assert all(spec[key].is_in(step[key]) for key in keys for step in steps)


def test_a_step_without_the_measurement_says_which_key_is_missing():
    env = TransformedEnv(AutoResetCounter(torch.tensor([5.0]), measure_in_step=False), _network())
    td = env.reset()
    with pytest.raises(MissingKeyError, match="NetworkTransform: no 'measurement'"):
        env.step(td.set("action", torch.zeros(1, 1)))


def _network() -> NetworkTransform:
    return NetworkTransform(0.3, 0.5, in_keys=["measurement"], seed=0)


def test_per_env_p_q_on_a_batch_unlocked_env_are_checked_at_reset():
    # PendulumEnv's spec has no batch: per-env p, q meet their batch only at reset
    def env() -> TransformedEnv:
        p, q = torch.tensor([0.1, 0.2]), torch.tensor([0.3, 0.4])
        unsqueeze = UnsqueezeTransform(-1, in_keys=["th"], out_keys=["th1"])
        return TransformedEnv(
            PendulumEnv(), Compose(unsqueeze, NetworkTransform(p, q, in_keys=["th1"], seed=0))
        )

    two = env()
    assert two.observation_spec["delivered_stamp"].shape == (1,)
    td = two.reset(two.base_env.gen_params(batch_size=[2]))
    assert td["slot"].shape == (2, 1)
    three = env()
    with pytest.raises(ValueError, match=r"per-env p/q have 2 entries but the env batch \(3,\)"):
        three.reset(three.base_env.gen_params(batch_size=[3]))


@pytest.mark.parametrize("seed", [True, 1.5, "0"])
def test_a_seed_that_is_no_int_is_refused_by_the_constructor_and_set_seed(seed):
    for make in (lambda: NetworkTransform(0.3, 0.5, seed=seed), lambda: AgeTransform(seed=seed)):
        with pytest.raises(ValueError, match="seed must be an int or None, got"):
            make()
    for transform in (NetworkTransform(0.3, 0.5, seed=0), AgeTransform(seed=0)):
        with pytest.raises(ValueError, match="seed must be an int or None, got"):
            transform.set_seed(seed)


def test_per_env_p_with_a_zero_dim_tensor_q_is_checked_against_the_batch():
    # p has 3 entries, q is a one-entry tensor: the per-env count is p's, not q's
    network = NetworkTransform(torch.full((3,), 0.1), torch.tensor(0.3), in_keys=["measurement"])
    env = TransformedEnv(AutoResetCounter(torch.full((4,), 50.0)), network)
    with pytest.raises(ValueError, match=r"per-env p/q have 3 entries but the env batch \(4,\)"):
        env.reset()
