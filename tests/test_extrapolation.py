"""ExtrapolationEstimator (dead reckoning of any system): hand cases, a ramp it must track
exactly, angle wrapping, the slot-by-slot and whole-sequence paths agreeing on real
rollouts, and its refusals."""

from __future__ import annotations

import doctest
import math

import pytest
import torch
from _driver import drive
from tensordict import TensorDict
from torchrl.envs.utils import RandomPolicy

import laa_rl.estimators.extrapolation
from laa_rl.envs import make_env
from laa_rl.estimators import ExtrapolationEstimator, HoldEstimator


def sequence_td(y, age, received, is_init=None) -> TensorDict:
    """A [1, T] sequence of one env from per-slot lists (state part only, no control)."""
    y = torch.tensor(y, dtype=torch.float64).reshape(1, -1, 1)
    t_len = y.shape[1]
    age = torch.tensor(age, dtype=torch.float64).reshape(1, t_len, 1).expand(1, t_len, 2)
    received = torch.tensor(received).reshape(1, t_len, 1)
    is_init = torch.zeros_like(received) if is_init is None else torch.tensor(is_init)
    is_init = is_init.reshape(1, t_len, 1).clone()
    is_init[0, 0] = True
    return TensorDict(
        received_measurement=y, age=age.clone(), received=received, is_init=is_init,
        batch_size=[1, t_len],
    )  # fmt: skip


def step_through(est: ExtrapolationEstimator, seq: TensorDict) -> torch.Tensor:
    """:func:`_driver.drive` (slot by slot, its state carried as a rollout does) over a
    ``[N, T]`` sequence; estimates ``[N, T, d]``."""
    return drive(
        est,
        seq["received_measurement"].transpose(0, 1),
        seq[est.age_key].transpose(0, 1),
        seq["received"][..., 0].T.numpy(),
        seq["is_init"][..., 0].T.numpy(),
    ).transpose(0, 1)


def test_hand_case_rate_from_the_two_freshest_packets():
    # slot:      0    1    2    3    4    5
    # packets:   y(0)=1 at the reset; stamp 1 (y=3) comes at slot 2 (age 1); held; then
    # stamp 4 (y=0) at slot 5 (age 1)
    seq = sequence_td(
        y=[1.0, 1.0, 3.0, 3.0, 3.0, 0.0],
        age=[0, 1, 1, 2, 3, 1],
        received=[False, False, True, False, False, True],
    )
    est = ExtrapolationEstimator(target_dim=1)
    out = est.filter_sequence(seq.clone())["estimate"][0, :, 0]
    # rate 2 per slot after slot 2 (1 -> 3 over stamps 0 -> 1); then (0 - 3) / (4 - 1) = -1
    expected = torch.tensor([1.0, 1.0, 3 + 2 * 1, 3 + 2 * 2, 3 + 2 * 3, 0 - 1 * 1])
    assert torch.allclose(out, expected.double())
    assert torch.allclose(step_through(est, seq)[0, :, 0], expected.double())


def test_a_ramp_is_tracked_exactly_after_two_packets_whatever_the_ages():
    torch.manual_seed(0)
    t_len, slope = 60, 0.7
    delivered_at = sorted(torch.randperm(t_len - 1)[:12].add(1).tolist())
    stamps, age, y, received, held = [], [], [], [], 0
    for t in range(t_len):
        if t in delivered_at:
            held = max(held, t - int(torch.randint(0, 4, ()).clamp(max=t)))
        age.append(t - held)
        y.append(slope * held)
        received.append(t in delivered_at and (not stamps or held > stamps[-1]))
        if received[-1]:
            stamps.append(held)
    seq = sequence_td(y, age, received)
    out = ExtrapolationEstimator(1).filter_sequence(seq)["estimate"][0, :, 0]
    truth = slope * torch.arange(t_len, dtype=torch.float64)
    second = [t for t, r in enumerate(received) if r][0]  # the reset is the first packet
    assert torch.allclose(out[second:], truth[second:])
    assert torch.equal(out[:second], torch.zeros(second, dtype=torch.float64))  # held y(0)


def test_angles_take_the_short_way_round_and_stay_wrapped():
    # an angle turning +0.3 rad a slot across pi: 3.0 -> 3.3 - 2 pi
    turn = 3.3 - 2 * math.pi
    seq = sequence_td(y=[3.0, turn, turn], age=[0, 0, 1], received=[False, True, False])
    est = ExtrapolationEstimator(1, angle_components=[0])
    out = est.filter_sequence(seq)["estimate"][0, :, 0]
    assert torch.allclose(out, torch.tensor([3.0, turn, turn + 0.3]).double())
    assert (out.abs() <= math.pi).all()
    plain = ExtrapolationEstimator(1).filter_sequence(seq.clone())["estimate"][0, 2, 0]
    assert math.isclose(plain, turn + (turn - 3.0))  # unwrapped: the long way, 0.3 - 2 pi


def test_max_age_caps_the_extrapolation():
    seq = sequence_td(
        y=[0.0, 1.0, 1.0, 1.0], age=[0, 0, 5, 9], received=[False, True, False, False]
    )
    out = ExtrapolationEstimator(1, max_age=2).filter_sequence(seq)["estimate"][0, :, 0]
    assert torch.allclose(out, torch.tensor([0.0, 1.0, 3.0, 3.0]).double())


@pytest.mark.parametrize(
    "system,noisy", [("linear_vehicle", False), ("cartpole", False), ("linear_vehicle", True)]
)
def test_step_and_sequence_paths_agree_on_rollouts(system, noisy):
    torch.manual_seed(0)
    env = make_env(
        {"name": system}, {"mode": "varying"}, {"noisy_age": noisy}, num_envs=4, seed=3,
        max_steps=40,
    )  # fmt: skip
    target = 4 if system == "linear_vehicle" else 3
    age_key = "noisy_age" if noisy else "age"
    est = ExtrapolationEstimator(target, angle_components=[0] if system == "cartpole" else [],
                                 age_key=age_key)  # fmt: skip
    env.append_transform(est.make_tensordict_primer())
    roll = env.rollout(80, policy=RandomPolicy(env.action_spec), break_when_any_done=False)
    stepped = step_through(est, roll.exclude("next"))
    whole = est.filter_sequence(roll.clone())["estimate"]
    assert roll["is_init"][:, 1:].any()  # partial resets inside the sequence
    assert torch.allclose(stepped, whole, atol=1e-9)


def test_beats_hold_on_the_vehicle_positions():
    torch.manual_seed(0)
    env = make_env(
        {"name": "linear_vehicle"}, {"mode": "fixed", "p": 0.3, "q": 0.5}, num_envs=8, seed=1
    )
    roll = env.rollout(400, policy=RandomPolicy(env.action_spec))
    extrapolated = ExtrapolationEstimator(4).filter_sequence(roll.clone())["estimate"]
    held = HoldEstimator(4, 6).filter_sequence(roll.clone())["estimate"]
    truth = roll["state"].double()
    # the positions integrate the velocity: their finite-difference rate is what moves them
    err = {name: (est[..., :2] - truth[..., :2]).pow(2).mean() for name, est in
           (("extrapolated", extrapolated), ("hold", held))}  # fmt: skip
    assert err["extrapolated"] < 0.8 * err["hold"]


def test_refusals_name_the_value():
    with pytest.raises(ValueError, match=r"angle_components=\[3\]"):
        ExtrapolationEstimator(3, angle_components=[3])
    with pytest.raises(ValueError, match="max_age=-1"):
        ExtrapolationEstimator(3, max_age=-1)
    with pytest.raises(ValueError, match="target_dim=0"):
        ExtrapolationEstimator(0)


def test_docstring_example_runs():
    result = doctest.testmod(laa_rl.estimators.extrapolation, raise_on_error=False)
    assert result.attempted > 0 and result.failed == 0
