"""The queue behind NetworkTransform: its block-at-once simulation equals the slot-by-slot
recursion, and its state follows clone and state_dict (the transform's buffers)."""

from __future__ import annotations

import pytest
import torch

from laa_rl.network import FCFSQueue


def step_all(queue: FCFSQueue, payload: torch.Tensor, slot_by_slot: bool):
    """One slot; ``slot_by_slot`` takes the per-slot recursion (an all-True partial step
    uses the same draws but none of the block's closed form)."""
    active = torch.ones(queue.num_envs, dtype=torch.bool) if slot_by_slot else None
    return queue.step(payload, active=active)


@pytest.mark.parametrize(
    ("n", "p", "q", "mode"),
    [
        (8, 0.3, 0.35, "fixed"),
        (1024, 0.1, 0.3, "fixed"),
        (16, 0.3, 0.5, "varying"),
        (1, 0.5, 0.6, "fixed"),
    ],
)
def test_block_simulation_equals_the_slot_by_slot_recursion(n, p, q, mode):
    """Same seed, same draws: deliveries, stamps, payloads and counters agree slot by slot
    over several blocks, through partial and full resets and buffer growth."""
    kwargs = {"mode": mode, "capacity": 2, "seed": 5, "allow_unstable": True}
    planned, stepped = FCFSQueue(n, (3,), p, q, **kwargs), FCFSQueue(n, (3,), p, q, **kwargs)
    payloads = torch.randn(700, n, 3)
    mask = torch.arange(n) % 3 == 0
    for t in range(700):
        if t in (90, 333):
            planned.reset(mask)
            stepped.reset(mask)
        if t == 500:
            planned.reset()
            stepped.reset()
        a = step_all(planned, payloads[t], slot_by_slot=False)
        b = step_all(stepped, payloads[t], slot_by_slot=True)
        assert torch.equal(a.delivered, b.delivered), t
        assert torch.equal(a.stamp, b.stamp), t
        assert torch.equal(a.payload, b.payload), t
        # length and slot first: inside a block they come from the plan, not the counters
        for name in ("length", "slot", "arrivals", "deliveries"):
            assert torch.equal(getattr(planned, name), getattr(stepped, name)), (t, name)
    assert planned.deliveries.sum() > 0 and planned.capacity > 2  # it grew


def test_clone_and_state_dict_continue_the_same_stream():
    queue = FCFSQueue(32, (2,), 0.3, 0.5, seed=1)
    for t in range(37):  # mid-block
        queue.step(torch.full((32, 2), float(t)))
    copies = [queue.clone(), FCFSQueue.from_state_dict(queue.state_dict())]
    payload = torch.randn(32, 2)
    expected = [queue.step(payload) for _ in range(50)]
    for copy in copies:
        for want in expected:
            got = copy.step(payload)
            assert torch.equal(got.stamp, want.stamp) and torch.equal(got.payload, want.payload)
