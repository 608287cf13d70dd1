"""NetworkTransform and AgeTransform as TorchRL transforms, on stand-in and TorchRL envs."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import (
    CatTensors,
    Compose,
    EnvBase,
    InitTracker,
    TransformedEnv,
    UnsqueezeTransform,
)
from torchrl.envs.custom import PendulumEnv
from torchrl.envs.utils import check_env_specs, step_mdp

from laa_rl.network import average_age
from laa_rl.transforms import AgeTransform, NetworkTransform
from laa_rl.transforms.age import noise_block_slots


class ClockEnv(EnvBase):
    """Stand-in system whose measurement names its own generation slot.

    ``y(t) = [t, -t, u(t-1)]`` with ``t`` the slots since the env's reset, so the state part
    (``target_dim = 2``) of any received measurement must equal its stamp. ``horizon``
    (``[*B]`` ints) terminates env ``i`` at ``t = horizon[i]``, for natural partial resets.
    """

    batch_locked = True
    target_dim = 2

    def __init__(self, batch_size=(4,), horizon: torch.Tensor | None = None):
        super().__init__(batch_size=torch.Size(batch_size))
        b = self.batch_size
        self.observation_spec = Composite(measurement=Unbounded((*b, 3)), shape=b)
        self.action_spec = Bounded(-1.0, 1.0, (*b, 1))
        self.reward_spec = Unbounded((*b, 1))
        self.t = torch.zeros((*b, 1))
        self.last_u = torch.zeros((*b, 1))
        self.horizon = None if horizon is None else horizon.reshape(*b, 1).float()
        self.poison = False

    def _out(self, done: torch.Tensor, reward: bool) -> TensorDict:
        measurement = torch.cat([self.t, -self.t, self.last_u], -1)
        if self.poison:
            measurement[..., 0] = float("nan")
        out = {"measurement": measurement, "done": done, "terminated": done.clone()}
        if reward:
            out["reward"] = torch.zeros_like(self.t)
        return TensorDict(out, batch_size=self.batch_size)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDict:
        reset = None if tensordict is None else tensordict.get("_reset", None)
        if reset is None:
            self.t, self.last_u = torch.zeros_like(self.t), torch.zeros_like(self.last_u)
        else:
            keep = ~reset.reshape(self.t.shape)
            self.t, self.last_u = self.t * keep, self.last_u * keep
        return self._out(torch.zeros(self.t.shape, dtype=torch.bool), reward=False)

    def _step(self, tensordict: TensorDictBase) -> TensorDict:
        self.t = self.t + 1
        self.last_u = tensordict.get("action").clone()
        done = torch.zeros(self.t.shape, dtype=torch.bool)
        if self.horizon is not None:
            done = self.t >= self.horizon
        return self._out(done, reward=True)

    def _set_seed(self, seed: int | None) -> None:
        pass


def clock_stack(n=4, p=0.3, q=0.5, *, seed=0, horizon=None, network=None, age=None):
    network = {"seed": seed, "diagnostics": True, **(network or {})}
    age = {"seed": seed + 1, **(age or {})}
    return TransformedEnv(
        ClockEnv((n,), horizon=horizon),
        Compose(NetworkTransform(p, q, **network), AgeTransform(**age), InitTracker()),
    )


def td_equal(a: TensorDictBase, b: TensorDictBase) -> bool:
    """Same keys, and every entry equal."""
    keys_a, keys_b = set(a.keys(True, True)), set(b.keys(True, True))
    return keys_a == keys_b and all(torch.equal(a[k], b[k]) for k in keys_a)


def policy(td: TensorDictBase) -> TensorDictBase:
    """A deterministic control that changes every slot (so u(t-1) is recognisable)."""
    return td.set("action", torch.sin(td.get("measurement")[..., :1] + 0.5))


# -------------------------------------------------------------------------------- specs
@pytest.mark.parametrize("mode", ["fixed", "varying"])
@pytest.mark.parametrize("known_control", [False, True])
@pytest.mark.parametrize("noisy_age", [False, True])
def test_check_env_specs_stand_in(mode, known_control, noisy_age):
    env = clock_stack(
        network={"mode": mode}, age={"known_control": known_control, "noisy_age": noisy_age}
    )
    check_env_specs(env)
    td = env.rollout(3)
    assert ("noisy_age" in td) == noisy_age
    assert td["next", "age"].shape == (4, 3, 2) and td["next", "received_stamp"].shape == (4, 3, 2)
    assert td["next", "slot"].dtype == torch.int64 and td["next", "delivered"].dtype == torch.bool


def test_batch_unlocked_torchrl_pendulum():
    """PendulumEnv gets its batch at reset; its (theta, theta_dot) is the measurement."""
    env = TransformedEnv(
        PendulumEnv(),
        Compose(
            UnsqueezeTransform(-1, in_keys=["th", "thdot"], out_keys=["th1", "thdot1"]),
            CatTensors(["th1", "thdot1"], "observation"),
            NetworkTransform(0.3, 0.5, in_keys=["observation"], seed=0),
            AgeTransform("observation", seed=1),
        ),
    )
    base = env.base_env
    td = env.reset(base.gen_params(batch_size=[8]))
    assert td["age"].shape == (8, 2) and (td["age"] == 0).all()
    assert torch.equal(td["received_measurement"], td["observation"])
    rollout = env.rollout(30, tensordict=td, auto_reset=False)
    nxt = rollout["next"]
    assert torch.equal(nxt["slot"][:, -1, 0], torch.full((8,), 30))
    assert torch.equal(nxt["age"][..., 0], (nxt["slot"] - nxt["received_stamp"])[..., 0].float())


def test_two_dimensional_batch():
    env = TransformedEnv(
        ClockEnv((2, 3)), Compose(NetworkTransform(0.3, 0.5, seed=0), AgeTransform(seed=0))
    )
    check_env_specs(env)
    rollout = env.rollout(20)
    assert rollout["next", "age"].shape == (2, 3, 20, 2)
    stamp = rollout["next", "received_stamp"][..., 0].float()
    assert torch.equal(rollout["next", "received_measurement"][..., 0], stamp)


# ------------------------------------------------------------------------ contract
def test_received_measurement_is_the_one_generated_at_its_stamp():
    env = clock_stack(n=16, p=0.3, q=0.5)
    td0 = env.reset()
    assert (td0["age"] == 0).all() and (td0["received_stamp"] == 0).all()
    assert torch.equal(td0["received_measurement"], td0["measurement"])
    assert not td0["received"].any() and (td0["slot"] == 0).all()
    rollout = env.rollout(300, policy, tensordict=td0, auto_reset=False)
    nxt = rollout["next"]
    y_tilde, stamp, slot = nxt["received_measurement"], nxt["received_stamp"], nxt["slot"]
    assert torch.equal(y_tilde[..., 0], stamp[..., 0].float())  # y~ = y(U): its own stamp
    assert torch.equal(y_tilde[..., 1], -stamp[..., 0].float())
    assert torch.equal(nxt["age"], (slot - stamp).float())
    received = nxt["received"][..., 0]
    assert torch.equal(received, nxt["delivered"][..., 0])  # FCFS: every delivery is fresher
    age = nxt["age"][..., 0]
    previous = torch.cat([torch.zeros(16, 1), age[:, :-1]], 1)
    assert torch.equal(age[~received], previous[~received] + 1)  # held: age grows by one
    delivered_age = (slot[..., 0] - nxt["delivered_stamp"][..., 0]).float()
    assert torch.equal(age[received], delivered_age[received])
    assert received.any() and (nxt["queue_length"] > 0).any()
    # the control part travels in the same packet: u(U - 1)
    assert torch.equal(stamp[..., 1], stamp[..., 0])


def test_p_one_q_one_gives_fresh_measurements():
    env = clock_stack(n=3, p=1.0, q=1.0, network={"allow_unstable": True})
    rollout = env.rollout(10, policy)
    assert (rollout["next", "age"] == 0).all()
    assert torch.equal(rollout["next", "received_measurement"], rollout["next", "measurement"])


def test_known_control_is_current_with_age_zero():
    env = clock_stack(n=8, p=0.1, q=0.3, age={"known_control": True})
    rollout = env.rollout(100, policy)
    nxt = rollout["next"]
    assert torch.equal(nxt["received_measurement"][..., 2], nxt["measurement"][..., 2])
    assert (nxt["age"][..., 1] == 0).all()
    assert torch.equal(nxt["received_stamp"][..., 1], nxt["slot"][..., 0])
    assert torch.equal(nxt["received_measurement"][..., 0], nxt["received_stamp"][..., 0].float())
    assert (nxt["age"][..., 0] > 0).any()


# ------------------------------------------------------------------------ noisy age
V_STD = math.sqrt(4 / 12)  # std of U(0, 2)


def test_per_slot_noisy_age_model_and_true_age_untouched():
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


@pytest.mark.parametrize("known_control", [False, True])
def test_per_packet_noisy_age_hand_computed(known_control):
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


def test_per_packet_draws_have_the_papers_distribution():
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


def test_noisy_age_model_refuses_unknown_values():
    with pytest.raises(ValueError, match=r"noisy_age_model='.*' is not one of \('per_packet'"):
        AgeTransform(noisy_age_model="per_step")


def test_noisy_age_reset_is_zero_and_partial_reset_keeps_offsets():
    env = clock_stack(n=6, p=0.4, q=0.45)
    td = step_mdp(env.rollout(40, policy, return_contiguous=True)[..., -1])
    assert (td["noisy_age_offset"] != 0).any()
    before = td.clone()
    mask = torch.tensor([True, False, False, True, False, False])
    td = env.reset(td.set("_reset", mask.unsqueeze(-1)))
    assert (td["noisy_age"][mask] == 0).all() and (td["noisy_age_offset"][mask] == 0).all()
    assert torch.equal(td["noisy_age_offset"][~mask], before["noisy_age_offset"][~mask])
    assert torch.equal(td["noisy_age"][~mask], before["noisy_age"][~mask])


# ----------------------------------------------------------------- partial resets
def test_partial_reset_touches_only_reset_envs():
    env = clock_stack(n=6, p=0.4, q=0.45)
    td = env.rollout(40, policy, return_contiguous=True)[..., -1]
    td = step_mdp(td)
    before = td.clone()
    mask = torch.tensor([True, False, False, True, False, False])
    td.set("_reset", mask.unsqueeze(-1))
    td = env.reset(td)
    keep = ~mask
    for key in before.keys(True, True):
        assert torch.equal(td[key][keep], before[key][keep]), key
    assert (td["slot"][mask] == 0).all() and (td["age"][mask] == 0).all()
    assert (td["queue_length"][mask] == 0).all() and td["is_init"][mask].all()
    assert torch.equal(td["received_measurement"][mask], td["measurement"][mask])
    td = env.step(policy(td))["next"]
    assert torch.equal(td["slot"][keep], before["slot"][keep] + 1)
    assert (td["slot"][mask] == 1).all()


def test_done_triggers_partial_reset_through_step_and_maybe_reset():
    horizon = torch.tensor([3, 5, 7, 1000])
    env = clock_stack(n=4, p=0.5, q=0.6, horizon=horizon)
    rollout = env.rollout(20, policy, break_when_any_done=False)
    slot = rollout["next", "slot"][..., 0]
    for i, h in enumerate(horizon.tolist()):
        expected = torch.arange(20) % h + 1
        assert torch.equal(slot[i], expected), i
    stamp = rollout["next", "received_stamp"][..., 0].float()
    assert torch.equal(rollout["next", "received_measurement"][..., 0], stamp)
    assert (rollout["next", "received_stamp"][..., 0] <= slot).all()


# ------------------------------------------------------------- long-run mean age
def test_long_run_mean_age_through_the_torchrl_stack():
    settings = [(0.3, 0.5), (0.1, 0.3)]
    n_per = 256
    p = torch.tensor([s[0] for s in settings]).repeat_interleave(n_per)
    q = torch.tensor([s[1] for s in settings]).repeat_interleave(n_per)
    env = clock_stack(
        n=len(p), p=p, q=q, seed=11, network={"check_finite": False}, age={"noisy_age": False}
    )
    td = env.reset()
    td.set("action", torch.zeros(len(p), 1))
    total, warmup, slots = torch.zeros(len(p), dtype=torch.float64), 300, 3000
    for t in range(warmup + slots):
        td = step_mdp(env.step(td), keep_other=True, exclude_action=False)
        if t >= warmup:
            total += td["age"][:, 0]
    for k, (pk, qk) in enumerate(settings):
        mean = float(total[k * n_per : (k + 1) * n_per].mean()) / slots
        assert mean == pytest.approx(average_age(pk, qk), rel=0.02), (pk, qk)


# ---------------------------------------------------------------- varying network
def test_varying_network_is_constant_per_episode_and_redrawn_at_reset():
    horizon = torch.full((256,), 10)
    env = clock_stack(n=256, network={"mode": "varying"}, horizon=horizon)
    rollout = env.rollout(25, policy, break_when_any_done=False)
    p, q = rollout["next", "network_p"][..., 0], rollout["next", "network_q"][..., 0]
    assert (q >= 1e-2).all() and (q < 1).all() and (p >= 1e-3).all() and (p < q).all()
    for episode in (slice(0, 9), slice(10, 19)):
        assert (p[:, episode] == p[:, episode.start : episode.start + 1]).all()
    assert (q[:, 0] != q[:, 10]).all() and (p[:, 10] != p[:, 20]).all()


# ------------------------------------------------------------------------- seeding
def test_same_seed_same_trajectory_different_seed_differs():
    def run(seed):
        return clock_stack(n=8, seed=seed).rollout(50, policy)

    assert td_equal(run(1), run(1))
    different = run(2)
    assert not torch.equal(run(1)["next", "delivered"], different["next", "delivered"])
    assert not torch.equal(run(1)["next", "noisy_age"], different["next", "noisy_age"])


def test_set_seed_on_transforms_replays():
    env = clock_stack(n=8, seed=0)
    first = env.rollout(30, policy)
    for transform in env.transform:
        if hasattr(transform, "set_seed"):
            transform.set_seed(0 if isinstance(transform, NetworkTransform) else 1)
    assert td_equal(env.rollout(30, policy), first)


# -------------------------------------------------------------------------- errors
def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="in_keys takes exactly one key"):
        NetworkTransform(0.1, 0.3, in_keys=["a", "b"])
    with pytest.raises(ValueError, match=r"p must lie in \(0, 1\]"):
        NetworkTransform(1.5, 0.3)
    with pytest.raises(ValueError, match="unstable"):
        NetworkTransform(0.3, 0.3)
    with pytest.raises(ValueError, match=r"mode=.other. is not one of"):
        NetworkTransform(0.1, 0.3, mode="other")
    with pytest.raises(ValueError, match="same number of entries"):
        NetworkTransform(torch.full((3,), 0.1), torch.full((2,), 0.3))
    with pytest.raises(ValueError, match="target_dim must be"):
        AgeTransform(target_dim=-1)


def test_per_env_p_must_match_the_batch():
    env = clock_stack(n=4, p=torch.full((3,), 0.1), q=0.3)
    with pytest.raises(ValueError, match="per-env p/q have 3 entries but the env batch"):
        env.reset()


def test_target_dim_larger_than_measurement_raises():
    env = TransformedEnv(ClockEnv((2,)), Compose(NetworkTransform(), AgeTransform(target_dim=4)))
    with pytest.raises(ValueError, match=r"target_dim must lie in \[0, 3\]"):
        env.reset()


def test_step_before_reset_raises():
    env = clock_stack(n=2)
    td = env.full_action_spec.rand()
    with pytest.raises((RuntimeError, KeyError)):
        env.step(td)


def test_nan_measurement_reaching_the_network_raises():
    env = clock_stack(n=2)
    td = env.reset()
    env.base_env.poison = True
    with pytest.raises(ValueError, match="non-finite"):
        env.rand_step(td)
    fast = clock_stack(n=2, network={"check_finite": False})
    td = fast.reset()
    fast.base_env.poison = True
    fast.rand_step(td)  # switched off: no check


def test_forward_is_not_supported():
    with pytest.raises(NotImplementedError, match="stateful"):
        NetworkTransform()(TensorDict({}, []))


def test_partial_step_advances_only_named_envs():
    env = clock_stack(n=3, p=1.0, q=1.0, network={"allow_unstable": True})
    td = env.reset()
    td = policy(td)
    td.set("_step", torch.tensor([True, False, True]))
    nxt = env.step(td)["next"]
    assert nxt["slot"][:, 0].tolist() == [1, 0, 1]
    assert nxt["delivered"][:, 0].tolist() == [True, False, True]
    assert nxt["age"][1].tolist() == [0.0, 0.0]
