"""HoldEstimator and DeadReckoningEstimator: hand-computed cases and the real stack."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import RandomPolicy

from laa_rl.envs import make_env
from laa_rl.estimators import DeadReckoningEstimator, HoldEstimator


def slot_td(y: torch.Tensor, age: torch.Tensor, key: str = "age") -> TensorDict:
    n = y.shape[0]
    return TensorDict(
        {
            "received_measurement": y,
            key: age,
            "received": torch.zeros(n, 1, dtype=torch.bool),
            "is_init": torch.zeros(n, 1, dtype=torch.bool),
        },
        [n],
    )


def test_hold_returns_state_part_in_float64():
    y = torch.tensor([[1.0, 2, 3, 4, 5, 6], [7, 8, 9, 10, 11, 12]], dtype=torch.float32)
    td = HoldEstimator(4, 6)(slot_td(y, torch.full((2, 2), 5.0)))
    assert td["estimate"].dtype == torch.float64
    assert torch.equal(td["estimate"], y[:, :4].double())
    cart = HoldEstimator(3, out_key="hold")(slot_td(y[:, :4], torch.zeros(2, 2)))
    assert torch.equal(cart["hold"], y[:, :3].double())


def test_dead_reckoning_hand_case_and_noisy_age():
    y = torch.tensor([[1.0, -2.0, 0.5, -1.0, 3.0, 3.0]], dtype=torch.float64)
    td = DeadReckoningEstimator(dt=0.1)(slot_td(y, torch.tensor([[4.0, 4.0]])))
    assert torch.allclose(
        td["estimate"], torch.tensor([[1.2, -2.4, 0.5, -1.0]], dtype=torch.float64)
    )
    noisy = DeadReckoningEstimator(age_key="noisy_age")(
        slot_td(y, torch.tensor([[-0.3, 0.0]]), key="noisy_age")
    )
    assert torch.equal(noisy["estimate"], y[:, :4])  # a negative noisy age counts as 0


def test_batch_dims_are_preserved():
    y = torch.randn(2, 3, 6)
    td = TensorDict(
        {
            "received_measurement": y,
            "age": torch.ones(2, 3, 2),
            "received": torch.zeros(2, 3, 1, dtype=torch.bool),
            "is_init": torch.zeros(2, 3, 1, dtype=torch.bool),
        },
        [2, 3],
    )
    out = DeadReckoningEstimator()(td)["estimate"]
    assert out.shape == (2, 3, 4)
    assert torch.allclose(out[..., :2], (y[..., :2] + 0.1 * y[..., 2:4]).double())


def test_bad_inputs():
    with pytest.raises(ValueError, match="dt"):
        DeadReckoningEstimator(dt=0.0)
    with pytest.raises(ValueError, match="age_key"):
        HoldEstimator(4, age_key="")  # any (nested) key is accepted; an empty one is not
    with pytest.raises(ValueError, match="measurement_dim=6"):
        DeadReckoningEstimator()(slot_td(torch.zeros(1, 4), torch.zeros(1, 2)))
    with pytest.raises(ValueError, match="expected 2"):
        HoldEstimator(4)(slot_td(torch.zeros(1, 6), torch.zeros(1, 3)))


def test_dead_reckoning_beats_hold_on_the_vehicle():
    torch.manual_seed(0)
    env = make_env(
        {"name": "linear_vehicle"}, {"mode": "fixed", "p": 0.1, "q": 0.3}, num_envs=8, seed=1
    )
    hold, dr = HoldEstimator(4, 6, out_key="hold"), DeadReckoningEstimator(out_key="dr")
    driver = RandomPolicy(env.action_spec)
    roll = env.rollout(300, policy=lambda td: driver(dr(hold(td))))
    err = {k: (roll[k] - roll["state"].double()).pow(2).sum(-1).mean() for k in ("hold", "dr")}
    # measured MSE ratio 0.12 (0.09, 0.11 for two reseeds): dead reckoning uses the velocity
    assert err["dr"] < 0.3 * err["hold"]


def test_dead_reckoning_reads_the_state_groups_age_only():
    # age [state group, control group] = [4, 7]: only the state group's 4 slots count
    y = torch.tensor([[1.0, -2.0, 0.5, -1.0, 3.0, 3.0]], dtype=torch.float64)
    estimator = DeadReckoningEstimator(dt=0.1)
    out = estimator(slot_td(y, torch.tensor([[4.0, 7.0]])))["estimate"]
    assert torch.allclose(out, torch.tensor([[1.2, -2.4, 0.5, -1.0]], dtype=torch.float64))
    # target_dim says the estimate's size: [px, py, vx, vy]
    assert estimator.target_dim == out.shape[-1] == 4
