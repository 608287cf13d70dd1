"""Every network simulator's state as an nn.Module's: a clone is independent, a saved and
loaded state replays the same slots, ``.to()`` converts the payloads and keeps the
stream, and a transform whose queue is not built yet loads a saved one."""

from __future__ import annotations

import io
from pathlib import Path

import pytest
import torch
from torch import nn
from torchrl.envs import TransformedEnv

from laa_rl.network import FCFS, Blocking, FixedDelay, LCFSPreemptive, RandomDelay, Replace
from laa_rl.network.models import PacketTrace
from laa_rl.transforms import NetworkTransform
from tests._counter_env import AutoResetCounter

TRACES = Path(__file__).resolve().parents[1] / "examples" / "traces"
RATES = {"p": 0.4, "q": 0.5}
GILBERT_ELLIOTT = {"good_to_bad": 0.1, "bad_to_good": 0.3, "loss_good": 0.0, "loss_bad": 0.9}
MODELS = {  # one of each simulator and of each of their ways to draw
    "fcfs": FCFS,
    "fcfs loss": lambda: FCFS(loss=[0.1, 0.3]),
    "fcfs service trace": lambda: FCFS(service_trace=str(TRACES / "opportunities.txt"), dt=0.01),
    "fcfs buffer=3 oldest": lambda: FCFS(buffer=3, drop="oldest"),
    "lcfs_preemptive": LCFSPreemptive,
    "blocking": Blocking,
    "replace gilbert_elliott": lambda: Replace(gilbert_elliott=GILBERT_ELLIOTT),
    "random_delay geometric": RandomDelay,
    "random_delay uniform": lambda: RandomDelay(distribution="uniform", low=0, high=4),
    "random_delay pmf": lambda: RandomDelay(distribution="pmf", pmf=[0.5, 0.3, 0.2]),
    "fixed_delay": lambda: FixedDelay(delay=[0, 6]),
    "trace": lambda: PacketTrace(path=str(TRACES / "link.csv"), dt=0.1),
}
NUM_ENVS = 6


def _build(name: str, dtype: torch.dtype = torch.float32):
    network = MODELS[name]().build(NUM_ENVS, (2,), rates=RATES, dtype=dtype, seed=3)
    for t in range(45):  # mid-block, with packets waiting or in flight
        network.step(torch.full((NUM_ENVS, 2), float(t + 1), dtype=dtype))
    return network


def _run(network, slots: int = 40) -> list[tuple[torch.Tensor, ...]]:
    """The deliveries of ``slots`` slots, a partial step and a partial reset among them."""
    num_envs, shape = network.num_envs, network.payload_shape
    out, half = [], torch.arange(num_envs) % 2 == 0
    for t in range(slots):
        payload = torch.full((num_envs, *shape), 100.0 + t, dtype=network.dtype)
        delivery = network.step(payload, active=half if t == 7 else None)
        if t == 20:
            network.reset(half)
        out.append((delivery.delivered, delivery.stamp, delivery.payload.double()))
    out.append((network.slot, network.arrivals, network.length))
    return out


def _assert_same(a, b) -> None:
    for x, y in zip(a, b, strict=True):
        for u, v in zip(x, y, strict=True):
            assert torch.equal(u, v)


@pytest.mark.parametrize("name", MODELS)
def test_a_clone_is_independent_and_replays_the_same_slots(name):
    network = _build(name)
    copy = network.clone()
    assert isinstance(copy, nn.Module) and copy.generator is not network.generator
    slot = copy.slot.clone()
    expected = _run(network)  # stepping the original leaves the copy where it was
    assert torch.equal(copy.slot, slot)
    _assert_same(_run(copy), expected)


@pytest.mark.parametrize("name", MODELS)
def test_state_dict_round_trip_through_torch_save(name):
    """Saved with torch.save, loaded with torch.load's default weights_only=True into a
    network built from the saved settings: the next slots are the original's."""
    network = _build(name)
    buffer = io.BytesIO()
    torch.save(network.state_dict(), buffer)
    buffer.seek(0)
    restored = type(network).from_state_dict(torch.load(buffer))
    _assert_same(_run(restored), _run(network))


@pytest.mark.parametrize("name", MODELS)
def test_to_float64_converts_the_payloads_and_keeps_the_stream(name):
    network, twin = _build(name), _build(name)
    assert network.to(torch.float64) is network
    assert network.dtype == torch.float64 and network.p.dtype == torch.float32
    out = network.step(torch.full((NUM_ENVS, 2), 0.5, dtype=torch.float64))
    assert out.payload.dtype == torch.float64
    twin.step(torch.full((NUM_ENVS, 2), 0.5))
    # the same draws: float32 payloads (small integers) are exact in float64
    _assert_same(_run(network), _run(twin))
    assert network.state_dict()["_extra_state"]["settings"]["dtype"] == torch.float64


@pytest.mark.parametrize("name", ["fcfs", "fcfs loss", "random_delay geometric"])
def test_a_transform_without_its_queue_loads_a_saved_one(name):
    """The queue is built at the first reset; a fresh transform builds it from the saved
    simulator's class and settings, then loads its state (a ring that grew included)."""
    env = AutoResetCounter(torch.full((4,), 10**6))
    kwargs = {"in_keys": ["measurement"], "seed": 0, "capacity": 1, "model": MODELS[name]()}
    transform = NetworkTransform(0.45, 0.5, **kwargs)
    first = TransformedEnv(env, transform)
    first.rollout(30, break_when_any_done=False)
    fresh = NetworkTransform(0.45, 0.5, **kwargs)
    assert fresh.queue is None
    fresh.load_state_dict(transform.state_dict())
    assert type(fresh.queue) is type(transform.queue)
    _assert_same(_run(fresh.queue), _run(transform.queue))
    assert fresh.clone().queue is not fresh.queue
