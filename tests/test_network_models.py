"""The network models of laa_rl.network.models: each simulator against a plain-Python
reference fed the same uniforms, the counters' balance, partial resets, saved state, the
fixed delay against a hand-written delayed observation, reordering under the age layer,
and refused settings."""

from __future__ import annotations

import math
from collections import deque
from pathlib import Path

import pytest
import torch
from torchrl.envs import Compose, TransformedEnv

from laa_rl.network import (
    FCFS,
    Blocking,
    FixedDelay,
    LCFSPreemptive,
    RandomDelay,
    Replace,
)
from laa_rl.network.models import PacketTrace
from laa_rl.transforms import AgeTransform, NetworkTransform
from tests._counter_env import AutoResetCounter

RATES = {"p": 0.4, "q": 0.5}


def _counter(num_envs: int) -> AutoResetCounter:
    """y(t) = [t], no episode end in the test's horizon."""
    return AutoResetCounter(torch.full((num_envs,), 10**6))


def _uniform_stream(seed: int, rows: int, num_envs: int):
    """The uniforms a simulator draws from its seed, slot by slot: ``torch.rand(R, rows, N)``
    blocks of ``R = min(64, 32768 // (rows N))`` slots (laa_rl.network.simulator)."""
    generator = torch.Generator().manual_seed(seed)
    slots = max(1, min(64, 32768 // (rows * num_envs)))
    while True:
        yield from torch.rand(slots, rows, num_envs, generator=generator)


def _reference_buffer(p, q, buffer, drop, uniforms, slots):
    """Delivered stamps of one env by a deque (-1: none), the slot order of laa_rl.keys."""
    held, out, drops = deque(), [], 0
    for slot in range(1, slots + 1):
        u = next(uniforms)
        if u[0, 0] < p:
            drops += len(held) == buffer
            if len(held) < buffer:
                held.append(slot)
            elif drop == "oldest":
                held.popleft()
                held.append(slot)
            elif drop == "newest":
                held[-1] = slot
        out.append(held.popleft() if held and u[1, 0] < q else -1)
    return out, drops


@pytest.mark.parametrize(
    ("model", "buffer", "drop"),
    [
        (FCFS(buffer=3), 3, "arrival"),
        (FCFS(buffer=2, drop="oldest"), 2, "oldest"),
        (FCFS(buffer=3, drop="newest"), 3, "newest"),
        (LCFSPreemptive(), 1, "oldest"),
        (Blocking(), 1, "arrival"),
        (Replace(), 2, "newest"),
    ],
)
def test_buffered_disciplines_match_a_deque_reference(model, buffer, drop):
    network = model.build(1, (), rates=RATES, seed=3)
    got = [int(network.step(torch.zeros(1)).stamp) for _ in range(400)]
    want, drops = _reference_buffer(0.4, 0.5, buffer, drop, _uniform_stream(3, 2, 1), 400)
    assert got == want
    assert int(network.dropped) == drops
    assert sum(s >= 0 for s in got) > 50 and drops > 5  # deliveries and drops exercised


def _reference_delays(p, delay_of, uniforms, slots):
    """Delivered stamps of one env when each packet travels alone (freshest wins a slot)."""
    due, out = {}, []
    for slot in range(1, slots + 1):
        u = next(uniforms)
        if u[0, 0] < p:
            due[slot + delay_of(float(u[2, 0]))] = slot  # a later packet overwrites
        out.append(due.pop(slot, -1))
    return out


@pytest.mark.parametrize(
    ("model", "delay_of"),
    [
        (
            RandomDelay(distribution="geometric"),
            lambda u: math.floor(math.log1p(-u) / math.log(0.5)),
        ),
        (RandomDelay(distribution="uniform", low=1, high=4), lambda u: 1 + min(int(u * 4), 3)),
        (RandomDelay(distribution="pmf", pmf=[0.2, 0.0, 0.8]), lambda u: 0 if u < 0.2 else 2),
        (FixedDelay(delay=3), lambda u: 3),
    ],
)
def test_delay_models_match_a_reference_and_reorder(model, delay_of):
    network = model.build(1, (), rates=RATES, seed=5)
    got = [int(network.step(torch.zeros(1)).stamp) for _ in range(400)]
    assert got == _reference_delays(0.4, delay_of, _uniform_stream(5, 3, 1), 400)
    if not isinstance(model, FixedDelay):
        delivered = [s for s in got if s >= 0]
        assert any(
            b < a for a, b in zip(delivered[:-1], delivered[1:], strict=True)
        )  # out of order


ALL_MODELS = [
    FCFS(buffer=4),
    FCFS(loss=0.3),
    LCFSPreemptive(loss=[0.0, 0.5]),
    Blocking(),
    Replace(
        gilbert_elliott={"good_to_bad": 0.1, "bad_to_good": 0.3, "loss_good": 0.0, "loss_bad": 0.9}
    ),
    RandomDelay(),
    FixedDelay(delay=[0, 6]),
]


@pytest.mark.parametrize("model", ALL_MODELS, ids=repr)
def test_no_packet_disappears_uncounted(model):
    network = model.build(32, (2,), rates=RATES, seed=0)
    for t in range(200):
        delivery = network.step(torch.full((32, 2), float(t + 1)))
        delivered = delivery.delivered
        assert torch.equal(delivery.payload[delivered, 0].long(), delivery.stamp[delivered])
        assert bool((delivery.stamp[~delivered] == -1).all())
        assert bool((delivery.payload[~delivered] == 0).all())
    balance = network.deliveries + network.dropped + network.lost + network.length
    assert torch.equal(network.arrivals, balance)


@pytest.mark.parametrize("model", ALL_MODELS, ids=repr)
def test_partial_reset_and_saved_state(model):
    network = model.build(8, (), rates=RATES, seed=1)
    for _ in range(30):
        network.step(torch.randn(8))
    twin = type(network).from_state_dict(network.state_dict())
    mask = torch.tensor([True, False] * 4)
    network.reset(mask)
    assert bool((network.slot[mask] == 0).all()) and bool((network.arrivals[mask] == 0).all())
    assert torch.equal(network.slot[~mask], twin.slot[~mask])
    # a copy made from the saved state replays the same slots as the original would
    copy = twin.clone()
    for _ in range(20):
        a, b = twin.step(torch.ones(8)), copy.step(torch.ones(8))
        assert torch.equal(a.stamp, b.stamp)


def test_fixed_delay_equals_a_hand_written_delayed_observation():
    """With p = 1 and delay d, y~(t) = y(max(t - d, 0)): TorchRL's ObservationDelay (absent
    from the installed TorchRL 0.15) and gymnasium's DelayObservation."""
    delay = 3
    env = TransformedEnv(
        _counter(2),
        Compose(
            NetworkTransform(
                1.0, 1.0, in_keys=["measurement"], seed=0, model=FixedDelay(delay=delay)
            ),
            AgeTransform(
                in_keys=["measurement"], out_keys=["received_measurement"], noisy_age=False
            ),
        ),
    )
    td = env.rollout(12, break_when_any_done=False)
    observed = td["next", "measurement"]
    received = td["next", "received_measurement"]
    for t in range(12):  # rollout row t is slot t + 1
        source = max(t + 1 - delay, 0)
        want = td["measurement"][:, 0] if source == 0 else observed[:, source - 1]
        assert torch.equal(received[:, t], want)
    assert bool((td["next", "age"][:, delay - 1 :] == delay).all())


def test_per_episode_delay_is_drawn_per_env():
    network = FixedDelay(delay=[2, 5]).build(400, (), rates={"p": 1.0, "q": 1.0}, seed=0)
    drawn = network.parameter("delay")
    assert set(drawn.tolist()) == {2, 3, 4, 5}
    network.reset()
    assert not torch.equal(drawn, network.parameter("delay"))


def test_age_under_reordering_keeps_the_freshest_and_never_jumps_up():
    env = TransformedEnv(
        _counter(16),
        Compose(
            NetworkTransform(0.6, 0.3, in_keys=["measurement"], seed=0, model=RandomDelay()),
            AgeTransform(
                in_keys=["measurement"], out_keys=["received_measurement"], noisy_age=False
            ),
        ),
    )
    nxt = env.rollout(300, break_when_any_done=False)["next"]
    delivered, fresh = nxt["delivered"], nxt["fresh"]
    assert bool((fresh <= delivered).all()) and bool((fresh == nxt["received"]).all())
    assert bool((delivered & ~fresh).any())  # out-of-order packets were delivered
    stamps = torch.where(delivered, nxt["delivered_stamp"], 0)
    assert torch.equal(nxt["received_stamp"][..., :1], stamps.cummax(1).values)
    age = nxt["age"][..., 0]  # [env, slot]
    assert bool((age[:, 1:] <= age[:, :-1] + 1).all())


@pytest.mark.parametrize(
    ("build", "message"),
    [
        (lambda: FCFS(buffer=0), "buffer"),
        (lambda: FCFS(buffer=True), "buffer"),
        (lambda: FCFS(buffer=257), "buffer must be 1..256 packets, got 257"),
        (lambda: FCFS(drop="middle"), "drop"),
        (lambda: Blocking(loss=1.5), "loss"),
        (lambda: Blocking(loss=True), "loss"),
        (lambda: Blocking(loss=[0.5, 0.1]), "loss"),
        (lambda: Replace(gilbert_elliott={"good_to_bad": 0.1}), "gilbert_elliott"),
        (lambda: RandomDelay(distribution="pmf", pmf=[0.5, 0.6]), "sum"),
        (lambda: RandomDelay(distribution="pmf", pmf=[1.2, -0.2]), "pmf[1]"),
        (lambda: RandomDelay(distribution="uniform", low=3, high=1), "low <= high"),
        (lambda: FixedDelay(delay=-1), "delay"),
        (lambda: FCFS(drop="oldest"), "needs a finite buffer"),
        (lambda: RandomDelay(high=3), "set the uniform delay"),
        (lambda: FixedDelay(delay=1.5), "delay"),
        (lambda: PacketTrace(path="no/such/file.csv", dt=0.1), "no/such/file.csv"),
    ],
)
def test_bad_settings_are_refused_at_construction(build, message):
    with pytest.raises(ValueError, match=message.replace("[", r"\[")):
        build()


def test_finite_buffers_accept_an_overloaded_link():
    """p >= q is refused for the infinite queue only: a finite buffer stays bounded."""
    with pytest.raises(ValueError, match="unstable"):
        NetworkTransform(0.6, 0.3)
    NetworkTransform(0.6, 0.3, model=Blocking())
    NetworkTransform(0.6, 0.3, model=FCFS(buffer=5))


def test_varying_mode_draws_rates_per_env_and_episode_for_any_model():
    network = Blocking(loss=[0.0, 0.4]).build(
        256, (), rates={"p": 0.1, "q": 0.3, "mode": "varying"}, seed=0
    )
    p, q, loss = network.p.clone(), network.q.clone(), network.parameter("loss").clone()
    assert bool((p < q).all()) and len(set(q.tolist())) == 256
    assert float(loss.min()) >= 0.0 and float(loss.max()) <= 0.4 and loss.std() > 0.05
    mask = torch.arange(256) < 128
    network.reset(mask)
    assert not torch.equal(network.q[mask], q[mask]) and torch.equal(network.q[~mask], q[~mask])
    assert torch.equal(network.parameter("loss")[~mask], loss[~mask])


@pytest.mark.parametrize("model", [Replace(loss=0.2), RandomDelay(), FixedDelay(delay=2)], ids=repr)
def test_a_transform_with_a_model_saves_and_restores_its_network(model):
    def env(seed):
        return TransformedEnv(
            _counter(4),
            NetworkTransform(0.5, 0.6, in_keys=["measurement"], seed=seed, model=model),
        )

    first = env(0)
    td = first.rollout(20, break_when_any_done=False)
    second = env(1)
    second.reset()
    second.transform.load_state_dict(first.transform.state_dict())
    last = td[:, -1]["next"].exclude("reward", "done", "terminated")
    a = first.rollout(30, auto_reset=False, tensordict=last, break_when_any_done=False)
    b = second.rollout(30, auto_reset=False, tensordict=last, break_when_any_done=False)
    assert torch.equal(a["next", "delivered_stamp"], b["next", "delivered_stamp"])
    assert type(second.transform.queue).__name__ == type(first.transform.queue).__name__


def test_the_fcfs_model_is_the_default_queue_bit_for_bit():
    def stamps(model):
        env = TransformedEnv(
            _counter(8), NetworkTransform(0.3, 0.5, in_keys=["measurement"], seed=4, model=model)
        )
        return env.rollout(300, break_when_any_done=False)["next", "delivered_stamp"]

    assert torch.equal(stamps(None), stamps(FCFS()))


TRACES = Path(__file__).resolve().parents[1] / "examples" / "traces"
GILBERT_ELLIOTT = {"good_to_bad": 0.1, "bad_to_good": 0.3, "loss_good": 0.05, "loss_bad": 0.9}
PLANNED_MODELS = [
    Blocking(loss=0.2),
    Replace(gilbert_elliott=GILBERT_ELLIOTT),
    FCFS(buffer=3, drop="oldest"),
    LCFSPreemptive(service_trace=str(TRACES / "opportunities.txt"), dt=0.1),
    RandomDelay(loss=0.3),
    RandomDelay(distribution="pmf", pmf=[0.2, 0.0, 0.8], gilbert_elliott=GILBERT_ELLIOTT),
    FixedDelay(delay=[0, 4]),
    PacketTrace(path=str(TRACES / "link.csv"), dt=0.1, loss=0.2),
]


@pytest.mark.parametrize("num_envs", [1, 40])
@pytest.mark.parametrize("model", PLANNED_MODELS, ids=repr)
def test_planned_full_steps_equal_the_slot_recursion(model, num_envs):
    """Full steps take the block plan; the same steps named active for every env take the
    slot recursion on the same draws: the two agree slot by slot, through partial resets,
    partial steps and copies."""
    planned, stepped = (model.build(num_envs, (2,), rates=RATES, seed=7) for _ in range(2))
    every = torch.ones(num_envs, dtype=torch.bool)
    events, delivered = torch.Generator().manual_seed(1), 0
    for t in range(300):
        payload = torch.full((num_envs, 2), float(t + 1))
        draw = torch.rand(3, generator=events)
        if draw[0] < 0.03:
            mask = torch.rand(num_envs, generator=events) < 0.5
            planned.reset(mask)
            stepped.reset(mask)
        if draw[1] < 0.03:
            some = torch.rand(num_envs, generator=events) < 0.5
            got, want = planned.step(payload, active=some), stepped.step(payload, active=some)
        else:
            got, want = planned.step(payload), stepped.step(payload, active=every)
        if draw[2] < 0.02:
            planned = planned.clone()
        for a, b in zip(got, want, strict=True):
            assert torch.equal(a, b)
        delivered += int(got.delivered.sum())
        for name in ("slot", "arrivals", "deliveries", "dropped", "lost", "length"):
            assert torch.equal(getattr(planned, name), getattr(stepped, name)), name
    assert delivered > 20
