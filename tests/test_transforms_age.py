"""AgeTransform (after NetworkTransform), the ages of the received measurement:
TorchRL's transform contract, the noisy age, target_dim and the known control, partial
resets, seeding, the state spec, bad inputs (a class each).

The map of all the transform tests: ``_transform_contract.py``.
"""

from __future__ import annotations

import math

import pytest
import torch
from _counter_env import AutoResetCounter
from _transform_contract import ContractBase, age, network
from _transform_envs import ClockEnv, clock_stack, pair, policy, td_equal
from tensordict import TensorDict
from torchrl.envs import Compose, GymEnv, TransformedEnv, UnsqueezeTransform
from torchrl.envs.custom import PendulumEnv
from torchrl.envs.utils import step_mdp

from laa_rl.systems import LinearVehicleEnv
from laa_rl.transforms import AgeTransform, NetworkTransform
from laa_rl.transforms._common import MissingKeyError
from laa_rl.transforms.age import noise_block_slots


class TestAgeTransformContract(ContractBase):
    """TorchRL's transform contract on AgeTransform (behind a NetworkTransform)."""

    make = staticmethod(age)
    below = staticmethod(lambda: [network()])


V_STD = math.sqrt(4 / 12)  # std of U(0, 2)


class FixedNetwork(NetworkTransform):
    """Delivers the packets of a fixed schedule: ``deliveries[t] = stamp`` (or absent)."""

    def __init__(self, deliveries: dict[int, int]) -> None:
        super().__init__(1.0, 1.0, allow_unstable=True)
        self.deliveries = deliveries

    def _step(self, tensordict, next_tensordict):
        next_tensordict = super()._step(tensordict, next_tensordict)
        slot = int(next_tensordict["slot"])
        stamp = self.deliveries.get(slot, -1)
        measurement = next_tensordict["measurement"]
        delivered = torch.tensor([stamp >= 0])
        payload = torch.tensor([float(stamp), -float(stamp), 0.0]) if stamp >= 0 else measurement
        next_tensordict.set("delivered", delivered)
        next_tensordict.set("delivered_stamp", torch.tensor([stamp]))
        next_tensordict.set("delivered_measurement", payload * delivered)
        return next_tensordict


def clamped_draw_moments(fraction: float, high: float = 2.0) -> tuple[float, float]:
    """Mean and variance of ``max(0, V + fraction * Z)``, ``V ~ U(0, high)``, ``Z ~ N(0, 1)``:
    the Gaussian partial moments in closed form, integrated over ``V`` (trapezoid)."""
    v = torch.linspace(0.0, high, 200_001, dtype=torch.float64)
    if fraction == 0:
        first, second = v, v**2
    else:
        a = v / fraction
        cdf, pdf = torch.special.ndtr(a), torch.exp(-(a**2) / 2) / math.sqrt(2 * math.pi)
        first = v * cdf + fraction * pdf
        second = (v**2 + fraction**2) * cdf + v * fraction * pdf
    mean = float(torch.trapezoid(first, v)) / high
    return mean, float(torch.trapezoid(second, v)) / high - mean**2


class TestAgeNoisyAge:
    """The noisy age: per slot and per packet, against hand-computed draws and the
    paper's distribution; the true age untouched."""

    def test_per_slot_noisy_age_model_and_true_age_untouched(self):
        kwargs = {"n": 512, "p": 0.05, "q": 0.5, "seed": 3}
        noisy = clock_stack(**kwargs, age={"noisy_age_model": "per_slot"}).rollout(100, policy)
        plain = clock_stack(**kwargs, age={"noisy_age": False}).rollout(100, policy)
        assert td_equal(noisy.exclude("noisy_age", ("next", "noisy_age")), plain)
        age, estimate = noisy["next", "age"], noisy["next", "noisy_age"]
        assert (estimate >= 0).all()
        assert (estimate[age == 0] == 0).all()
        ratio = estimate[age > 5] / age[age > 5]  # clamping is negligible there
        assert float(ratio.mean()) == pytest.approx(1.0, abs=0.01)  # E[U(0,2)] = 1
        assert float(ratio.std()) == pytest.approx(math.sqrt(4 / 12 + 0.01), rel=0.02)
        # fresh draws per slot: consecutive slots of the same (held) age differ
        assert not torch.equal(estimate[:, 1:], estimate[:, :-1])

    @pytest.mark.parametrize("known_control", [False, True])
    def test_per_packet_noisy_age_hand_computed(self, known_control):
        """Packets (stamp 2 at slot 5, stamp 4 at slot 6, stamp 9 at slot 12) and a generator
        seeded as the transform's: between receptions the noisy age is the true age plus a
        constant offset, and each offset is ``max(0, D (V + 0.1 Z)) - D`` for the delay D at
        reception, with the V and Z of that slot drawn as the transform draws them (a block of
        K slots: K uniforms, then K normals)."""
        deliveries = {5: 2, 6: 4, 12: 9}
        env = TransformedEnv(
            ClockEnv(()),
            Compose(
                FixedNetwork(deliveries),
                AgeTransform(seed=7, known_control=known_control),
            ),
        )
        nxt = env.rollout(15, lambda td: td.set("action", torch.zeros(1)))["next"]
        gen = torch.Generator().manual_seed(7)
        block = noise_block_slots(1)
        assert block >= 15  # one block serves the whole rollout
        v = 2.0 * torch.rand(block, 1, generator=gen)  # V ~ U(0, 2) of slots 1, 2, ...
        z = torch.randn(block, 1, generator=gen)
        expected_age, expected_noisy, offset, stamp = [], [], 0.0, 0
        for slot in range(1, 16):
            if slot in deliveries:
                stamp, delay = deliveries[slot], float(slot - deliveries[slot])
                w = float(v[slot - 1] + 0.1 * z[slot - 1])
                offset = max(0.0, delay * w) - delay
            expected_age.append(slot - stamp)
            expected_noisy.append(slot - stamp + offset)
        assert nxt["age"][:, 0].tolist() == expected_age
        assert nxt["received"][:, 0].tolist() == [s in deliveries for s in range(1, 16)]
        assert torch.allclose(nxt["noisy_age"][:, 0], torch.tensor(expected_noisy), atol=1e-5)
        # the offset is constant between receptions, and not zero (it was drawn)
        offsets = (nxt["noisy_age"] - nxt["age"])[:, 0]
        assert torch.allclose(offsets[4:5], torch.zeros(1) + offsets[4]) and offsets[4] != 0
        assert torch.allclose(offsets[5:11], offsets[5].expand(6))
        assert (offsets[:4] == 0).all()  # before the first packet: y(0) with noisy age 0
        if known_control:
            assert (nxt["noisy_age"][:, 1] == 0).all() and (nxt["age"][:, 1] == 0).all()
        else:  # one packet carries both groups: one draw for both
            assert torch.equal(nxt["noisy_age"][:, 1], nxt["noisy_age"][:, 0])

    def test_per_packet_draws_have_the_papers_distribution(self):
        """Estimated delay / D at every reception with D >= 1 is ``max(0, V + 0.1 Z)``: its mean
        (about 1, E[V] = 1) and variance match the closed form within 4 standard errors, and the
        variance without the Gaussian term lies more than 6 standard errors away (so a dropped
        Gaussian term fails this test)."""
        env = clock_stack(n=4096, p=0.2, q=0.3, seed=5)
        nxt = env.rollout(150, policy)["next"]
        received = nxt["received"][..., 0]
        delay = (nxt["slot"] - nxt["delivered_stamp"])[..., 0].double()
        noisy, age = nxt["noisy_age"][..., 0].double(), nxt["age"][..., 0].double()
        # noisy age = age + offset; the offset changes only at receptions
        offset = noisy - age
        previous = torch.cat([torch.zeros(len(offset), 1, dtype=offset.dtype), offset[:, :-1]], 1)
        assert torch.allclose(offset[~received], previous[~received], atol=1e-3)
        at = received & (delay >= 1)
        ratio = noisy[at] / delay[at]
        n = ratio.numel()
        assert n > 80_000
        mean, variance = clamped_draw_moments(0.1)
        assert mean == pytest.approx(1.0, abs=2e-3)  # the clamp moves the mean by ~1e-3
        assert float(ratio.mean()) == pytest.approx(mean, abs=4 * math.sqrt(variance / n))
        mu4 = 16 / 80 + 6 * V_STD**2 * 0.01 + 3 * 0.01**2  # 4th central moment of V + 0.1 Z
        se_var = math.sqrt((mu4 - variance**2) / n)
        assert float(ratio.var()) == pytest.approx(variance, abs=4 * se_var)
        _, variance_without_gaussian = clamped_draw_moments(0.0)
        assert abs(variance_without_gaussian - variance) > 6 * se_var

    def test_a_zero_noise_std_fraction_is_the_uniform_noise_alone(self):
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


class TwoEntryCounter(AutoResetCounter):
    """``y = [t, -t]``; ``target_dim`` set by each subclass (the AgeTransform reads it)."""

    def __init__(self, horizon: torch.Tensor) -> None:
        super().__init__(horizon, entries=2)


class SplitCounter(TwoEntryCounter):
    target_dim = 1


class BoolTargetDimCounter(TwoEntryCounter):
    target_dim = True  # not an int: ignored


class TestAgeTargetDimAndKnownControl:
    """target_dim splits the measurement; with the known control its part is current."""

    def test_known_control_is_current_with_age_zero(self):
        env = clock_stack(n=8, p=0.1, q=0.3, age={"known_control": True})
        rollout = env.rollout(100, policy)
        nxt = rollout["next"]
        assert torch.equal(nxt["received_measurement"][..., 2], nxt["measurement"][..., 2])
        assert (nxt["age"][..., 1] == 0).all()
        assert torch.equal(nxt["received_stamp"][..., 1], nxt["slot"][..., 0])
        assert torch.equal(
            nxt["received_measurement"][..., 0], nxt["received_stamp"][..., 0].float()
        )
        assert (nxt["age"][..., 0] > 0).any()

    def test_target_dim_of_the_age_layer_lies_in_zero_to_the_measurement_size(self):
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

    def test_the_base_envs_int_target_dim_splits_the_known_control_and_a_bool_is_ignored(self):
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

    def test_target_dim_of_the_base_env_without_a_batched_env(self):
        env = TransformedEnv(
            LinearVehicleEnv(batch_size=(2,)), pair("measurement", known_control=True)
        )
        nxt = env.rollout(20)["next"]  # target_dim 4 from the class: controls fresh, age 0
        assert torch.equal(nxt["received_measurement"][..., 4:], nxt["measurement"][..., 4:])
        assert (nxt["age"][..., 1] == 0).all() and (nxt["age"][..., 0] > 0).any()

    def test_scalar_key_in_known_control_mode_has_an_empty_control_part(self):
        env = TransformedEnv(PendulumEnv(), pair("th", known_control=True))
        td = env.reset(PendulumEnv.gen_params(batch_size=[3]))
        nxt = env.rollout(20, tensordict=td, auto_reset=False)["next"]
        assert (nxt["age"][..., 1] == 0).all() and nxt["received_measurement"].shape == (3, 20)


class TestAgePartialReset:
    """A partial reset zeroes the reset envs' ages and keeps the others' state."""

    def test_noisy_age_reset_is_zero_and_partial_reset_keeps_offsets(self):
        env = clock_stack(n=6, p=0.4, q=0.45)
        td = step_mdp(env.rollout(40, policy, return_contiguous=True)[..., -1])
        assert (td["noisy_age_offset"] != 0).any()
        before = td.clone()
        mask = torch.tensor([True, False, False, True, False, False])
        td = env.reset(td.set("_reset", mask.unsqueeze(-1)))
        assert (td["noisy_age"][mask] == 0).all() and (td["noisy_age_offset"][mask] == 0).all()
        assert torch.equal(td["noisy_age_offset"][~mask], before["noisy_age_offset"][~mask])
        assert torch.equal(td["noisy_age"][~mask], before["noisy_age"][~mask])

    def test_partial_reset_keeps_the_other_envs_stamps_and_noisy_age_offsets(self):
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
        assert (before["received_stamp"][1] > 0).all() and (
            before["noisy_age_offset"][1] != 0
        ).all()
        out = env.reset(td.set("_reset", torch.tensor([[True], [False]])))
        # (TorchRL itself restores the kept envs' entries from the input: only dtypes show)
        for key in (
            "received_measurement",
            "received_stamp",
            "age",
            "noisy_age",
            "noisy_age_offset",
        ):
            assert torch.equal(out[key][1], before[key][1]) and out[key].dtype == before[key].dtype
        assert out["received_stamp"].dtype == torch.int64
        assert (out["age"][0] == 0).all() and (out["noisy_age_offset"][0] == 0).all()
        assert torch.equal(out["received_stamp"][0], torch.zeros(2, dtype=torch.int64))


def _pair(network_seed: int | None = 0) -> Compose:
    return Compose(
        NetworkTransform(0.3, 0.5, in_keys=["measurement"], seed=network_seed),
        AgeTransform(in_keys=["measurement"], seed=1),
    )


class TestAgeSeeding:
    """The noise's seeding: seeded and from torch's RNG."""

    def test_a_seeded_age_layer_draws_fresh_noise_in_every_episode(self):
        # the network re-seeds from torch's RNG at each full reset (seed None): both episodes
        # get the same packets; the age layer's seeded stream runs on, so the noise differs
        env = TransformedEnv(
            AutoResetCounter(torch.tensor([1000.0, 1000.0])), _pair(network_seed=None)
        )
        episodes = []
        for _ in range(2):
            torch.manual_seed(0)
            episodes.append(env.rollout(40, break_when_any_done=False)["next"])
        first, second = episodes
        assert torch.equal(first["age"], second["age"]) and (first["age"] > 0).any()
        assert not torch.equal(first["noisy_age"], second["noisy_age"])

    def test_an_unseeded_age_layer_replays_after_torch_manual_seed_whatever_came_before(self):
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


class TestAgeSpecs:
    """The state spec."""

    def test_the_state_spec_keeps_the_base_envs_entries_and_adds_the_age_state(self):
        # TorchRL's PendulumEnv has state entries of its own (th, thdot, params)
        unsqueeze = UnsqueezeTransform(-1, in_keys=["th"], out_keys=["th1"])
        network = NetworkTransform(0.3, 0.5, in_keys=["th1"], seed=0)
        env = TransformedEnv(
            PendulumEnv(), Compose(unsqueeze, network, AgeTransform(in_keys=["th1"]))
        )
        base = set(PendulumEnv().state_spec.keys(True, True))
        state = set(env.state_spec.keys(True, True))
        assert base and base <= state
        assert {"received_measurement", "received_stamp", "noisy_age_offset"} <= state


class TestAgeBadInputs:
    """Bad arguments and tensordicts without the carried state are refused."""

    def test_noisy_age_model_refuses_unknown_values(self):
        with pytest.raises(ValueError, match=r"noisy_age_model='.*' is not one of \('per_packet'"):
            AgeTransform(noisy_age_model="per_step")

    def test_target_dim_larger_than_measurement_raises(self):
        env = TransformedEnv(
            ClockEnv((2,)), Compose(NetworkTransform(), AgeTransform(target_dim=4))
        )
        with pytest.raises(ValueError, match=r"target_dim must lie in \[0, 3\]"):
            env.reset()

    @pytest.mark.parametrize("key", ["received_measurement", "noisy_age_offset"])
    def test_a_step_without_a_carried_key_says_which_key_is_missing(self, key):
        # the held measurement (network layer) and the packet's noisy-age offset (age layer)
        env = TransformedEnv(AutoResetCounter(torch.tensor([50.0])), _pair())
        td = env.reset().exclude(key)
        with pytest.raises(MissingKeyError, match=f"no '{key}'"):
            env.step(td.set("action", torch.zeros(1, 1)))

    def test_stepping_a_tensordict_without_the_age_state_says_so(self):
        env = TransformedEnv(GymEnv("Pendulum-v1"), pair())
        td = env.reset().exclude("received_stamp")
        with pytest.raises(MissingKeyError, match="step the tensordict returned by env.reset"):
            env.rand_step(td)
