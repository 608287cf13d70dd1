"""AgeTransform (after NetworkTransform): partial resets, target_dim and the known control,
the noisy age's seeding and noise, the state spec, missing carried keys."""

from __future__ import annotations

import pytest
import torch
from _counter_env import AutoResetCounter
from tensordict import TensorDict
from torchrl.envs import Compose, TransformedEnv, UnsqueezeTransform
from torchrl.envs.custom import PendulumEnv
from torchrl.envs.utils import step_mdp

from laa_rl.transforms import AgeTransform, NetworkTransform
from laa_rl.transforms._common import MissingKeyError


def test_partial_reset_keeps_the_other_envs_stamps_and_noisy_age_offsets():
    # per-packet noisy ages (the default): the state is y~, the stamps and the offsets
    pair = Compose(
        NetworkTransform(0.5, 0.6, in_keys=["measurement"], seed=0),
        AgeTransform(in_keys=["measurement"], seed=1),
    )
    env = TransformedEnv(AutoResetCounter(torch.tensor([1000.0, 1000.0])), pair)
    td = env.reset()
    for _ in range(200):  # until env 1 holds a delayed packet (a nonzero offset)
        td = step_mdp(env.step(td.set("action", torch.zeros(2, 1))))
        if (td["noisy_age_offset"][1] != 0).all():
            break
    before = td.clone()
    assert (before["received_stamp"][1] > 0).all() and (before["noisy_age_offset"][1] != 0).all()
    out = env.reset(td.set("_reset", torch.tensor([[True], [False]])))
    # (TorchRL itself restores the kept envs' entries from the input: only dtypes show)
    for key in ("received_measurement", "received_stamp", "age", "noisy_age", "noisy_age_offset"):
        assert torch.equal(out[key][1], before[key][1]) and out[key].dtype == before[key].dtype
    assert out["received_stamp"].dtype == torch.int64
    assert (out["age"][0] == 0).all() and (out["noisy_age_offset"][0] == 0).all()
    assert torch.equal(out["received_stamp"][0], torch.zeros(2, dtype=torch.int64))


def test_target_dim_of_the_age_layer_lies_in_zero_to_the_measurement_size():
    assert AgeTransform(target_dim=0).resolve_target_dim(4) == 0  # all control
    assert AgeTransform(target_dim=4).resolve_target_dim(4) == 4
    with pytest.raises(ValueError, match=r"target_dim must lie in \[0, 4\] .* got 5"):
        AgeTransform(target_dim=5).resolve_target_dim(4)

    def scalar_env(target_dim: int) -> TransformedEnv:  # a scalar key has one entry
        network = NetworkTransform(0.3, 0.5, in_keys=["th"], seed=0)
        return TransformedEnv(
            PendulumEnv(), Compose(network, AgeTransform(in_keys=["th"], target_dim=target_dim))
        )

    assert scalar_env(1).reset(PendulumEnv.gen_params(batch_size=[2]))["age"].shape == (2, 2)
    with pytest.raises(ValueError, match=r"target_dim must lie in \[0, 1\]"):
        scalar_env(2).reset(PendulumEnv.gen_params(batch_size=[2]))


class TwoEntryCounter(AutoResetCounter):
    """``y = [t, -t]``; ``target_dim`` set by each subclass (the AgeTransform reads it)."""

    def __init__(self, horizon: torch.Tensor) -> None:
        super().__init__(horizon, entries=2)


class SplitCounter(TwoEntryCounter):
    target_dim = 1


class BoolTargetDimCounter(TwoEntryCounter):
    target_dim = True  # not an int: ignored


def test_the_base_envs_int_target_dim_splits_the_known_control_and_a_bool_is_ignored():
    # known control: the entries past target_dim are the current control, the rest is held
    def rollout(base) -> TensorDict:
        pair = Compose(
            NetworkTransform(0.3, 0.5, in_keys=["measurement"], seed=0),
            AgeTransform(in_keys=["measurement"], known_control=True, seed=1),
        )
        env = TransformedEnv(base(torch.tensor([1000.0])), pair)
        return env.rollout(20, break_when_any_done=False)["next"]

    split, whole = rollout(SplitCounter), rollout(BoolTargetDimCounter)
    received, current = split["received_measurement"], split["measurement"]
    assert torch.equal(received[..., 1], current[..., 1])  # the control part is current
    assert (received[..., 0] != current[..., 0]).any()  # the state part is held
    assert torch.equal(
        whole["received_measurement"][..., 0], -whole["received_measurement"][..., 1]
    )
    assert (whole["received_measurement"][..., 1] != whole["measurement"][..., 1]).any()


def test_a_seeded_age_layer_draws_fresh_noise_in_every_episode():
    # the network re-seeds from torch's RNG at each full reset (seed None): both episodes
    # get the same packets; the age layer's seeded stream runs on, so the noise differs
    env = TransformedEnv(AutoResetCounter(torch.tensor([1000.0, 1000.0])), _pair(network_seed=None))
    episodes = []
    for _ in range(2):
        torch.manual_seed(0)
        episodes.append(env.rollout(40, break_when_any_done=False)["next"])
    first, second = episodes
    assert torch.equal(first["age"], second["age"]) and (first["age"] > 0).any()
    assert not torch.equal(first["noisy_age"], second["noisy_age"])


def _pair(network_seed: int | None = 0) -> Compose:
    return Compose(
        NetworkTransform(0.3, 0.5, in_keys=["measurement"], seed=network_seed),
        AgeTransform(in_keys=["measurement"], seed=1),
    )


@pytest.mark.parametrize("key", ["received_measurement", "noisy_age_offset"])
def test_a_step_without_a_carried_key_says_which_key_is_missing(key):
    # the held measurement (network layer) and the packet's noisy-age offset (age layer)
    env = TransformedEnv(AutoResetCounter(torch.tensor([50.0])), _pair())
    td = env.reset().exclude(key)
    with pytest.raises(MissingKeyError, match=f"no '{key}'"):
        env.step(td.set("action", torch.zeros(1, 1)))


def test_a_zero_noise_std_fraction_is_the_uniform_noise_alone():
    # per slot: noisy age = age * max(0, V + 0 Z) = age * V, V ~ U(0, 2): in [0, 2 age]
    age_layer = AgeTransform(
        in_keys=["measurement"], noisy_age_model="per_slot", noise_std_fraction=0.0, seed=1
    )
    network = NetworkTransform(0.3, 0.5, in_keys=["measurement"], seed=0)
    env = TransformedEnv(AutoResetCounter(torch.tensor([1000.0])), Compose(network, age_layer))
    nxt = env.rollout(200, break_when_any_done=False)["next"]
    age, noisy = nxt["age"], nxt["noisy_age"]
    assert (age > 0).sum() > 100
    assert (noisy >= 0).all() and (noisy <= 2 * age).all()
    with pytest.raises(ValueError, match="noise_std_fraction"):
        AgeTransform(noise_std_fraction=-0.1)


def test_an_unseeded_age_layer_replays_after_torch_manual_seed_whatever_came_before():
    # seed=None: each full reset re-seeds from torch's RNG and drops the pending noise, so
    # the episode after torch.manual_seed(0) is the same after 3 or 11 slots of use
    pair = Compose(
        NetworkTransform(0.3, 0.5, in_keys=["measurement"], seed=None),
        AgeTransform(in_keys=["measurement"], seed=None),
    )
    env = TransformedEnv(AutoResetCounter(torch.tensor([1000.0, 1000.0])), pair)
    runs = []
    for warmup in (3, 11):
        env.rollout(warmup, break_when_any_done=False)
        torch.manual_seed(0)
        runs.append(env.rollout(40, break_when_any_done=False)["next"])
    assert torch.equal(runs[0]["age"], runs[1]["age"]) and (runs[0]["age"] > 0).any()
    assert torch.equal(runs[0]["noisy_age"], runs[1]["noisy_age"])


def test_the_state_spec_keeps_the_base_envs_entries_and_adds_the_age_state():
    # TorchRL's PendulumEnv has state entries of its own (th, thdot, params)
    unsqueeze = UnsqueezeTransform(-1, in_keys=["th"], out_keys=["th1"])
    network = NetworkTransform(0.3, 0.5, in_keys=["th1"], seed=0)
    env = TransformedEnv(PendulumEnv(), Compose(unsqueeze, network, AgeTransform(in_keys=["th1"])))
    base = set(PendulumEnv().state_spec.keys(True, True))
    state = set(env.state_spec.keys(True, True))
    assert base and base <= state
    assert {"received_measurement", "received_stamp", "noisy_age_offset"} <= state
