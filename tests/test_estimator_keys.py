"""Estimators fed by an age layer with custom keys, in recurrent mode, and the bad keys and
missing inputs the estimator base refuses. (The bad inputs of the transforms it stands on are
in ``test_transforms_network.py``.)"""

from __future__ import annotations

import pytest
import torch
from torchrl.envs import Compose, InitTracker, TransformedEnv
from torchrl.modules import set_recurrent_mode

from laa_rl.envs import make_env
from laa_rl.estimators import DeadReckoningEstimator, HoldEstimator
from laa_rl.estimators.base import state_key
from laa_rl.systems import LinearVehicleEnv
from laa_rl.transforms import AgeTransform, NetworkTransform

CUSTOM = {
    "measurement_key": ("agent", "y_tilde"),
    "age_key": ("agent", "aoi"),
    "received_key": "fresh",
    "is_init_key": "first",
}


def custom_key_stack(n: int = 4) -> TransformedEnv:
    """The linear vehicle behind an age layer (and InitTracker) with custom, nested keys."""
    return TransformedEnv(
        LinearVehicleEnv(batch_size=(n,), seed=0),
        Compose(
            NetworkTransform(0.2, 0.4, seed=0),
            AgeTransform(
                out_keys=[CUSTOM["measurement_key"]],
                age_key=CUSTOM["age_key"],
                received_key=CUSTOM["received_key"],
                seed=1,
            ),
            InitTracker(init_key=CUSTOM["is_init_key"]),
        ),
    )


def test_hold_and_dead_reckoning_read_custom_nested_keys():
    env = custom_key_stack()
    hold = HoldEstimator(4, 6, out_key=("agent", "hold"), **CUSTOM)
    dead = DeadReckoningEstimator(0.1, out_key="dead", **CUSTOM)
    rollout = env.rollout(60, lambda td: dead(hold(td.set("action", torch.ones(4, 2)))))
    y = rollout["agent", "y_tilde"].double()
    age = rollout["agent", "aoi"][..., :1].double()
    assert torch.equal(rollout["agent", "hold"], y[..., :4])  # hand truth: y~'s state part
    position = y[..., :2] + y[..., 2:4] * age * 0.1
    assert torch.allclose(rollout["dead"], torch.cat([position, y[..., 2:4]], -1))
    assert (age > 0).any()


def test_state_keys_of_a_nested_out_key():
    assert state_key(("agent", "estimate"), "mean") == ("agent", "estimate_mean")
    assert state_key("estimate", "mean") == "estimate_mean"


@pytest.mark.parametrize("bad", ["", ("agent", ""), 3, ()])
def test_a_key_that_is_no_key_is_refused(bad):
    with pytest.raises(ValueError, match="must be a non-empty str or a tuple"):
        HoldEstimator(4, age_key=bad)


def test_missing_input_key_says_which_and_what_to_pass():
    env = custom_key_stack()
    with pytest.raises(KeyError, match="reads 'received_measurement'.*measurement_key"):
        HoldEstimator(4, 6)(env.reset())


# ----------------------------------------------------------------- recurrent mode
def test_recurrent_mode_runs_the_whole_sequence_path():
    env = make_env({"name": "linear_vehicle"}, {"mode": "fixed", "p": 0.2, "q": 0.4}, seed=0)
    rollout = env.rollout(80)
    dead = DeadReckoningEstimator(out_key="dead")
    stepped = torch.stack([dead(rollout[..., t].clone())["dead"] for t in range(80)], -2)
    with set_recurrent_mode(True):
        whole = dead(rollout.clone())["dead"]
    assert whole.shape == (1, 80, 4) and torch.equal(whole, stepped)
    by_default = DeadReckoningEstimator(out_key="dead", default_recurrent_mode=True)
    assert torch.equal(by_default(rollout.clone())["dead"], stepped)
    with set_recurrent_mode(False):  # the context manager overrides the default
        one_slot = by_default(rollout[..., 5].clone())["dead"]
    assert torch.equal(one_slot, stepped[..., 5, :])


def test_recurrent_mode_refuses_a_batch_without_a_time_dim():
    env = make_env({"name": "linear_vehicle"}, {"mode": "fixed", "p": 0.2, "q": 0.4}, num_envs=8)
    td = env.reset()  # [8]: eight envs, one slot
    with pytest.raises(ValueError, match=r"needs a time dim, got batch_size \[8\]"):
        HoldEstimator(4).filter_sequence(td)
    with set_recurrent_mode(True), pytest.raises(ValueError, match="needs a time dim"):
        HoldEstimator(4)(td)
    one_env = env.rollout(5)[0]  # [T] with its dim named "time": accepted
    assert HoldEstimator(4).filter_sequence(one_env)["estimate"].shape == (5, 4)
